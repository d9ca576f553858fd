"""Pose-error metrics (BOP19 VSD / MSSD / MSPD, ADD, ADD-S) and recall, numpy float64.

Convention:
    - Metres everywhere (points, translations, diameters, depth); pixels for MSPD.
    - A pose T_cam_obj is (4, 4), x_cam = R x_obj + t. A symmetry S is a (4, 4) transform of
      the object frame: the pose T_gt @ S looks the same as T_gt.
    - OpenCV pinhole K, pixel centres at integer coordinates (see geometry/camera.py). Note
      the BOP toolkit's renderer samples pixel (u, v) at (u + 0.5, v + 0.5); VSD figures
      computed with renders through integer centres differ from the toolkit's by ~0.002.
    - Depth maps are camera Z in metres, 0 = none; VSD turns them into distance images.
    - Thresholds are generated exactly as the BOP toolkit does (`np.arange`), and an estimate
      is correct iff its error is strictly below the threshold; a missing estimate has error
      inf. MSPD errors are plain pixels: the x 640 / width normalisation is applied to the
      thresholds in `recall_mspd` / `average_recall` (threshold x width / 640).
    - Errors are computed on the points the caller passes: sample them uniformly on the
      surface (`sample_model_points`) so means are not biased by vertex density.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import trimesh

from .bop import ContinuousSymmetry, ModelInfo
from .errors import InputError
from .geometry.camera import pixel_rays, project
from .geometry.se3 import se3_act, so3_exp
from .validate import check_K

VSD_DELTA_M = 0.015  # visibility tolerance (BOP: 15 mm; 5 mm for ITODD)
VSD_TAUS = np.arange(0.05, 0.51, 0.05)  # misalignment tolerance, x diameter
VSD_THETAS = np.arange(0.05, 0.51, 0.05)  # correctness threshold on the VSD error
MSSD_THETAS = np.arange(0.05, 0.51, 0.05)  # x diameter
MSPD_THETAS_PX = np.arange(5, 51, 5)  # pixels at a 640-wide image (x width / 640)
MSPD_REF_WIDTH_PX = 640
SYM_MAX_STEP_RAD = 0.01  # continuous symmetries: n = ceil(pi / step) rotations
_POINTS_PER_CHUNK = 2_000_000  # bound on (symmetries x points) held at once


def _points(pts_obj: np.ndarray) -> np.ndarray:
    pts = np.asarray(pts_obj, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise InputError(f"pts_obj must be (N, 3) object points in metres, N >= 1, got {pts.shape}.")
    return pts


def _pose(T: np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError(f"{name} must be a finite (4, 4) T_cam_obj in metres, got shape {T.shape}.")
    return T


def _symmetries(symmetries: np.ndarray | None) -> np.ndarray:
    if symmetries is None:
        return np.eye(4)[None]
    S = np.asarray(symmetries, dtype=np.float64)
    if S.ndim != 3 or S.shape[1:] != (4, 4) or len(S) == 0:
        raise InputError(f"symmetries must be (M, 4, 4), M >= 1 (see symmetry_transforms), got {S.shape}.")
    return S


# ---------------------------------------------------------------- points and simple errors


def sample_model_points(mesh: trimesh.Trimesh, n: int, seed: int = 0) -> np.ndarray:
    """mesh: trimesh in metres; n: count; seed -> (n, 3) float64 points uniform on the surface."""
    if n < 1:
        raise InputError(f"n must be a positive number of points, got {n}.")
    pts, _ = trimesh.sample.sample_surface(mesh, int(n), seed=seed)
    return np.asarray(pts, dtype=np.float64)


def add(pts_obj: np.ndarray, T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """pts_obj: (N, 3) metres; T_est, T_gt: (4, 4) -> mean ||T_est x - T_gt x||, metres."""
    pts = _points(pts_obj)
    diff = se3_act(_pose(T_est, "T_est"), pts) - se3_act(_pose(T_gt, "T_gt"), pts)
    return float(np.linalg.norm(diff, axis=1).mean())


def adds(pts_obj: np.ndarray, T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """pts_obj: (N, 3) metres; T_est, T_gt: (4, 4) -> mean over GT points of the distance to
    the closest estimated point (ADD-S), metres."""
    from scipy.spatial import cKDTree  # evaluation-only dependency

    pts = _points(pts_obj)
    dists, _ = cKDTree(se3_act(_pose(T_est, "T_est"), pts)).query(se3_act(_pose(T_gt, "T_gt"), pts), k=1)
    return float(np.mean(dists))


def rotation_error_deg(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """T_est, T_gt: (4, 4) poses or (3, 3) rotations -> angle of R_est^T R_gt in degrees."""
    R_e, R_g = (np.asarray(T, dtype=np.float64)[:3, :3] for T in (T_est, T_gt))
    D = R_e.T @ R_g
    sin = 0.5 * np.linalg.norm([D[2, 1] - D[1, 2], D[0, 2] - D[2, 0], D[1, 0] - D[0, 1]])
    cos = 0.5 * (np.trace(D) - 1.0)
    return float(np.degrees(math.atan2(sin, cos)))


def translation_error_m(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """T_est, T_gt: (4, 4) poses -> ||t_est - t_gt||, metres."""
    return float(np.linalg.norm(_pose(T_est, "T_est")[:3, 3] - _pose(T_gt, "T_gt")[:3, 3]))


# ---------------------------------------------------------------- symmetries, MSSD, MSPD


def symmetry_transforms(
    discrete: Sequence[np.ndarray] = (),
    continuous: Sequence[ContinuousSymmetry] = (),
    max_step_rad: float = SYM_MAX_STEP_RAD,
    include_zero_step: bool = True,
) -> np.ndarray:
    """discrete: (4, 4) transforms, t metres; continuous: axis + offset_m -> (M, 4, 4) set.

    D = {I} + discrete. Each continuous symmetry gives n = ceil(pi / max_step_rad) rotations
    C_i = rotation by i 2 pi / n about the axis through the offset, i = 0..n-1 (n = 315).
    The set is {C @ D} over all pairs (D alone when there is no continuous symmetry).
    include_zero_step=False drops i = 0, as the BOP toolkit's loop does (314 per axis).
    """
    D = [np.eye(4)] + [np.asarray(S, dtype=np.float64).reshape(4, 4) for S in discrete]
    n = int(math.ceil(math.pi / max_step_rad))
    C = []
    for sym in continuous:
        axis = np.asarray(sym.axis, dtype=np.float64)
        axis = axis / np.linalg.norm(axis)
        offset = np.asarray(sym.offset_m, dtype=np.float64)
        for i in range(0 if include_zero_step else 1, n):
            Ci = np.eye(4)
            Ci[:3, :3] = so3_exp(axis * (i * 2.0 * math.pi / n))
            Ci[:3, 3] = offset - Ci[:3, :3] @ offset  # x -> R (x - o) + o
            C.append(Ci)
    if not C:
        return np.stack(D)
    return np.stack([Ci @ Di for Di in D for Ci in C])


def model_symmetries(info: ModelInfo, max_step_rad: float = SYM_MAX_STEP_RAD) -> np.ndarray:
    """info: ModelInfo (metres) -> (M, 4, 4) symmetry set of `symmetry_transforms`."""
    return symmetry_transforms(info.symmetries_discrete, info.symmetries_continuous, max_step_rad)


def _min_over_symmetries(
    pts: np.ndarray, T_gt: np.ndarray, syms: np.ndarray, cost: Callable[[np.ndarray], np.ndarray]
) -> float:
    """cost: (m, N, 3) GT-symmetric camera points -> (m,) errors; -> min over all symmetries."""
    chunk = max(1, _POINTS_PER_CHUNK // len(pts))
    best = math.inf
    for k in range(0, len(syms), chunk):
        pts_gt = se3_act(T_gt @ syms[k:k + chunk], pts)
        best = min(best, float(cost(pts_gt).min()))
    return best


def mssd(
    pts_obj: np.ndarray,
    T_est: np.ndarray,
    T_gt: np.ndarray,
    symmetries: np.ndarray | None = None,
    diameter: float | None = None,
) -> float:
    """pts_obj: (N, 3) metres; T_est, T_gt: (4, 4); symmetries: (M, 4, 4) or None (identity);
    diameter: metres or None -> min_S max_x ||T_est x - T_gt S x||, metres.

    With `diameter`, returns inf when ||t_est - t_gt|| >= diameter (the toolkit's shortcut).
    """
    pts, T_e, T_g = _points(pts_obj), _pose(T_est, "T_est"), _pose(T_gt, "T_gt")
    if diameter is not None and np.linalg.norm(T_e[:3, 3] - T_g[:3, 3]) >= diameter:
        return math.inf
    pts_est = se3_act(T_e, pts)
    return _min_over_symmetries(
        pts, T_g, _symmetries(symmetries), lambda g: np.linalg.norm(g - pts_est, axis=-1).max(-1)
    )


def mspd(
    pts_obj: np.ndarray,
    K: np.ndarray,
    T_est: np.ndarray,
    T_gt: np.ndarray,
    symmetries: np.ndarray | None = None,
) -> float:
    """pts_obj: (N, 3) metres; K: (3, 3); T_est, T_gt: (4, 4); symmetries: (M, 4, 4) or None
    -> min_S max_x ||pi(T_est x) - pi(T_gt S x)||, pixels, not normalised by image width."""
    pts, K = _points(pts_obj), check_K(K)
    uv_est = project(K, se3_act(_pose(T_est, "T_est"), pts))
    return _min_over_symmetries(
        pts,
        _pose(T_gt, "T_gt"),
        _symmetries(symmetries),
        lambda g: np.linalg.norm(project(K, g) - uv_est, axis=-1).max(-1),
    )


# ---------------------------------------------------------------- VSD


def depth_to_distance(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """depth: (H, W) camera Z metres, 0 = none; K: (3, 3) -> (H, W) float64 distance from the
    camera centre, metres (0 where depth is 0)."""
    depth = np.asarray(depth, dtype=np.float64)
    h, w = depth.shape
    return depth * np.linalg.norm(pixel_rays(K, h, w), axis=-1)


def vsd(
    depth_est: np.ndarray,
    depth_gt: np.ndarray,
    depth_test: np.ndarray,
    K: np.ndarray,
    diameter: float,
    delta: float = VSD_DELTA_M,
    taus: np.ndarray = VSD_TAUS,
) -> np.ndarray:
    """depth_est, depth_gt: (H, W) rendered camera Z metres, 0 = no object; depth_test: (H, W)
    measured Z metres, 0 = none; K: (3, 3); diameter, delta: metres; taus: (T,) fractions of
    the diameter -> (T,) float64 VSD error per tau (visibility mode bop19)."""
    maps = [np.asarray(d) for d in (depth_est, depth_gt, depth_test)]
    if any(m.ndim != 2 or m.shape != maps[0].shape for m in maps):
        raise InputError(f"depth maps must be (H, W) of one size, got {[m.shape for m in maps]}.")
    K = check_K(K)
    d_est, d_gt, d_test = (depth_to_distance(m, K) for m in maps)
    v_gt = (d_gt > 0) & ((d_gt - d_test <= delta) | (d_test == 0))
    v_est = ((d_est > 0) & ((d_est - d_test <= delta) | (d_test == 0))) | (v_gt & (d_est > 0))
    inter, union = v_gt & v_est, v_gt | v_est
    taus = np.asarray(taus, dtype=np.float64)
    n_union = int(union.sum())
    if n_union == 0:
        return np.ones(len(taus))
    cost = np.abs(d_gt[inter] - d_est[inter]) / diameter
    n_outside = n_union - int(inter.sum())
    bad = (cost[None, :] >= taus[:, None]).sum(axis=1)
    return (bad + n_outside) / n_union


def sphere_projections_overlap(T_est: np.ndarray, T_gt: np.ndarray, radius: float) -> bool:
    """T_est, T_gt: (4, 4); radius: metres -> whether the image projections of the two
    bounding spheres (centred at the object origins) may overlap (a rough upper bound)."""
    p_e, p_g = _pose(T_est, "T_est")[:3, 3], _pose(T_gt, "T_gt")[:3, 3]
    dist = np.linalg.norm(p_e[:2] / p_e[2] - p_g[:2] / p_g[2])
    return bool(dist < radius * (1.0 / p_e[2] + 1.0 / p_g[2]))


def vsd_from_poses(
    render_depth: Callable[[np.ndarray], np.ndarray],
    T_est: np.ndarray,
    T_gt: np.ndarray,
    depth_test: np.ndarray,
    K: np.ndarray,
    diameter: float,
    delta: float = VSD_DELTA_M,
    taus: np.ndarray = VSD_TAUS,
) -> np.ndarray:
    """render_depth: T_cam_obj (4, 4) -> (H, W) float32 Z metres of the model alone, at the
    size and K of depth_test; then as `vsd`. Errors are 1 when the bounding-sphere projections
    (radius diameter / 2) do not overlap, without rendering."""
    if not sphere_projections_overlap(T_est, T_gt, 0.5 * diameter):
        return np.ones(len(taus))
    return vsd(render_depth(T_est), render_depth(T_gt), depth_test, K, diameter, delta, taus)


# ---------------------------------------------------------------- recall and AR


def recall(errors: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """errors: (N,) one per target, inf = no estimate; thresholds: (K,) or (N, K) -> (K,)
    fraction of targets with error < threshold."""
    e = np.asarray(errors, dtype=np.float64)
    if e.ndim != 1 or len(e) == 0:
        raise InputError(f"errors must be a non-empty (N,) array, one per target, got {e.shape}.")
    return np.mean(e[:, None] < np.asarray(thresholds, dtype=np.float64), axis=0)


def recall_vsd(errors: np.ndarray, thetas: np.ndarray = VSD_THETAS) -> np.ndarray:
    """errors: (N, T) VSD error per target and tau (inf or 1 = no estimate) -> (T, Theta) recall."""
    e = np.asarray(errors, dtype=np.float64)
    if e.ndim != 2:
        raise InputError(f"vsd errors must be (N, n_taus), one row per target, got {e.shape}.")
    return np.stack([recall(e[:, i], thetas) for i in range(e.shape[1])])


def recall_mssd(
    errors_m: np.ndarray, diameters_m: np.ndarray, thetas: np.ndarray = MSSD_THETAS
) -> np.ndarray:
    """errors_m: (N,) MSSD metres; diameters_m: (N,) or scalar metres -> (K,) recall at
    error < theta x diameter."""
    d = np.broadcast_to(np.asarray(diameters_m, dtype=np.float64), np.shape(errors_m))
    return recall(errors_m, d[:, None] * np.asarray(thetas)[None, :])


def recall_mspd(
    errors_px: np.ndarray, image_width: float | np.ndarray, thetas: np.ndarray = MSPD_THETAS_PX
) -> np.ndarray:
    """errors_px: (N,) MSPD pixels; image_width: pixels, scalar or (N,) -> (K,) recall at
    error < theta x width / 640."""
    w = np.broadcast_to(np.asarray(image_width, dtype=np.float64), np.shape(errors_px))
    return recall(errors_px, (w / MSPD_REF_WIDTH_PX)[:, None] * np.asarray(thetas)[None, :])


@dataclass(frozen=True)
class AverageRecall:
    """BOP19 average recalls in [0, 1]; ar = (ar_vsd + ar_mssd + ar_mspd) / 3."""

    ar: float
    ar_vsd: float
    ar_mssd: float
    ar_mspd: float


def average_recall(
    vsd_errors: np.ndarray,
    mssd_errors_m: np.ndarray,
    mspd_errors_px: np.ndarray,
    diameters_m: np.ndarray,
    image_width: float | np.ndarray,
) -> AverageRecall:
    """vsd_errors: (N, 10) per tau; mssd_errors_m: (N,) metres; mspd_errors_px: (N,) pixels;
    diameters_m: (N,) or scalar; image_width: pixels -> AverageRecall, pooled over N targets."""
    ar_vsd = float(recall_vsd(vsd_errors).mean())
    ar_mssd = float(recall_mssd(mssd_errors_m, diameters_m).mean())
    ar_mspd = float(recall_mspd(mspd_errors_px, image_width).mean())
    return AverageRecall((ar_vsd + ar_mssd + ar_mspd) / 3.0, ar_vsd, ar_mssd, ar_mspd)


def match_greedy(scores: np.ndarray, errors: np.ndarray, threshold: float) -> list[tuple[int, int]]:
    """scores: (E,) estimates of one object in one image; errors: (E, G) against its G GT
    instances; threshold -> matched (estimate, gt) index pairs.

    BOP rule: the G highest-scoring estimates, in order of score (ties: input order), each
    take the unmatched GT instance with the lowest error strictly below the threshold. The
    true positives at this threshold are len(result); recall = sum over images / targets.
    """
    s, e = np.asarray(scores, dtype=np.float64), np.asarray(errors, dtype=np.float64)
    if e.ndim != 2 or e.shape[0] != len(s):
        raise InputError(f"errors must be (E, G) with E = len(scores) = {len(s)}, got {e.shape}.")
    taken = np.zeros(e.shape[1], dtype=bool)
    matches = []
    for i in np.argsort(-s, kind="stable")[: e.shape[1]]:
        free = np.flatnonzero(~taken & (e[i] < threshold))
        if free.size:
            g = int(free[np.argmin(e[i, free])])
            taken[g] = True
            matches.append((int(i), g))
    return matches


def auc(errors_m: np.ndarray, max_m: float = 0.1) -> float:
    """errors_m: (N,) e.g. ADD-S metres, inf = missing; max_m: metres -> area under the
    recall-vs-threshold curve on [0, max_m], normalised to [0, 1] (YCB-V ADD-S AUC).

    Exact integral: the mean over targets of 1 - min(e, max_m) / max_m.
    """
    e = np.asarray(errors_m, dtype=np.float64)
    return float(np.mean(1.0 - np.minimum(e, max_m) / max_m))
