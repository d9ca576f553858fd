"""The model folder's manifest.json, validated with pydantic, and its checks against graphs."""

from __future__ import annotations

import json
from pathlib import Path

from pydantic import BaseModel, ConfigDict, ValidationError

from ..errors import ModelLoadError

SUPPORTED_FORMAT_VERSION = 1
MIN_OPSET, MAX_OPSET = 17, 21
GRAPH_NAMES = ("encoder", "iteration", "pose_head")


class GraphSpec(BaseModel):
    model_config = ConfigDict(extra="allow")
    file: str
    sha256: str
    inputs: dict[str, list]
    outputs: dict[str, list]


class Manifest(BaseModel):
    model_config = ConfigDict(extra="allow")
    format: str
    format_version: int
    scflow2_version: str
    opset: int
    crop_size: int
    stride: int
    grid: int
    default_iterations: int
    pose_update: str
    shape_constraint: bool = True
    scene_flow: bool = True
    normalisation: dict
    conventions: dict
    model_config_: dict | None = None
    graphs: dict[str, GraphSpec]
    provenance: dict = {}
    calibration: dict = {}  # per-model runtime thresholds, e.g. {"guard_min_confidence": 0.015, "how": ...}

    @property
    def guard_min_confidence(self) -> float:
        """The divergence guard's calibrated confidence threshold (0: none calibrated, no check)."""
        return float(self.calibration.get("guard_min_confidence", 0.0))

    @property
    def multistart_max_confidence(self) -> float:
        """The multi-start rescue runs only below this network confidence (1: none calibrated, no gate)."""
        return float(self.calibration.get("multistart_max_confidence", 1.0))

    @property
    def hidden_dim(self) -> int:
        return int(self.graphs["encoder"].outputs["h0"][1])

    @property
    def ae_dim(self) -> int:
        return int(self.graphs["iteration"].inputs["ae"][1])


def load_manifest(folder: Path) -> Manifest:
    """folder: model directory -> Manifest, or ModelLoadError saying what is wrong."""
    path = Path(folder) / "manifest.json"
    if not Path(folder).is_dir():
        raise ModelLoadError(f"model folder {folder} does not exist; pass a folder written by scflow2_export "
                             "(or scflow2.default_model_dir()).")
    if not path.exists():
        raise ModelLoadError(f"{path} is missing; re-export the model (python -m scflow2_export.export_onnx).")
    try:
        raw = json.loads(path.read_text())
        raw["model_config_"] = raw.pop("model_config", None)
        m = Manifest(**raw)
    except (json.JSONDecodeError, ValidationError, TypeError) as exc:
        raise ModelLoadError(f"{path} is not a valid scflow2 manifest: {exc}") from exc
    if m.format != "scflow2-model" or m.format_version != SUPPORTED_FORMAT_VERSION:
        raise ModelLoadError(f"{path}: format {m.format!r} v{m.format_version} is not supported "
                             f"(this SDK reads scflow2-model v{SUPPORTED_FORMAT_VERSION}); upgrade scflow2 or re-export.")
    if not MIN_OPSET <= m.opset <= MAX_OPSET:
        raise ModelLoadError(f"{path}: opset {m.opset} is outside the supported range {MIN_OPSET}-{MAX_OPSET}; re-export.")
    missing = [g for g in GRAPH_NAMES if g not in m.graphs]
    if missing:
        raise ModelLoadError(f"{path}: the manifest lists no graph for {missing}; re-export the model.")
    from ..geometry.se3 import POSE_UPDATE_F
    from .inputs import DILATE_FRAC

    norm = m.normalisation
    for key, ours in (("input_mask_dilation_frac", DILATE_FRAC), ("pose_update_f", POSE_UPDATE_F)):
        if key in norm and abs(float(norm[key]) - ours) > 1e-9:
            raise ModelLoadError(f"{path}: normalisation {key} = {norm[key]} but this SDK uses {ours}; "
                                 "use the scflow2 version the model was exported with.")
    for key, default, upper, study in (("guard_min_confidence", 0.0, "1)", "confidence_study.py"),
                                       ("multistart_max_confidence", 1.0, "1]", "multistart_study.py")):
        th = m.calibration.get(key, default)
        if not isinstance(th, (int, float)) or not (0.0 <= th < 1.0 or (upper == "1]" and th == 1.0)):
            raise ModelLoadError(f"{path}: calibration.{key} must be a number in [0, {upper}, got {th!r}; "
                                 f"recalibrate (python benchmarks/{study} MODEL N --write T).")
    if m.crop_size % m.stride or m.crop_size // m.stride != m.grid:
        raise ModelLoadError(f"{path}: crop_size {m.crop_size}, stride {m.stride} and grid {m.grid} disagree.")
    return m
