"""SCFlow2-Lite: encoder, correlation pyramid, and the refinement loop in torch (training).

The loop mirrors the SDK's numpy loop step for step (ARCHITECTURE section 2):
    F_{k-1} = induced_flow(X_obj, P0 -> P_{k-1})          (0 at k = 1)
    h, ae, field, aux, dx_g = iteration(pyramid, h, ..., F_{k-1}, T_{k-1})
    base = exp(dx_g) T_{k-1} P0      (GN modes)   or   P_{k-1}   (regressor mode)
    P_k = update(base, rot6d(r6), dt)  with (r6, dt) = pose_head(field)   (regressor modes)
    T_k = P_k P0^-1 (field reset); pose, flow and field detached between iterations.
Only the GRU hidden state and the embeddings carry gradients across iterations.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .config import ModelConfig, PoseUpdateMode
from .correlation import build_pyramid
from .encoder import FeatureEncoder
from .geometry import apply_pose_update, make_pose, pose_induced_flow, relative_field, rot6d_to_matrix, se3_exp
from .iteration import Iteration
from .pose_head import PoseHead


@dataclass
class Encoded:
    pyramid: list[torch.Tensor]
    h: torch.Tensor
    inp: torch.Tensor


class Encoder(nn.Module):
    """Exported as encoder.onnx: crops -> correlation pyramid, h0, context input."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.features = FeatureEncoder(cfg)

    def forward(self, real_rgb, real_xyz, ren_rgb, ren_xyz):
        f_real, f_ren, h0, inp = self.features(real_rgb, real_xyz, ren_rgb, ren_xyz)
        return (*build_pyramid(f_ren, f_real, self.cfg.corr_levels), h0, inp)


def compose_pose(mode: PoseUpdateMode, P_prev, P0, field_R, field_t, dx_global, r6, dt):
    """The pose update of one iteration (torch twin of the SDK's numpy version)."""
    if mode is PoseUpdateMode.REGRESSOR:
        base = P_prev
    else:
        dR, dtt = se3_exp(dx_global)
        R = dR @ field_R
        t = (dR @ field_t[..., None])[..., 0] + dtt
        base = make_pose(R @ P0[:, :3, :3], (R @ P0[:, :3, 3:4])[..., 0] + t)
    if mode is PoseUpdateMode.GAUSS_NEWTON:
        return base
    return apply_pose_update(base, rot6d_to_matrix(r6), dt)


class SCFlow2Lite(nn.Module):
    def __init__(self, cfg: ModelConfig = ModelConfig()):
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg)
        self.iteration = Iteration(cfg)
        self.pose_head = PoseHead(cfg)

    def forward(self, batch: dict[str, torch.Tensor], iters: int | None = None) -> dict[str, list[torch.Tensor]]:
        """batch: the dataset's keys (float32) -> {'poses': [P_k (B, 4, 4)], 'aux_flows': [(B, 2, g, g)]}."""
        cfg = self.cfg
        iters = iters or cfg.train_iters
        *pyramid, h, inp = self.encoder(batch["real_rgb"], batch["real_xyz"], batch["ren_rgb"], batch["ren_xyz"])
        while len(pyramid) < 3:
            pyramid.append(pyramid[-1][..., :1, :1])
        B, _, g, _ = h.shape
        P0 = batch["T0"]
        P = P0
        mask = batch["grid_mask"][:, None]
        ae = torch.zeros(B, cfg.ae_dim, g, g, dtype=h.dtype, device=h.device)
        lookup_flow = torch.zeros(B, 2, g, g, dtype=h.dtype, device=h.device)
        poses, aux_flows = [], []
        for _ in range(iters):
            P = P.detach()
            induced = pose_induced_flow(batch["grid_xyz_obj"], batch["grid_mask"], batch["K_grid"], P0, P).detach()
            if cfg.shape_constraint:
                lookup_flow = induced
            field_R, field_t = relative_field(P0, P)
            h, ae, field, aux, dx_g = self.iteration(
                *pyramid, h, inp, ae, lookup_flow, induced, field_R, field_t,
                batch["grid_ren_depth"][:, None], batch["grid_real_depth"][:, None], mask, batch["K_grid"])
            if not cfg.shape_constraint:
                lookup_flow = aux.detach()
            r6, dt = self.pose_head(field if cfg.scene_flow else h)
            P = compose_pose(cfg.pose_update, P, P0, field_R, field_t, dx_g, r6, dt)
            poses.append(P)
            aux_flows.append(aux)
        return {"poses": poses, "aux_flows": aux_flows}
