"""Training loss: sum_k gamma^(N-k) (w_pose L_pose + w_flow L_flow).

L_pose: disentangled point-matching L1 over model points / diameter (rotation, xy, z
separately, GDR-Net style); L_flow: L1 of the aux (u, v) flow against the GT flow on valid
grid cells, in crop pixels (grid cells x stride).
"""

from __future__ import annotations

import torch

from ..model.geometry import transform

GAMMA = 0.8
W_POSE = 10.0
W_FLOW = 0.1


def disentangled_point_loss(P: torch.Tensor, P_gt: torch.Tensor, pts: torch.Tensor, diameter: torch.Tensor) -> torch.Tensor:
    """P, P_gt: (B, 4, 4); pts: (B, N, 3); diameter: (B,) -> (B,) loss."""
    gt = transform(P_gt, pts)
    R, t, Rg, tg = P[:, :3, :3], P[:, :3, 3], P_gt[:, :3, :3], P_gt[:, :3, 3]
    rot = pts @ R.transpose(1, 2) + tg[:, None]
    t_z = torch.cat([tg[:, :2], t[:, 2:]], -1)
    t_xy = torch.cat([t[:, :2], tg[:, 2:]], -1)
    z = pts @ Rg.transpose(1, 2) + t_z[:, None]
    xy = pts @ Rg.transpose(1, 2) + t_xy[:, None]
    err = sum((a - gt).abs().sum(-1).mean(-1) for a in (rot, z, xy))
    return err / diameter


def sequence_loss(out: dict, batch: dict, stride: int, gamma: float = GAMMA) -> tuple[torch.Tensor, dict]:
    """-> total loss and a dict of floats for logging (last-iteration terms)."""
    n = len(out["poses"])
    total = 0.0
    valid = batch["gt_flow_valid"][:, None]
    for k, (P, flow) in enumerate(zip(out["poses"], out["aux_flows"])):
        w = gamma ** (n - 1 - k)
        lp = disentangled_point_loss(P, batch["T_gt"], batch["model_points"], batch["diameter"]).mean()
        lf = ((flow - batch["gt_flow"]).abs() * valid).sum() * stride / valid.sum().clamp_min(1)
        total = total + w * (W_POSE * lp + W_FLOW * lf)
    return total, {"pose": float(lp.detach()), "flow": float(lf.detach())}
