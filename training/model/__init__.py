"""SCFlow2-Lite model: one module per stage of the paper's figure."""

from .config import DepthResidual, ModelConfig, PoseUpdateMode
from .scflow2_lite import Encoder, SCFlow2Lite, compose_pose

__all__ = ["DepthResidual", "ModelConfig", "PoseUpdateMode", "Encoder", "SCFlow2Lite", "compose_pose"]
