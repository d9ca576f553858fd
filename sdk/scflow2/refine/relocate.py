"""Re-locating a lost pose on the depth image's edges (no mask needed).

Why: the misses the refiner leaves that no symmetry explains are mostly small objects whose
initial pose is about a diameter off across the view or along the ray; their crop holds little
or none of the object, every candidate scores ~0 against the depth and the initial pose is
returned (`benchmarks/hypotheses.md`). A mask of the object says where it is
(recentre.py); without one, the object's outline does: an object stands out of its background
in depth, so its silhouette's contour lies on edges of the depth image. The initial pose's
silhouette contour, slid across the image and scaled (a chamfer search on the distance
transform of the depth edges), finds where an outline of that shape lies near the initial pose;
the silhouette placed there serves as the mask for `recentre_on_mask`, and the refiner runs
again from the re-centred pose (the relocate stage, stages.py).

Conventions: T_cam_obj (4, 4) float64, metres; pixel centres at integer coordinates; depth (H, W)
float32 metres, 0 = invalid.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..render import PreparedMesh, render_strided

RELOCATE_STRIDE = 2  # the silhouette is rendered on every 2nd pixel (320 x 240 rays for 640 x 480)
EDGE_STEP_REL = 0.01  # a depth edge: the depth changes by > 1 % of itself from one pixel to the next
CHAMFER_CLIP_PX = 8.0  # contour points further than this from an edge cost this much
MAX_CONTOUR_POINTS = 200
MAX_OFFSETS = 51  # per image axis: the search grid's step grows with its reach
MIN_INSIDE = 0.7  # a placement whose contour leaves the image by more than 30 % is not scored
S_DRIFT = 1.25  # the local refinement keeps the scale within scales' range widened by this factor


def depth_edges(depth: np.ndarray, step_rel: float = EDGE_STEP_REL) -> np.ndarray:
    """(H, W) bool: pixels where the (5 x 5 median-filtered) depth changes by more than
    step_rel x itself per pixel, and valid pixels next to invalid ones (a sensor loses depth at
    an object's outline)."""
    d = np.ascontiguousarray(depth, np.float32)
    dm = cv2.medianBlur(d, 5)
    gx = cv2.Sobel(dm, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(dm, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    valid = d > 0
    edges = (np.hypot(gx, gy) > step_rel * np.maximum(dm, 1e-3)) & valid
    near_hole = cv2.dilate((~valid).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    return edges | (near_hole & valid)


def _contour_points(cs: list[np.ndarray], stride: int) -> np.ndarray:
    """(N, 2) float image pixels (u, v) of a strided mask's outer contours `cs` (OpenCV's), at
    most MAX_CONTOUR_POINTS, evenly spaced."""
    if not cs:
        return np.zeros((0, 2))
    pts = np.concatenate([c[:, 0, :] for c in cs], 0).astype(np.float64) * stride
    if len(pts) > MAX_CONTOUR_POINTS:
        pts = pts[np.linspace(0, len(pts) - 1, MAX_CONTOUR_POINTS).astype(int)]
    return pts


def relocation_masks(mesh: PreparedMesh, K: np.ndarray, T_cam_obj: np.ndarray, depth: np.ndarray, n: int = 2,
                     reach_diameters: float = 1.5, max_reach_px: int = 400,
                     scales: tuple[float, ...] = (0.8, 0.9, 1.0, 1.1, 1.25)) -> list[tuple[float, np.ndarray]]:
    """The n best placements of T_cam_obj's silhouette on the depth image's edges, as masks.

    The silhouette's contour is scaled about the projected centre by each of `scales` (the
    object nearer or further) and moved across the image within reach_diameters x the
    object's projected diameter (at most max_reach_px); each placement costs the mean distance
    of its contour points to the nearest depth edge (clipped at CHAMFER_CLIP_PX). Placements
    closer than 0.15 diameters to a better one are dropped, and the n left are refined locally
    (offset to the pixel, scale by 3 % steps) so that the result does not hang on the coarse
    grid's step. -> [(cost_px, (H, W) bool mask of the placed silhouette)], best first; [] when
    the silhouette misses the image."""
    T = np.asarray(T_cam_obj, np.float64)
    H, W = depth.shape
    ren = render_strided(mesh, K, T, (H, W), RELOCATE_STRIDE)
    cs, _ = cv2.findContours(ren.mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    pts = _contour_points(cs, RELOCATE_STRIDE)
    if len(pts) < 3:
        return []
    c = K @ T[:3, 3]
    c0 = c[:2] / c[2]
    d_px = K[0, 0] * mesh.diameter / T[2, 3]
    reach = int(min(reach_diameters * d_px, max_reach_px))
    offs = np.linspace(-reach, reach, min(MAX_OFFSETS, 2 * reach + 1))
    # the distance map over the searched window only (exact there: edges further than the clip
    # distance do not count), padded with the clip distance so that placements need no bounds checks
    # (the local refinement below moves a placement by less than one grid step and its scale by
    # less than S_DRIFT)
    step = float(offs[1] - offs[0]) if len(offs) > 1 else 1.0
    s_lo, s_hi = min(scales) / S_DRIFT, max(scales) * S_DRIFT
    span = np.concatenate([c0 + s * (pts - c0) for s in (s_lo, s_hi)])
    lo = np.floor(span.min(0)).astype(int) - reach - int(step) - 2
    hi = np.ceil(span.max(0)).astype(int) + reach + int(step) + 2
    margin = int(CHAMFER_CLIP_PX) + 3  # (median filter and Sobel near the window's border)
    u0, v0 = max(lo[0] - margin, 0), max(lo[1] - margin, 0)
    u1, v1 = min(hi[0] + margin, W - 1), min(hi[1] + margin, H - 1)
    if u0 > u1 or v0 > v1:
        return []
    win = np.minimum(cv2.distanceTransform((~depth_edges(depth[v0:v1 + 1, u0:u1 + 1])).astype(np.uint8), cv2.DIST_L2, 3),
                     CHAMFER_CLIP_PX)
    pad_l, pad_t = max(u0 - lo[0], 0), max(v0 - lo[1], 0)
    pad_r, pad_b = max(hi[0] - u1, 0), max(hi[1] - v1, 0)
    dist = cv2.copyMakeBorder(win, pad_t, pad_b, pad_l, pad_r, cv2.BORDER_CONSTANT, value=CHAMFER_CLIP_PX).ravel()
    inside = cv2.copyMakeBorder(np.ones(win.shape, np.uint8), pad_t, pad_b, pad_l, pad_r, cv2.BORDER_CONSTANT, value=0).ravel()
    Wp = win.shape[1] + pad_l + pad_r
    origin = np.array([u0 - pad_l, v0 - pad_t])  # image pixel of the padded map's (0, 0)

    def costs(s: float, du: np.ndarray, dv: np.ndarray) -> np.ndarray:
        """Mean clipped edge distance of the contour scaled by s and moved by (du, dv), per
        placement ((N,) each; inf where less than MIN_INSIDE of it lies in the image)."""
        q = c0 + s * (pts - c0)
        idx = ((np.rint(q[None, :, 1] + dv[:, None]).astype(np.int64) - origin[1]) * Wp
               + np.rint(q[None, :, 0] + du[:, None]).astype(np.int64) - origin[0])
        return mean_cost(idx)

    def mean_cost(idx: np.ndarray) -> np.ndarray:
        """Flat indices into the padded maps (..., points) -> cost per placement, flattened."""
        n_in = inside[idx].sum(-1).ravel()
        cost = dist[idx].sum(-1).ravel() / np.maximum(n_in, 1)
        return np.where(n_in >= MIN_INSIDE * len(pts), cost, np.inf)

    def grid_costs(s: float) -> np.ndarray:
        """costs() on the coarse grid (offs x offs, dv-major), built separably."""
        q = c0 + s * (pts - c0)
        u = np.rint(q[None, :, 0] + offs[:, None]).astype(np.int64) - origin[0]  # (offsets, points)
        v = np.rint(q[None, :, 1] + offs[:, None]).astype(np.int64) - origin[1]
        return mean_cost((v * Wp)[:, None, :] + u[None, :, :])

    dv, du = (a.ravel() for a in np.meshgrid(offs, offs, indexing="ij"))
    found = []  # (cost, scale, du, dv) on the coarse grid
    for s in scales:
        cost = grid_costs(s)
        found += [(float(cost[k]), s, du[k], dv[k]) for k in np.argsort(cost)[:50] if np.isfinite(cost[k])]
    found.sort(key=lambda x: x[0])
    tol = 0.15 * d_px
    best: list[tuple[float, float, float, float]] = []
    for f in found:
        if all(np.hypot(f[2] - b[2], f[3] - b[3]) > tol for b in best):
            best.append(f)
        if len(best) == n:
            break
    # each placement refined locally: the offset step halved down to one pixel, the scale by +-3 %
    ring_u, ring_v = (a.ravel() for a in np.meshgrid([-1.0, 0.0, 1.0], [-1.0, 0.0, 1.0]))
    for j, (cost, s, ou, ov) in enumerate(best):
        h = step / 2
        while h >= 0.5:
            for s2 in (max(s / 1.03, s_lo), s, min(s * 1.03, s_hi)):
                near = costs(s2, ou + h * ring_u, ov + h * ring_v)
                k = int(np.argmin(near))
                if near[k] < cost:
                    cost, s, ou, ov = float(near[k]), s2, ou + h * ring_u[k], ov + h * ring_v[k]
            h /= 2
        best[j] = (cost, s, ou, ov)
    best.sort(key=lambda b: b[0])
    out = []
    for cost, s, ou, ov in best:
        m = np.zeros((H, W), np.uint8)
        placed = [np.rint(c0 + s * (cc[:, 0, :] * RELOCATE_STRIDE - c0) + [ou, ov]).astype(np.int32)[:, None, :] for cc in cs]
        cv2.drawContours(m, placed, -1, 1, -1)
        if m.any():
            out.append((cost, m.astype(bool)))
    return out
