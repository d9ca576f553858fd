"""Depth polish: a few robust point-to-plane Gauss-Newton steps against the observed depth.

ARCHITECTURE section 2, step 7 (beyond the paper). numpy only; one render per step at most.

Method, per step k = 0 .. steps-1 (T is T_cam_obj, metres):
    1. Model points. Render the mesh at T (only when T moved, since the last render, by more
       than `rerender_px` pixels or `rerender_m` metres at any bounding-box corner; otherwise
       the last render's object-frame hit points X_obj and normals n_obj are reused, moved by
       the new T). The render uses K_crop scaled to the crop / `render_stride` grid
       (`geometry.scale_intrinsics`), so it costs a quarter of a full-crop render at stride 2.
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
       twist xi = [v, w] about the pivot c (centroid of the associated model points, camera
       frame): J_i = [n_i, (x_i - c) x n_i]; the rotation part is scaled by the object
       radius so that both blocks are in metres and one isotropic lambda = damping x trace/6
       damps both. The step is clipped to the gate (trust region).
    5. T <- C exp(xi) C^-1 T, C = translation(c): a left update in the camera frame.
Guards: fewer than `min_inliers` inliers at any step, or a non-finite solve, returns the
input pose with a status flag; never NaN; bounded time (steps <= MAX_STEPS, O(S^2) a step).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import cv2
import numpy as np

from ..errors import InputError
from ..geometry.camera import pixel_rays, project, scale_intrinsics
from ..geometry.se3 import se3_act, se3_exp
from ..render import PreparedMesh, render

MAX_STEPS = 20
KERNELS = ("tukey", "huber")
_TUKEY_C = 4.685
_HUBER_C = 1.345


class PolishStatus(str, Enum):
    OK = "ok"  # polished (possibly converged early)
    DISABLED = "disabled"  # cfg.enabled is False or steps == 0: input pose returned
    NOT_VISIBLE = "not_visible"  # the mesh renders to (almost) nothing in the crop: input pose returned
    DEGENERATE = "degenerate"  # too few inliers / singular system: input pose returned


@dataclass(frozen=True)
class PolishConfig:
    """Depth polish settings (defaults chosen by the measurements in tests/test_polish_score.py).

    steps: Gauss-Newton steps; kernel: "tukey" | "huber"; gates in metres (see module
    docstring); min_inliers: fewer associated inliers than this -> input pose returned;
    render_stride: the model is rendered on the crop / render_stride grid (1 = full crop).
    """

    enabled: bool = True
    steps: int = 4
    kernel: str = "tukey"
    gate_start_m: float = 0.02
    gate_start_frac: float = 0.1
    gate_shrink: float = 0.5
    gate_min_m: float = 0.005
    noise_floor_m: float = 0.001
    min_inliers: int = 50
    damping: float = 1e-4
    render_stride: int = 2
    rerender_px: float = 0.5
    rerender_m: float = 0.002
    search_px: int = 0
    mask_dilate_frac: float = 0.08
    min_step_m: float = 1e-5  # stop early when the step moves no box corner more than this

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
    (inf when nothing could be measured); renders: render calls made."""

    pose: np.ndarray
    steps_run: int
    inlier_fraction: float
    residual_rms_m: float
    renders: int
    status: PolishStatus = PolishStatus.OK


@dataclass
class _Model:
    """The visible surface of one render: object-frame points, normals, dilated mask."""

    T: np.ndarray
    pts_obj: np.ndarray
    nrm_obj: np.ndarray
    keep: np.ndarray


