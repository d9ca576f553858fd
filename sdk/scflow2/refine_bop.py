"""Refine every row of a BOP results file (any method's output in, refined output out), with a
per-row report of what the refiner did beside the refined file."""

from __future__ import annotations

import csv
import sys
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from . import PoseRefiner, Status
from .bop import BopDataset, BopEstimate, read_results_csv, write_results_csv
from .errors import Scflow2Error
from .geometry.se3 import nearest_rotation, rotation_angle_deg
from .overlay import AFTER_BGR, BEFORE_BGR, NOT_OK_BGR, Layer, draw_overlay
from .render import PreparedMesh

ERROR_STATUS = "error"  # the report's status of a row whose whole image failed (input pose kept)
MOVED_MIN = 1e-6  # mm and degrees: a smaller change is float rounding of the input pose
REPORT_HEADER = ("scene_id", "im_id", "obj_id", "status", "chosen", "score", "image_time_s", "moved_mm", "rotated_deg",
                 "message")


@dataclass(frozen=True)
class RowReport:
    """What the refiner did with one results row: status (a Status value, or "error" when the
    image failed), chosen (the candidate returned), score in [0, 1] (-1: none), image_time_s
    (the image's refinement wall time, seconds), moved_mm / rotated_deg (returned pose against
    the input: translation change, mm, and rotation change, degrees), message (why, when not OK)."""

    scene_id: int
    im_id: int
    obj_id: int
    status: str
    chosen: str
    score: float
    image_time_s: float
    moved_mm: float
    rotated_deg: float
    message: str

    @property
    def ok(self) -> bool:
        return self.status == Status.OK.value

    @property
    def moved(self) -> bool:
        return self.moved_mm > MOVED_MIN or self.rotated_deg > MOVED_MIN


@dataclass(frozen=True)
class BopRefinement:
    """estimates: the refined rows in input order (metres); reports: one RowReport per row."""

    estimates: list[BopEstimate]
    reports: list[RowReport]

    @property
    def all_ok(self) -> bool:
        return all(r.ok for r in self.reports)

    def summary(self) -> str:
        """'N estimates: a moved, b kept, c not OK (status counts)': moved / kept are OK rows whose
        pose changed / did not; every other status counts as not OK."""
        ok = [r for r in self.reports if r.ok]
        moved = sum(r.moved for r in ok)
        bad = Counter(r.status for r in self.reports if not r.ok)
        detail = f" ({', '.join(f'{s} {n}' for s, n in sorted(bad.items()))})" if bad else ""
        return (f"{len(self.reports)} estimates: {moved} moved, {len(ok) - moved} kept, "
                f"{sum(bad.values())} not OK{detail}")


def report_path(out_csv: Path) -> Path:
    """out_csv: the refined BOP CSV -> the report beside it, OUT.report.csv."""
    return out_csv.with_name(out_csv.stem + ".report.csv")


def write_report_csv(path: Path, reports: list[RowReport]) -> None:
    """path: output CSV; reports: one per results row -> CSV with REPORT_HEADER."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(REPORT_HEADER)
        for r in reports:
            writer.writerow([r.scene_id, r.im_id, r.obj_id, r.status, r.chosen, f"{r.score:.4f}", f"{r.image_time_s:.3f}",
                             f"{r.moved_mm:.3f}", f"{r.rotated_deg:.3f}", r.message])


def refined_name(results: Path) -> str:
    """BOP's METHOD_DATASET-SPLIT.csv -> METHOD-scflow2_DATASET-SPLIT.csv (the method names the refinement)."""
    method, sep, rest = results.stem.partition("_")
    return f"{method}-scflow2{sep}{rest}.csv"


def progress(done: int, total: int, what: str, t0: float) -> None:
    """A dependency-free progress bar on stderr: `done` of `total` estimates, then `what`."""
    bar = int(30 * done / max(total, 1))
    eta = f"{(time.perf_counter() - t0) / done * (total - done):5.1f}s" if done else "    ?"
    sys.stderr.write(f"\rrefine-bop [{'#' * bar}{'.' * (30 - bar)}] {done}/{total} estimates  eta {eta}  {what:<40}")
    if done == total:
        sys.stderr.write("\n")
    sys.stderr.flush()


def _row_report(row: BopEstimate, T_in: np.ndarray, res, dt: float, error: str | None) -> RowReport:
    if error is not None:
        return RowReport(row.scene_id, row.im_id, row.obj_id, ERROR_STATUS, "initial", -1.0, dt, 0.0, 0.0, error)
    moved_mm = float(np.linalg.norm(res.pose[:3, 3] - T_in[:3, 3]) * 1000)
    rotated = float(rotation_angle_deg(res.pose[:3, :3] @ T_in[:3, :3].T)) if not np.array_equal(res.pose, T_in) else 0.0
    return RowReport(row.scene_id, row.im_id, row.obj_id, res.status.value, str(getattr(res.chosen, "value", res.chosen)),
                     float(res.score), dt, moved_mm, rotated, res.message)


