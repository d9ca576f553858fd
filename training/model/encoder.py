"""Encoders: RGB CNN, XYZ-map CNN, DenseFusion-lite fusion, context from the rendered crop.

Both real and rendered crops go through the same feature encoder (shared weights); the
context (GRU initial hidden state h0 and the context input) comes from the rendered crop only,
with its RGB features detached, as in the official release.
"""

from __future__ import annotations

import torch
from torch import nn

from .config import ModelConfig


def conv(cin: int, cout: int, k: int = 3, s: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, s, k // 2), nn.InstanceNorm2d(cout), nn.ReLU(inplace=True))


class ResBlock(nn.Module):
    def __init__(self, c: int):
        super().__init__()
        self.a = conv(c, c)
        self.b = nn.Sequential(nn.Conv2d(c, c, 3, 1, 1), nn.InstanceNorm2d(c))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(x + self.b(self.a(x)))


class RGBEncoder(nn.Module):
    """(B, 3, S, S) in [0, 1] -> (B, feat_dim, S/8, S/8)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        w1, w2, w3 = cfg.rgb_widths
        self.net = nn.Sequential(conv(3, w1, 5, 2), conv(w1, w2, 3, 2), ResBlock(w2), conv(w2, w3, 3, 2), ResBlock(w3),
                                 nn.Conv2d(w3, cfg.feat_dim, 1))

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        return self.net(rgb - 0.5)


class XYZEncoder(nn.Module):
    """(B, 4, S, S) [(XYZ - t0) / r, valid] -> (B, depth_widths[-1], S/8, S/8)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        w1, w2, w3 = cfg.depth_widths
        self.net = nn.Sequential(conv(4, w1, 3, 2), conv(w1, w2, 3, 2), conv(w2, w3, 3, 2), nn.Conv2d(w3, w3, 3, 1, 1))

    def forward(self, xyz: torch.Tensor) -> torch.Tensor:
        return self.net(xyz)


class DenseFusion(nn.Module):
    """Per-cell [rgb, geometry] features plus a global mean-pooled feature broadcast back."""

    def __init__(self, c_rgb: int, c_geo: int, c_out: int):
        super().__init__()
        self.e1 = nn.Conv2d(c_rgb, 64, 1)
        self.p_geo = nn.Conv2d(c_geo, 64, 1)
        self.p_rgb = nn.Conv2d(64, 64, 1)
        self.glob = nn.Sequential(nn.Conv2d(128, 128, 1), nn.ReLU(inplace=True), nn.Conv2d(128, 192, 1), nn.ReLU(inplace=True))
        self.out = nn.Sequential(nn.Conv2d(64 + c_geo + 128 + 192, 128, 1), nn.ReLU(inplace=True), nn.Conv2d(128, c_out, 1))

    def forward(self, f_rgb: torch.Tensor, f_geo: torch.Tensor) -> torch.Tensor:
        e1 = torch.relu(self.e1(f_rgb))
        pf1 = torch.cat([f_geo, e1], 1)
        pf2 = torch.cat([torch.relu(self.p_geo(f_geo)), torch.relu(self.p_rgb(e1))], 1)
        g = self.glob(pf2).mean(dim=(2, 3), keepdim=True).expand(-1, -1, pf2.shape[2], pf2.shape[3])
        return self.out(torch.cat([pf1, pf2, g], 1))


class FeatureEncoder(nn.Module):
    """Matching features (ReLU, shared by real and render) and context (h0, inp) of the render."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.rgb = RGBEncoder(cfg)
        self.xyz = XYZEncoder(cfg)
        self.ctx_xyz = XYZEncoder(cfg)
        g = cfg.depth_widths[-1]
        self.fuse = DenseFusion(cfg.feat_dim, g, cfg.feat_dim)
        self.ctx_fuse = DenseFusion(cfg.feat_dim, g, cfg.hidden_dim + 3 * cfg.context_dim)

    def features(self, rgb: torch.Tensor, xyz: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f_rgb = self.rgb(rgb)
        return torch.relu(self.fuse(f_rgb, self.xyz(xyz))), f_rgb

    def forward(self, real_rgb, real_xyz, ren_rgb, ren_xyz):
        """-> f_real, f_ren: (B, C, g, g); h0: (B, hidden, g, g); inp: (B, 3*context, g, g)."""
        B = real_rgb.shape[0]
        feats, f_rgb = self.features(torch.cat([real_rgb, ren_rgb]), torch.cat([real_xyz, ren_xyz]))
        f_real, f_ren = feats[:B], feats[B:]
        ctx = self.ctx_fuse(f_rgb[B:].detach(), self.ctx_xyz(ren_xyz))
        h0 = torch.tanh(ctx[:, : self.cfg.hidden_dim])
        inp = torch.relu(ctx[:, self.cfg.hidden_dim :])
        return f_real, f_ren, h0, inp
