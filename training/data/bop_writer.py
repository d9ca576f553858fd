"""A synthetic BOP dataset of novel meshes: models, RGB-D frames, ground truth, test targets and a
results CSV of perturbed estimates, so that `scflow2 refine-bop` (and any BOP pipeline) can be run
and timed on data of any size without downloads.

    python -m scflow2_training.data.bop_writer --out DIR --images N [--objects K] [--seed S]

Convention: the files follow the BOP layout and units (models and translations in mm, depth PNGs
uint16 times `depth_scale` = mm; `DEPTH_SCALE_MM` = 0.1 as YCB-V); the frames are the benchmark's
(`bench.frames.make_frame`: one annotated object of the procedural zoo's validation split per
640 x 480 image, with clutter and an unannotated distractor); every mesh is procedural, none is a
BOP / YCB / LineMOD / T-LESS object.

    DIR/models/obj_XXXXXX.ply, models_info.json
    DIR/test/000001/{rgb,depth}/NNNNNN.png, scene_camera.json, scene_gt.json, scene_gt_info.json
    DIR/test_targets_bop19.json
    DIR/inits/perturbed_synth-test.csv   (`hypotheses` estimates per instance, each the ground
                                          truth turned by `noise` deg and moved by `noise` mm)
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from scflow2.bop import MM_PER_M, BopEstimate, pose_to_bop, write_results_csv
from scflow2.geometry.se3 import perturb_pose

DEPTH_SCALE_MM = 0.1  # mm per depth-PNG unit: 0.1 mm steps, up to 6.5 m
SCENE_ID = 1
DATASET_NAME = "synth"
RESULTS_NAME = f"perturbed_{DATASET_NAME}-test.csv"  # BOP's METHOD_DATASET-SPLIT.csv
ESTIMATE_SEED_TAG = 271_828  # estimate rng = default_rng([seed, ESTIMATE_SEED_TAG, im_id])


@dataclass(frozen=True)
class WrittenDataset:
    """root: the BOP root; results: the CSV of perturbed estimates; images, estimates: counts."""

    root: Path
    results: Path
    images: int
    estimates: int


def _bbox(mask: np.ndarray) -> list[int]:
    """mask: (H, W) bool -> BOP's [x, y, w, h] in pixels ([-1, -1, 0, 0] when empty)."""
    ys, xs = np.nonzero(mask)
    if not len(xs):
        return [-1, -1, 0, 0]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


def _write_models(root: Path, sources) -> None:
    """models/obj_XXXXXX.ply (vertices in mm) and models_info.json (diameter and extents, mm)."""
    folder = root / "models"
    folder.mkdir(parents=True, exist_ok=True)
    info = {}
    for src in sources:
        mesh_mm = src.mesh.trimesh.copy()
        mesh_mm.apply_scale(MM_PER_M)
        mesh_mm.export(folder / f"obj_{src.obj_id:06d}.ply")
        lo, hi = mesh_mm.vertices.min(axis=0), mesh_mm.vertices.max(axis=0)
        info[str(src.obj_id)] = {"diameter": float(src.mesh.diameter * MM_PER_M),
                                 **{f"min_{a}": float(v) for a, v in zip("xyz", lo)},
                                 **{f"size_{a}": float(v) for a, v in zip("xyz", hi - lo)}}
    (folder / "models_info.json").write_text(json.dumps(info, indent=1))


def _bop_pose(T: np.ndarray, obj_id: int) -> dict:
    """T: (4, 4) T_cam_obj metres -> a scene_gt.json entry (t in mm)."""
    return {**pose_to_bop(T), "obj_id": int(obj_id)}


def _gt_info(frame) -> dict:
    """A scene_gt_info.json entry from the frame's object mask alone and its visible mask."""
    full = frame.gt_depth > 0
    visib = frame.mask
    n_all = int(full.sum())
    return {"bbox_obj": _bbox(full), "bbox_visib": _bbox(visib), "px_count_all": n_all,
            "px_count_valid": int((full & (frame.depth > 0)).sum()), "px_count_visib": int(visib.sum()),
            "visib_fract": float(visib.sum() / n_all) if n_all else 0.0}


