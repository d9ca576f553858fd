"""The three exported graphs and their fixed input/output names (the ONNX contract).

encoder.onnx:   crops -> correlation pyramid, h0, context input
iteration.onnx: one lookup + motion encoder + GRU + heads + dense SE(3) layer
pose_head.onnx: refined field -> (6D rotation, translation update)
Names and shapes live here and in the manifest only; the SDK reads them from the manifest.
"""

from __future__ import annotations

import torch
from torch import nn

from scflow2_training.model import ModelConfig, SCFlow2Lite
from scflow2_training.model.correlation import level_sizes

ENCODER_INPUTS = ["real_rgb", "real_xyz", "ren_rgb", "ren_xyz"]
ENCODER_OUTPUTS = ["corr0", "corr1", "corr2", "h0", "inp"]
ITERATION_INPUTS = ["corr0", "corr1", "corr2", "h", "inp", "ae", "lookup_flow", "induced_flow", "field_R",
                    "field_t", "ren_depth", "real_depth", "grid_mask", "K_grid"]
ITERATION_OUTPUTS = ["h_out", "ae_out", "field", "aux_flow", "dx_global", "confidence"]
POSE_HEAD_INPUTS = ["field"]
POSE_HEAD_OUTPUTS = ["rot6d", "dt"]


class EncoderGraph(nn.Module):
    """Pads the pyramid to three levels so the iteration graph has a fixed signature."""

    def __init__(self, model: SCFlow2Lite):
        super().__init__()
        self.encoder = model.encoder
        self.levels = model.cfg.corr_levels

    def forward(self, real_rgb, real_xyz, ren_rgb, ren_xyz):
        *pyr, h0, inp = self.encoder(real_rgb, real_xyz, ren_rgb, ren_xyz)
        while len(pyr) < 3:
            pyr.append(pyr[-1][:, :1])
        return (*pyr, h0, inp)


class IterationGraph(nn.Module):
    """One iteration with the confidence output (mean GN weight over the valid cells)."""

    def __init__(self, model: SCFlow2Lite):
        super().__init__()
        self.iteration = model.iteration

    def forward(self, *args):
        return self.iteration(*args, with_confidence=True)


def example_inputs(cfg: ModelConfig, batch: int = 2) -> dict[str, tuple[torch.Tensor, ...]]:
    """Random inputs of the right shapes for tracing and parity tests."""
    S, g, N = cfg.crop_size, cfg.grid, cfg.grid**2
    gen = torch.Generator().manual_seed(0)
    r = lambda *s: torch.rand(*s, generator=gen)  # noqa: E731
    enc = (r(batch, 3, S, S), r(batch, 4, S, S) - 0.5, r(batch, 3, S, S), r(batch, 4, S, S) - 0.5)
    K = torch.tensor([[60.0, 0, g / 2 - 0.5], [0, 60.0, g / 2 - 0.5], [0, 0, 1]]).expand(batch, 3, 3).contiguous()
    depth = 0.5 + 0.1 * r(batch, 1, g, g)
    # the pyramid levels as EncoderGraph gives them: (g / 2^l)^2 positions, one where it pads a level
    pyr = [r(batch, side ** 2 if lvl < cfg.corr_levels else 1, N) for lvl, side in enumerate(level_sizes(g, 3))]
    it = (*pyr, torch.tanh(r(batch, cfg.hidden_dim, g, g)),
          r(batch, 3 * cfg.context_dim, g, g), r(batch, cfg.ae_dim, g, g) - 0.5, r(batch, 2, g, g) - 0.5,
          r(batch, 2, g, g) - 0.5, torch.eye(3).expand(batch, 3, 3).contiguous(), 0.01 * r(batch, 3), depth,
          depth + 0.01 * r(batch, 1, g, g), (r(batch, 1, g, g) > 0.3).float(), K)
    head = (r(batch, 19 if cfg.scene_flow else cfg.hidden_dim, g, g),)
    return {"encoder": enc, "iteration": it, "pose_head": head}
