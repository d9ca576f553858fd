"""Torch twins of the runtime's numpy geometry (parity-tested): 6D rotation, SE(3) exp,
pose update, pose-induced flow on the grid, projection. Float32 or float64, batched, and
written with plain ops so that the iteration graph exports to ONNX.

Convention as in scflow2.geometry: twists [v, w]; poses (B, 4, 4) T_cam_obj; metres.
"""

from __future__ import annotations

import torch

from scflow2.geometry.se3 import POSE_UPDATE_F


def skew(w: torch.Tensor) -> torch.Tensor:
    """w: (..., 3) -> (..., 3, 3)."""
    z = torch.zeros_like(w[..., 0])
    return torch.stack([
        torch.stack([z, -w[..., 2], w[..., 1]], -1),
        torch.stack([w[..., 2], z, -w[..., 0]], -1),
        torch.stack([-w[..., 1], w[..., 0], z], -1),
    ], -2)


def se3_exp(xi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """xi: (..., 6) [v, w] -> (R (..., 3, 3), t (..., 3)). Taylor-safe near 0 (double where)."""
    v, w = xi[..., :3], xi[..., 3:]
    theta2 = (w * w).sum(-1)
    small = theta2 < 1e-8
    t2 = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(t2)
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / t2)
    c = torch.where(small, 1 / 6 - theta2 / 120, (theta - torch.sin(theta)) / (t2 * theta))
    W = skew(w)
    W2 = W @ W
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device).expand(W.shape)
    R = eye + a[..., None, None] * W + b[..., None, None] * W2
    V = eye + b[..., None, None] * W + c[..., None, None] * W2
    return R, (V @ v[..., None])[..., 0]


def rot6d_to_matrix(r6: torch.Tensor) -> torch.Tensor:
    """r6: (..., 6) [a, b] -> (..., 3, 3) columns x = a/|a|, z = x*b/|.|, y = z*x."""
    a, b = r6[..., :3], r6[..., 3:]
    x = a / torch.linalg.norm(a, dim=-1, keepdim=True).clamp_min(1e-8)
    z = torch.linalg.cross(x, b)
    z = z / torch.linalg.norm(z, dim=-1, keepdim=True).clamp_min(1e-8)
    y = torch.linalg.cross(z, x)
    return torch.stack([x, y, z], -1)


def make_pose(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """R: (B, 3, 3), t: (B, 3) -> (B, 4, 4)."""
    top = torch.cat([R, t[..., None]], -1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], -2)


def apply_pose_update(T: torch.Tensor, dR: torch.Tensor, dt: torch.Tensor, f: float = POSE_UPDATE_F,
                      detach_z_for_xy: bool = True) -> torch.Tensor:
    """T: (B, 4, 4) P_{k-1}; dR: (B, 3, 3); dt: (B, 3) -> (B, 4, 4) P_k (see scflow2.geometry.se3)."""
    t = T[:, :3, 3]
    z = t[:, 2] / torch.exp(dt[:, 2])
    zs = z.detach() if detach_z_for_xy else z
    xy = zs[:, None] * (dt[:, :2] / f + t[:, :2] / t[:, 2:3])
    return make_pose(dR @ T[:, :3, :3], torch.cat([xy, z[:, None]], -1))


def project(K: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    """K: (B, 3, 3); pts: (B, N, 3) -> (B, N, 2) pixels (Z clamped to 1e-4 m)."""
    uvw = pts @ K.transpose(1, 2)
    return uvw[..., :2] / uvw[..., 2:3].clamp_min(1e-4)


def transform(T: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    """T: (B, 4, 4); pts: (B, N, 3) -> (B, N, 3)."""
    return pts @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]


def pose_induced_flow(xyz_obj: torch.Tensor, valid: torch.Tensor, K: torch.Tensor,
                      T0: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """xyz_obj: (B, g, g, 3); valid: (B, g, g); K: (B, 3, 3) grid intrinsics; T0, T: (B, 4, 4)
    -> (B, 2, g, g) flow in grid cells, 0 where invalid (twin of refine.induced_flow)."""
    B, h, w, _ = xyz_obj.shape
    pts = xyz_obj.reshape(B, -1, 3)
    flow = project(K, transform(T, pts)) - project(K, transform(T0, pts))
    flow = flow * valid.reshape(B, -1, 1)
    return flow.reshape(B, h, w, 2).permute(0, 3, 1, 2)


def relative_field(T0: torch.Tensor, T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Field reset: the constant camera-frame motion T P0^-1 = (R R0^T, t - R R0^T t0)."""
    dR = T[:, :3, :3] @ T0[:, :3, :3].transpose(1, 2)
    return dR, T[:, :3, 3] - (dR @ T0[:, :3, 3:4])[..., 0]