def write_frame(scene_dir: Path, im_id: int, frame) -> None:
    """One frame's rgb/ and depth/ PNGs (depth in DEPTH_SCALE_MM units, uint16; 0 = none)."""
    cv2.imwrite(str(scene_dir / "rgb" / f"{im_id:06d}.png"), cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
    units = np.round(frame.depth.astype(np.float64) * MM_PER_M / DEPTH_SCALE_MM)
    units[(units > np.iinfo(np.uint16).max) | ~np.isfinite(units)] = 0  # beyond the PNG's range: no measurement
    cv2.imwrite(str(scene_dir / "depth" / f"{im_id:06d}.png"), units.astype(np.uint16))


def write_bop_dataset(out: Path, images: int, objects: int = 4, seed: int = 0, hypotheses: int = 1,
                      noise: float = 10.0, progress: bool = True) -> WrittenDataset:
    """out: the dataset root to write; images: frames (>= 1); objects: meshes drawn from the zoo's
    validation split (>= 1), obj_ids 1..objects; seed: meshes, frames and estimates; hypotheses:
    estimates per instance (>= 1); noise: each estimate's rotation (deg) and translation (mm) error."""
    if images < 1 or objects < 1 or hypotheses < 1:
        raise ValueError(f"images, objects and hypotheses must be >= 1, got {images}, {objects}, {hypotheses}.")
    if not np.isfinite(noise) or noise < 0:
        raise ValueError(f"noise must be a finite number of degrees = mm >= 0, got {noise}.")
    from tqdm import tqdm

    from ..bench.frames import make_frame, zoo_entry_source
    from ..bench.protocol import FRAME_SEED_TAG
    from .zoo import build_zoo

    _, val = build_zoo(max(200, 20 * objects), seed, None)
    if objects > len(val):
        raise ValueError(f"objects must be <= {len(val)} (the zoo's validation meshes), got {objects}.")
    picks = sorted(np.random.default_rng([seed, len(val)]).choice(len(val), objects, replace=False))
    sources = [zoo_entry_source(val[int(i)], k + 1) for k, i in enumerate(picks)]
    out = Path(out)
    _write_models(out, sources)
    scene_dir = out / "test" / f"{SCENE_ID:06d}"
    for sub in ("rgb", "depth"):
        (scene_dir / sub).mkdir(parents=True, exist_ok=True)
    cameras, gts, infos, targets, estimates = {}, {}, {}, [], []
    for k in tqdm(range(images), desc="bop frames", disable=not progress, file=sys.stderr):
        im_id = k + 1
        frame = make_frame(np.random.default_rng([seed, FRAME_SEED_TAG, k]), sources, k, symmetries=False)
        write_frame(scene_dir, im_id, frame)
        cameras[str(im_id)] = {"cam_K": frame.K.ravel().tolist(), "depth_scale": DEPTH_SCALE_MM}
        gts[str(im_id)] = [_bop_pose(frame.T_gt, frame.obj_id)]
        infos[str(im_id)] = [_gt_info(frame)]
        targets.append({"im_id": im_id, "inst_count": 1, "obj_id": frame.obj_id, "scene_id": SCENE_ID})
        rng = np.random.default_rng([seed, ESTIMATE_SEED_TAG, im_id])
        for h in range(hypotheses):
            T0 = perturb_pose(frame.T_gt, float(noise), noise / MM_PER_M, rng)
            estimates.append(BopEstimate(SCENE_ID, im_id, frame.obj_id, 1.0 / (h + 1), T0, -1.0))
    for name, data in (("scene_camera.json", cameras), ("scene_gt.json", gts), ("scene_gt_info.json", infos)):
        (scene_dir / name).write_text(json.dumps(data, indent=1))
    (out / "test_targets_bop19.json").write_text(json.dumps(targets, indent=1))
    results = out / "inits" / RESULTS_NAME
    write_results_csv(results, estimates)
    return WrittenDataset(out, results, images, len(estimates))


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m scflow2_training.data.bop_writer", description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="dataset root to write")
    p.add_argument("--images", type=int, required=True, help="frames to write (one annotated object each)")
    p.add_argument("--objects", type=int, default=4, help="novel procedural meshes (obj_ids 1..K)")
    p.add_argument("--seed", type=int, default=0, help="seed of meshes, frames and estimates")
    p.add_argument("--hypotheses", type=int, default=1, help="estimates per instance in the results CSV")
    p.add_argument("--noise", type=float, default=10.0, help="each estimate's error: degrees of rotation = mm of shift")
    args = p.parse_args(argv)
    try:
        ds = write_bop_dataset(args.out, args.images, args.objects, args.seed, args.hypotheses, args.noise)
    except ValueError as exc:
        p.error(str(exc))
    print(f"wrote {ds.images} images, {ds.estimates} estimates: dataset {ds.root}, results {ds.results}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
