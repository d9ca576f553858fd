"""Refine every row of a BOP results file (any method's output in, refined output out), with a
per-row report of what the refiner did beside the refined file.

The unit of work is one image (`ImageWork`: all its rows, refined in one `refine_many` call by an
`ImageRefiner`). An engine runs the images, here (`engines.LocalEngine`) or on a Ray cluster
(`engines.RayEngine`); `run_refine_bop` writes each outcome as it comes and records it in
OUT.done.jsonl (`journal`), so a re-run skips the images already done."""

from __future__ import annotations

import csv
import sys
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from . import PoseRefiner, Status
from .bop import BopDataset, BopEstimate, read_results_csv_skipping
from .errors import InputError
from .geometry.se3 import nearest_rotation, rotation_angle_deg
from .journal import RunJournal, journal_path, rows_digest
from .overlay import AFTER_BGR, BEFORE_BGR, NOT_OK_BGR, Layer, draw_overlay
from .render import PreparedMesh
from .validate import check_in_front, check_pose

ERROR_STATUS = "error"  # the report's status of a row that could not be refined (input pose kept)
MOVED_MIN = 1e-6  # mm and degrees: a smaller change is float rounding of the input pose
REPORT_HEADER = ("scene_id", "im_id", "obj_id", "status", "chosen", "score", "image_time_s", "moved_mm", "rotated_deg",
                 "message")


