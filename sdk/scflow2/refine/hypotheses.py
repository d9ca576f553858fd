"""Multi-start rescue: when the selected pose still agrees poorly with the depth, restart the
network from that pose rotated about the object's centre, and moved across the viewing
direction, and keep whichever scores best.

Why: on novel meshes with the paper's training jitter, the refined poses that miss ADD < 0.1 d
are mostly a wrong rotation basin (10 of 12 were 19-43 deg off) whose depth score is below the
ground truth's in every case (0.11-0.88 vs 0.72-0.97), so the score can tell them apart, but
one network run from there does not leave the basin. Starting it again from a few rotated poses does
(`benchmarks/hypotheses.md`).

Conventions: poses (4, 4) float64 T_cam_obj, metres, of the bounding-box-centred mesh (the
refiner works on that), so the object's centre in the camera frame is T[:3, 3].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..geometry.se3 import so3_exp


@dataclass(frozen=True)
class HypothesisConfig:
    """enabled: run the rescue; below: only for poses whose score (score.pose_score) is below
    this; accept_min: a rescued pose is returned only if it scores at least this (and beats
    the first pick by the refiner's margin rule): a rescue that still scores low has found
    another wrong basin as often as the right one; angle_deg: the rotation of each start;
    axes: the camera axes to rotate about ("x", "y": out of plane, "z": in plane), two starts
    each; iterations: network iterations from each start (None: the refine call's); passes:
    network passes from each start (each re-crops and re-renders, as RefinerConfig.passes);
    shift_diameters: also start from the pose moved by -/+ this x the diameter along each of
    the camera's axes in shift_axes (two starts each; 0: no shifted starts); after_guard: also
    rescue an object whose network pose the divergence guard rejected (status DIVERGED; a
    rescued pose then returns status OK); turn_deg: the turn check, last of all: polish the
    pose turned -/+ this about the mesh's principal axis (`PreparedMesh.principal_axis`) and
    return the better polish if it scores turn_margin above the pose (0: off); turn_below: only
    for a pose scoring below this; turn_screen_stride: screen the turns first with a cheap
    polish (this render stride, one render) and give the refiner's full polish only to the
    best screened turn, and only if it already scores above the pose (0: both turns get the
    full polish)."""

    enabled: bool = True
    below: float = 0.7
    accept_min: float = 0.7
    angle_deg: float = 30.0
    axes: str = "xyz"
    iterations: int | None = None
    passes: int = 1
    # shifted starts and the rescue after the guard, session 11 (tuning seeds 0 / 3, 64 frames,
    # `benchmarks/refiner_variants.py`; "ell" = the guard's depth ellipsoid alone): paper jitter
    # ADD < 0.1 d 93.8 / 84.4 % -> 93.8 / 85.9 %, AR 96.8 / 90.3 -> 96.8 / 91.5; noise sweep AR L30
    # 94.7 / 88.6 -> 94.7 / 92.3, L50 67.9 / 69.9 -> 71.7 / 72.1, degraded unchanged, L10 equal.
    # Either alone gained at most half of that (the frames it adds are mostly small objects whose
    # crop, made at the initial pose, cuts off part of the object: the network diverges, the guard
    # fires, and only a shifted start sees the whole object). Also tried, not adopted: two more
    # starts moved along the viewing ray by -/+ 12 % of the distance: seeds 0 / 3 unchanged,
    # seed 4 (128 frames) 83.6 -> 84.4 % (one frame)
    shift_diameters: float = 0.5
    shift_axes: str = "xy"
    after_guard: bool = True
    # the turn check, session 12 (tuning seeds 0 / 3 / 4, 64 / 64 / 128 paper-jitter frames, the
    # default pipeline's returned poses, /tmp probes): polishing the pose turned -/+ 30 deg about
    # the principal axis and keeping it at >= 0.05 above the returned pose's score moved 2 / 1 / 2
    # misses to ADD < 0.1 d (returned poses 0.12-0.27 d off, scoring 0.61-0.88; the turned
    # polishes 0.87-0.96) and no hit away; -/+ 60 deg as well lost one hit (seed 4) at margins
    # 0.02-0.05; a margin of 0.02 lost one hit (seed 0). The raw turned poses score too low to pick
    # from without the polish (0.51-0.61 where their polish reached 0.89-0.96).
    turn_deg: float = 30.0
    turn_below: float = 0.9
    turn_margin: float = 0.05
    # ... screened (session 13, opt-in): each turn's cheap polish (stride 4, one render) first,
    # the full polish for the better one only if it already scores above the pose. Tuning seeds
    # 0 / 3 / 4, paper jitter ADD < 0.1 d 96.9 / 87.5 / 89.1 % either way (AR 97.8 / 93.4 / 93.9 ->
    # 97.8 / 93.2 / 93.9), seed-0 noise L3-L50 within 0.1 AR; the check on the demo frame (which
    # scores 0.86, so it runs) 16 -> 8 ms (benchmarks/turn_cost.py). But on the held-out frames it
    # lost one of the turn check's mends (seed 1 frame 30, 0.001 -> 0.20 d; ADD < 0.1 d 87.5 -> 85.9 %,
    # seed 2 unchanged), so the default gives both turns the full polish (0)
    turn_screen_stride: int = 0

    def __post_init__(self):
        if not 0.0 <= self.below <= 1.0:
            raise InputError(f"HypothesisConfig.below must be a score in [0, 1], got {self.below}.")
        if not 0.0 <= self.accept_min <= 1.0:
            raise InputError(f"HypothesisConfig.accept_min must be a score in [0, 1], got {self.accept_min}.")
        if not 0.0 < self.angle_deg <= 90.0:
            raise InputError(f"HypothesisConfig.angle_deg must be in (0, 90] degrees, got {self.angle_deg}.")
        if not self.axes or set(self.axes) - set("xyz") or len(set(self.axes)) != len(self.axes):
            raise InputError(f"HypothesisConfig.axes must be distinct letters of 'xyz', got {self.axes!r}.")
        if self.iterations is not None and not (isinstance(self.iterations, int) and 1 <= self.iterations <= 32):
            raise InputError(f"HypothesisConfig.iterations must be None or an int in [1, 32], got {self.iterations!r}.")
        if not (isinstance(self.passes, int) and 1 <= self.passes <= 4):
            raise InputError(f"HypothesisConfig.passes must be an int in [1, 4], got {self.passes!r}.")
        if not 0.0 <= self.shift_diameters <= 2.0:
            raise InputError(f"HypothesisConfig.shift_diameters must be in [0, 2] (x the diameter), got {self.shift_diameters}.")
        if not 0.0 <= self.turn_deg <= 90.0:
            raise InputError(f"HypothesisConfig.turn_deg must be in [0, 90] degrees (0: no turn check), got {self.turn_deg}.")
        if not 0.0 <= self.turn_below <= 1.0:
            raise InputError(f"HypothesisConfig.turn_below must be a score in [0, 1], got {self.turn_below}.")
        if not 0.0 <= self.turn_margin < 1.0:
            raise InputError(f"HypothesisConfig.turn_margin must be in [0, 1) (score units), got {self.turn_margin}.")
        if not (isinstance(self.turn_screen_stride, int) and 0 <= self.turn_screen_stride <= 8):
            raise InputError(f"HypothesisConfig.turn_screen_stride must be an int in [0, 8] (0: no screening), got {self.turn_screen_stride!r}.")
        if not self.shift_axes or set(self.shift_axes) - set("xyz") or len(set(self.shift_axes)) != len(self.shift_axes):
            raise InputError(f"HypothesisConfig.shift_axes must be distinct letters of 'xyz', got {self.shift_axes!r}.")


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
