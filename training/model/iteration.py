"""One refinement iteration as exported: correlation lookup, motion features, GRU, heads and
the dense SE(3) layer. Stateless: state goes in and out as tensors; the caller (torch training
loop or the numpy SDK loop) owns the iteration count, the pose update and the field reset.

Inputs (B = objects): corr pyramid levels; h (B, hidden, g, g); inp (B, 3*ctx, g, g);
ae (B, E, g, g); lookup_flow (B, 2, g, g) grid cells (pose-induced flow, or the previous aux
flow with the shape constraint off); induced_flow (B, 2, g, g); field_R (B, 3, 3) and
field_t (B, 3) metres (constant field P_{k-1} P0^-1); ren_depth, real_depth, grid_mask
(B, 1, g, g); K_grid (B, 3, 3).
Outputs: h, ae, field (B, 19, g, g) for the pose head, aux_flow (B, 2, g, g) grid cells,
dx_global (B, 6) the global rigid GN increment (twist [v, w]); with_confidence=True (the
exported graph) adds confidence (B,): the mean Gauss-Newton weight over the valid cells and
the three residual channels, in (0, 1) (the network's own trust in its correspondences).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .config import DepthResidual, ModelConfig
from .correlation import lookup
from .se3_layer import gauss_newton_field, gauss_newton_step, refined_field
from .update import UpdateBlock

MOTION_CLAMP = 50.0


def grid_points(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """depth: (B, 1, g, g) metres; K: (B, 3, 3) grid intrinsics -> (B, g*g, 3) camera points."""
    B, _, h, w = depth.shape
    ys, xs = torch.meshgrid(torch.arange(h, dtype=depth.dtype, device=depth.device), torch.arange(w, dtype=depth.dtype, device=depth.device), indexing="ij")
    x = (xs[None] - K[:, 0, 2, None, None]) / K[:, 0, 0, None, None]
    y = (ys[None] - K[:, 1, 2, None, None]) / K[:, 1, 1, None, None]
    d = depth[:, 0]
    return torch.stack([x * d, y * d, d], -1).reshape(B, h * w, 3)


def sample_grid(img: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """img: (B, 1, g, g); coords: (B, g, g, 2) (x, y) grid cells -> (B, 1, g, g) bilinear."""
    h, w = img.shape[-2:]
    norm = torch.stack([2 * coords[..., 0] / (w - 1) - 1, 2 * coords[..., 1] / (h - 1) - 1], -1)
    return F.grid_sample(img, norm, mode="bilinear", padding_mode="zeros", align_corners=True)


class Iteration(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.update = UpdateBlock(cfg)

    def motion_features(self, X1, induced_flow, field_R, field_t, real_depth, valid):
        """[flow, 10 twist, 10 dz], clamped; twist to first order: (t, vee(R - R^T) / 2)."""
        B, _, g, _ = induced_flow.shape
        ys, xs = torch.meshgrid(torch.arange(g, dtype=X1.dtype, device=X1.device), torch.arange(g, dtype=X1.dtype, device=X1.device), indexing="ij")
        coords1 = torch.stack([xs, ys], -1)[None] + induced_flow.permute(0, 2, 3, 1)
        obs = sample_grid(real_depth, coords1)
        Z1 = X1[..., 2].reshape(B, 1, g, g)
        dz = torch.where(obs > 0, obs - Z1, torch.zeros_like(obs)) * valid
        R = field_R
        w = torch.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], -1) / 2
        twist = torch.cat([field_t, w], -1)[:, :, None, None].expand(-1, -1, g, g) * valid
        m = torch.cat([induced_flow, 10 * twist, 10 * dz], 1)
        return m.clamp(-MOTION_CLAMP, MOTION_CLAMP)

    def forward(self, corr0, corr1, corr2, h, inp, ae, lookup_flow, induced_flow, field_R, field_t,
                ren_depth, real_depth, grid_mask, K_grid, with_confidence: bool = False):
        cfg = self.cfg
        pyramid = [corr0, corr1, corr2][: cfg.corr_levels]
        B, _, g, _ = h.shape
        X0 = grid_points(ren_depth, K_grid)
        X1 = X0 @ field_R.transpose(1, 2) + field_t[:, None]
        corr = lookup(pyramid, lookup_flow, cfg.corr_radius)
        motion = self.motion_features(X1, induced_flow, field_R, field_t, real_depth, grid_mask)
        h, delta, weight, ae = self.update(h, inp, corr, motion, ae)
        if cfg.depth_residual is DepthResidual.METRIC:  # cells-last form: few, wide ONNX ops
            cols = lambda x: x.reshape(B, x.shape[1], g * g)  # noqa: E731
            field, dx_global = gauss_newton_field(X1, cols(delta), cols(weight), cols(ae), cols(grid_mask), K_grid,
                                                  field_R, field_t, cfg.gn_damping, cfg.gn_lm)
            field = field.reshape(B, -1, g, g)
        else:
            flat = lambda x: x.permute(0, 2, 3, 1).reshape(B, g * g, -1)  # noqa: E731
            valid = grid_mask.reshape(B, g * g)
            dx, dx_global = gauss_newton_step(X1, flat(delta), flat(weight), flat(ae), valid, K_grid,
                                              cfg.depth_residual, cfg.gn_damping, cfg.gn_lm)
            R_i, t_i = refined_field(dx, field_R, field_t)
            field = torch.cat([R_i.reshape(B, g * g, 9), 10 * t_i, dx, valid[..., None]], -1)
            field = field.reshape(B, g, g, -1).permute(0, 3, 1, 2)
        aux_flow = (induced_flow + delta[:, :2]) * grid_mask
        if with_confidence:
            n_valid = grid_mask.sum((1, 2, 3)).clamp_min(1.0)
            confidence = (weight.mean(1, keepdim=True) * grid_mask).sum((1, 2, 3)) / n_valid
            return h, ae, field, aux_flow, dx_global, confidence
        return h, ae, field, aux_flow, dx_global
