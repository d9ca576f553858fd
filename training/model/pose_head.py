"""Pose regressor (implicit voting): refined SE(3) field -> 6D rotation + translation update.

Input per cell (19 channels): R'_i (9), 10 t'_i (3), the GN increment dx_i (6), rendered-valid
(1); or, with scene_flow off, the GRU hidden state. Three stride-2 convs with GroupNorm, two
FC layers; initialised to the identity update (6D bias [1,0,0,0,1,0], zero translation).
"""

from __future__ import annotations

import torch
from torch import nn

from .config import ModelConfig

FIELD_CHANNELS = 19


class PoseHead(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        cin = FIELD_CHANNELS if cfg.scene_flow else cfg.hidden_dim
        g = cfg.grid // 8
        self.convs = nn.Sequential(
            nn.Conv2d(cin, 32, 3, 2, 1), nn.GroupNorm(8, 32), nn.ReLU(inplace=True),
            nn.Conv2d(32, 64, 3, 2, 1), nn.GroupNorm(8, 64), nn.ReLU(inplace=True),
            nn.Conv2d(64, 128, 3, 2, 1), nn.GroupNorm(8, 128), nn.ReLU(inplace=True),
        )
        self.fc = nn.Sequential(nn.Flatten(), nn.Linear(128 * g * g, 256), nn.ReLU(inplace=True),
                                nn.Linear(256, 128), nn.ReLU(inplace=True))
        self.rot = nn.Linear(128, 6)
        self.trans = nn.Linear(128, 3)
        for lin, bias in ((self.rot, [1.0, 0, 0, 0, 1, 0]), (self.trans, [0.0, 0, 0])):
            nn.init.zeros_(lin.weight)
            with torch.no_grad():
                lin.bias.copy_(torch.tensor(bias))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x: (B, cin, g, g) -> rot6d (B, 6), dt (B, 3)."""
        f = self.fc(self.convs(x))
        return self.rot(f), self.trans(f)
