"""Start poses of the rescue stages: the multi-start's rotated and shifted starts, the turn check's
turns about the mesh's principal axis (stages.py runs them).

Why: on novel meshes with the paper's training jitter, the refined poses that miss ADD < 0.1 d
are mostly a wrong rotation basin (10 of 12 were 19-43 deg off) whose depth score is below the
ground truth's in every case (0.11-0.88 vs 0.72-0.97), so the score can tell them apart, but
one network run from there does not leave the basin. Starting it again from a few rotated poses does
(`benchmarks/hypotheses.md`).

Conventions: poses (4, 4) float64 T_cam_obj, metres, of the bounding-box-centred mesh (the
refiner works on that), so the object's centre in the camera frame is T[:3, 3].
"""

from __future__ import annotations

import numpy as np

from ..geometry.se3 import so3_exp


def rotated_starts(T_cam_obj: np.ndarray, angle_deg: float, axes: str = "xyz") -> list[np.ndarray]:
    """(4, 4) T_cam_obj -> 2 len(axes) poses: T rotated by -angle and +angle about each of the
    camera's axes (letters of "xyz") through the object's origin (the translation is kept)."""
    T = np.asarray(T_cam_obj, np.float64)
    out = []
    for axis in ("xyz".index(a) for a in axes):
        for sign in (-1.0, 1.0):
            H = T.copy()
            H[:3, :3] = so3_exp(np.eye(3)[axis] * sign * np.deg2rad(angle_deg)) @ T[:3, :3]
            out.append(H)
    return out


def shifted_starts(T_cam_obj: np.ndarray, shift_m: float, axes: str = "xy") -> list[np.ndarray]:
    """(4, 4) T_cam_obj -> 2 len(axes) poses: T moved by -shift_m and +shift_m (metres) along
    each of the camera's axes (letters of "xyz"); the rotation is kept."""
    T = np.asarray(T_cam_obj, np.float64)
    out = []
    for axis in ("xyz".index(a) for a in axes):
        for sign in (-1.0, 1.0):
            H = T.copy()
            H[axis, 3] += sign * shift_m
            out.append(H)
    return out


def turned_poses(T_cam_obj: np.ndarray, centre_obj: np.ndarray, axis_obj: np.ndarray, angle_deg: float) -> list[np.ndarray]:
    """(4, 4) T_cam_obj -> [T turned by -angle, T turned by +angle] about the object-frame axis
    axis_obj (unit) through the object-frame point centre_obj (T @ the turn, which keeps
    centre_obj where T puts it)."""
    T = np.asarray(T_cam_obj, np.float64)
    c = np.asarray(centre_obj, np.float64)
    out = []
    for sign in (-1.0, 1.0):
        R = so3_exp(np.asarray(axis_obj, np.float64) * sign * np.deg2rad(angle_deg))
        turn = np.eye(4)
        turn[:3, :3], turn[:3, 3] = R, c - R @ c
        out.append(T @ turn)
    return out
