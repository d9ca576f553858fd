"""All-pairs correlation pyramid and its lookup (RAFT style; the lookup exports as gathers, no GridSample).

corr[b, i, y, x] = <f_ren[b, :, cell i], f_real[b, :, y, x]> / sqrt(C), average-pooled 2x per
level. Lookup: around each rendered cell's position + lookup flow (grid cells), a
(2r+1)^2 window per level, bilinear, zero padding, align_corners=True (pixel centres at
integer grid coordinates, matching the runtime convention).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def build_pyramid(f_ren: torch.Tensor, f_real: torch.Tensor, levels: int) -> list[torch.Tensor]:
    """f_ren, f_real: (B, C, g, g) -> [ (B, g*g, g/2^l, g/2^l) for l < levels ]."""
    B, C, h, w = f_ren.shape
    corr = torch.einsum("bci,bcj->bij", f_ren.reshape(B, C, h * w), f_real.reshape(B, C, h * w)) / C**0.5
    corr = corr.reshape(B * h * w, 1, h, w)
    out = [corr.reshape(B, h * w, h, w)]
    for _ in range(1, levels):
        corr = F.avg_pool2d(corr, 2, 2)
        out.append(corr.reshape(B, h * w, corr.shape[-2], corr.shape[-1]))
    return out


def lookup(pyramid: list[torch.Tensor], flow: torch.Tensor, radius: int) -> torch.Tensor:
    """pyramid: levels (B, N, h_l, w_l); flow: (B, 2, g, g) grid cells -> (B, L*(2r+1)^2, g, g).

    The window's taps share one fractional offset, so the bilinear lookup is one gather of the
    (2r+2)^2 integer neighbourhood per cell and level (indices clamped into the map, taps outside
    it masked to 0 = zero padding) and a separable blend; equal to grid_sample (bilinear, zeros,
    align_corners=True) up to float rounding, in fewer and cheaper ONNX ops (benchmarks/DECISIONS.md)."""
    B, _, g, _ = flow.shape
    n = g * g
    ys, xs = torch.meshgrid(torch.arange(g, dtype=flow.dtype, device=flow.device), torch.arange(g, dtype=flow.dtype, device=flow.device), indexing="ij")
    centre = (torch.stack([xs, ys], 0)[None] + flow).reshape(B, 2, n, 1)  # (x, y) per cell
    k = 2 * radius + 1
    taps = torch.arange(-radius, radius + 2, device=flow.device)  # k + 1 integer taps around floor
    out = []
    for lvl, corr in enumerate(pyramid):
        h, w = corr.shape[-2:]
        # grid coordinate at level l of a level-0 position p: (p + 0.5) / 2^l - 0.5
        pts = (centre + 0.5) / 2**lvl - 0.5
        p0 = torch.floor(pts)
        frac = pts - p0  # (B, 2, n, 1)
        # clamp the floor so the index arithmetic stays small; a clamped window lies wholly outside
        lo = torch.tensor([-radius - 2, -radius - 2], dtype=flow.dtype, device=flow.device).reshape(1, 2, 1, 1)
        hi = torch.tensor([w + radius, h + radius], dtype=flow.dtype, device=flow.device).reshape(1, 2, 1, 1)
        p0 = torch.minimum(torch.maximum(p0, lo), hi).to(torch.int64)
        pos = p0 + taps  # (B, 2, n, k+1) integer coordinates of the taps
        size = torch.tensor([w, h], device=flow.device).reshape(1, 2, 1, 1)
        inside = ((pos >= 0) & (pos < size)).to(flow.dtype)
        pos = torch.minimum(torch.maximum(pos, torch.zeros_like(pos)), size - 1)
        idx = pos[:, 1, :, :, None] * w + pos[:, 0, :, None, :]  # (B, n, k+1, k+1) row-major
        win = torch.gather(corr.reshape(B, n, h * w), 2, idx.reshape(B, n, (k + 1) ** 2)).reshape(B, n, k + 1, k + 1)
        win = win * (inside[:, 1, :, :, None] * inside[:, 0, :, None, :])
        fx, fy = frac[:, 0, :, :, None], frac[:, 1, :, :, None]  # (B, n, 1, 1)
        rows = win[:, :, :k] * (1 - fy) + win[:, :, 1:] * fy
        out.append((rows[..., :k] * (1 - fx) + rows[..., 1:] * fx).reshape(B, n, k * k))
    return torch.cat(out, -1).permute(0, 2, 1).reshape(B, -1, g, g)


def lookup_grid_sample(pyramid: list[torch.Tensor], flow: torch.Tensor, radius: int) -> torch.Tensor:
    """The reference form of lookup (one GridSample per level), kept for the parity test."""
    B, _, g, _ = flow.shape
    ys, xs = torch.meshgrid(torch.arange(g, dtype=flow.dtype, device=flow.device), torch.arange(g, dtype=flow.dtype, device=flow.device), indexing="ij")
    centre = torch.stack([xs, ys], 0)[None] + flow  # (B, 2, g, g) (x, y)
    centre = centre.permute(0, 2, 3, 1).reshape(B * g * g, 1, 1, 2)
    d = torch.arange(-radius, radius + 1, dtype=flow.dtype, device=flow.device)
    dy, dx = torch.meshgrid(d, d, indexing="ij")
    delta = torch.stack([dx, dy], -1)[None]  # (1, k, k, 2)
    out = []
    for lvl, corr in enumerate(pyramid):
        h, w = corr.shape[-2:]
        c = corr.reshape(B * g * g, 1, h, w)
        # grid coordinate at level l of a level-0 position p: (p + 0.5) / 2^l - 0.5
        pts = (centre + 0.5) / 2**lvl - 0.5 + delta
        norm = torch.stack([2 * pts[..., 0] / max(w - 1, 1) - 1, 2 * pts[..., 1] / max(h - 1, 1) - 1], -1)
        s = F.grid_sample(c, norm, mode="bilinear", padding_mode="zeros", align_corners=True)
        out.append(s.reshape(B, g, g, -1))
    return torch.cat(out, -1).permute(0, 3, 1, 2)
