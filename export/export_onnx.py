"""Export a checkpoint into a model folder: encoder.onnx, iteration.onnx, pose_head.onnx and
manifest.json (versions, opset, names, shapes, crop size, stride, normalisation, default
iterations, conventions, training provenance).

    python -m scflow2_export.export_onnx --checkpoint runs/default/best.pt --out DIR
"""

from __future__ import annotations

import argparse
import hashlib
import json
import platform
from pathlib import Path

import onnx
import torch

import scflow2
from scflow2.refine.inputs import DILATE_FRAC
from scflow2_training.model import ModelConfig, SCFlow2Lite

from .graphs import (
    ENCODER_INPUTS, ENCODER_OUTPUTS, ITERATION_INPUTS, ITERATION_OUTPUTS, POSE_HEAD_INPUTS,
    POSE_HEAD_OUTPUTS, EncoderGraph, IterationGraph, example_inputs,
)

OPSET = 17


def _export(module: torch.nn.Module, args: tuple, path: Path, inputs: list[str], outputs: list[str]) -> None:
    dynamic = {n: {0: "batch"} for n in inputs + outputs}
    torch.onnx.export(module, args, str(path), input_names=inputs, output_names=outputs, opset_version=OPSET,
                      dynamic_axes=dynamic, dynamo=False, do_constant_folding=True)
    onnx.checker.check_model(onnx.load(str(path)))


def _shapes(path: Path) -> dict[str, list]:
    m = onnx.load(str(path))
    dims = lambda v: [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]  # noqa: E731
    return {"inputs": {v.name: dims(v) for v in m.graph.input}, "outputs": {v.name: dims(v) for v in m.graph.output}}


def _kept_calibration(out: Path, provenance: dict) -> dict | None:
    """The calibration of a manifest already in `out` when it was exported from the same checkpoint
    (the same provenance: path, step and validation record, whose time tells a retrain apart); the
    thresholds belong to the weights, so a re-export of new graph code keeps them."""
    path = out / "manifest.json"
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError):
        return None  # no manifest, or one that cannot be read: nothing to keep
    if not (isinstance(old, dict) and old.get("calibration") and provenance.get("checkpoint")):
        return None
    same = (old.get("provenance") or {}) == json.loads(json.dumps(provenance))
    print(f"{'kept' if same else 'dropped'} the calibration of {path}"
          + ("" if same else " (exported from another checkpoint)"))
    return old["calibration"] if same else None


def export_model(model: SCFlow2Lite, out: Path, provenance: dict | None = None) -> Path:
    """Write the three graphs and the manifest for `model` into `out`. Returns the manifest path.
    A calibration in `out` from the same checkpoint (the same provenance) is kept."""
    model = model.eval().float()
    calibration = _kept_calibration(out, provenance or {})
    cfg = model.cfg
    out.mkdir(parents=True, exist_ok=True)
    ex = example_inputs(cfg)
    with torch.no_grad():
        _export(EncoderGraph(model), ex["encoder"], out / "encoder.onnx", ENCODER_INPUTS, ENCODER_OUTPUTS)
        _export(IterationGraph(model), ex["iteration"], out / "iteration.onnx", ITERATION_INPUTS, ITERATION_OUTPUTS)
        _export(model.pose_head, ex["pose_head"], out / "pose_head.onnx", POSE_HEAD_INPUTS, POSE_HEAD_OUTPUTS)
    graphs = {}
    for name in ("encoder", "iteration", "pose_head"):
        p = out / f"{name}.onnx"
        graphs[name] = {"file": p.name, "sha256": hashlib.sha256(p.read_bytes()).hexdigest(), **_shapes(p)}
    manifest = {
        "format": "scflow2-model",
        "format_version": 1,
        "scflow2_version": scflow2.__version__,
        "torch_version": torch.__version__,
        "onnx_version": onnx.__version__,
        "opset": OPSET,
        "python": platform.python_version(),
        "crop_size": cfg.crop_size,
        "stride": cfg.stride,
        "grid": cfg.grid,
        "default_iterations": cfg.test_iters,
        "trained_iterations": cfg.train_iters,
        "pose_update": cfg.pose_update.value,
        "shape_constraint": cfg.shape_constraint,
        "scene_flow": cfg.scene_flow,
        "normalisation": {
            "rgb": "RGB uint8 / 255 (graph subtracts 0.5)",
            "xyz": "(camera XYZ - t0) / (diameter / 2), 4th channel = depth valid",
            "input_mask_dilation_frac": DILATE_FRAC,
            "pose_update_f": scflow2.geometry.POSE_UPDATE_F,
        },
        "conventions": {
            "units": "metres",
            "pose": "T_cam_obj (4, 4), x_cam = R x_obj + t",
            "camera": "OpenCV pinhole, pixel centres at integer coordinates",
            "twist": "[v, w]",
            "grid_intrinsics": "scale_intrinsics(K_crop, stride): u_grid = (u + 0.5) / stride - 0.5",
            "flow_units": "grid cells",
        },
        "model_config": cfg.to_dict(),
        "graphs": graphs,
        "provenance": provenance or {},
    }
    if calibration:
        manifest["calibration"] = calibration
    path = out / "manifest.json"
    path.write_text(json.dumps(manifest, indent=1) + "\n")
    return path


def load_checkpoint(path: Path) -> tuple[SCFlow2Lite, dict]:
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    model = SCFlow2Lite(ModelConfig.from_dict(ckpt["config"]))
    model.load_state_dict(ckpt["model"])
    vals = [h for h in ckpt.get("history", []) if h.get("kind") == "val"]
    prov = {"checkpoint": str(path), "step": ckpt.get("step"), "validation": vals[-1] if vals else None,
            "best_val_median_add_mm": ckpt.get("best")}
    return model, prov


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path, help="torch checkpoint (omit with --random for untrained weights)")
    p.add_argument("--random", action="store_true", help="export randomly initialised weights")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    if args.random:
        torch.manual_seed(0)
        model, prov = SCFlow2Lite(ModelConfig()), {"checkpoint": None, "note": "random weights"}
    else:
        model, prov = load_checkpoint(args.checkpoint)
    print(export_model(model, args.out, prov))


if __name__ == "__main__":
    main()
