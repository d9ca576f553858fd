"""Registration rescue: robust nearest-neighbour point-to-plane ICP against the observed depth.

Beyond the paper (ARCHITECTURE section 2, step 7). The depth polish (polish.py) associates
each model point with the observed pixel it projects to: cheap, sub-millimetre, but its basin
ends near 10-15 deg. When the best candidate still scores poorly (the network left a large
error, typically a rotation of 15-30 deg), this stage associates in 3-D instead, as classical
ICP does, which reaches much further. numpy + OpenCV's FLANN k-d tree; no Open3D.

Method (T is T_cam_obj, metres):
    Model: the visible surface rendered at the start pose (every `render_stride`-th crop pixel:
        object-frame points and normals), at most `max_model_points`.
    Scene: observed crop depth on every `scene_stride`-th pixel inside the render mask dilated
        by `region_frac` x the projected diameter, with |z - z_T| < diameter; back-projected
        with K_crop, indexed once in a k-d tree.
    Coarse to fine, for each max correspondence distance d in `distances_m`, at most
    `steps_per_distance` steps: x = T X_obj, nearest scene point x_obs (exact, FLANN's
    single k-d tree: repeatable),
    pairs closer than d kept; residual r = n . (x - x_obs) (model normals); Tukey weights
    (polish.robust_weights, scale >= noise_floor_m); one point_to_plane_step (pivot the box centre,
    trust region d); next distance when the step moves less than `min_step_m`.
Guards (input pose returned, flagged): fewer than `min_points` model or scene points or pairs,
a non-finite solve, or a total motion above `max_motion_frac` x diameter. Bounded time:
at most len(distances_m) x steps_per_distance steps, one render, one tree.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import InputError
from ..geometry.camera import backproject
from ..render import PreparedMesh, RenderResult, render_strided
from .polish import PolishConfig, PolishResult, PolishStatus, box_motion, robust_weights, point_to_plane_step


@dataclass(frozen=True)
class RegisterConfig:
    """Registration settings (module docstring). enabled: False returns the start pose
    (DISABLED). The refiner runs it when the best candidate scores below
    RefinerConfig.register_below (benchmarks/DECISIONS.md)."""

    enabled: bool = True
    distances_m: tuple[float, ...] = (0.03, 0.01, 0.005)
    steps_per_distance: int = 8
    max_model_points: int = 1500
    render_stride: int = 2
    scene_stride: int = 2
    region_frac: float = 0.25
    noise_floor_m: float = 0.001
    min_points: int = 30
    max_motion_frac: float = 0.5
    min_step_m: float = 1e-4
    damping: float = 1e-4
    weak_dof_rel: float = 1e-3

    def __post_init__(self):
        if not self.distances_m or min(self.distances_m) <= 0:
            raise InputError(f"RegisterConfig.distances_m must be positive metres, got {self.distances_m!r}.")
        if not 1 <= int(self.steps_per_distance) <= 30 or int(self.render_stride) < 1 or int(self.scene_stride) < 1:
            raise InputError("RegisterConfig: steps_per_distance in [1, 30], render_stride >= 1 and scene_stride >= 1 are required.")


def _scene_points(depth: np.ndarray, K: np.ndarray, mask: np.ndarray, T: np.ndarray, diameter: float,
                  cfg: RegisterConfig) -> np.ndarray:
    """(N, 3) float32 observed camera points near the object (module docstring)."""
    s = int(cfg.scene_stride)
    proj_px = K[0, 0] * diameter / max(T[2, 3], 1e-3)
    k = max(3, int(round(cfg.region_frac * proj_px)))
    region = cv2.dilate(mask.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1))) > 0
    sub = np.zeros_like(region)
    sub[::s, ::s] = True
    sel = region & sub & (depth > 0) & (np.abs(depth - T[2, 3]) < diameter)
    v, u = np.nonzero(sel)
    z = depth[v, u]
    return backproject(K, np.stack([u, v], 1).astype(np.float64), z).astype(np.float32)


def register_pose(
    mesh: PreparedMesh,
    K_crop: np.ndarray,
    T_cam_obj: np.ndarray,
    depth_crop: np.ndarray,
    cfg: RegisterConfig = RegisterConfig(),
    ren: RenderResult | None = None,
) -> PolishResult:
    """Nearest-neighbour robust ICP of the model's visible surface to the observed depth.

    mesh: PreparedMesh (metres); K_crop: (3, 3); T_cam_obj: (4, 4) start pose; depth_crop:
    (S, S) float32 metres, 0 = invalid (crop.warp_depth); ren: the render of T_cam_obj at
    cfg.render_stride when already made. -> PolishResult (steps_run, renders = 1; never NaN;
    the input pose unless status is OK)."""
    T0 = np.array(T_cam_obj, dtype=np.float64)
    K = np.asarray(K_crop, np.float64)
    depth = np.asarray(depth_crop, np.float64)
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0)
    fail = lambda status, steps=0: PolishResult(T0, steps, 0.0, float("inf"), 1, status)  # noqa: E731
    if not cfg.enabled:
        return PolishResult(T0, 0, 0.0, float("inf"), 0, PolishStatus.DISABLED)
    if T0[2, 3] <= 1e-3:
        return fail(PolishStatus.NOT_VISIBLE)
    s = int(cfg.render_stride)
    h, w = depth.shape
    if ren is None or ren.depth.shape != ((h + s - 1) // s, (w + s - 1) // s):
        ren = render_strided(mesh, K, T0, (h, w), s)
    m = ren.mask
    if m.sum() < cfg.min_points:
        return fail(PolishStatus.NOT_VISIBLE)
    pts_obj, nrm_obj = ren.xyz_obj[m], ren.normals_cam[m].astype(np.float64) @ T0[:3, :3]
    if len(pts_obj) > cfg.max_model_points:
        keep = np.linspace(0, len(pts_obj) - 1, cfg.max_model_points).round().astype(int)
        pts_obj, nrm_obj = pts_obj[keep], nrm_obj[keep]
    full_mask = np.repeat(np.repeat(m, s, 0), s, 1)[:h, :w] if s > 1 else m
    scene = _scene_points(depth, K, full_mask, T0, mesh.diameter, cfg)
    if not np.any(depth > 0) or len(scene) < cfg.min_points:
        return fail(PolishStatus.NO_DEPTH)
    # FLANN_INDEX_KDTREE_SINGLE: one deterministic k-d tree, exact search (measured 0.5 ms for
    # 1500 queries in 4000 points; the randomised KDTREE was 4x slower, inexact and not repeatable)
    tree = cv2.flann_Index(scene, dict(algorithm=4, leaf_max_size=10))
    params = dict(checks=32)
    pol = PolishConfig(noise_floor_m=cfg.noise_floor_m)  # the robust kernel's settings
    radius = max(mesh.diameter / 2, 1e-4)
    centre = mesh.bbox_corners.mean(0)
    T, steps = T0.copy(), 0
    for d in cfg.distances_m:
        for _ in range(int(cfg.steps_per_distance)):
            x = pts_obj @ T[:3, :3].T + T[:3, 3]
            idx, dist2 = tree.knnSearch(x.astype(np.float32), 1, params=params)
            near = dist2[:, 0] < d * d  # FLANN's L2 returns squared distances
            if near.sum() < cfg.min_points:
                return fail(PolishStatus.DEGENERATE, steps)
            n = nrm_obj[near] @ T[:3, :3].T
            xm, xo = x[near], scene[idx[near, 0]].astype(np.float64)
            r = np.einsum("ij,ij->i", n, xm - xo)
            wt = robust_weights(r, pol)
            inl = wt > 0
            if inl.sum() < cfg.min_points:
                return fail(PolishStatus.DEGENERATE, steps)
            step = point_to_plane_step(T, xm[inl], n[inl], r[inl], wt[inl], centre, radius, d, cfg.damping, cfg.weak_dof_rel)
            if step is None:
                return fail(PolishStatus.DEGENERATE, steps)
            T, size, _ = step
            steps += 1
            if size < cfg.min_step_m:
                break
    moved, _ = box_motion(mesh, K, T0, T)
    if not np.all(np.isfinite(T)) or moved > cfg.max_motion_frac * mesh.diameter:
        return fail(PolishStatus.DIVERGED, steps)
    return PolishResult(T, steps, float(inl.mean()), float(np.sqrt(np.average(r * r, weights=np.maximum(wt, 1e-12)))), 1,
                        PolishStatus.OK)
