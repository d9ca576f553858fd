"""Model configuration: every width, size and switch of SCFlow2-Lite in one frozen dataclass."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from enum import Enum


class PoseUpdateMode(str, Enum):
    """How an iteration's pose update is formed."""

    REGRESSOR = "regressor"  # paper: the pose regressor alone sets the update
    GAUSS_NEWTON = "gauss_newton"  # the dense SE(3) layer's global rigid update only
    GN_PLUS_CORRECTION = "gn_plus_correction"  # GN rigid update as base + regressor correction


class DepthResidual(str, Enum):
    METRIC = "metric"  # consistent: target Z - Z, Jacobian of Z (ours)
    OFFICIAL_INVERSE = "official_inverse"  # official kernel: metric target minus 1/Z (biased)


@dataclass(frozen=True)
class ModelConfig:
    crop_size: int = 128
    stride: int = 8
    rgb_widths: tuple[int, int, int] = (16, 32, 64)
    depth_widths: tuple[int, int, int] = (16, 32, 32)
    feat_dim: int = 96
    hidden_dim: int = 64
    context_dim: int = 64  # per GRU gate: context input is 3 x context_dim
    corr_levels: int = 3
    corr_radius: int = 3
    ae_dim: int = 8
    gn_damping: float = 2.5  # official 10 at 32x32 cells; scaled by N / 1024
    gn_lm: float = 1e-4
    # the shipped default: Gauss-Newton alone learned fastest at equal compute (benchmarks/pose_update_modes*)
    # and its full run beat the gn_plus_correction default (training/checkpoints/default/TRAINING.json)
    pose_update: PoseUpdateMode = PoseUpdateMode.GAUSS_NEWTON
    shape_constraint: bool = True  # lookup at the pose-induced flow (False: at the previous aux flow)
    scene_flow: bool = True  # pose head on the SE(3) field (False: on the GRU hidden state)
    depth_residual: DepthResidual = DepthResidual.METRIC
    train_iters: int = 4
    test_iters: int = 4

    @property
    def grid(self) -> int:
        return self.crop_size // self.stride

    @property
    def corr_channels(self) -> int:
        return self.corr_levels * (2 * self.corr_radius + 1) ** 2

    def to_dict(self) -> dict:
        d = asdict(self)
        d["pose_update"] = self.pose_update.value
        d["depth_residual"] = self.depth_residual.value
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        d = dict(d)
        d["pose_update"] = PoseUpdateMode(d["pose_update"])
        d["depth_residual"] = DepthResidual(d["depth_residual"])
        for k in ("rgb_widths", "depth_widths"):
            d[k] = tuple(d[k])
        return cls(**d)