def run_refine_bop(refiner: PoseRefiner, dataset: Path, results: Path, out: Path, split: str = "test",
                   overlay_dir: Path | None = None, iterations: int | None = None, quiet: bool = False) -> BopRefinement:
    """Refine each row of `results` with its image from `dataset`; write `out` (BOP CSV, one row
    per input row, columns as BOP tools expect, `time` = this image's refinement wall time plus
    the input's own time when known) and its report (`report_path(out)`). overlay_dir: one
    before/after PNG per image, each object labelled with its id and status."""
    ds = BopDataset(dataset, split=split)
    rows = read_results_csv(results)
    by_image: dict[tuple[int, int], list[int]] = defaultdict(list)
    for k, r in enumerate(rows):
        by_image[(r.scene_id, r.im_id)].append(k)
    meshes: dict[int, PreparedMesh] = {}
    refined: list[BopEstimate | None] = [None] * len(rows)
    reports: list[RowReport | None] = [None] * len(rows)
    t0, done = time.perf_counter(), 0
    for (scene, im), idx in sorted(by_image.items()):
        if not quiet:
            progress(done, len(rows), f"scene {scene} image {im} ({len(idx)} estimates)", t0)
        poses = []
        for k in idx:
            T = rows[k].T_cam_obj.copy()
            T[:3, :3] = nearest_rotation(T[:3, :3])  # CSV text precision
            poses.append(T)
        t_img, results_, error = time.perf_counter(), [None] * len(idx), None
        try:
            rgb, depth, K = ds.rgb(scene, im), ds.depth(scene, im), ds.camera(scene, im)
            for k in idx:
                if rows[k].obj_id not in meshes:
                    meshes[rows[k].obj_id] = PreparedMesh(ds.load_mesh(rows[k].obj_id), name=f"obj_{rows[k].obj_id:06d}")
            results_ = refiner.refine_many(rgb, depth, K, [meshes[rows[k].obj_id] for k in idx], poses, iterations=iterations)
        except Scflow2Error as exc:  # one bad image keeps its input poses; the run goes on
            error = f"{type(exc).__name__}: {exc}; input pose kept"
            sys.stderr.write(f"\nscene {scene} image {im}: {error}\n")
        dt = time.perf_counter() - t_img
        for j, k in enumerate(idx):
            T = poses[j] if error is not None else results_[j].pose
            base = rows[k].time_s if rows[k].time_s >= 0 else 0.0
            refined[k] = replace(rows[k], T_cam_obj=T, time_s=base + dt)
            reports[k] = _row_report(rows[k], poses[j], results_[j], dt, error)
        if overlay_dir is not None and error is None:
            _write_overlay(overlay_dir, scene, im, rgb, K, [meshes[rows[k].obj_id] for k in idx], poses, results_,
                           [rows[k].obj_id for k in idx], dt)
        done += len(idx)
    if not quiet:
        progress(done, len(rows), "done", t0)
    write_results_csv(out, refined)
    write_report_csv(report_path(out), reports)
    return BopRefinement(refined, reports)


def refine_bop(refiner: PoseRefiner, dataset: Path, results: Path, out: Path, split: str = "test",
               overlay_dir: Path | None = None, iterations: int | None = None, quiet: bool = False) -> list[BopEstimate]:
    """`run_refine_bop`, returning only the refined estimates (input order, metres)."""
    return run_refine_bop(refiner, dataset, results, out, split, overlay_dir, iterations, quiet).estimates


def _write_overlay(folder: Path, scene: int, im: int, rgb, K, meshes, poses, results, obj_ids, dt: float) -> None:
    """One PNG per image: each estimate before (red) and after (green; orange when its status is
    not OK), tagged 'obj N: status'."""
    folder.mkdir(parents=True, exist_ok=True)
    layers = []
    for mesh, P0, res, obj_id in zip(meshes, poses, results, obj_ids):
        ok = res.status == Status.OK
        layers += [Layer(mesh, P0, BEFORE_BGR, "before"),
                   Layer(mesh, res.pose, AFTER_BGR if ok else NOT_OK_BGR, "after" if ok else "after, status not ok",
                         tag=f"obj {obj_id}: {res.status.value}")]
    img = draw_overlay(rgb, K, layers, title=f"scene {scene} image {im}: {len(poses)} estimates, {dt * 1000:.0f} ms")
    cv2.imwrite(str(folder / f"{scene:06d}_{im:06d}.png"), img)
