"""Refine every row of a BOP results file (any method's output in, refined output out)."""

from __future__ import annotations

import sys
import time
from collections import defaultdict
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from .bop import BopDataset, BopEstimate, read_results_csv, write_results_csv
from .errors import Scflow2Error
from .geometry.se3 import nearest_rotation
from .overlay import AFTER_BGR, BEFORE_BGR, draw_overlay
from .refine.refiner import PoseRefiner
from .render import PreparedMesh


def progress(i: int, n: int, what: str, t0: float) -> None:
    """A dependency-free progress bar on stderr."""
    done = int(30 * i / max(n, 1))
    eta = (time.perf_counter() - t0) / max(i, 1) * (n - i)
    sys.stderr.write(f"\r{what} [{'#' * done}{'.' * (30 - done)}] {i}/{n}  eta {eta:5.1f}s")
    if i == n:
        sys.stderr.write("\n")
    sys.stderr.flush()


def refine_bop(refiner: PoseRefiner, dataset: Path, results: Path, out: Path, split: str = "test",
               overlay_dir: Path | None = None, iterations: int | None = None, quiet: bool = False) -> list[BopEstimate]:
    """Refine each row of `results` with its image from `dataset`; write `out` (BOP CSV, one row
    per input row, `time` = this image's refinement wall time plus the input's own time when
    known). Returns the refined estimates."""
    ds = BopDataset(dataset, split=split)
    rows = read_results_csv(results)
    by_image: dict[tuple[int, int], list[int]] = defaultdict(list)
    for k, r in enumerate(rows):
        by_image[(r.scene_id, r.im_id)].append(k)
    meshes: dict[int, PreparedMesh] = {}
    refined: list[BopEstimate | None] = [None] * len(rows)
    t0 = time.perf_counter()
    for n, ((scene, im), idx) in enumerate(sorted(by_image.items()), start=1):
        rgb, depth, K = ds.rgb(scene, im), ds.depth(scene, im), ds.camera(scene, im)
        for k in idx:
            if rows[k].obj_id not in meshes:
                meshes[rows[k].obj_id] = PreparedMesh(ds.load_mesh(rows[k].obj_id), name=f"obj_{rows[k].obj_id:06d}")
        poses = []
        for k in idx:
            T = rows[k].T_cam_obj.copy()
            T[:3, :3] = nearest_rotation(T[:3, :3])  # CSV text precision
            poses.append(T)
        t_img = time.perf_counter()
        try:
            res = refiner.refine_many(rgb, depth, K, [meshes[rows[k].obj_id] for k in idx], poses, iterations=iterations)
            refined_poses = [r.pose for r in res]
        except Scflow2Error as exc:  # one bad image keeps its input poses; the run goes on
            sys.stderr.write(f"\nscene {scene} image {im}: {exc}; input poses kept\n")
            refined_poses = poses
        dt = time.perf_counter() - t_img
        for k, T in zip(idx, refined_poses):
            base = rows[k].time_s if rows[k].time_s >= 0 else 0.0
            refined[k] = replace(rows[k], T_cam_obj=T, time_s=base + dt)
        if overlay_dir is not None:
            overlay_dir.mkdir(parents=True, exist_ok=True)
            layers = []
            for k, P0, T in zip(idx, poses, refined_poses):
                layers += [(meshes[rows[k].obj_id], P0, BEFORE_BGR, "before"), (meshes[rows[k].obj_id], T, AFTER_BGR, "after")]
            img = draw_overlay(rgb, K, layers, title=f"scene {scene} image {im}: {len(idx)} estimates, {dt * 1000:.0f} ms")
            cv2.imwrite(str(overlay_dir / f"{scene:06d}_{im:06d}.png"), img)
        if not quiet:
            progress(n, len(by_image), "refine-bop", t0)
    write_results_csv(out, refined)
    return refined
