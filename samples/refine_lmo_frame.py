"""Refine the real LM-O frame from its MegaPose estimates and compare with the ground truth.

    python samples/refine_lmo_frame.py --data ../shared/data/lmo_real_frame --out out/sample_lmo
"""

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

import scflow2
from scflow2.bop import BopDataset, read_results_csv
from scflow2.geometry import nearest_rotation
from scflow2.metrics import add, sample_model_points
from scflow2.overlay import AFTER_BGR, BEFORE_BGR, draw_overlay
from scflow2.render import PreparedMesh


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="../shared/data/lmo_real_frame")
    ap.add_argument("--out", required=True)
    ap.add_argument("--model", default=None)
    args = ap.parse_args()
    data, out = Path(args.data), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    ds = BopDataset(data)
    estimates = read_results_csv(data / "inits" / "megapose_lmo_scene2_im3.csv")
    rgb, depth, K = ds.rgb(2, 3), ds.depth(2, 3), ds.camera(2, 3)
    gt = {g.obj_id: g.T_cam_obj for g in ds.gt(2, 3)}
    meshes = {e.obj_id: PreparedMesh(ds.load_mesh(e.obj_id)) for e in estimates}
    poses = []
    for e in estimates:
        T = e.T_cam_obj.copy()
        T[:3, :3] = nearest_rotation(T[:3, :3])
        poses.append(T)

    refiner = scflow2.PoseRefiner.from_onnx(args.model or scflow2.default_model_dir())
    results = refiner.refine_many(rgb, depth, K, [meshes[e.obj_id] for e in estimates], poses)

    rows = []
    for e, P0, r in zip(estimates, poses, results):
        pts = sample_model_points(meshes[e.obj_id].trimesh, 1000)
        T_gt = gt[e.obj_id]
        rows.append({"obj_id": e.obj_id, "score_in": e.score, "status": r.status.value,
                     "add_mm_before": add(pts, P0, T_gt) * 1000, "add_mm_after": add(pts, r.pose, T_gt) * 1000})
        print(f"obj {e.obj_id:2d}: ADD {rows[-1]['add_mm_before']:7.1f} -> {rows[-1]['add_mm_after']:7.1f} mm ({r.status.value})")
    (out / "result.json").write_text(json.dumps(rows, indent=2))
    layers = []
    for e, P0, r in zip(estimates, poses, results):
        layers += [(meshes[e.obj_id], P0, BEFORE_BGR, "MegaPose"), (meshes[e.obj_id], r.pose, AFTER_BGR, "scflow2")]
    cv2.imwrite(str(out / "overlay.png"), draw_overlay(rgb, K, layers, title="LM-O scene 2 image 3"))


if __name__ == "__main__":
    main()
