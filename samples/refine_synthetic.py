"""Refine one synthetic frame: render a mesh at a known pose, perturb it, refine it.

    python samples/refine_synthetic.py --out out/sample_synthetic
"""

import argparse
import json
from pathlib import Path

import numpy as np
import trimesh

import scflow2
from scflow2.geometry import make_pose, perturb_pose, so3_exp
from scflow2.render import PreparedMesh, render


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--model", default=None)
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    box = trimesh.creation.box(extents=(0.12, 0.08, 0.05))
    colours = (np.abs(np.sin(box.vertices * 40)) * 255).astype(np.uint8)
    mesh = PreparedMesh(trimesh.Trimesh(box.vertices, box.faces, vertex_colors=colours, process=False))
    K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    T_gt = make_pose(so3_exp([0.5, -0.4, 0.3]), [0.02, -0.01, 0.7])
    frame = render(mesh, K, T_gt, (480, 640))
    rgb, depth = (frame.rgb * 255).astype(np.uint8), frame.depth

    T_init = perturb_pose(T_gt, angle_deg=8.0, shift_m=0.008, rng=np.random.default_rng(0))
    refiner = scflow2.PoseRefiner.from_onnx(args.model or scflow2.default_model_dir())
    result = refiner.refine(rgb, depth, K, mesh, T_init)

    err = lambda T: float(np.linalg.norm(T[:3, 3] - T_gt[:3, 3]) * 1000)  # noqa: E731
    summary = {"status": result.status.value, "translation_error_mm": {"before": err(T_init), "after": err(result.pose)},
               "timings_ms": result.timings_ms}
    (out / "result.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary["translation_error_mm"]))


if __name__ == "__main__":
    main()
