"""A cheap pose score from depth (and optionally mask) agreement, in [0, 1].

Used to choose between candidate poses of one object in one crop (initial, network, polished:
the best score wins) and as a divergence guard. Scores of different crops/objects are only
roughly comparable; within one crop they rank poses.

Formula. Render the mesh at T_cam_obj on the crop subsampled by `stride` (pixel (j, i) of
the render is crop pixel (stride j, stride i), exactly: K_s = diag(1/s, 1/s, 1) K_crop). For
every rendered pixel i with valid observed depth z_o (> 0), d_i = z_o - z_model:
    agree     |d_i| <= tol:  s_i = (1 - (d_i / tol)^2)^2      (Tukey biweight, 1 at d = 0)
    behind    d_i  >  tol:   s_i = 0  (the model floats in front of a visible background:
                             the object is missing there; counts fully against)
    in front  d_i  < -tol:   occluded; excluded from the numerator and counted only with
                             weight OCCLUDED_WEIGHT (0.25) in the denominator, so a pose sunk
                             behind the visible surface (which looks occluded everywhere)
                             cannot score well
    depth_agreement = sum_agree s_i / (N_agree + N_behind + OCCLUDED_WEIGHT N_front)
Edge term (depth only, no mask needed): the ring of pixels within EDGE_RING_PX (render
pixels) outside the rendered silhouette; a ring pixel whose observed depth is valid and within
tol of the nearest rendered depth (max over the ring kernel) is object surface the pose does
not cover. edge_agreement = 1 - (such pixels) / (all ring pixels), 1 when the ring has no
depth. (Dividing by the ring pixels *with depth* instead made the term 0 at the true pose of
an object seen against missing depth (no background, dark or out of range): its few ring
pixels with depth are all mixed object-edge pixels, and a too-large pose scored higher.)
Mask term (only when obs_mask, an (S, S) bool observed object mask, is given):
mask_agreement = IoU(rendered mask, obs_mask) on the subsampled grid.
    s_d   = depth_agreement * (1 - EDGE_WEIGHT * (1 - edge_agreement)),  EDGE_WEIGHT = 0.5
    score = s_d                                (no obs_mask)
    score = sqrt(s_d * mask_agreement)         (with obs_mask: a geometric mean)
robust_residual_m = mean over agree + behind pixels of min(|d_i|, tol) (tol when none).
tol_m defaults to max(10 mm, 0.02 x diameter): on synthetic 1 mm-noise frames 5, 7.5 and
10 mm rank alike (GT above 1-5 deg / mm perturbations in 97-100 %), while on the real LM-O
frame (depth 3-6 mm behind the ground-truth render for several objects) GT beat 5 deg / 5 mm
perturbations in 75 % of 80 cases at 5 mm and 86 % at 10 mm. The soft kernel keeps
millimetre differences visible inside the tolerance. No valid depth under the model:
score 0 (or sqrt(0 * IoU) = 0), never NaN.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..render import PreparedMesh, RenderResult, render_strided

OCCLUDED_WEIGHT = 0.25
EDGE_RING_PX = 2
EDGE_WEIGHT = 0.5
TOL_MIN_M = 0.01
TOL_DIAMETER_FRAC = 0.02


@dataclass(frozen=True)
class ScoreResult:
    """score in [0, 1] (module docstring); depth_agreement, edge_agreement in [0, 1];
    mask_agreement: IoU in [0, 1] or None without obs_mask; robust_residual_m: truncated mean
    |depth residual| (metres); n_pixels: rendered pixels with valid observed depth that are
    not occluded (agree + behind); n_occluded: rendered pixels with observed depth in front."""

    score: float
    depth_agreement: float
    edge_agreement: float
    mask_agreement: float | None
    robust_residual_m: float
    n_pixels: int
    n_occluded: int


def default_tol_m(mesh: PreparedMesh) -> float:
    """max(10 mm, 2 % of the diameter)."""
    return max(TOL_MIN_M, TOL_DIAMETER_FRAC * mesh.diameter)


def pose_score(
    mesh: PreparedMesh,
    K_crop: np.ndarray,
    T_cam_obj: np.ndarray,
    depth_crop: np.ndarray,
    obs_mask: np.ndarray | None = None,
    tol_m: float | None = None,
    stride: int = 2,
    ren: RenderResult | None = None,
) -> ScoreResult:
    """mesh: PreparedMesh (metres); K_crop: (3, 3) crop intrinsics; T_cam_obj: (4, 4);
    depth_crop: (S, S) float32 metres, 0 = invalid (the crop of the refine call); obs_mask:
    optional (S, S) bool observed object mask; tol_m: agreement tolerance (default
    `default_tol_m`); stride: subsampling of the crop (1 = every pixel); ren: the render of
    T_cam_obj at this stride when already made (`render_strided(mesh, K_crop, T, (S, S),
    stride)`), else it is rendered here -> ScoreResult."""
    tol = float(tol_m) if tol_m is not None else default_tol_m(mesh)
    s = max(int(stride), 1)
    depth = np.asarray(depth_crop)[::s, ::s].astype(np.float64)
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0)
    h, w = depth.shape
    T = np.asarray(T_cam_obj, np.float64)
    mask_obs = None if obs_mask is None else np.asarray(obs_mask, bool)[::s, ::s]
    if T[2, 3] <= 1e-3:
        return ScoreResult(0.0, 0.0, 1.0, None if mask_obs is None else 0.0, tol, 0, 0)
    if ren is None:
        ren = render_strided(mesh, K_crop, T, depth_crop.shape, s)
    elif ren.depth.shape != (h, w):
        raise ValueError(f"pose_score: ren is {ren.depth.shape}, expected the stride-{s} render {(h, w)}.")
    m = ren.mask
    z_m = ren.depth.astype(np.float64)
    z_o = depth[m]
    d = z_o - z_m[m]
    valid = z_o > 0
    agree = valid & (np.abs(d) <= tol)
    behind = valid & (d > tol)
    front = valid & (d < -tol)
    n_agree, n_behind, n_front = int(agree.sum()), int(behind.sum()), int(front.sum())
    denom = n_agree + n_behind + OCCLUDED_WEIGHT * n_front
    q = 1.0 - (d[agree] / tol) ** 2
    depth_agreement = float(np.sum(q * q) / denom) if denom > 0 else 0.0
    n_pix = n_agree + n_behind
    robust = float(np.mean(np.minimum(np.abs(d[agree | behind]), tol))) if n_pix else tol

    edge = 1.0
    if m.any():
        k = np.ones((2 * EDGE_RING_PX + 1, 2 * EDGE_RING_PX + 1), np.uint8)
        ring = cv2.dilate(m.astype(np.uint8), k).astype(bool) & ~m
        seen = ring & (depth > 0)
        if seen.any():
            z_near = cv2.dilate(z_m.astype(np.float32), k).astype(np.float64)[seen]
            uncovered = np.abs(depth[seen] - z_near) <= tol
            edge = 1.0 - float(uncovered.sum()) / float(ring.sum())
    score = depth_agreement * (1.0 - EDGE_WEIGHT * (1.0 - edge))
    mask_agreement = None
    if mask_obs is not None:
        union = int((m | mask_obs).sum())
        mask_agreement = float((m & mask_obs).sum()) / union if union else 0.0
        score = float(np.sqrt(max(score, 0.0) * mask_agreement))
    score = float(min(max(score, 0.0), 1.0))
    return ScoreResult(score, depth_agreement, edge, mask_agreement, robust, n_pix, n_front)
