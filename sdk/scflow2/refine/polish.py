"""Depth polish: a few robust point-to-plane Gauss-Newton steps against the observed depth.

ARCHITECTURE section 2, step 7 (beyond the paper). numpy only; at most `max_renders` renders.

Method, per step k = 0 .. steps-1 (T is T_cam_obj, metres):
    1. Model points. Render the mesh at T (at k = 0, then only when T moved, since the last
       render, by more than `rerender_px` crop pixels or `rerender_m` metres at a bounding-box
       corner, and at most `max_renders` times in all; otherwise
       the last render's object-frame hit points X_obj and normals n_obj are reused, moved by
       the new T). The render samples every `render_stride`-th crop pixel exactly
       (K_s = diag(1/s, 1/s, 1) K_crop), so it costs a quarter of a full-crop render at s = 2.
    2. Projective association. x = T X_obj (camera), n = R n_obj; the observed point is
       the back-projection of depth_crop at the pixel nearest to K_crop x (optionally the
       nearest in 3-D within a (2 r + 1)^2 window, `search_px` = r). Kept if the observed
       depth is valid, the pixel lies in the render mask dilated by `mask_dilate_frac` x S, and
       |z_obs - z_model| < gate_k, gate_k = max(gate_min_m, gate0 * gate_shrink^k),
       gate0 = max(gate_start_m, gate_start_frac x diameter).
    3. Residual r_i = n_i . (x_i - x_obs_i); robust scale sigma = max(noise_floor_m,
       1.4826 MAD(r)); weights w_i from the kernel (Tukey c = 4.685 sigma, or Huber
       c = 1.345 sigma).
    4. Solve the damped 6 x 6 normal equations (J^T W J + lambda I) xi = -J^T W r for a
       twist xi = [v, w] about the pivot c = T (centre of the mesh's bounding box), camera
       frame: J_i = [n_i, (x_i - c) x n_i]; the rotation part is scaled by the object
       radius so that both blocks are in metres and one isotropic lambda = damping x trace/6
       damps both. With the pivot at the object's centre, the unobservable motions of
       symmetric shapes (rotation of a sphere, of a cylinder about its axis) are pure
       rotations. Directions whose eigenvalue is below weak_dof_rel x the largest (measured:
       <= 4e-4 for a faceted sphere / cylinder, >= 6e-3 for the asymmetric test shapes) are
       not updated at all: they would only fit noise (a sphere drifted 3-8 deg in rotation
       without this). The step is clipped to the gate (trust region).
    5. T <- C exp(xi) C^-1 T, C = translation(c): a left update in the camera frame.
Implementation: steps 3-5 are solved in the object frame (residual n_obj . (X_obj - T^-1
x_obs), J_i = [n_obj, (X_obj - c_obj) x n_obj], update T <- T C_o exp(xi_o) C_o^-1). That is
the same step (xi = blockdiag(R, R) xi_o; the damping, trust region and weak directions do not
change under a rotation; equal to the camera-frame form within 1e-15 on the refiner's inputs),
but its Jacobian rows stay fixed while a render is reused, so they are formed once a render
and the observed depth is back-projected once a polish (4.6 vs 5.1 ms a polish, paired, idle).
Guards (each returns the input pose with a status flag): fewer than `min_inliers` inliers at
any step or fewer than `min_inlier_frac` of the rendered points at the first (a mostly
occluded object: on the real LM-O frame the 86 %-occluded ape otherwise rotated 25 deg off
its ground truth), a non-finite solve, a total motion above max(max_motion_m,
max_motion_frac x diameter) or an inlier fraction that collapsed below `min_inlier_keep` x
the first step's. Never NaN; bounded time (steps <= MAX_STEPS, <= max_renders renders,
O(S^2) a step).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import cv2
import numpy as np

from ..errors import InputError
from ..geometry.camera import depth_to_xyz, project
from ..geometry.se3 import se3_act, se3_exp
from ..render import PreparedMesh, RenderResult, render_strided

MAX_STEPS = 20
KERNELS = ("tukey", "huber")
_TUKEY_C = 4.685
_HUBER_C = 1.345


class PolishStatus(str, Enum):
    OK = "ok"  # polished (possibly converged early)
    DISABLED = "disabled"  # cfg.enabled is False or steps == 0: input pose returned
    NOT_VISIBLE = "not_visible"  # the mesh renders to (almost) nothing in the crop: input pose returned
    NO_DEPTH = "no_depth"  # no valid observed depth in the crop: input pose returned
    DEGENERATE = "degenerate"  # too few inliers (count or fraction) / singular system: input pose returned
    DIVERGED = "diverged"  # moved too far or lost most of its inliers: input pose returned


@dataclass(frozen=True)
class PolishConfig:
    """Depth polish settings (module docstring; the evidence for the defaults is in
    benchmarks/DECISIONS.md, from `python -m scflow2_training.bench.polish --variants`).

    steps: Gauss-Newton steps (<= MAX_STEPS); kernel: "tukey" | "huber"; gates and
    noise_floor in metres; min_inliers, min_inlier_frac: fewer associated inliers than this
    count, or than this fraction of the rendered model points, at the first step -> input
    pose returned (DEGENERATE; e.g. a mostly occluded object); max_motion_m/_frac: a final
    pose whose bounding-box corners moved more than max(max_motion_m, max_motion_frac x
    diameter) from the input, or whose inlier fraction fell below min_inlier_keep x the
    first step's -> input pose returned (DIVERGED); render_stride: the model is rendered on
    every s-th crop pixel (1 = all).
    """

    enabled: bool = True
    steps: int = 8
    kernel: str = "tukey"
    gate_start_m: float = 0.03
    gate_start_frac: float = 0.1
    gate_shrink: float = 0.8
    gate_min_m: float = 0.005
    noise_floor_m: float = 0.001
    min_inliers: int = 50
    min_inlier_frac: float = 0.2
    max_motion_m: float = 0.03
    max_motion_frac: float = 0.25
    min_inlier_keep: float = 0.5
    damping: float = 1e-4
    weak_dof_rel: float = 1e-3
    render_stride: int = 2
    rerender_px: float = 2.0
    rerender_m: float = 0.005
    max_renders: int = 2
    search_px: int = 0
    mask_dilate_frac: float = 0.08
    min_step_m: float = 5e-5  # stop early when the step moves no box corner more than this

    def __post_init__(self):
        if self.kernel not in KERNELS:
            raise InputError(f"PolishConfig.kernel must be one of {KERNELS}, got {self.kernel!r}.")
        if not 0 <= int(self.steps) <= MAX_STEPS:
            raise InputError(f"PolishConfig.steps must be in [0, {MAX_STEPS}], got {self.steps!r}.")
        if int(self.render_stride) < 1 or int(self.search_px) < 0 or int(self.min_inliers) < 6:
            raise InputError("PolishConfig: render_stride >= 1, search_px >= 0 and min_inliers >= 6 are required.")


@dataclass(frozen=True)
class PolishResult:
    """pose: (4, 4) float64 T_cam_obj (the input pose unless status is OK); steps_run: GN
    steps applied; inlier_fraction: inliers / rendered model points at the final pose;
    residual_rms_m: weighted RMS point-to-plane residual of the inliers at the final pose
    (inf when nothing could be measured); renders: render calls made; weak_dofs: directions
    of the last step's normal equations left unchanged as unobservable (e.g. 3 for a sphere,
    1 for a cylinder, usually 0 otherwise; a large flat face seen head-on can give 1)."""

    pose: np.ndarray
    steps_run: int
    inlier_fraction: float
    residual_rms_m: float
    renders: int
    status: PolishStatus = PolishStatus.OK
    weak_dofs: int = 0


@dataclass
class _Model:
    """The visible surface of one render, object frame: points, normals, their Jacobian rows
    [n, (p - c) x n / radius] (c: the box centre; fixed while the render is reused), and the
    dilated render mask (flattened crop)."""

    T: np.ndarray
    pts_obj: np.ndarray
    J: np.ndarray
    n_dot_p: np.ndarray
    keep: np.ndarray


def _render_model(mesh: PreparedMesh, K_crop: np.ndarray, T: np.ndarray, shape: tuple[int, int],
                  cfg: PolishConfig, ren: RenderResult | None = None) -> _Model:
    """Render on every render_stride-th crop pixel: render pixel (j, i) is crop pixel
    (s j, s i) exactly (render_strided), so at the render pose each model point projects onto a
    crop pixel centre (no half-pixel bias in the association). ren: that render, if made."""
    s = int(cfg.render_stride)
    h, w = shape
    if ren is None:
        ren = render_strided(mesh, K_crop, T, shape, s)
    m = ren.mask
    pts = np.ascontiguousarray(ren.xyz_obj[m])
    nrm = ren.normals_cam[m].astype(np.float64) @ T[:3, :3]  # R^T n for row vectors
    J = np.empty((len(pts), 6))
    J[:, :3] = nrm
    J[:, 3:] = _cross(pts - mesh.bbox_corners.mean(0), nrm) / max(mesh.diameter / 2, 1e-4)
    full = m if s == 1 else np.repeat(np.repeat(m, s, 0), s, 1)[:h, :w]
    r = int(round(cfg.mask_dilate_frac * max(h, w)))
    keep = cv2.dilate(full.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8)).astype(bool) if r > 0 else full
    return _Model(T.copy(), pts, J, np.einsum("ij,ij->i", nrm, pts), keep.ravel())


def box_motion(mesh: PreparedMesh, K: np.ndarray, T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """Max bounding-box corner displacement between two poses: (metres, pixels)."""
    a, b = se3_act(T_a, mesh.bbox_corners), se3_act(T_b, mesh.bbox_corners)
    d_m = float(np.linalg.norm(a - b, axis=1).max())
    if min(a[:, 2].min(), b[:, 2].min()) <= 1e-6:
        return d_m, np.inf
    return d_m, float(np.linalg.norm(project(K, a) - project(K, b), axis=1).max())


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a x b for (M, 3) arrays (np.cross has a large per-call overhead)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


@dataclass(frozen=True)
class _Observed:
    """The observed depth of the crop, flattened: z (0 = invalid) and its back-projection
    K^-1 [u, v, 1] z (camera frame), computed once a polish."""

    z: np.ndarray
    xyz: np.ndarray
    h: int
    w: int


def _observed(depth: np.ndarray, K: np.ndarray) -> _Observed:
    h, w = depth.shape
    xyz = depth_to_xyz(depth, K).reshape(-1, 3)  # Z: the depth, 0 where not finite and > 0
    return _Observed(xyz[:, 2], xyz, h, w)


def _associate(model: _Model, T: np.ndarray, K: np.ndarray, obs: _Observed, gate: float,
               search_px: int) -> tuple[np.ndarray, np.ndarray]:
    """-> (idx (M,): the gated model points, y (M, 3): their observed points in the object
    frame, T^-1 x_obs)."""
    h, w = obs.h, obs.w
    R, t = T[:3, :3], T[:3, 3]
    uvw = model.pts_obj @ (K @ R).T + K @ t  # K (R p + t); its Z is the camera depth
    z = uvw[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uf = np.rint(uvw[:, 0] / z)
        vf = np.rint(uvw[:, 1] / z)
    ok = (z > 1e-6) & (uf >= 0) & (uf < w) & (vf >= 0) & (vf < h)
    idx = np.flatnonzero(ok)
    u, v = uf.take(idx).astype(np.int64), vf.take(idx).astype(np.int64)
    if search_px > 0 and len(idx):  # the observed point nearest in 3-D within the window
        r = int(search_px)
        du, dv = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1))
        uu = np.clip(u[:, None] + du.ravel(), 0, w - 1)
        vv = np.clip(v[:, None] + dv.ravel(), 0, h - 1)
        cand = obs.xyz[vv * w + uu]  # (M, k, 3)
        x = model.pts_obj[idx] @ R.T + t
        dist = np.where(obs.z[vv * w + uu] > 0, np.linalg.norm(cand - x[:, None], axis=2), np.inf)
        best = np.argmin(dist, 1)
        u, v = uu[np.arange(len(u)), best], vv[np.arange(len(v)), best]
    flat = v * w + u
    z_obs = obs.z.take(flat)
    good = (z_obs > 0) & model.keep.take(flat) & (np.abs(z_obs - z.take(idx)) < gate)
    return idx[good], (obs.xyz.take(flat[good], 0) - t) @ R


def _residuals(model: _Model, idx: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """-> (point-to-plane residuals n . (p - y) (object frame: equal to the camera frame's),
    the Jacobian rows of those points)."""
    J = model.J.take(idx, 0)
    return model.n_dot_p.take(idx) - np.einsum("ij,ij->i", J[:, :3], y), J


def _median(x: np.ndarray) -> float:
    """Median (upper middle element for even sizes) by one partition: np.median's overhead is
    several times the work at these sizes."""
    k = len(x) // 2
    return float(np.partition(x, k)[k])


def robust_weights(r: np.ndarray, cfg: PolishConfig) -> np.ndarray:
    sigma = max(cfg.noise_floor_m, 1.4826 * _median(np.abs(r - _median(r))))
    if cfg.kernel == "tukey":
        c = _TUKEY_C * sigma
        q = np.clip(1.0 - (r / c) ** 2, 0.0, None)
        return q * q
    c = _HUBER_C * sigma
    a = np.abs(r)
    return np.where(a <= c, 1.0, c / np.maximum(a, 1e-300))


def _stats(r: np.ndarray, n_model: int, cfg: PolishConfig) -> tuple[float, float]:
    if len(r) == 0 or n_model == 0:
        return 0.0, float("inf")
    wt = robust_weights(r, cfg)
    inl = wt > 0
    if not inl.any():
        return 0.0, float("inf")
    rms = float(np.sqrt(np.sum(wt * r * r) / max(np.sum(wt), 1e-300)))
    return float(inl.sum()) / n_model, rms


def _solve_twist(J: np.ndarray, r: np.ndarray, wt: np.ndarray, radius: float, max_step_m: float, damping: float,
                 weak_dof_rel: float) -> tuple[np.ndarray, float, int] | None:
    """The damped, weighted normal equations of module docstring step 4. J: (M, 6) rows
    [n, q / radius]. -> (twist [v, w] with w in radians, step size in metres, number of weak
    directions left unchanged), or None when the solve is not finite."""
    Jw = J * wt[:, None]
    H = Jw.T @ J
    g = Jw.T @ r
    lam = damping * np.trace(H) / 6 + 1e-12
    try:
        e, V = np.linalg.eigh(H)
    except np.linalg.LinAlgError:
        return None
    strong = e >= weak_dof_rel * max(e[-1], 1e-300)
    xi = -V @ np.where(strong, (V.T @ g) / (e + lam), 0.0)
    if not math.isfinite(float(np.abs(xi).sum())):
        return None
    size = max(math.hypot(*xi[:3]), math.hypot(*xi[3:]))  # metres (rotation at the rim)
    if size > max_step_m:
        xi *= max_step_m / size
    xi[3:] /= radius
    return xi, float(size), int(6 - strong.sum())


def point_to_plane_step(T: np.ndarray, x: np.ndarray, n: np.ndarray, r: np.ndarray, wt: np.ndarray,
                        centre_obj: np.ndarray, radius: float, max_step_m: float, damping: float,
                        weak_dof_rel: float) -> tuple[np.ndarray, float, int] | None:
    """One damped, weighted point-to-plane Gauss-Newton step (module docstring, steps 4-5), in
    the camera frame (register.py; the polish solves the same step in the object frame).

    T: (4, 4) current T_cam_obj; x, n: (M, 3) model points and unit normals, camera frame;
    r: (M,) residuals n . (x - x_obs); wt: (M,) robust weights; centre_obj: (3,) pivot in the
    object frame; radius: metres (scales the rotation block); max_step_m: trust region (the
    step moves no point of the object's sphere more than this). -> (new T, step size in
    metres, number of weak directions left unchanged), or None when the solve is not finite."""
    c = T[:3, :3] @ centre_obj + T[:3, 3]
    J = np.concatenate([n, _cross(x - c, n) / radius], 1)  # (M, 6): [v, w * radius]
    solved = _solve_twist(J, r, wt, radius, max_step_m, damping, weak_dof_rel)
    if solved is None:
        return None
    xi, size, weak = solved
    E = se3_exp(xi)  # T <- C E C^-1 T, C = translation(c): x -> c + dR (x - c) + dt
    T_new = np.eye(4)
    T_new[:3, :3] = E[:3, :3] @ T[:3, :3]
    T_new[:3, 3] = E[:3, :3] @ (T[:3, 3] - c) + c + E[:3, 3]
    return T_new, size, weak


def _object_frame_step(T: np.ndarray, J: np.ndarray, r: np.ndarray, wt: np.ndarray, centre_obj: np.ndarray,
                       radius: float, max_step_m: float, damping: float,
                       weak_dof_rel: float) -> tuple[np.ndarray, float, int] | None:
    """point_to_plane_step in the object frame: the same step (the camera frame's twist is
    R times this one, and the damping, trust region and weak directions do not change under a
    rotation), with Jacobian rows that stay fixed while a render is reused. The update is
    T <- T C_o E C_o^-1, C_o = translation(centre_obj): p -> c_o + dR (p - c_o) + dt."""
    solved = _solve_twist(J, r, wt, radius, max_step_m, damping, weak_dof_rel)
    if solved is None:
        return None
    xi, size, weak = solved
    E = se3_exp(xi)
    T_new = np.eye(4)
    T_new[:3, :3] = T[:3, :3] @ E[:3, :3]
    T_new[:3, 3] = T[:3, :3] @ (centre_obj - E[:3, :3] @ centre_obj + E[:3, 3]) + T[:3, 3]
    return T_new, size, weak


def polish_pose(
    mesh: PreparedMesh,
    K_crop: np.ndarray,
    T_cam_obj: np.ndarray,
    depth_crop: np.ndarray,
    cfg: PolishConfig = PolishConfig(),
    ren: RenderResult | None = None,
) -> PolishResult:
    """Robust point-to-plane alignment of the model's visible surface to the observed depth.

    mesh: PreparedMesh (metres); K_crop: (3, 3) intrinsics of the crop (CropBox.K_crop(K));
    T_cam_obj: (4, 4) float64 pose to polish; depth_crop: (S, S) float32 observed depth in
    metres, 0 = invalid, cropped with the same box (crop.warp_depth; masking it with the
    dilated render mask first is allowed, not required); cfg: PolishConfig; ren: the render
    of T_cam_obj at cfg.render_stride (`render_strided`) when already made (it counts as one
    of the max_renders).
    Returns PolishResult (never NaN; on any failure the input pose, flagged).
    Inside the package: inputs are trusted to be finite (K, pose checked at the public call).
    """
    T0 = np.array(T_cam_obj, dtype=np.float64)
    K = np.asarray(K_crop, dtype=np.float64)
    if not cfg.enabled or cfg.steps == 0:
        return PolishResult(T0, 0, 0.0, float("inf"), 0, PolishStatus.DISABLED)
    h, w = np.shape(depth_crop)
    if T0[2, 3] <= 1e-3:
        return PolishResult(T0, 0, 0.0, float("inf"), 0, PolishStatus.NOT_VISIBLE)
    obs = _observed(np.asarray(depth_crop), K)  # (non-finite and negative depths read as invalid)
    if not np.any(obs.z > 0):
        return PolishResult(T0, 0, 0.0, float("inf"), 0, PolishStatus.NO_DEPTH)
    radius = max(mesh.diameter / 2, 1e-4)
    centre = mesh.bbox_corners.mean(0)
    gate0 = max(cfg.gate_start_m, cfg.gate_start_frac * mesh.diameter)
    st = int(cfg.render_stride)
    if ren is not None and ren.depth.shape != ((h + st - 1) // st, (w + st - 1) // st):
        ren = None  # another stride: render here
    model = _render_model(mesh, K, T0, (h, w), cfg, ren)
    renders = 1
    if len(model.pts_obj) < cfg.min_inliers:
        return PolishResult(T0, 0, 0.0, float("inf"), renders, PolishStatus.NOT_VISIBLE)
    T = T0.copy()
    steps_run = 0
    weak_dofs = 0
    frac0 = 0.0
    for k in range(int(cfg.steps)):
        if k > 0 and renders < cfg.max_renders:
            d_m, d_px = box_motion(mesh, K, model.T, T)
            if d_px > cfg.rerender_px or d_m > cfg.rerender_m:
                model = _render_model(mesh, K, T, (h, w), cfg)
                renders += 1
                if len(model.pts_obj) < cfg.min_inliers:
                    return PolishResult(T0, steps_run, 0.0, float("inf"), renders, PolishStatus.DEGENERATE)
        gate = max(cfg.gate_min_m, gate0 * cfg.gate_shrink**k)
        idx, y = _associate(model, T, K, obs, gate, cfg.search_px)
        if len(idx) < cfg.min_inliers:
            return PolishResult(T0, steps_run, 0.0, float("inf"), renders, PolishStatus.DEGENERATE)
        r, J = _residuals(model, idx, y)
        wt = robust_weights(r, cfg)
        inl = wt > 0
        if inl.sum() < cfg.min_inliers:
            return PolishResult(T0, steps_run, 0.0, float("inf"), renders, PolishStatus.DEGENERATE)
        if k == 0:
            frac0 = float(inl.sum()) / len(model.pts_obj)
            if frac0 < cfg.min_inlier_frac:
                return PolishResult(T0, 0, frac0, float("inf"), renders, PolishStatus.DEGENERATE)
        step = _object_frame_step(T, J, r, wt, centre, radius, gate, cfg.damping, cfg.weak_dof_rel)  # (outliers: weight 0)
        if step is None:
            return PolishResult(T0, steps_run, 0.0, float("inf"), renders, PolishStatus.DEGENERATE)
        T, size, weak_dofs = step
        steps_run += 1
        if size < cfg.min_step_m:
            break
    if not np.all(np.isfinite(T)):
        return PolishResult(T0, steps_run, 0.0, float("inf"), renders, PolishStatus.DEGENERATE)
    gate = max(cfg.gate_min_m, gate0 * cfg.gate_shrink**steps_run)
    idx, y = _associate(model, T, K, obs, gate, cfg.search_px)
    frac, rms = _stats(_residuals(model, idx, y)[0], len(model.pts_obj), cfg)
    moved_m, _ = box_motion(mesh, K, T0, T)
    if moved_m > max(cfg.max_motion_m, cfg.max_motion_frac * mesh.diameter) or frac < cfg.min_inlier_keep * frac0:
        return PolishResult(T0, steps_run, frac, rms, renders, PolishStatus.DIVERGED, weak_dofs)
    return PolishResult(T, steps_run, frac, rms, renders, PolishStatus.OK, weak_dofs)
