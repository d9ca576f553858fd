"""Checks at the public boundary: each raises `InputError` naming the argument and the fix.

Inside the package the checked values are trusted; these run once per public call.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError
from .geometry.se3 import nearest_rotation

ROTATION_TOL = 1e-3  # poses from files are rigid only to their text or float32 precision (5 digits: ~1e-5)
ROTATION_EXACT = 1e-12  # rigid to float64 rounding: returned unchanged
MIN_DEPTH_M = 0.01  # an object closer than 1 cm to the camera centre is rejected
MIN_MEDIAN_DEPTH_M = 0.05  # a depth image whose median valid depth is below 5 cm is mis-scaled


def check_K(K, name: str = "K") -> np.ndarray:
    """K: (3, 3) finite intrinsics with positive focal lengths -> float64 copy."""
    K = np.asarray(K)
    if K.shape != (3, 3):
        raise InputError(f"{name} must be a (3, 3) intrinsics matrix, got shape {K.shape}.")
    if not np.issubdtype(K.dtype, np.number):
        raise InputError(f"{name} must be numeric, got dtype {K.dtype}.")
    K = K.astype(np.float64)
    if not np.all(np.isfinite(K)):
        raise InputError(f"{name} contains NaN or inf; pass the camera's finite intrinsics.")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(
            f"{name} has non-positive focal length (fx={K[0, 0]:g}, fy={K[1, 1]:g}); "
            "pass the OpenCV pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0."
        )
    if abs(K[2, 0]) > 1e-8 or abs(K[2, 1]) > 1e-8 or abs(K[2, 2] - 1) > 1e-5 or abs(K[1, 0]) > 1e-9 or abs(K[0, 1]) > 1e-9:
        raise InputError(f"{name} must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew), got {K.tolist()}.")
    return K


def rotation_deviation(T) -> float:
    """T: (4, 4) pose or (3, 3) rotation -> max |R^T R - I| (0 for an exact rotation)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape not in ((4, 4), (3, 3)):
        raise InputError(f"rotation_deviation needs a (4, 4) pose or a (3, 3) rotation, got shape {T.shape}.")
    R = T[:3, :3]
    return float(np.abs(R.T @ R - np.eye(3)).max())


def check_pose(T, name: str = "pose") -> np.ndarray:
    """T: (4, 4) T_cam_obj, R orthonormal with det +1 up to ROTATION_TOL, last row [0, 0, 0, 1]
    -> float64 copy with R projected onto SO(3) (SVD) when it deviates by more than
    ROTATION_EXACT; an already rigid pose comes back bit-identical."""
    T = np.asarray(T)
    if T.shape != (4, 4):
        hint = " (a 3x4 [R | t]? append the row [0, 0, 0, 1])" if T.shape == (3, 4) else ""
        raise InputError(f"{name} must be a (4, 4) matrix T_cam_obj, got shape {T.shape}{hint}.")
    if not np.issubdtype(T.dtype, np.number):
        raise InputError(f"{name} must be numeric, got dtype {T.dtype}.")
    T = T.astype(np.float64)  # a copy: the caller's array is never changed
    if not np.all(np.isfinite(T)):
        raise InputError(f"{name} contains NaN or inf; pass a finite rigid transform.")
    if np.abs(T[3] - (0.0, 0.0, 0.0, 1.0)).max() > 1e-5:
        raise InputError(f"{name} must have last row [0, 0, 0, 1], got {T[3].tolist()}.")
    R = T[:3, :3]
    err, det = rotation_deviation(T), float(np.linalg.det(R))
    if err > ROTATION_TOL:
        raise InputError(
            f"{name} is not rigid: R^T R deviates from I by {err:.2e} (accepted up to {ROTATION_TOL:g}, "
            f"then projected onto SO(3)); det(R) = {det:.4f}. Pass a rotation matrix, not a scaled or "
            "sheared one (scale folded into R? rows and columns of a 3x4 / 4x4 mixed up?)."
        )
    if det < 0:
        raise InputError(
            f"{name} has a reflection (det(R) = {det:.4f}), not a rotation: a left-handed frame or a "
            "flipped axis; negate that axis (one column of R) so that det(R) = +1."
        )
    T[3] = (0.0, 0.0, 0.0, 1.0)
    if err > ROTATION_EXACT:
        T[:3, :3] = nearest_rotation(R)
    return T