@dataclass(frozen=True)
class RowReport:
    """What the refiner did with one results row: status (a Status value, or "error" when the
    row or its image could not be refined), chosen (the candidate returned), score in [0, 1] (-1: none), image_time_s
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
    """estimates: the refined rows in input order (metres; those of the images done when
    interrupted); reports: one RowReport per row; skipped_images: images done by an earlier run;
    failed_images: 'scene S image I: reason' per image that could not be read or refined;
    malformed_lines: one message per input line that is not a results row, left out."""

    estimates: list[BopEstimate]
    reports: list[RowReport]
    images: int = 0
    skipped_images: int = 0
    failed_images: tuple[str, ...] = ()
    malformed_lines: tuple[str, ...] = ()
    interrupted: bool = False

    @property
    def all_ok(self) -> bool:
        return all(r.ok for r in self.reports) and not (self.interrupted or self.malformed_lines)

    def summary(self) -> str:
        """'N estimates: a moved, b kept, c not OK (status counts)': moved / kept are OK rows whose
        pose changed / did not; every other status counts as not OK. Then the images skipped."""
        ok = [r for r in self.reports if r.ok]
        moved = sum(r.moved for r in ok)
        bad = Counter(r.status for r in self.reports if not r.ok)
        detail = f" ({', '.join(f'{s} {n}' for s, n in sorted(bad.items()))})" if bad else ""
        skipped = f"; skipped {self.skipped_images} of {self.images} images, done by an earlier run" if self.skipped_images else ""
        return (f"{len(self.reports)} estimates: {moved} moved, {len(ok) - moved} kept, "
                f"{sum(bad.values())} not OK{detail}{skipped}")

    def details(self) -> list[str]:
        """Lines for what did not go through: failed images, malformed input lines, an interruption."""
        n = len(self.failed_images)
        lines = [f"{n} image{'s' * (n != 1)} failed (input poses kept; the next run tries again):",
                 *(f"  {f}" for f in self.failed_images)] if self.failed_images else []
        if self.malformed_lines:
            lines += [f"{len(self.malformed_lines)} input line{'s' * (len(self.malformed_lines) != 1)} not a results row, "
                      "left out:",
                      *(f"  {m}" for m in self.malformed_lines)]
        if self.interrupted:
            lines.append("interrupted: the output holds the images done so far; run the same command again to finish.")
        return lines


@dataclass(frozen=True)
class BopJob:
    """What every image of a run shares: dataset (BOP root), split, iterations (None: the model's),
    overlay_dir (one before/after PNG per image; None: none)."""

    dataset: Path
    split: str = "test"
    iterations: int | None = None
    overlay_dir: Path | None = None


@dataclass(frozen=True, eq=False)
class ImageWork:
    """One image's rows: rows (input row indices) and their estimates (metres), in input order."""

    scene_id: int
    im_id: int
    rows: tuple[int, ...]
    estimates: tuple[BopEstimate, ...]

    @property
    def digest(self) -> str:
        return rows_digest(self.estimates)


@dataclass(frozen=True, eq=False)
class ImageOutcome:
    """One image's refined rows and reports, aligned with ImageWork.rows; error: why the whole
    image failed (its input poses kept), None when it was refined; digest: of its input rows."""

    scene_id: int
    im_id: int
    rows: tuple[int, ...]
    refined: tuple[BopEstimate, ...]
    reports: tuple[RowReport, ...]
    error: str | None = None
    digest: str = field(default="", repr=False)


def report_path(out_csv: Path) -> Path:
    """out_csv: the refined BOP CSV -> the report beside it, OUT.report.csv."""
    return out_csv.with_name(out_csv.stem + ".report.csv")


def report_row(r: RowReport) -> list[str]:
    """r -> its report-CSV fields, in REPORT_HEADER order."""
    return [str(r.scene_id), str(r.im_id), str(r.obj_id), r.status, r.chosen, f"{r.score:.4f}", f"{r.image_time_s:.3f}",
            f"{r.moved_mm:.3f}", f"{r.rotated_deg:.3f}", r.message]


def write_report_csv(path: Path, reports: list[RowReport]) -> None:
    """path: output CSV; reports: one per results row -> CSV with REPORT_HEADER."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(REPORT_HEADER)
        writer.writerows(report_row(r) for r in reports)


def refined_name(results: Path) -> str:
    """BOP's METHOD_DATASET-SPLIT.csv -> METHOD-scflow2_DATASET-SPLIT.csv (the method names the refinement)."""
    method, sep, rest = results.stem.partition("_")
    return f"{method}-scflow2{sep}{rest}.csv"


def _reason(exc: Exception) -> str:
    return f"{type(exc).__name__}: {exc}; input pose kept"


def _row_report(row: BopEstimate, T_in: np.ndarray, res, dt: float, error: str | None) -> RowReport:
    if error is not None:
        return RowReport(row.scene_id, row.im_id, row.obj_id, ERROR_STATUS, "initial", -1.0, dt, 0.0, 0.0, error)
    moved_mm = float(np.linalg.norm(res.pose[:3, 3] - T_in[:3, 3]) * 1000)
    rotated = float(rotation_angle_deg(res.pose[:3, :3] @ T_in[:3, :3].T)) if not np.array_equal(res.pose, T_in) else 0.0
    return RowReport(row.scene_id, row.im_id, row.obj_id, res.status.value, str(getattr(res.chosen, "value", res.chosen)),
                     float(res.score), dt, moved_mm, rotated, res.message)


class ImageRefiner:
    """Refines one image's rows per call with one PoseRefiner, keeping each object's PreparedMesh
    (its ray-casting structure) for the images after. Never raises for the data: an image that
    cannot be read fails whole, a row whose mesh or pose is unusable fails alone."""

    def __init__(self, refiner: PoseRefiner, job: BopJob) -> None:
        self.refiner, self.job = refiner, job
        self.ds = BopDataset(job.dataset, split=job.split)
        self.meshes: dict[int, PreparedMesh] = {}

    def mesh(self, obj_id: int) -> PreparedMesh:
        if obj_id not in self.meshes:
            self.meshes[obj_id] = PreparedMesh(self.ds.load_mesh(obj_id), name=f"obj_{obj_id:06d}")
        return self.meshes[obj_id]

    def __call__(self, work: ImageWork) -> ImageOutcome:
        t0, n = time.perf_counter(), len(work.rows)
        poses = []
        for e in work.estimates:
            T = e.T_cam_obj.copy()
            T[:3, :3] = nearest_rotation(T[:3, :3])  # CSV text precision
            poses.append(T)
        errors: list[str | None] = [None] * n
        results: list = [None] * n
        image_error = None
        try:
            rgb, depth, K = self.ds.rgb(work.scene_id, work.im_id), self.ds.depth(work.scene_id, work.im_id), \
                self.ds.camera(work.scene_id, work.im_id)
            for j, e in enumerate(work.estimates):
                try:
                    self.mesh(e.obj_id)
                    check_in_front(check_pose(poses[j], f"the pose of object {e.obj_id}"), f"the pose of object {e.obj_id}")
                except Exception as exc:  # a bad row fails alone
                    errors[j] = _reason(exc)
            good = [j for j in range(n) if errors[j] is None]
            if good:
                out = self.refiner.refine_many(rgb, depth, K, [self.mesh(work.estimates[j].obj_id) for j in good],
                                               [poses[j] for j in good], iterations=self.job.iterations)
                for j, r in zip(good, out):
                    results[j] = r
        except Exception as exc:  # one bad image keeps its input poses; the run goes on
            image_error = _reason(exc)
            errors = [image_error] * n
        dt = time.perf_counter() - t0
        refined, reports = [], []
        for j, e in enumerate(work.estimates):
            base = e.time_s if e.time_s >= 0 else 0.0
            refined.append(replace(e, T_cam_obj=poses[j] if errors[j] else results[j].pose, time_s=base + dt))
            reports.append(_row_report(e, poses[j], results[j], dt, errors[j]))
        if self.job.overlay_dir is not None and image_error is None:
            good = [j for j in range(n) if errors[j] is None]
            _write_overlay(self.job.overlay_dir, work.scene_id, work.im_id, rgb, K,
                           [self.mesh(work.estimates[j].obj_id) for j in good], [poses[j] for j in good],
                           [results[j] for j in good], [work.estimates[j].obj_id for j in good], dt)
        return ImageOutcome(work.scene_id, work.im_id, work.rows, tuple(refined), tuple(reports), image_error, work.digest)


def plan_images(rows: Sequence[BopEstimate]) -> list[ImageWork]:
    """rows: a results file's estimates -> one ImageWork per image, sorted by (scene_id, im_id)."""
    by_image: dict[tuple[int, int], list[int]] = defaultdict(list)
    for k, r in enumerate(rows):
        by_image[(r.scene_id, r.im_id)].append(k)
    return [ImageWork(s, i, tuple(idx), tuple(rows[k] for k in idx)) for (s, i), idx in sorted(by_image.items())]


BAR_FORMAT = "{desc} {n_fmt}/{total_fmt} estimates |{bar:20}| {elapsed}<{remaining}, {rate_fmt}{postfix}"


def run_refine_bop(refiner, dataset: Path, results: Path, out: Path, split: str = "test",
                   overlay_dir: Path | None = None, iterations: int | None = None, quiet: bool = False,
                   resume: bool = True) -> BopRefinement:
    """Refine each row of `results` with its image from `dataset`; write `out` (BOP CSV, one row
    per well-formed input row in input order, columns as BOP tools expect, `time` = this image's
    refinement wall time plus the input's own time when known) and its report (`report_path(out)`).
    refiner: a PoseRefiner (runs here) or an engine of `scflow2.engines` (e.g. RayEngine);
    overlay_dir: one before/after PNG per image, each object labelled with its id and status;
    resume: skip the images OUT.done.jsonl records as done with the same rows and settings
    (False: refine all again). Ctrl-C stops with the images done so far written."""
    from tqdm import tqdm

    from .engines import LocalEngine

    engine = LocalEngine(refiner) if isinstance(refiner, PoseRefiner) else refiner
    if not (callable(getattr(engine, "run", None)) and isinstance(getattr(engine, "settings", None), dict)):
        raise InputError(f"refiner must be a PoseRefiner or an engine of scflow2.engines (LocalEngine, RayEngine), "
                         f"got {type(refiner).__name__}.")
    job = BopJob(Path(dataset), split, iterations, None if overlay_dir is None else Path(overlay_dir))
    BopDataset(job.dataset, split=split)  # a wrong root or split stops here, before any work
    rows, malformed = read_results_csv_skipping(results)
    works = plan_images(rows)
    journal = RunJournal(out, report_path(out), {**engine.settings, "iterations": iterations}, resume=resume)
    outcomes, todo = [], []
    for w in works:
        o = journal.finished(w)
        outcomes.append(o) if o is not None else todo.append(w)
    if outcomes and not quiet:
        sys.stderr.write(f"refine-bop: skipping {len(outcomes)} of {len(works)} images, done by an earlier run "
                         f"({journal_path(Path(out))})\n")
    skipped, failed, interrupted = len(outcomes), [], False
    journal.open(outcomes)
    bar = tqdm(total=sum(len(w.rows) for w in todo), desc="refine-bop", unit="est", bar_format=BAR_FORMAT,
               disable=quiet or not todo, file=sys.stderr)
    stream = engine.run(job, todo)
    try:
        for o in stream:
            journal.add(o)
            outcomes.append(o)
            if o.error is not None:
                failed.append(f"scene {o.scene_id} image {o.im_id}: {o.error}")
                bar.write(f"refine-bop: {failed[-1]}", file=sys.stderr)
            bar.set_postfix_str(f"scene {o.scene_id} image {o.im_id} ({len(o.rows)} estimates)", refresh=False)
            bar.update(len(o.rows))
    except KeyboardInterrupt:
        interrupted = True
    finally:
        stream.close()
        bar.close()
        journal.close()
        journal.rewrite(outcomes)
    pairs = sorted(((k, e, r) for o in outcomes for k, e, r in zip(o.rows, o.refined, o.reports)), key=lambda x: x[0])
    return BopRefinement([e for _, e, _ in pairs], [r for _, _, r in pairs], len(works), skipped, tuple(failed),
                         tuple(malformed), interrupted)


def refine_bop(refiner, dataset: Path, results: Path, out: Path, split: str = "test",
               overlay_dir: Path | None = None, iterations: int | None = None, quiet: bool = False) -> list[BopEstimate]:
    """`run_refine_bop` over every image (no resume), returning only the refined estimates (input order, metres)."""
    return run_refine_bop(refiner, dataset, results, out, split, overlay_dir, iterations, quiet, resume=False).estimates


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
