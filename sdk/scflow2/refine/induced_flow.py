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


def pose_induced_flow(
    xyz_obj: np.ndarray, valid: np.ndarray, K: np.ndarray, T0_cam_obj: np.ndarray, T_cam_obj: np.ndarray
) -> np.ndarray:
    """xyz_obj: (H, W, 3) metres object frame; valid: (H, W) bool; K: (3, 3);
    T0_cam_obj, T_cam_obj: (4, 4) -> (H, W, 2) float64 flow (du, dv), 0 where invalid."""
    h, w = valid.shape
    pts = xyz_obj.reshape(-1, 3)
    uv0 = project(K, se3_act(T0_cam_obj, pts))
    uv1 = project(K, se3_act(T_cam_obj, pts))
    flow = (uv1 - uv0).reshape(h, w, 2)
    ok = valid & np.all(np.isfinite(flow), -1)
    return np.where(ok[..., None], flow, 0.0)