def check_in_front(T_cam_obj: np.ndarray, name: str = "pose") -> None:
    """The object origin must lie in front of the camera (Z > MIN_DEPTH_M)."""
    z = T_cam_obj[2, 3]
    if z <= MIN_DEPTH_M:
        raise InputError(
            f"{name} puts the object at Z = {z:.4f} m, behind or at the camera; poses are "
            "T_cam_obj in metres with +Z forward (did you pass T_obj_cam or millimetres?)."
        )


def check_image_size(size, name: str = "size") -> tuple[int, int]:
    """size: (H, W) positive ints -> tuple."""
    try:
        h, w = (int(s) for s in size)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be (height, width) integers, got {size!r}.") from None
    if h <= 0 or w <= 0 or h > 16384 or w > 16384:
        raise InputError(f"{name} must be positive and at most 16384, got {(h, w)}.")
    return h, w


def check_rgb(rgb, name: str = "rgb") -> np.ndarray:
    """rgb: (H, W, 3) uint8, RGB order."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        hint = " (channels-first? transpose to (H, W, 3))" if rgb.ndim == 3 and rgb.shape[0] == 3 else ""
        raise InputError(f"{name} must be (H, W, 3) uint8 RGB, got shape {rgb.shape}{hint}.")
    if rgb.dtype != np.uint8:
        raise InputError(
            f"{name} must be uint8 in [0, 255], got dtype {rgb.dtype}; for float images in "
            "[0, 1] pass (img * 255).round().astype(np.uint8)."
        )
    return rgb


def check_mask(mask, shape: tuple[int, int], name: str = "mask") -> np.ndarray:
    """mask: (H, W) bool, or integers / floats where nonzero = object (a detector's or a
    segmenter's mask of the object's visible pixels) -> (H, W) bool with at least one pixel."""
    mask = np.asarray(mask)
    if mask.ndim != 2 or mask.shape != tuple(shape):
        raise InputError(f"{name} must be a (H, W) = {tuple(shape)} array like rgb (the object's visible pixels), got shape {mask.shape}.")
    if not (mask.dtype == bool or np.issubdtype(mask.dtype, np.number)):
        raise InputError(f"{name} must be bool (or numeric, nonzero = object), got dtype {mask.dtype}.")
    if mask.dtype != bool:
        if not np.all(np.isfinite(mask)):
            raise InputError(f"{name} contains NaN or inf; pass a bool mask (True = object).")
        mask = mask != 0
    if not mask.any():
        raise InputError(f"{name} has no object pixels; pass None to refine this object without a mask.")
    return mask


def check_depth(depth, shape: tuple[int, int] | None = None, name: str = "depth") -> np.ndarray:
    """depth: (H, W) float metres, 0 = invalid; NaN/inf/negative become invalid (0).

    Raises when the values look like millimetres (median valid depth above 20 m).
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise InputError(f"{name} must be a (H, W) array in metres, got shape {depth.shape}.")
    if shape is not None and depth.shape != tuple(shape):
        raise InputError(f"{name} has shape {depth.shape} but rgb is {tuple(shape)}; register them.")
    if not np.issubdtype(depth.dtype, np.number):
        raise InputError(f"{name} must be numeric, got dtype {depth.dtype}.")
    depth = np.array(depth, dtype=np.float32)  # a copy: the caller's array is never changed
    with np.errstate(invalid="ignore"):
        np.copyto(depth, 0.0, where=~((depth > 0) & (depth < np.inf)))  # NaN, inf, <= 0 -> invalid
    sub = depth[::4, ::4]  # the units check needs a robust statistic, not every pixel
    valid = sub[sub > 0]
    median = float(np.median(valid)) if valid.size else 0.0
    if median > 20.0:
        raise InputError(
            f"{name} looks like millimetres (median {median:.0f}); the SDK expects "
            "metres: pass depth_mm / 1000 (or depth_raw * depth_scale / 1000 for BOP data)."
        )
    if 0 < median < MIN_MEDIAN_DEPTH_M:
        raise InputError(
            f"{name} has a median valid depth of {median * 1000:.2f} mm; the SDK expects metres "
            "(was a metric depth scaled by 1/1000 twice?)."
        )
    return depth
