"""Network inputs from a crop: masking, normalised XYZ maps, grid quantities.

One implementation, used by the SDK at run time and by the training data engine.

Convention: images channels-first float32 (C, S, S); RGB in [0, 1]; XYZ maps are camera
coordinates relative to the initial object position t0, divided by the object radius
(diameter / 2), with a 4th channel that is 1 where depth is valid. The real input is masked by
the rendered mask dilated by DILATE_FRAC of the crop side (the same at training and test).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.camera import depth_to_xyz
from .crop import dilate_mask

DILATE_FRAC = 0.08  # official: 39 px box at 256 (radius 19); here radius ~10 px at 128


@dataclass(frozen=True)
class CropInputs:
    """Dense inputs of the encoder graph for one crop (no batch axis).

    real_rgb, ren_rgb: (3, S, S) float32 [0, 1]; real_xyz, ren_xyz: (4, S, S) float32;
    ren_mask: (1, S, S) float32; real_depth_masked: (S, S) float32 metres.
    """

    real_rgb: np.ndarray
    real_xyz: np.ndarray
    ren_rgb: np.ndarray
    ren_xyz: np.ndarray
    ren_mask: np.ndarray
    real_depth_masked: np.ndarray


def xyz_map(depth: np.ndarray, K: np.ndarray, t0: np.ndarray, radius_m: float) -> np.ndarray:
    """depth: (S, S) metres; K: (3, 3) crop intrinsics; t0: (3,) metres -> (4, S, S) float32
    [(XYZ - t0) / radius, valid]."""
    valid = depth > 0
    xyz = depth_to_xyz(depth, K)
    out = np.empty((4,) + valid.shape, np.float32)
    for c in range(3):  # channel by channel: the float64 values of the whole-map form, written once
        out[c] = np.where(valid, (xyz[..., c] - t0[c]) / radius_m, 0.0)
    out[3] = valid
    return out


def input_mask(ren_mask: np.ndarray) -> np.ndarray:
    """(S, S) bool rendered mask -> the pixels the real inputs keep: the mask dilated by DILATE_FRAC x S."""
    return dilate_mask(ren_mask, int(round(DILATE_FRAC * ren_mask.shape[0])))


def crop_inputs(
    real_rgb: np.ndarray,
    real_depth: np.ndarray,
    ren_rgb: np.ndarray,
    ren_depth: np.ndarray,
    ren_mask: np.ndarray,
    K_crop: np.ndarray,
    t0: np.ndarray,
    radius_m: float,
) -> CropInputs:
    """real_rgb: (S, S, 3) uint8; real_depth: (S, S) metres; ren_rgb: (S, S, 3) float [0, 1];
    ren_depth: (S, S) metres; ren_mask: (S, S) bool; K_crop: (3, 3); t0: (3,) initial
    translation; radius_m: object radius -> CropInputs."""
    keep = input_mask(ren_mask)
    rgb = np.where(keep, real_rgb.transpose(2, 0, 1).astype(np.float32) / 255.0, np.float32(0.0))
    depth = np.where(keep, real_depth, 0.0).astype(np.float32)
    return CropInputs(
        real_rgb=rgb,
        real_xyz=xyz_map(depth, K_crop, t0, radius_m),
        ren_rgb=np.asarray(ren_rgb, np.float32).transpose(2, 0, 1),
        ren_xyz=xyz_map(np.where(ren_mask, ren_depth, 0.0), K_crop, t0, radius_m),
        ren_mask=ren_mask[None].astype(np.float32),
        real_depth_masked=depth,
    )


def grid_depth_from_crop(depth_crop: np.ndarray, stride: int) -> np.ndarray:
    """depth_crop: (S, S) -> (S/stride, S/stride) nearest sample at each cell centre
    (cell centre stride*j + (stride-1)/2 rounds to pixel stride*j + stride/2)."""
    return np.ascontiguousarray(depth_crop[stride // 2 :: stride, stride // 2 :: stride])
