"""The per-iteration pose update and field reset in numpy (twins of the torch training code).

    field T_{k-1} = P_{k-1} P0^-1                         (constant SE(3) field, camera frame)
    base = exp(dx_global) T_{k-1} P0   (Gauss-Newton modes)  or  P_{k-1}  (regressor only)
    P_k  = update(base, rot6d(r6), dt)  (regressor modes; see geometry.se3.apply_pose_update)
"""

from __future__ import annotations

import numpy as np

from ..geometry.se3 import apply_pose_update, rot6d_to_matrix, se3_exp, se3_inverse

REGRESSOR, GAUSS_NEWTON, GN_PLUS_CORRECTION = "regressor", "gauss_newton", "gn_plus_correction"
POSE_UPDATE_MODES = (REGRESSOR, GAUSS_NEWTON, GN_PLUS_CORRECTION)


def relative_field(T0_cam_obj: np.ndarray, T_cam_obj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(B, 4, 4) P0, (B, 4, 4) P -> field (R (B, 3, 3), t (B, 3)) = P P0^-1."""
    F = T_cam_obj @ se3_inverse(T0_cam_obj)
    return F[:, :3, :3], F[:, :3, 3]


def compose_pose(mode: str, P_prev: np.ndarray, P0: np.ndarray, dx_global: np.ndarray,
                 rot6d: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """P_prev, P0: (B, 4, 4); dx_global: (B, 6) twist [v, w]; rot6d: (B, 6); dt: (B, 3) -> P_k."""
    if mode == REGRESSOR:
        base = P_prev
    else:
        base = se3_exp(dx_global) @ P_prev  # exp(dx) (P_{k-1} P0^-1) P0
    if mode == GAUSS_NEWTON:
        return base
    return apply_pose_update(base, rot6d_to_matrix(rot6d), dt)