def _render_model(mesh: PreparedMesh, K_crop: np.ndarray, T: np.ndarray, shape: tuple[int, int],
                  cfg: PolishConfig) -> _Model:
    stride = int(cfg.render_stride)
    h, w = shape
    K_r = scale_intrinsics(K_crop, stride) if stride > 1 else K_crop
    ren = render(mesh, K_r, T, (max(h // stride, 1), max(w // stride, 1)))
    m = ren.mask
    pts = ren.xyz_obj[m]
    nrm = ren.normals_cam[m].astype(np.float64) @ T[:3, :3]  # R^T n for row vectors
    full = m if stride == 1 else cv2.resize(m.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)
    r = int(round(cfg.mask_dilate_frac * max(h, w)))
    keep = cv2.dilate(full.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8)).astype(bool) if r > 0 else full
    return _Model(T.copy(), pts, nrm, keep)


def _moved(mesh: PreparedMesh, K: np.ndarray, T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """Max bounding-box corner displacement between two poses: (metres, pixels)."""
    a, b = se3_act(T_a, mesh.bbox_corners), se3_act(T_b, mesh.bbox_corners)
    d_m = float(np.linalg.norm(a - b, axis=1).max())
    if np.any(a[:, 2] <= 1e-6) or np.any(b[:, 2] <= 1e-6):
        return d_m, np.inf
    return d_m, float(np.linalg.norm(project(K, a) - project(K, b), axis=1).max())


def _associate(model: _Model, T: np.ndarray, K: np.ndarray, depth: np.ndarray, rays: np.ndarray,
               gate: float, search_px: int):
    """-> (x_model_cam (M, 3), n_cam (M, 3), x_obs (M, 3)) for the gated correspondences."""
    h, w = depth.shape
    R, t = T[:3, :3], T[:3, 3]
    x = model.pts_obj @ R.T + t
    n = model.nrm_obj @ R.T
    front = x[:, 2] > 1e-6
    x, n = x[front], n[front]
    uvw = x @ K.T
    u = np.rint(uvw[:, 0] / uvw[:, 2])
    v = np.rint(uvw[:, 1] / uvw[:, 2])
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    x, n, u, v = x[inside], n[inside], u[inside].astype(np.int64), v[inside].astype(np.int64)
    if search_px > 0 and len(x):
        r = int(search_px)
        du, dv = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1))
        uu = np.clip(u[:, None] + du.ravel(), 0, w - 1)
        vv = np.clip(v[:, None] + dv.ravel(), 0, h - 1)
        cand = rays[vv, uu] * depth[vv, uu][..., None]  # (M, k, 3)
        dist = np.linalg.norm(cand - x[:, None], axis=2)
        dist = np.where(depth[vv, uu] > 0, dist, np.inf)
        best = np.argmin(dist, 1)
        u, v = uu[np.arange(len(u)), best], vv[np.arange(len(v)), best]
    z_obs = depth[v, u]
    ok = (z_obs > 0) & model.keep[v, u] & (np.abs(z_obs - x[:, 2]) < gate)
    x_obs = rays[v[ok], u[ok]] * z_obs[ok, None]
    return x[ok], n[ok], x_obs


def _weights(r: np.ndarray, cfg: PolishConfig) -> np.ndarray:
    sigma = max(cfg.noise_floor_m, 1.4826 * float(np.median(np.abs(r - np.median(r)))))
    if cfg.kernel == "tukey":
        c = _TUKEY_C * sigma
        q = np.clip(1.0 - (r / c) ** 2, 0.0, None)
        return q * q
    c = _HUBER_C * sigma
    a = np.abs(r)
    return np.where(a <= c, 1.0, c / np.maximum(a, 1e-300))


def _stats(x, n, x_obs, n_model: int, cfg: PolishConfig) -> tuple[float, float]:
    if len(x) == 0 or n_model == 0:
        return 0.0, float("inf")
    r = np.einsum("ij,ij->i", n, x - x_obs)
    wt = _weights(r, cfg)
    inl = wt > 0
    if not inl.any():
        return 0.0, float("inf")
    rms = float(np.sqrt(np.sum(wt * r * r) / max(np.sum(wt), 1e-300)))
    return float(inl.sum()) / n_model, rms


def polish_pose(
    mesh: PreparedMesh,
    K_crop: np.ndarray,
    T_cam_obj: np.ndarray,
    depth_crop: np.ndarray,
    cfg: PolishConfig = PolishConfig(),
) -> PolishResult:
    """Robust point-to-plane alignment of the model's visible surface to the observed depth.

    mesh: PreparedMesh (metres); K_crop: (3, 3) intrinsics of the crop (CropBox.K_crop(K));
    T_cam_obj: (4, 4) float64 pose to polish; depth_crop: (S, S) float32 observed depth in
    metres, 0 = invalid, cropped with the same box (crop.warp_depth; masking it with the
    dilated render mask first is allowed, not required); cfg: PolishConfig.
    Returns PolishResult (never NaN; on any failure the input pose, flagged).
    Inside the package: inputs are trusted to be finite (K, pose checked at the public call).
    """
    T0 = np.array(T_cam_obj, dtype=np.float64)
    K = np.asarray(K_crop, dtype=np.float64)
    depth = np.asarray(depth_crop, dtype=np.float64)
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0)
    if not cfg.enabled or cfg.steps == 0:
        return PolishResult(T0, 0, 0.0, float("inf"), 0, PolishStatus.DISABLED)
    h, w = depth.shape
    if T0[2, 3] <= 1e-3 or not np.any(depth > 0):
        status = PolishStatus.NOT_VISIBLE if T0[2, 3] <= 1e-3 else PolishStatus.DEGENERATE
        return PolishResult(T0, 0, 0.0, float("inf"), 0, status)
    rays = pixel_rays(K, h, w)
    radius = max(mesh.diameter / 2, 1e-4)
    gate0 = max(cfg.gate_start_m, cfg.gate_start_frac * mesh.diameter)
    model = _render_model(mesh, K, T0, (h, w), cfg)
    renders = 1
    if len(model.pts_obj) < cfg.min_inliers:
        return PolishResult(T0, 0, 0.0, float("inf"), renders, PolishStatus.NOT_VISIBLE)
    T = T0.copy()
    steps_run = 0
    for k in range(int(cfg.steps)):
        if k > 0:
            d_m, d_px = _moved(mesh, K, model.T, T)
            if d_px > cfg.rerender_px * cfg.render_stride or d_m > cfg.rerender_m:
                model = _render_model(mesh, K, T, (h, w), cfg)
                renders += 1
                if len(model.pts_obj) < cfg.min_inliers:
                    return PolishResult(T0, steps_run, 0.0, float("inf"), renders, PolishStatus.DEGENERATE)
        gate = max(cfg.gate_min_m, gate0 * cfg.gate_shrink**k)
        x, n, x_obs = _associate(model, T, K, depth, rays, gate, cfg.search_px)
        if len(x) < cfg.min_inliers:
            return PolishResult(T0, steps_run, 0.0, float("inf"), renders, PolishStatus.DEGENERATE)
        r = np.einsum("ij,ij->i", n, x - x_obs)
        wt = _weights(r, cfg)
        inl = wt > 0
        if inl.sum() < cfg.min_inliers:
            return PolishResult(T0, steps_run, 0.0, float("inf"), renders, PolishStatus.DEGENERATE)
        x, n, r, wt = x[inl], n[inl], r[inl], wt[inl]
        c = x.mean(0)
        J = np.concatenate([n, np.cross(x - c, n) / radius], 1)  # (M, 6): [v, w * radius]
        Jw = J * wt[:, None]
        H = Jw.T @ J
        g = Jw.T @ r
        lam = cfg.damping * np.trace(H) / 6 + 1e-12
        try:
            xi = -np.linalg.solve(H + lam * np.eye(6), g)
        except np.linalg.LinAlgError:
            return PolishResult(T0, steps_run, 0.0, float("inf"), renders, PolishStatus.DEGENERATE)
        if not np.all(np.isfinite(xi)):
            return PolishResult(T0, steps_run, 0.0, float("inf"), renders, PolishStatus.DEGENERATE)
        size = max(np.linalg.norm(xi[:3]), np.linalg.norm(xi[3:]))  # metres (rotation at the rim)
        if size > gate:
            xi *= gate / size
        xi[3:] /= radius
        C = np.eye(4)
        C[:3, 3] = c
        Ci = np.eye(4)
        Ci[:3, 3] = -c
        T = C @ se3_exp(xi) @ Ci @ T
        steps_run += 1
        if size < cfg.min_step_m:
            break
    if not np.all(np.isfinite(T)):
        return PolishResult(T0, steps_run, 0.0, float("inf"), renders, PolishStatus.DEGENERATE)
    gate = max(cfg.gate_min_m, gate0 * cfg.gate_shrink**steps_run)
    x, n, x_obs = _associate(model, T, K, depth, rays, gate, cfg.search_px)
    frac, rms = _stats(x, n, x_obs, len(model.pts_obj), cfg)
    return PolishResult(T, steps_run, frac, rms, renders, PolishStatus.OK)
