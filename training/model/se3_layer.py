"""Dense SE(3) layer: one damped Gauss-Newton step of a per-cell rigid field, exact dense form.

The field entering the step is constant, T (camera-frame motion P_{k-1} P0^-1). With X0_j the
rendered point of cell j (camera frame at P0), X1_j = T X0_j, and the target
    target_j = pi(X1_j) + delta_j,   pi(X) = (fx X/Z + cx, fy Y/Z + cy, Z),
the residual at xi = 0 is r_j = delta_j and J_j = d pi(exp(xi) X1_j) / d xi
= J_pi(X1_j) [I | -[X1_j]_x]. The z row is scaled by fx / Z1 (METRIC mode) so that depth and
image residuals share pixel units. Each cell i solves
    (sum_j A_ij M_j + (lm diag + ep) I) dx_i = sum_j A_ij g_j,
    M_j = sum_c w_jc J_jc^T J_jc,  g_j = sum_c w_jc J_jc^T r_jc,  A_ij = sigmoid(-|ae_i - ae_j|^2),
with an unrolled 6x6 Cholesky, and T'_i = exp(dx_i) T. The global rigid update (A = 1) is
solved too: it is the base of the GN-based pose-update modes. Invalid cells contribute nothing.
OFFICIAL_INVERSE mode reproduces the official kernel's inconsistent z residual (target Z
against 1/Z with inverse-depth Jacobians) for the ablation.
"""

from __future__ import annotations

import torch

from .config import DepthResidual
from .geometry import se3_exp, skew


def cholesky_solve6(H: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """H: (..., 6, 6) SPD; b: (..., 6) -> (..., 6), unrolled (ONNX has no Cholesky op)."""
    n = 6
    L = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1):
            s = H[..., i, j]
            for k in range(j):
                s = s - L[i][k] * L[j][k]
            if i == j:
                L[i][j] = torch.sqrt(s.clamp_min(1e-12))
            else:
                L[i][j] = s / L[j][j]
    y = [None] * n
    for i in range(n):
        s = b[..., i]
        for k in range(i):
            s = s - L[i][k] * y[k]
        y[i] = s / L[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        s = y[i]
        for k in range(i + 1, n):
            s = s - L[k][i] * x[k]
        x[i] = s / L[i][i]
    return torch.stack(x, -1)


def _jacobians(X1: torch.Tensor, K: torch.Tensor, mode: DepthResidual) -> torch.Tensor:
    """X1: (B, N, 3) camera points; K: (B, 3, 3) grid intrinsics -> (B, N, 3, 6)."""
    fx, fy = K[:, 0, 0, None], K[:, 1, 1, None]
    X, Y, Z = X1[..., 0], X1[..., 1], X1[..., 2].clamp_min(0.05)
    zero = torch.zeros_like(X)
    if mode is DepthResidual.METRIC:
        z_row = torch.stack([zero, zero, fx / Z], -1)  # d(fx/Z1 * Z)/dX, fx/Z1 held fixed
    else:
        z_row = torch.stack([zero, zero, -1 / Z**2], -1)  # inverse-depth Jacobian (official)
    Jpi = torch.stack([
        torch.stack([fx / Z, zero, -fx * X / Z**2], -1),
        torch.stack([zero, fy / Z, -fy * Y / Z**2], -1),
        z_row,
    ], -2)  # (B, N, 3, 3)
    eye = torch.eye(3, dtype=X1.dtype, device=X1.device).expand(X1.shape[:-1] + (3, 3))
    return Jpi @ torch.cat([eye, -skew(X1)], -1)


def gauss_newton_step(X1, delta, weight, ae, valid, K, mode: DepthResidual, damping: float, lm: float):
    """X1: (B, N, 3) points under the current field; delta, weight: (B, N, 3); ae: (B, N, E);
    valid: (B, N) -> (dx per cell (B, N, 6), dx_global (B, 6))."""
    J = _jacobians(X1, K, mode)
    r = delta
    if mode is DepthResidual.OFFICIAL_INVERSE:
        Z = X1[..., 2].clamp_min(0.05)
        r = torch.stack([delta[..., 0], delta[..., 1], (Z + delta[..., 2]) - 1 / Z], -1)
    w = weight * valid[..., None]
    M = torch.einsum("bnci,bnc,bncj->bnij", J, w, J)  # (B, N, 6, 6)
    g = torch.einsum("bnci,bnc,bnc->bni", J, w, r)  # (B, N, 6)
    d2 = (ae * ae).sum(-1)
    dist = d2[:, :, None] + d2[:, None, :] - 2 * ae @ ae.transpose(1, 2)
    A = torch.sigmoid(-dist.clamp_min(0))  # (B, N, N)
    B_, N = valid.shape
    H = (A @ M.reshape(B_, N, 36)).reshape(B_, N, 6, 6)
    b = A @ g
    eye = torch.eye(6, dtype=H.dtype, device=H.device)
    H = H + (lm * H * eye + damping * eye)
    dx = cholesky_solve6(H, b)
    Hg = M.sum(1) + (lm * M.sum(1) * eye + damping * eye)
    dx_global = cholesky_solve6(Hg, g.sum(1))
    return dx, dx_global


def refined_field(dx: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """dx: (B, N, 6); constant field (R (B, 3, 3), t (B, 3)) -> per-cell exp(dx_i) T:
    (B, N, 3, 3), (B, N, 3)."""
    dR, dt = se3_exp(dx)
    return dR @ R[:, None], (dR @ t[:, None, :, None])[..., 0] + dt
