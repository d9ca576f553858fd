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
    lower = [[H[..., i, j] if j <= i else None for j in range(6)] for i in range(6)]
    return torch.stack(_cholesky_solve6_entries(lower, [b[..., i] for i in range(6)]), -1)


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


def _cholesky_solve6_entries(H: list, b: list) -> list:
    """The unrolled 6 x 6 Cholesky solve on entries: H[i][j] (j <= i; the upper ones are not
    read) and b[i] same-shaped tensors of any shape -> the six entries of x."""
    n = 6
    L = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1):
            s = H[i][j]
            for k in range(j):
                s = s - L[i][k] * L[j][k]
            L[i][j] = torch.sqrt(s.clamp_min(1e-12)) if i == j else s / L[j][j]
    y = [None] * n
    for i in range(n):
        s = b[i]
        for k in range(i):
            s = s - L[i][k] * y[k]
        y[i] = s / L[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        s = y[i]
        for k in range(i + 1, n):
            s = s - L[k][i] * x[k]
        x[i] = s / L[i][i]
    return x


def _se3_exp_cols(dx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """se3_exp with the twist on dim 1: dx (B, 6, N) -> R (B, 3, 3, N), t (B, 3, N)."""
    v, w = dx[:, :3], dx[:, 3:]
    theta2 = (w * w).sum(1, keepdim=True)  # (B, 1, N)
    small = theta2 < 1e-8
    t2 = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(t2)
    sin, cos = torch.sin(theta), torch.cos(theta)
    a = torch.where(small, 1 - theta2 / 6, sin / theta)[:, None]
    b = torch.where(small, 0.5 - theta2 / 24, (1 - cos) / t2)[:, None]
    c = torch.where(small, 1 / 6 - theta2 / 120, (theta - sin) / (t2 * theta))[:, None]
    w0, w1, w2 = w.split(1, 1)
    z = torch.zeros_like(w0)
    W = torch.cat([z, -w2, w1, w2, z, -w0, -w1, w0, z], 1).reshape(w.shape[0], 3, 3, -1)
    W2 = (W[:, :, :, None] * W[:, None]).sum(2)  # W @ W per column
    eye = torch.eye(3, dtype=dx.dtype, device=dx.device)[None, :, :, None]
    R = eye + a * W + b * W2
    V = eye + b * W + c * W2
    return R, (V * v[:, None]).sum(2)


def gauss_newton_field(X1: torch.Tensor, delta: torch.Tensor, weight: torch.Tensor, ae: torch.Tensor,
                       valid: torch.Tensor, K: torch.Tensor, field_R: torch.Tensor, field_t: torch.Tensor,
                       damping: float, lm: float) -> tuple[torch.Tensor, torch.Tensor]:
    """gauss_newton_step + refined_field in a cells-last layout (few, wide ONNX ops), for the
    METRIC depth residual only (iteration.py keeps gauss_newton_step for OFFICIAL_INVERSE).

    X1: (B, N, 3); delta, weight: (B, 3, N); ae: (B, E, N); valid: (B, 1, N); K (B, 3, 3); field
    (R (B, 3, 3), t (B, 3)) -> (field (B, 19, N) = [R'_i (9), 10 t'_i (3), dx_i (6), valid],
    dx_global (B, 6)). Same math as gauss_newton_step + refined_field; the global system is
    solved as an extra column next to the per-cell ones."""
    B, N = X1.shape[:2]
    fx, fy = K[:, 0, 0, None, None], K[:, 1, 1, None, None]  # (B, 1, 1)
    X, Y, Zr = X1.transpose(1, 2).split(1, 1)  # (B, 1, N)
    Z = Zr.clamp_min(0.05)
    a, b = fx / Z, fy / Z
    p02, p12 = -fx * X / Z**2, -fy * Y / Z**2
    z = torch.zeros_like(X)
    # J = J_pi(X1) [I | -[X1]_x], rows (u, v, z), columns [v, w]; zero products dropped (exact)
    J = torch.cat([a, z, p02, p02 * Y, a * Zr - p02 * X, -a * Y,
                   z, b, p12, p12 * Y - b * Zr, -p12 * X, b * X,
                   z, z, a, a * Y, -a * X, z], 1).reshape(B, 3, 6, N)
    wJ = J * (weight * valid)[:, :, None]  # (B, 3, 6, N)
    M = (wJ[:, :, :, None] * J[:, :, None]).sum(1).reshape(B, 36, N)
    g = (wJ * delta[:, :, None]).sum(1)  # (B, 6, N)
    d2 = (ae * ae).sum(1)
    dist = d2[:, :, None] + d2[:, None, :] - 2 * ae.transpose(1, 2) @ ae
    A = torch.sigmoid(-dist.clamp_min(0))  # (B, N, N)
    Mg = torch.cat([M, g], 1)  # (B, 42, N)
    Hb = Mg @ A.transpose(1, 2)  # column i: sum_j A_ij [M_j, g_j]
    Hb = torch.cat([Hb, Mg.sum(2, keepdim=True)], 2)  # + the global system (A = 1): (B, 42, N + 1)
    e = Hb.split(1, 1)
    H = [[e[6 * i + j] for j in range(6)] for i in range(6)]
    for i in range(6):
        H[i][i] = H[i][i] + (lm * H[i][i] + damping)
    x = torch.cat(_cholesky_solve6_entries(H, list(e[36:])), 1)  # (B, 6, N + 1)
    dx, dx_global = x[:, :, :N], x[:, :, N]
    dR, dt = _se3_exp_cols(dx)  # (B, 3, 3, N), (B, 3, N)
    R_i = (dR[:, :, :, None] * field_R[:, None, :, :, None]).sum(2)  # dR @ R per cell
    t_i = (dR * field_t[:, None, :, None]).sum(2) + dt
    field = torch.cat([R_i.reshape(B, 9, N), 10 * t_i, dx, valid], 1)
    return field, dx_global
