"""Re-centring the initial pose on a detector's mask (optional; `refine(..., mask=...)`).

Why: an initial pose whose translation is about a diameter off (a small object, an estimator's
depth error) gives a crop and a render in which the object's own pixels are few or none; the
network, the depth polish and the rescue then all start from a place the depth cannot pull back
from (`benchmarks/hypotheses.md`: 7 of the 10 tuning misses that no symmetry
explains, mended with the ground truth's visible mask). A mask of the object's visible pixels says
where it is: move the pose so that its silhouette's centroid lands on the mask's centroid and its
median rendered depth on the median observed depth inside the mask; the rotation is kept.

Conventions: T_cam_obj (4, 4) float64, metres; pixel centres at integer coordinates; the render
at `stride` is exact on every stride-th pixel (render_strided).
"""

from __future__ import annotations

import numpy as np

from ..render import PreparedMesh, RenderResult, render_strided
from .context import croppable

MASK_STRIDE = 4  # the silhouette is rendered on every 4th pixel (160 x 120 rays for 640 x 480)


def mask_coverage(mesh: PreparedMesh, K: np.ndarray, T_cam_obj: np.ndarray, mask: np.ndarray, stride: int = MASK_STRIDE,
                  ren: RenderResult | None = None) -> float:
    """The fraction in [0, 1] of the mask's pixels ((H, W) bool) that the model's silhouette at
    T_cam_obj covers, on every stride-th pixel (1 where the mask has no pixel at that stride).
    Not the IoU: an occluded object's visible mask lies inside its silhouette at the right pose
    (coverage ~1) but fills only part of it (a low IoU); triggering on the IoU re-centred such
    poses and cost the small-noise sweep (benchmarks/hypotheses.md). ren: the
    render_strided(mesh, K, T_cam_obj, mask.shape, stride) of the caller, if it has one."""
    ren = ren if ren is not None else render_strided(mesh, K, T_cam_obj, mask.shape, stride)
    ms = mask[::stride, ::stride]
    n = int(ms.sum())
    return float((ren.mask & ms).sum()) / n if n else 1.0


def recentre_on_mask(mesh: PreparedMesh, K: np.ndarray, T_cam_obj: np.ndarray, depth: np.ndarray, mask: np.ndarray,
                     stride: int = MASK_STRIDE, ren: RenderResult | None = None) -> np.ndarray:
    """T_cam_obj moved (rotation kept) so that the silhouette's centroid (image pixels) goes to
    the mask's and the silhouette's median rendered depth to the median valid observed depth in
    the mask (unchanged depth when the mask has no valid depth). depth: (H, W) float32 metres,
    0 = invalid; mask: (H, W) bool with at least one pixel. A pose whose silhouette misses the
    image at this stride is moved by its centre's projection instead (the centre goes to the
    mask's centroid). ren: as in mask_coverage."""
    T = np.asarray(T_cam_obj, np.float64)
    K = np.asarray(K, np.float64)
    ren = ren if ren is not None else render_strided(mesh, K, T, mask.shape, stride)
    c = T[:3, 3]
    uc = (K @ c)[:2] / c[2]
    vm, um = np.nonzero(mask)
    target = np.array([um.mean(), vm.mean()])
    z_obs = depth[mask & (depth > 0)]
    if ren.mask.any():
        rv, ru = np.nonzero(ren.mask)
        shift_px = target - stride * np.array([ru.mean(), rv.mean()])
        dz = float(np.median(z_obs) - np.median(ren.depth[ren.mask])) if z_obs.size else 0.0
    else:
        shift_px = target - uc
        dz = float(np.median(z_obs) - c[2]) if z_obs.size else 0.0
    z = max(c[2] + dz, 1e-3)
    u, v = uc + shift_px
    out = T.copy()
    out[:3, 3] = z * (np.linalg.inv(K) @ np.array([u, v, 1.0]))
    return out


def recentred_start(mesh: PreparedMesh, K: np.ndarray, depth: np.ndarray, T_cam_obj: np.ndarray, mask: np.ndarray | None,
                    config, crop_size: int) -> np.ndarray | None:
    """The start of the refine stages given a mask: T_cam_obj re-centred on it when its silhouette
    covers less than config.mask_recentre_below of it (and the re-centred pose can be cropped),
    else None (start from T_cam_obj itself)."""
    if mask is None or not config.mask_recentre_below:
        return None
    ren = render_strided(mesh, K, T_cam_obj, mask.shape, MASK_STRIDE)
    if mask_coverage(mesh, K, T_cam_obj, mask, ren=ren) >= config.mask_recentre_below:
        return None
    Q = recentre_on_mask(mesh, K, T_cam_obj, depth, mask, ren=ren)
    return Q if croppable(mesh, K, Q, config.rho, crop_size) else None
