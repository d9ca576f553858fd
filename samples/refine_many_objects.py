"""Several objects of one frame refined in one batched call.

    python samples/refine_many_objects.py --out out/sample_many
"""

import argparse
import json
from pathlib import Path

import numpy as np
import trimesh

import scflow2
from scflow2.geometry import make_pose, perturb_pose, so3_exp
from scflow2.render import PreparedMesh, render_scene


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--model", default=None)
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    shapes = [trimesh.creation.box(extents=(0.1, 0.06, 0.04)), trimesh.creation.cylinder(radius=0.03, height=0.12),
              trimesh.creation.capsule(radius=0.025, height=0.08), trimesh.creation.icosphere(radius=0.04)]
    meshes = [PreparedMesh(trimesh.Trimesh(s.vertices, s.faces, vertex_colors=(np.abs(np.cos(s.vertices * 50)) * 255)
                                           .astype(np.uint8), process=False)) for s in shapes]
    K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    gts = [make_pose(so3_exp([0.3 * i, 0.5, -0.2 * i]), [-0.15 + 0.1 * i, 0.02 * (-1) ** i, 0.75]) for i in range(4)]
    frame = render_scene(list(zip(meshes, gts)), K, (480, 640))
    rgb, depth = (frame.rgb * 255).astype(np.uint8), frame.depth

    rng = np.random.default_rng(1)
    inits = [perturb_pose(T, 6.0, 0.006, rng) for T in gts]
    refiner = scflow2.PoseRefiner.from_onnx(args.model or scflow2.default_model_dir())
    results = refiner.refine_many(rgb, depth, K, meshes, inits)
    errs = [{"before_mm": float(np.linalg.norm(P0[:3, 3] - T[:3, 3]) * 1000),
             "after_mm": float(np.linalg.norm(r.pose[:3, 3] - T[:3, 3]) * 1000), "status": r.status.value}
            for P0, r, T in zip(inits, results, gts)]
    (out / "result.json").write_text(json.dumps(errs, indent=2))
    print(json.dumps(errs))


if __name__ == "__main__":
    main()
