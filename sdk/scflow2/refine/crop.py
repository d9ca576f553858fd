"""Crop from the initial pose: a square box around the projected mesh, K' = A K, and warps.

Convention: pixel centres at integer coordinates in both the image and the crop. The box is
[x_lo, x_lo + side] x [y_lo, y_lo + side] in continuous image coordinates; crop pixel i covers
image coordinates x_lo + [i, i + 1] * side / S, so its centre is
    u = x_lo + (i + 0.5) side / S   <=>   i = s (u - x_lo) - 0.5,   s = S / side,
and A = [[s, 0, -s x_lo - 0.5], [0, s, -s y_lo - 0.5], [0, 0, 1]], K' = A K. Every warp uses
exactly A (= K' K^-1): RGB bilinear, depth and masks nearest (depth is never blended across
edges). Boxes partly outside the image are padded (RGB with PAD_RGB, depth/masks with 0), not
clipped or shifted.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import InputError
from ..geometry.camera import project
from ..geometry.se3 import se3_act
from ..render.mesh import PreparedMesh

PAD_RGB = 0
MIN_SIDE_PX = 4.0  # an object projecting smaller than this cannot be refined


@dataclass(frozen=True)
class CropBox:
    """A square crop. x_lo, y_lo, side: continuous image coordinates (pixels); size: S."""

    x_lo: float
    y_lo: float
    side: float
    size: int

    @property
    def A(self) -> np.ndarray:
        """(3, 3) image -> crop pixel transform (K' = A K)."""
        s = self.size / self.side
        return np.array([[s, 0, -s * self.x_lo - 0.5], [0, s, -s * self.y_lo - 0.5], [0, 0, 1.0]])

    def K_crop(self, K: np.ndarray) -> np.ndarray:
        """K: (3, 3) of the image -> (3, 3) K' of the S x S crop."""
        return self.A @ K

    def overlaps(self, height: int, width: int) -> bool:
        """Whether the box covers at least one pixel centre of an H x W image."""
        return (self.x_lo < width - 0.5 and self.x_lo + self.side > -0.5
                and self.y_lo < height - 0.5 and self.y_lo + self.side > -0.5)


def crop_box_from_pose(
    mesh: PreparedMesh, K: np.ndarray, T_cam_obj: np.ndarray, rho: float, size: int
) -> CropBox:
    """Square box around the projection of the mesh's sample vertices at T_cam_obj.

    mesh: PreparedMesh; K: (3, 3); T_cam_obj: (4, 4) metres; rho: side scale (1.1 at test);
    size: crop side S in pixels. Raises InputError if part of the mesh is behind the camera
    or the projection is smaller than MIN_SIDE_PX.
    """
    pts = se3_act(T_cam_obj, mesh.sample_points)
    if np.any(pts[:, 2] <= 1e-3):
        raise InputError("pose puts part of the object behind the camera; pass T_cam_obj in metres with +Z forward.")
    uv = project(K, pts)
    lo, hi = uv.min(0), uv.max(0)
    centre = (lo + hi) / 2
    side = float(max(hi - lo)) * rho
    if side < MIN_SIDE_PX:
        raise InputError(f"the object projects to {side:.1f} px only; it is too far or too small to refine.")
    return CropBox(float(centre[0] - side / 2), float(centre[1] - side / 2), side, int(size))


def _warp(img: np.ndarray, box: CropBox, interp: int, pad) -> np.ndarray:
    return cv2.warpAffine(
        img, box.A[:2], (box.size, box.size), flags=interp,
        borderMode=cv2.BORDER_CONSTANT, borderValue=pad,
    )


def warp_rgb(rgb: np.ndarray, box: CropBox) -> np.ndarray:
    """rgb: (H, W, 3) uint8 -> (S, S, 3) uint8, bilinear."""
    return _warp(rgb, box, cv2.INTER_LINEAR, (PAD_RGB,) * 3)


def warp_depth(depth: np.ndarray, box: CropBox) -> np.ndarray:
    """depth: (H, W) float32 metres -> (S, S) float32, nearest neighbour, 0 outside."""
    return _warp(np.asarray(depth, np.float32), box, cv2.INTER_NEAREST, 0)


def warp_mask(mask: np.ndarray, box: CropBox) -> np.ndarray:
    """mask: (H, W) bool -> (S, S) bool, nearest neighbour, False outside."""
    return _warp(mask.astype(np.uint8), box, cv2.INTER_NEAREST, 0).astype(bool)


def scaled_box(box: CropBox, stride: int) -> CropBox:
    """The same box sampled at S / stride pixels (its K is scale_intrinsics(K', stride))."""
    return CropBox(box.x_lo, box.y_lo, box.side, box.size // stride)


def dilate_mask(mask: np.ndarray, radius_px: int) -> np.ndarray:
    """mask: (S, S) bool -> bool dilated by a (2r+1) square (the input mask of the refiner)."""
    if radius_px <= 0:
        return mask.copy()
    kernel = np.ones((2 * radius_px + 1, 2 * radius_px + 1), np.uint8)
    return cv2.dilate(mask.astype(np.uint8), kernel).astype(bool)
