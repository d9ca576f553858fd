"""Pinhole camera geometry in float64 numpy.

Convention:
    - OpenCV pinhole: +X right, +Y down, +Z forward; K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
      (no skew assumed by the crop, but projection uses the full matrix).
    - Pixel centres sit at integer coordinates: pixel (u, v) covers [u-0.5, u+0.5] x
      [v-0.5, v+0.5]; u indexes columns, v rows. The same convention holds for crop, render,
      lifting and projection.
    - Depth is camera Z in metres; 0 means invalid.
"""

from __future__ import annotations

import numpy as np


def project(K: np.ndarray, pts_cam: np.ndarray) -> np.ndarray:
    """K: (..., 3, 3); pts_cam: (..., N, 3) metres -> (..., N, 2) pixel coordinates (u, v).

    Points with Z <= 0 give inf/nan; callers mask them.
    """
    uvw = pts_cam @ np.swapaxes(K, -1, -2)
    with np.errstate(divide="ignore", invalid="ignore"):
        return uvw[..., :2] / uvw[..., 2:3]


def backproject(K: np.ndarray, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """K: (3, 3); uv: (..., 2) pixels; depth: (...) camera Z metres -> (..., 3) camera points."""
    K_inv = np.linalg.inv(K)
    rays = np.concatenate([uv, np.ones_like(uv[..., :1])], -1) @ K_inv.T
    return rays * depth[..., None]


def pixel_grid(height: int, width: int) -> np.ndarray:
    """-> (H, W, 2) float64 (u, v) pixel-centre coordinates."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    return np.stack([u, v], -1)


def pixel_rays(K: np.ndarray, height: int, width: int) -> np.ndarray:
    """K: (3, 3) -> (H, W, 3) unnormalised ray directions K^-1 [u, v, 1] (Z component = 1)."""
    uv = pixel_grid(height, width)
    return np.concatenate([uv, np.ones((height, width, 1))], -1) @ np.linalg.inv(K).T


def depth_to_xyz(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """depth: (H, W) metres, 0 = invalid; K: (3, 3) -> (H, W, 3) float64 camera XYZ (0 where
    depth is invalid)."""
    h, w = depth.shape
    d = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float64)
    K = np.asarray(K, np.float64)
    y = (np.arange(h, dtype=np.float64) - K[1, 2]) / K[1, 1]  # K^-1 [u, v, 1] for upper-triangular K
    x = (np.arange(w, dtype=np.float64)[None, :] - K[0, 2] - K[0, 1] * y[:, None]) / K[0, 0]
    out = np.empty((h, w, 3))
    out[..., 0] = x * d
    out[..., 1] = y[:, None] * d
    out[..., 2] = d
    return out


def scale_intrinsics(K: np.ndarray, stride: int) -> np.ndarray:
    """K: (3, 3) of an S x S image -> (3, 3) of its (S/stride)^2 feature grid.

    Grid cell (i, j) covers pixels [stride*j, stride*j + stride - 1]; its centre is at pixel
    coordinate stride*j + (stride-1)/2, which maps to grid coordinate j exactly:
    u_grid = (u + 0.5) / stride - 0.5.
    """
    A = np.array([[1 / stride, 0, 0.5 / stride - 0.5], [0, 1 / stride, 0.5 / stride - 0.5], [0, 0, 1]])
    return A @ K
