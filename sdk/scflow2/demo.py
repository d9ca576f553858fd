"""The bundled sample: a synthetic RGB-D frame of the bundled mesh (runtime renderer only),
a perturbed initial pose, one refinement, an overlay PNG and a JSON with the errors."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import trimesh

from .geometry.se3 import make_pose, perturb_pose, rotation_angle_deg, se3_act, so3_exp
from .overlay import AFTER_BGR, BEFORE_BGR, GT_BGR, draw_overlay
from .render import Appearance, Light, PreparedMesh, render_scene

ASSETS = Path(__file__).resolve().parent / "assets"
DEMO_K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class SampleFrame:
    """rgb (H, W, 3) uint8; depth (H, W) float32 metres; K (3, 3); the object's mesh, its
    ground-truth pose and a perturbed initial pose (T_cam_obj, metres)."""

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    mesh: PreparedMesh
    T_gt: np.ndarray
    T_init: np.ndarray


def bundled_mesh() -> PreparedMesh:
    """The bundled demo object (a procedural shape of a family held out from training)."""
    return PreparedMesh(ASSETS / "demo_object.ply", name="demo_object")


def sample_frame(seed: int = 0, angle_deg: float = 10.0, shift_m: float = 0.01) -> SampleFrame:
    """A synthetic frame: the object on a textured table with a box beside it, sensor-like
    depth noise (1 mm + 0.2 %), and an initial pose off by exactly angle_deg / shift_m."""
    rng = np.random.default_rng(seed)
    mesh = bundled_mesh()
    T_gt = make_pose(so3_exp([0.9, 0.3, -0.4]), [0.01, -0.01, 0.65])
    table = PreparedMesh(trimesh.creation.box(extents=(2.0, 2.0, 0.01)),
                         appearance=Appearance(albedo_fn=lambda x, n: 0.45 + 0.15 * np.sign(np.sin(x[:, :1] * 60)) * [1, 0.8, 0.6]))
    T_table = make_pose(so3_exp([0.35, 0, 0]), [0, 0, 0.74])
    box = PreparedMesh(trimesh.creation.box(extents=(0.08, 0.05, 0.12)), appearance=Appearance(color=(0.2, 0.4, 0.8)))
    T_box = make_pose(so3_exp([0.2, 0.6, 0.1]), [0.16, 0.05, 0.7])
    r = render_scene([(mesh, T_gt), (table, T_table), (box, T_box)], DEMO_K, (480, 640),
                     light=Light(direction=(0.3, -0.5, -0.8), ambient=0.35, diffuse=0.65, specular=0.15))
    rgb = np.clip(r.rgb * 255 + rng.normal(0, 3, r.rgb.shape), 0, 255).astype(np.uint8)
    depth = r.depth * (1 + rng.normal(0, 0.002, r.depth.shape)) + rng.normal(0, 0.001, r.depth.shape)
    depth = np.where(r.mask, depth, 0).astype(np.float32)
    return SampleFrame(rgb, depth, DEMO_K.copy(), mesh, T_gt, perturb_pose(T_gt, angle_deg, shift_m, rng))


def pose_errors(mesh: PreparedMesh, T: np.ndarray, T_gt: np.ndarray) -> dict[str, float]:
    """ADD (mm, over vertices), rotation (deg) and translation (mm) errors."""
    pts = mesh.sample_points
    add = np.linalg.norm(se3_act(T, pts) - se3_act(T_gt, pts), axis=1).mean()
    return {"add_mm": float(add * 1000), "rot_deg": float(rotation_angle_deg(T[:3, :3] @ T_gt[:3, :3].T)),
            "trans_mm": float(np.linalg.norm(T[:3, 3] - T_gt[:3, 3]) * 1000)}


def run_demo(out: Path, model_dir: Path | None = None, seed: int = 0, threads: int | None = None,
             iterations: int | None = None) -> dict:
    """Refine the sample frame with the bundled (or given) model; write overlay.png and
    result.json into out. threads: onnxruntime intra-op threads (None: its default);
    iterations: None = the model's default. Returns the result dict."""
    from . import PoseRefiner, default_model_dir

    out.mkdir(parents=True, exist_ok=True)
    f = sample_frame(seed)
    refiner = PoseRefiner.from_onnx(model_dir or default_model_dir(), threads=threads)
    res = refiner.refine(f.rgb, f.depth, f.K, f.mesh, f.T_init, iterations=iterations)
    before, after = pose_errors(f.mesh, f.T_init, f.T_gt), pose_errors(f.mesh, res.pose, f.T_gt)
    img = draw_overlay(f.rgb, f.K, [(f.mesh, f.T_gt, GT_BGR, "ground truth"),
                                    (f.mesh, f.T_init, BEFORE_BGR, f"before: ADD {before['add_mm']:.1f} mm"),
                                    (f.mesh, res.pose, AFTER_BGR, f"after: ADD {after['add_mm']:.1f} mm")],
                       title=f"scflow2 demo ({res.status.value}, {res.timings_ms['total']:.0f} ms)")
    cv2.imwrite(str(out / "overlay.png"), img)
    result = {"status": res.status.value, "message": res.message, "score": res.score,
              "chosen": getattr(res.chosen, "value", res.chosen), "pose_units": "m",
              "confidence": res.confidence, "before": before, "after": after,
              "initial_pose": f.T_init.tolist(), "refined_pose": res.pose.tolist(), "gt_pose": f.T_gt.tolist(),
              "timings_ms": res.timings_ms, "model": str(model_dir or default_model_dir())}
    (out / "result.json").write_text(json.dumps(result, indent=2))
    return result
