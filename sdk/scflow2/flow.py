"""An object's rigid motion between two RGB-D frames from sparse optical flow.

The tracker's measured prior (track.py). Where the depth cannot observe a direction (a mug
turning about its axis with the handle out of view) the observed texture can, whatever the
mesh's own colours. Per object, from frame k-1 (pose T known) to frame k:

    points   corners (cv2.goodFeaturesToTrack) inside the object's visible pixels at k-1 (the
             render at T where the observed depth agrees with it: occluders left out), eroded
             by ERODE_PX, in a window around the silhouette
    flow     pyramidal Lucas-Kanade k-1 -> k, kept where the flow back k -> k-1 returns within
             FB_MAX_PX
    motion   the corners back-projected with frame k-1's depth, and M (4, 4), x_k = M x_{k-1}
             (camera frame), the motion whose reprojection into frame k fits their flow
             (RANSAC, inliers within REPROJ_PX, refined on them)
    None     no visible pixels, no texture (no corner reaches MIN_CORNER), fewer than MIN_PAIRS
             corners with flow and depth, or fewer than max(MIN_PAIRS, half of them) inliers

The 2-D fit, not a 3-D one between the two depth maps: the depth's noise (millimetres over a
few centimetres) turned a 3-D fit's rotation by about as much as the object turns in a frame.
Conventions: gray (H, W) uint8; depth (H, W) float32 metres, 0 = invalid; K (3, 3); poses (4, 4)
T_cam_obj, metres.
"""

from __future__ import annotations

import cv2
import numpy as np

from .geometry.camera import backproject
from .refine.score import default_tol_m
from .render import PreparedMesh, render_strided

MAX_CORNERS = 120
MASK_STRIDE = 4  # the visibility render's stride (pixels)
ERODE_PX = 3  # corners this far inside the visible pixels (not on the silhouette, where the background shows)
MARGIN_PX = 64  # the flow's window: the silhouette's box grown by this and by a quarter of its size
FB_MAX_PX = 1.0
REPROJ_PX = 2.0
RANSAC_ITERS = 200
MIN_PAIRS = 12
MIN_CORNER = 3e-4  # a corner's smallest structure-tensor eigenvalue (cv2.cornerMinEigenVal): texture, not sensor noise
_LK = dict(winSize=(15, 15), maxLevel=2, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03))


def visible_mask(mesh: PreparedMesh, K: np.ndarray, T_cam_obj: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """(ceil(H / MASK_STRIDE), ceil(W / MASK_STRIDE)) bool: every MASK_STRIDE-th pixel of the
    render at T_cam_obj where the observed depth agrees with it (within the score's tolerance)."""
    h, w = depth.shape
    ren = render_strided(mesh, K, T_cam_obj, (h, w), MASK_STRIDE)
    obs = depth[::MASK_STRIDE, ::MASK_STRIDE]
    return ren.mask & (obs > 0) & (np.abs(obs - ren.depth) < default_tol_m(mesh))


def object_motion(mesh: PreparedMesh, K: np.ndarray, T_prev: np.ndarray, prev_gray: np.ndarray, prev_depth: np.ndarray,
                  gray: np.ndarray) -> np.ndarray | None:
    """The object's motion from frame k-1 (pose T_prev; prev_gray, prev_depth) to frame k (gray)
    -> M (4, 4) with x_k = M x_{k-1} in the camera frame, or None where the flow does not
    determine it (module docstring)."""
    small = visible_mask(mesh, K, T_prev, prev_depth)
    rows, cols = np.flatnonzero(small.any(1)), np.flatnonzero(small.any(0))
    if not len(rows):
        return None
    (h, w), s = gray.shape, MASK_STRIDE
    gu, gv = MARGIN_PX + s * (cols[-1] - cols[0]) // 4, MARGIN_PX + s * (rows[-1] - rows[0]) // 4
    u0, u1 = max(s * cols[0] - gu, 0), min(s * cols[-1] + gu + 1, w)
    v0, v1 = max(s * rows[0] - gv, 0), min(s * rows[-1] + gv + 1, h)
    win0, win1 = prev_gray[v0:v1, u0:u1], gray[v0:v1, u0:u1]
    du, dv = s * cols[0] - u0, s * rows[0] - v0  # the silhouette's box inside the window
    mask = np.repeat(np.repeat(small[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1], s, 0), s, 1)[:v1 - v0 - dv, :u1 - u0 - du]
    # (a block of the mask starts at its sample: eroding s - 1 more keeps ERODE_PX on every side)
    k = 2 * (ERODE_PX + s - 1) + 1
    mask = cv2.erode(mask.astype(np.uint8), np.ones((k, k), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    box = win0[dv:dv + mask.shape[0], du:du + mask.shape[1]]
    strength = cv2.cornerMinEigenVal(box, 3, 3)
    top = float(strength[mask > 0].max()) if mask.any() else 0.0
    if top < MIN_CORNER:
        return None  # no texture: the flow would follow the shading or the noise
    corners = cv2.goodFeaturesToTrack(box, MAX_CORNERS, max(0.01, MIN_CORNER / top), 3, mask=mask)
    if corners is None or len(corners) < MIN_PAIRS:
        return None
    corners = corners + np.float32([du, dv])
    nxt, ok, _ = cv2.calcOpticalFlowPyrLK(win0, win1, corners, None, **_LK)
    back, ok_b, _ = cv2.calcOpticalFlowPyrLK(win1, win0, nxt, None, **_LK)
    keep = (ok[:, 0] == 1) & (ok_b[:, 0] == 1) & (np.linalg.norm(back[:, 0] - corners[:, 0], axis=1) < FB_MAX_PX)
    a, b = (x[keep, 0].astype(np.float64) + (u0, v0) for x in (corners, nxt))
    z = prev_depth[np.round(a[:, 1]).astype(int), np.round(a[:, 0]).astype(int)]
    if (z > 0).sum() < MIN_PAIRS:
        return None
    return pnp_motion(backproject(K, a[z > 0], z[z > 0].astype(np.float64)), b[z > 0], K)


def pnp_motion(p: np.ndarray, uv: np.ndarray, K: np.ndarray) -> np.ndarray | None:
    """p: (N, 3) camera points of frame k-1; uv: (N, 2) pixels where frame k sees them -> M (4, 4)
    with x_k = M x_{k-1} minimising the reprojection error (RANSAC with its own random state,
    then Levenberg-Marquardt on the inliers), or None when fewer than max(MIN_PAIRS, N / 2)
    agree or the fit fails."""
    usac = cv2.UsacParams()  # the same fit for the same flow, whatever else draws on OpenCV's random state
    usac.threshold, usac.confidence, usac.maxIterations = REPROJ_PX, 0.999, RANSAC_ITERS
    usac.loMethod, usac.final_polisher = cv2.LOCAL_OPTIM_NULL, cv2.NONE_POLISHER  # (the LM below refines)
    try:
        ok, _, rvec, tvec, inl = cv2.solvePnPRansac(p, uv, K, None, params=usac)
        if not ok or inl is None or len(inl) < max(MIN_PAIRS, len(p) // 2):
            return None
        rvec, tvec = cv2.solvePnPRefineLM(p[inl[:, 0]], uv[inl[:, 0]], K, None, rvec, tvec)
    except cv2.error:  # a degenerate set (collinear points)
        return None
    if not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
        return None
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = cv2.Rodrigues(rvec)[0], tvec[:, 0]
    return M
