"""All-pairs correlation pyramid and its lookup (RAFT style; the lookup exports as gathers, no GridSample).

Level l holds corr_l[b, q, i] = <f_real_l[b, :, q], f_ren[b, :, i]> / sqrt(C): real position q of
the 2^l x average-pooled real features (row-major, g/2^l per side) against rendered cell i, the
cells last (B, (g/2^l)^2, g*g). Pooling commutes with the dot product, so this is the all-pairs
volume average-pooled 2x per level. Lookup: around each rendered cell's position + lookup flow
(grid cells), a (2r+1)^2 window per level, bilinear, zero padding, align_corners=True (pixel
centres at integer grid coordinates, matching the runtime convention).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def build_pyramid(f_ren: torch.Tensor, f_real: torch.Tensor, levels: int) -> list[torch.Tensor]:
    """f_ren, f_real: (B, C, g, g) -> [ (B, (g/2^l)^2, g*g) for l < levels ]."""
    B, C, h, w = f_ren.shape
    ren = f_ren.reshape(B, C, h * w) / C**0.5
    out, real = [], f_real
    for lvl in range(levels):
        if lvl:
            real = F.avg_pool2d(real, 2, 2)
        out.append(real.reshape(B, C, -1).transpose(1, 2) @ ren)
    return out


def level_sizes(g: int, levels: int) -> list[int]:
    """Side of each pyramid level for a g x g grid (avg_pool2d's floor)."""
    return [g >> lvl for lvl in range(levels)]


def lookup(pyramid: list[torch.Tensor], flow: torch.Tensor, radius: int) -> torch.Tensor:
    """pyramid: levels (B, (g/2^l)^2, g*g); flow: (B, 2, g, g) grid cells -> (B, L*(2r+1)^2, g, g).

    The window's taps share one fractional offset, so the bilinear lookup is one gather of the
    (2r+2)^2 integer neighbourhood per cell and level (indices clamped into the map, taps outside
    it weighted 0 = zero padding) and a separable blend; equal to grid_sample (bilinear, zeros,
    align_corners=True) up to float rounding. Every tensor keeps the cells last, so each ONNX op
    runs over contiguous rows of g*g (benchmarks/DECISIONS.md)."""
    B, _, g, _ = flow.shape
    n = g * g
    k = 2 * radius + 1
    dev, dt = flow.device, flow.dtype
    ys, xs = torch.meshgrid(torch.arange(g, dtype=dt, device=dev), torch.arange(g, dtype=dt, device=dev), indexing="ij")
    centre = (torch.stack([xs, ys], 0)[None] + flow).reshape(B, 2, 1, n)  # (x, y) per cell
    taps = torch.arange(-radius, radius + 2, device=dev).reshape(1, 1, k + 1, 1)  # k + 1 integer taps around floor
    out = []
    for lvl, (corr, side) in enumerate(zip(pyramid, level_sizes(g, len(pyramid)))):
        # grid coordinate at level l of a level-0 position p: (p + 0.5) / 2^l - 0.5
        pts = (centre + 0.5) / 2**lvl - 0.5
        p0 = torch.floor(pts)
        frac = pts - p0  # (B, 2, 1, n)
        # clamp the floor so the index arithmetic stays small; a clamped window lies wholly outside
        p0 = p0.clamp(-radius - 2, side + radius).to(torch.int64)
        pos = p0 + taps  # (B, 2, k+1, n) integer coordinates of the taps
        inside = ((pos >= 0) & (pos < side)).to(dt)
        pos = pos.clamp(0, side - 1)
        idx = pos[:, 1, :, None] * side + pos[:, 0, None]  # (B, k+1, k+1, n) row-major
        win = torch.gather(corr, 1, idx.reshape(B, (k + 1) ** 2, n)).reshape(B, k + 1, k + 1, n)
        fx, fy = frac[:, 0], frac[:, 1]  # (B, 1, n)
        ix, iy = inside[:, 0], inside[:, 1]  # (B, k+1, n)
        rows = win[:, :k] * ((1 - fy) * iy[:, :k])[:, :, None] + win[:, 1:] * (fy * iy[:, 1:])[:, :, None]
        cols = rows[:, :, :k] * ((1 - fx) * ix[:, :k])[:, None] + rows[:, :, 1:] * (fx * ix[:, 1:])[:, None]
        out.append(cols.reshape(B, k * k, n))
    return torch.cat(out, 1).reshape(B, -1, g, g)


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
    for lvl, (corr, side) in enumerate(zip(pyramid, level_sizes(g, len(pyramid)))):
        c = corr.transpose(1, 2).reshape(B * g * g, 1, side, side)
        # grid coordinate at level l of a level-0 position p: (p + 0.5) / 2^l - 0.5
        pts = (centre + 0.5) / 2**lvl - 0.5 + delta
        norm = 2 * pts / max(side - 1, 1) - 1
        s = F.grid_sample(c, norm, mode="bilinear", padding_mode="zeros", align_corners=True)
        out.append(s.reshape(B, g, g, -1))
    return torch.cat(out, -1).permute(0, 3, 1, 2)
