"""Pose-induced flow: how the rendered visible surface moves in the crop when P0 becomes P.

    F(p) = pi(K (R X_obj(p) + t)) - pi(K (R0 X_obj(p) + t0)),   X_obj(p) from the render at P0

on the valid (rendered) pixels and 0 elsewhere. With K = K' this is the flow in crop pixels;
with K = scale_intrinsics(K', 8) and the grid render it is the flow on the 1/8 feature grid
in grid cells (exactly the crop flow / 8). The torch twin in training is parity-tested.
"""

from __future__ import annotations

import numpy as np

from ..geometry.camera import project
from ..geometry.se3 import se3_act


def reference_projection(xyz_obj: np.ndarray, K: np.ndarray, T0_cam_obj: np.ndarray) -> np.ndarray:
    """xyz_obj: (H, W, 3); K: (3, 3); T0_cam_obj: (4, 4) -> (H*W, 2) pi(K (R0 X + t0)), the
    constant start of every iteration's flow (compute it once, before the loop)."""
    return project(K, se3_act(T0_cam_obj, xyz_obj.reshape(-1, 3)))


def pose_induced_flow(
    xyz_obj: np.ndarray, valid: np.ndarray, K: np.ndarray, T0_cam_obj: np.ndarray, T_cam_obj: np.ndarray,
    uv0: np.ndarray | None = None,
) -> np.ndarray:
    """xyz_obj: (H, W, 3) metres object frame; valid: (H, W) bool; K: (3, 3);
    T0_cam_obj, T_cam_obj: (4, 4); uv0: optional `reference_projection` (same result, less
    work per iteration) -> (H, W, 2) float64 flow (du, dv), 0 where invalid."""
    h, w = valid.shape
    if uv0 is None:
        uv0 = reference_projection(xyz_obj, K, T0_cam_obj)
    uv1 = project(K, se3_act(T_cam_obj, xyz_obj.reshape(-1, 3)))
    flow = (uv1 - uv0).reshape(h, w, 2)
    ok = valid & np.all(np.isfinite(flow), -1)
    return np.where(ok[..., None], flow, 0.0)
