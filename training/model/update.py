"""Update block: correlation / motion / embedding encoders, ConvGRU, heads.

h_k = GRU(h_{k-1}; context, corr_enc(L_C(F_{k-1})), motion_enc([flow, 10 twist, 10 dz]),
ae_enc(ae_{k-1})); heads on h_k: scene-flow revision (du, dv, dz), confidence weights
(sigmoid, per u/v/z), rigid-motion embeddings ae (8-d).
"""

from __future__ import annotations

import torch
from torch import nn

from .config import ModelConfig


class ConvGRU(nn.Module):
    """Gates from conv3x3(h) + conv3x3 dilation 3 (h) + the summed input projections."""

    def __init__(self, hidden: int):
        super().__init__()
        self.hz = nn.Conv2d(hidden, hidden, 3, 1, 1)
        self.hz3 = nn.Conv2d(hidden, hidden, 3, 1, 3, dilation=3)
        self.hr = nn.Conv2d(hidden, hidden, 3, 1, 1)
        self.hr3 = nn.Conv2d(hidden, hidden, 3, 1, 3, dilation=3)
        self.hq = nn.Conv2d(hidden, hidden, 3, 1, 1)
        self.hq3 = nn.Conv2d(hidden, hidden, 3, 1, 3, dilation=3)

    def forward(self, h: torch.Tensor, xz: torch.Tensor, xr: torch.Tensor, xq: torch.Tensor) -> torch.Tensor:
        z = torch.sigmoid(self.hz(h) + self.hz3(h) + xz)
        r = torch.sigmoid(self.hr(h) + self.hr3(h) + xr)
        q = torch.tanh(self.hq(r * h) + self.hq3(r * h) + xq)
        return (1 - z) * h + z * q


class UpdateBlock(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        c3 = 3 * cfg.context_dim
        self.corr_enc = nn.Sequential(nn.Conv2d(cfg.corr_channels, 96, 3, 1, 1), nn.ReLU(inplace=True), nn.Conv2d(96, c3, 1))
        self.motion_enc = nn.Sequential(nn.Conv2d(9, 48, 5, 1, 2), nn.ReLU(inplace=True), nn.Conv2d(48, c3, 1))
        self.ae_enc = nn.Conv2d(cfg.ae_dim, c3, 3, 1, 1)
        self.gru = ConvGRU(cfg.hidden_dim)
        self.head = nn.Sequential(nn.Conv2d(cfg.hidden_dim, 96, 3, 1, 1), nn.ReLU(inplace=True), nn.Conv2d(96, cfg.ae_dim + 6, 1))
        self.ae_dim = cfg.ae_dim
        nn.init.zeros_(self.head[-1].weight)
        nn.init.zeros_(self.head[-1].bias)

    def forward(self, h, inp, corr, motion, ae):
        """-> h (B, hidden, g, g), delta (B, 3, g, g), weight (B, 3, g, g) in (0, 1), ae (B, ae, g, g)."""
        x = inp + self.corr_enc(corr) + self.motion_enc(motion) + self.ae_enc(ae)
        xz, xr, xq = torch.chunk(x, 3, dim=1)
        h = self.gru(h, xz, xr, xq)
        out = self.head(h)
        ae = out[:, : self.ae_dim]
        delta = out[:, self.ae_dim : self.ae_dim + 3]
        weight = torch.sigmoid(out[:, self.ae_dim + 3 :])
        return h, delta, weight, ae
