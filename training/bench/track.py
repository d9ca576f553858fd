"""Tracking benchmark: `PoseTracker` and frame-to-frame Open3D ICP on synthetic RGB-D sequences
of novel meshes (data/sequence.py: one profile and one validation-split mesh each, 640x480 at
30 fps), both started from the first frame's ground truth turned by 5 deg and moved by 5 mm.

    python -m scflow2_training.bench.track --out benchmarks/tracking [--sequences ...] [--frames 300]
        [--seed 0] [--no-icp] [--config TRACKER_JSON]

Per sequence and method: the share of frames with ADD(-S) < 0.1 d (ADD-S for symmetric meshes,
as sweep.evaluate_pose; over the frames where the object is not fully hidden), drift (mean
ADD(-S) of the last 50 frames minus that of the first 50), update time median / p99 (the first
frame, which prepares the mesh, apart), frames to report LOST after the full occlusion begins,
frames to re-lock after it ends (ADD(-S) < 0.1 d and TRACKING), and confident wrong poses
(TRACKING with ADD(-S) >= 0.1 d) on the hidden frames. ICP has no status: every frame counts as
tracking. A sequence's frames are rendered first, then each method runs over them alone (an
update's time is the tracker's own). Writes track.json, track.md and track.png into --out.
Poses T_cam_obj (4, 4) metres, errors in mm, times in ms.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
import warnings
from datetime import datetime
from pathlib import Path
from typing import Sequence

import numpy as np

from scflow2 import PoseRefiner, PoseTracker, TrackerConfig, TrackStatus, default_model_dir
from scflow2.geometry.se3 import perturb_pose
from scflow2.metrics import add, adds

from ..data.sequence import PROFILES, RgbdSequence, make_sequence, profile_sources
from .frames import Frame, MeshSource
from .methods import IcpMethod
from .protocol import ADD_THRESHOLD
from .report import command_line, peak_rss_mib, pyplot, shown_path, software, software_line

PROG = "python -m scflow2_training.bench.track"
DEFAULT_SEQUENCES = ("slow-object", "medium-object", "fast-object", "slow-camera", "fast-camera", "occluder", "hidden")
INIT_TAG = 141_421  # start of sequence k: perturb_pose(T_gt[0], INIT_DEG, INIT_MM, default_rng([seed, INIT_TAG, k]))
INIT_DEG, INIT_MM = 5.0, 5.0
EDGE_FRAMES = 50  # drift: the last EDGE_FRAMES frames against the first
TARGET_MEDIAN_MS, TARGET_P99_MS, TARGET_GOOD, TARGET_DRIFT_MM, TARGET_LOST_FRAMES = 33.0, 60.0, 0.98, 2.0, 3
TARGET_GOOD_SEQUENCES = ("slow-object", "medium-object", "slow-camera", "medium-camera")
METHODS = ("scflow2", "icp")


# ---------------------------------------------------------------- metrics


def _first(flags: np.ndarray, start: int, stop: int) -> int | None:
    """1 + the offset from start of the first True in flags[start:stop], None if none."""
    hit = np.flatnonzero(flags[start:stop])
    return int(hit[0]) + 1 if len(hit) else None


def sequence_metrics(add_s_m: np.ndarray, diameter: float, hidden: np.ndarray, status: Sequence[str] | None = None,
                     ms: np.ndarray | None = None, edge: int = EDGE_FRAMES, adds_m: np.ndarray | None = None,
                     weak_dofs: np.ndarray | None = None) -> dict:
    """add_s_m: (N,) ADD(-S) per frame, metres; hidden: (N,) bool, the object fully hidden;
    status: (N,) TrackStatus values (None: every frame tracking, as ICP); ms: (N,) update
    times (frame 0 reported apart); adds_m: (N,) ADD-S whatever the mesh's symmetries (the
    shape's fit, blind to a turn the view cannot show); weak_dofs: (N,) the tracker's
    TrackResult.weak_dofs -> the sequence's metrics (shares in [0, 1], mm, ms, frames);
    share_flagged: visible TRACKING frames with weak directions; wrong_unflagged: visible
    TRACKING frames that are not good and carry no weak direction (wrong without a warning).

    frames_to_lost: k >= 1 when the k-th hidden frame is the first LOST (0: LOST already on
    the frame before the hidden stretch; None: not LOST while hidden); frames_to_untracked:
    the same for the first frame not TRACKING; frames_to_relock: k >= 1 when the k-th frame
    after the hidden stretch is the first good and TRACKING one (None: never)."""
    add_s_m, hidden = np.asarray(add_s_m, np.float64), np.asarray(hidden, bool)
    n = len(add_s_m)
    status = np.asarray(status if status is not None else [TrackStatus.TRACKING.value] * n)
    tracking, lost = status == TrackStatus.TRACKING.value, status == TrackStatus.LOST.value
    good, seen = add_s_m < ADD_THRESHOLD * diameter, ~hidden
    e = max(1, min(edge, n // 2))
    first, last = add_s_m[:e][seen[:e]], add_s_m[-e:][seen[-e:]]
    out = {"frames": n, "share_good": float(good[seen].mean()) if seen.any() else None,
           "share_good_tracking": float((good & tracking)[seen].mean()) if seen.any() else None,
           "share_tracking": float(tracking[seen].mean()) if seen.any() else None,
           "median_add_s_mm": float(np.median(add_s_m[seen]) * 1e3) if seen.any() else None,
           "first_add_s_mm": float(first.mean() * 1e3) if len(first) else None,
           "last_add_s_mm": float(last.mean() * 1e3) if len(last) else None,
           "wrong_tracking_frames": int((tracking & ~good & seen).sum())}
    if adds_m is not None and seen.any():
        out["share_good_adds"] = float((np.asarray(adds_m, np.float64) < ADD_THRESHOLD * diameter)[seen].mean())
    if weak_dofs is not None and seen.any():
        flagged = np.asarray(weak_dofs) > 0
        out.update(share_flagged=float((tracking & flagged)[seen].mean()),
                   wrong_unflagged=int((tracking & ~good & seen & ~flagged).sum()))
    out["drift_mm"] = out["last_add_s_mm"] - out["first_add_s_mm"] if len(first) and len(last) else None
    if ms is not None and n:
        ms = np.asarray(ms, np.float64)
        rest = ms[1:] if n > 1 else ms
        out.update(first_ms=float(ms[0]), median_ms=float(np.median(rest)), p99_ms=float(np.percentile(rest, 99)),
                   max_ms=float(rest.max()))
    if hidden.any():
        h0, h1 = int(np.flatnonzero(hidden)[0]), int(np.flatnonzero(hidden)[-1]) + 1
        before = h0 > 0 and lost[h0 - 1]
        out.update(hidden_frames=[h0, h1], frames_to_lost=0 if before else _first(lost, h0, h1),
                   frames_to_untracked=0 if h0 > 0 and not tracking[h0 - 1] else _first(~tracking, h0, h1),
                   frames_to_relock=_first(good & tracking, h1, n),
                   confident_wrong_hidden=int((tracking & ~good)[h0:h1].sum()),
                   tracking_hidden=int(tracking[h0:h1].sum()))
    return out


# ---------------------------------------------------------------- runs


def initial_pose(seq: RgbdSequence, seed: int) -> np.ndarray:
    """The first frame's ground truth turned by INIT_DEG about a random axis, moved by INIT_MM."""
    k = list(PROFILES).index(seq.profile.name) if seq.profile.name in PROFILES else len(PROFILES)
    return perturb_pose(seq.T_cam_obj[0], INIT_DEG, INIT_MM / 1e3, np.random.default_rng([seed, INIT_TAG, k]))


def _frame(seq: RgbdSequence, fr, src: MeshSource) -> Frame:
    """The benchmark's Frame of one sequence frame (IcpMethod's input)."""
    return Frame(fr.index, seq.name, src.obj_id, fr.rgb, fr.depth, seq.K, seq.mesh, fr.T_cam_obj, src.points,
                 src.symmetries, 1.0 - fr.visib_fract, fr.visib_fract, fr.visible)


def frame_add_s_m(src: MeshSource, T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """ADD(-S) in metres as sweep.evaluate_pose's add_s_m (ADD-S when the mesh has symmetries),
    without the VSD / MSSD / MSPD it also computes (~100 ms a call)."""
    return adds(src.points, T_est, T_gt) if len(src.symmetries) > 1 else add(src.points, T_est, T_gt)


def render_frames(seq: RgbdSequence, bar=None) -> tuple[list, list[float]]:
    """Every frame of seq rendered up front (without its noise-free depth, which no method
    reads) -> (frames, render ms per frame)."""
    frames, ms = [], []
    for i in range(len(seq)):
        t0 = time.perf_counter()
        frames.append(dataclasses.replace(seq.frame(i), clean_depth=None))
        ms.append(round((time.perf_counter() - t0) * 1e3, 1))
        if bar is not None:
            bar.update(1)
    return frames, ms


def track_frames(seq: RgbdSequence, frames: Sequence, src: MeshSource, refiner: PoseRefiner, config: TrackerConfig,
                 seed: int, bar=None) -> dict:
    """A PoseTracker with config over seq's rendered frames from initial_pose -> per-frame lists
    {add_s_mm, adds_mm, status, score, ms, weak_dofs}."""
    return track_lockstep(seq, frames, src, refiner, {"": config}, seed, bar)[""]


def track_lockstep(seq: RgbdSequence, frames: Sequence, src: MeshSource, refiner: PoseRefiner,
                   configs: dict[str, TrackerConfig], seed: int, bar=None) -> dict[str, dict]:
    """One PoseTracker per config over the same frames in lockstep (each updates on frame k, in
    an order rotated from frame to frame, before any sees frame k + 1: a drift in CPU load falls
    on all alike) -> {name: track_frames' per-frame lists}."""
    names = list(configs)
    trackers = {v: PoseTracker(refiner, seq.mesh, seq.K, initial_pose(seq, seed), configs[v]) for v in names}
    kept = {v: [] for v in names}  # per frame (pose, status, score, weak_dofs, ms), not the TrackResult
    for i, fr in enumerate(frames):
        for v in names[i % len(names):] + names[:i % len(names)]:
            t0 = time.perf_counter()
            r = trackers[v].update(fr.rgb, fr.depth)
            kept[v].append((r.pose, r.status.value, round(float(r.score), 4), r.weak_dofs,
                            round((time.perf_counter() - t0) * 1e3, 2)))
        if bar is not None:
            bar.update(1)
    return {v: {"add_s_mm": [round(frame_add_s_m(src, k[0], fr.T_cam_obj) * 1e3, 3) for k, fr in zip(ks, frames)],
                "adds_mm": [round(adds(src.points, k[0], fr.T_cam_obj) * 1e3, 3) for k, fr in zip(ks, frames)],
                "status": [k[1] for k in ks], "score": [k[2] for k in ks], "weak_dofs": [k[3] for k in ks],
                "ms": [k[4] for k in ks]} for v, ks in kept.items()}


def run_sequence(seq: RgbdSequence, src: MeshSource, refiner: PoseRefiner, config: TrackerConfig, icp: IcpMethod | None,
                 seed: int, bar=None) -> dict:
    """Track seq with a PoseTracker and (icp given) frame-to-frame ICP from the same start ->
    per-frame lists {"scflow2": {add_s_mm, status, score, ms}, "icp": {add_s_mm, ms, failed},
    "render_ms", "visib"}. The frames are rendered first and each method runs over them alone,
    so an update's time is the tracker's own (no rendering or ICP between two updates)."""
    frames, render_ms = render_frames(seq, bar)
    out = {"render_ms": render_ms, "visib": [round(fr.visib_fract, 4) for fr in frames],
           "scflow2": track_frames(seq, frames, src, refiner, config, seed, bar)}
    if icp is not None:
        T_icp, out["icp"] = initial_pose(seq, seed), {"add_s_mm": [], "adds_mm": [], "ms": [], "failed": 0}
        for fr in frames:
            t0 = time.perf_counter()
            try:
                T_icp = np.asarray(icp(_frame(seq, fr, src), T_icp), np.float64)
            except Exception as exc:  # a failed frame keeps the previous pose, counted
                warnings.warn(f"icp failed on {seq.name} frame {fr.index}: {exc}", stacklevel=2)
                out["icp"]["failed"] += 1
            out["icp"]["ms"].append(round((time.perf_counter() - t0) * 1e3, 2))
            out["icp"]["add_s_mm"].append(round(frame_add_s_m(src, T_icp, fr.T_cam_obj) * 1e3, 3))
            out["icp"]["adds_mm"].append(round(adds(src.points, T_icp, fr.T_cam_obj) * 1e3, 3))
            if bar is not None:
                bar.update(1)
    return out


def summarise(seq: RgbdSequence, runs: dict) -> dict:
    """run_sequence's lists -> {method: sequence_metrics}."""
    out = {}
    for m in METHODS:
        if m in runs:
            r = runs[m]
            out[m] = sequence_metrics(np.asarray(r["add_s_mm"]) / 1e3, seq.mesh.diameter, seq.hidden, r.get("status"), r["ms"],
                                      adds_m=np.asarray(r["adds_mm"]) / 1e3 if "adds_mm" in r else None,
                                      weak_dofs=r.get("weak_dofs"))
    return out


# ---------------------------------------------------------------- targets and reports


def targets(results: dict) -> list[dict]:
    """The issue's targets, each {target, sequence, value, pass} (pass None: not measured, or a
    tie with ICP)."""
    rows = []
    for name, res in results.items():
        t, icp = res["scflow2"], res.get("icp")
        rows += [{"target": f"median update <= {TARGET_MEDIAN_MS:.0f} ms", "sequence": name, "value": f"{t['median_ms']:.1f} ms",
                  "pass": t["median_ms"] <= TARGET_MEDIAN_MS},
                 {"target": f"p99 update <= {TARGET_P99_MS:.0f} ms", "sequence": name, "value": f"{t['p99_ms']:.1f} ms",
                  "pass": t["p99_ms"] <= TARGET_P99_MS},
                 {"target": f"drift within {TARGET_DRIFT_MM:.0f} mm", "sequence": name, "value": _num(t["drift_mm"], 2, " mm"),
                  "pass": None if t["drift_mm"] is None else abs(t["drift_mm"]) <= TARGET_DRIFT_MM}]
        if name in TARGET_GOOD_SEQUENCES:
            rows.append({"target": f">= {100 * TARGET_GOOD:.0f} % frames ADD(-S) < {ADD_THRESHOLD} d", "sequence": name,
                         "value": _pct(t["share_good"]), "pass": t["share_good"] >= TARGET_GOOD})
        if "frames_to_lost" in t:
            rows += [{"target": f"lost within {TARGET_LOST_FRAMES} frames of the full occlusion", "sequence": name,
                      "value": _num(t["frames_to_lost"], 0, " frames"),
                      "pass": t["frames_to_lost"] is not None and t["frames_to_lost"] <= TARGET_LOST_FRAMES},
                     {"target": "no confident wrong pose while hidden", "sequence": name,
                      "value": f"{t['confident_wrong_hidden']} frames", "pass": t["confident_wrong_hidden"] == 0}]
        if icp is not None:
            tie = t["share_good"] == icp["share_good"]
            broken = f"; median ADD(-S) {_num(t['median_add_s_mm'], 1)} vs {_num(icp['median_add_s_mm'], 1)} mm"
            rows.append({"target": "more good frames than ICP", "sequence": name,
                         "value": f"{_pct(t['share_good'])} vs {_pct(icp['share_good'])}" + (f" (tie{broken})" if tie else ""),
                         "pass": None if tie else t["share_good"] > icp["share_good"]})
    return rows


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


def _num(x, d: int, unit: str = "") -> str:
    return "never" if x is None else f"{x:.{d}f}{unit}"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + ["| " + " | ".join(r) + " |" for r in rows]


def _method_table(data: dict, method: str) -> list[str]:
    rows = []
    for name, res in data["results"].items():
        if method not in res:
            continue
        m = res[method]
        rows.append([name, _pct(m["share_good"]), _pct(m.get("share_good_adds")),
                     _pct(m["share_good_tracking"]) if method == "scflow2" else "-",
                     _num(m["median_add_s_mm"], 1), _num(m["first_add_s_mm"], 1), _num(m["last_add_s_mm"], 1),
                     _num(m["drift_mm"], 2), _num(m["median_ms"], 1), _num(m["p99_ms"], 1), _num(m["first_ms"], 0),
                     _num(m.get("frames_to_lost"), 0) if "hidden_frames" in m and method == "scflow2" else "-",
                     _num(m.get("frames_to_relock"), 0) if "hidden_frames" in m else "-",
                     str(m["confident_wrong_hidden"]) if "hidden_frames" in m else "-", str(m["wrong_tracking_frames"]),
                     _pct(m.get("share_flagged")), str(m.get("wrong_unflagged", "-"))])
    return _table(["sequence", "good", "good by ADD-S", "good & tracking", "median ADD(-S) mm", "first-50 mm", "last-50 mm", "drift mm",
                   "median ms", "p99 ms", "frame-0 ms", "to lost", "to re-lock", "confident wrong (hidden)",
                   "tracking but wrong (visible)", "flagged weak", "wrong, unflagged"], rows)


def write_markdown(out: Path, data: dict) -> str:
    meta = data["meta"]
    lines = ["# Tracking: PoseTracker and frame-to-frame ICP on synthetic RGB-D sequences", "",
             f"Command: `{meta['command']}`  ",
             f"Date: {meta['date']}; model: `{meta['model']}`; TrackerConfig: `{json.dumps(meta['config'])}`; "
             f"{meta['frames']} frames a sequence at {meta['fps']:.0f} fps, {meta['size'][1]}x{meta['size'][0]}; seed {meta['seed']}; "
             f"start: the first frame's ground truth turned by {INIT_DEG:.0f} deg and moved by {INIT_MM:.0f} mm; "
             f"{meta['cpu_count']} CPU cores, 1-minute load average {meta['load_start']:.1f} at the start and "
             f"{meta['load_end']:.1f} at the end (other processes share the cores: times are noisy above 1 a core); "
             f"wall time {meta['wall_s']:.0f} s; peak memory {meta['peak_rss_mib']:.0f} MiB.{software_line(meta)}", "",
             f"good: ADD(-S) < {ADD_THRESHOLD} d (ADD-S for symmetric meshes), over the frames where the object is not fully "
             f"hidden; good by ADD-S: the same with ADD-S for every mesh (the shape's fit: blind to a turn about an axis "
             "the view cannot show, such as a mug's with its handle out of sight); "
             f"drift: mean ADD(-S) of the last {EDGE_FRAMES} frames minus the first {EDGE_FRAMES}'s; times: the "
             "update's wall time over frames rendered beforehand (nothing else runs between two updates), frame 0 "
             "(which prepares the mesh) apart; to lost: the k-th hidden frame is the first LOST; "
             "to re-lock: the k-th frame after the hidden stretch is the first good and TRACKING one; confident wrong: "
             "TRACKING with ADD(-S) >= 0.1 d on a hidden frame; flagged weak: TRACKING with directions the depth cannot "
             "observe (TrackResult.weak_dofs > 0), over the visible frames; wrong, unflagged: visible TRACKING frames "
             "not good and not flagged. ICP has no status (every frame counts as tracking).", "", "## Targets", ""]
    lines += _table(["target", "sequence", "value", "met"],
                    [[t["target"], t["sequence"], t["value"], {True: "yes", False: "**no**", None: "-"}[t["pass"]]]
                     for t in data["targets"]])
    lines += ["", "## scflow2 PoseTracker", ""] + _method_table(data, "scflow2")
    lines += ["", "## Open3D ICP, frame to frame (`bench/methods.py` IcpMethod from the previous frame's pose)", ""]
    lines += _method_table(data, "icp") if meta["icp_skipped"] is None else [f"Skipped: {meta['icp_skipped']}."]
    lines += ["", "## Sequences", "", "Peak speeds measured on the trajectory (object and camera in the world, and the "
              "object in the camera frame); visible: the smallest visible fraction outside the hidden stretch.", ""]
    lines += _table(["sequence", "mesh", "d mm", "object m/s, deg/s", "camera m/s, deg/s", "in camera m/s, deg/s",
                     "events", "min visible", "render ms"],
                    [[s["name"], s["mesh"], f"{s['diameter_m'] * 1e3:.0f}",
                      f"{s['peaks']['object_m_s']:.2f}, {s['peaks']['object_deg_s']:.0f}",
                      f"{s['peaks']['camera_m_s']:.2f}, {s['peaks']['camera_deg_s']:.0f}",
                      f"{s['peaks']['relative_m_s']:.2f}, {s['peaks']['relative_deg_s']:.0f}", s["events"],
                      f"{s['min_visib_fract']:.2f}", f"{s['render_ms']:.0f}"] for s in data["sequences"].values()])
    lines += ["", "![ADD(-S) over time](track.png)", ""]
    md = "\n".join(lines)
    (out / "track.md").write_text(md)
    return md


def plot(out: Path, data: dict) -> None:
    """ADD(-S) / d over time: one panel per method, one line per sequence, hidden frames shaded."""
    plt = pyplot()
    methods = [m for m in METHODS if any(m in r for r in data["per_frame"].values())]
    fig, axes = plt.subplots(len(methods), 1, figsize=(11, 3.6 * len(methods)), sharex=True, squeeze=False)
    for ax, m in zip(axes[:, 0], methods):
        for k, (name, pf) in enumerate(data["per_frame"].items()):
            if m not in pf:
                continue
            c = f"C{k}"
            d = data["sequences"][name]["diameter_m"] * 1e3
            y = np.maximum(np.asarray(pf[m]["add_s_mm"]) / d, 1e-4)
            ax.plot(y, color=c, lw=1, label=name)
            h = data["sequences"][name]["hidden_frames"]
            if h:
                ax.axvspan(h[0] - 0.5, h[1] - 0.5, color=c, alpha=0.15)
            if "status" in pf[m]:
                off = np.flatnonzero(np.asarray(pf[m]["status"]) != TrackStatus.TRACKING.value)
                ax.plot(off, np.full(len(off), 1.3e-4 * 1.25 ** k), "|", color=c, ms=4)
        ax.axhline(ADD_THRESHOLD, color="k", ls="--", lw=0.8)
        ax.set_yscale("log")
        ax.set_ylim(1e-4, 10)
        ax.set_ylabel("ADD(-S) / diameter")
        ax.set_title(f"{m}" + (": ticks at the bottom = frames not TRACKING; shaded = object fully hidden" if m == "scflow2" else ""))
        ax.legend(fontsize=7, ncol=4, loc="upper left")
    axes[-1, 0].set_xlabel("frame (30 fps)")
    fig.tight_layout()
    fig.savefig(out / "track.png", dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------- CLI


def tracker_config(text: str | None) -> TrackerConfig:
    """A TrackerConfig from JSON (a string or a file path) of its fields; None: the defaults."""
    if not text:
        return TrackerConfig()
    data = json.loads(Path(text).read_text() if Path(text).is_file() else text)
    unknown = sorted(set(data) - {f.name for f in dataclasses.fields(TrackerConfig)})
    if unknown:
        raise ValueError(f"--config: unknown TrackerConfig fields {unknown}")
    return TrackerConfig(**data)


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("benchmarks/tracking"), help="output folder")
    p.add_argument("--sequences", nargs="+", default=list(DEFAULT_SEQUENCES), choices=list(PROFILES),
                   help=f"profiles, one sequence each (default: {' '.join(DEFAULT_SEQUENCES)})")
    p.add_argument("--frames", type=int, default=300, help="frames a sequence (30 fps; default 300)")
    p.add_argument("--seed", type=int, default=0, help="seed of meshes, trajectories, noise and starts")
    p.add_argument("--no-icp", action="store_true", help="skip the Open3D ICP rows")
    p.add_argument("--config", default=None, help="TrackerConfig as JSON, or a JSON file (default: the defaults)")
    p.add_argument("--model", type=Path, default=None, help="model folder (default: the bundled model)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    if args.frames < 2:
        p.error("--frames must be >= 2")
    try:
        args.tracker_config = tracker_config(args.config)
    except (ValueError, TypeError) as exc:
        p.error(str(exc))
    return args


def _icp(skip: bool) -> tuple[IcpMethod | None, str | None]:
    if skip:
        return None, "--no-icp"
    try:
        return IcpMethod("point_to_plane"), None
    except ImportError as exc:
        reason = f"open3d is not importable ({exc}); install: apt-get install -y libusb-1.0-0; pip install open3d"
        print(f"warning: ICP rows skipped: {reason}", file=sys.stderr)
        return None, reason


def _sequence_info(seq: RgbdSequence, runs: dict) -> dict:
    h = np.flatnonzero(seq.hidden)
    p = seq.profile
    events = ", ".join(([f"{p.crossings} occluder crossings"] if p.crossings else [])
                       + ([f"hidden frames {h[0]}-{h[-1]}"] if len(h) else [])) or "-"
    return {"name": seq.name, "profile": dataclasses.asdict(p), "mesh": seq.mesh.name, "diameter_m": seq.mesh.diameter,
            "peaks": seq.peaks, "events": events, "hidden_frames": [int(h[0]), int(h[-1]) + 1] if len(h) else None,
            "min_visib_fract": float(min((v for v, hid in zip(runs["visib"], seq.hidden) if not hid), default=0.0)),
            "render_ms": float(np.median(runs["render_ms"]))}


def main(argv: Sequence[str] | None = None) -> dict:
    from tqdm import tqdm

    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    t_start, load_start = time.perf_counter(), os.getloadavg()[0]
    model = args.model or default_model_dir()
    refiner = PoseRefiner.from_onnx(model)
    icp, icp_skipped = _icp(args.no_icp)
    sources = profile_sources(args.sequences, args.seed)
    steps = 2 + (icp is not None)  # render, track, ICP
    bar = tqdm(total=len(args.sequences) * args.frames * steps, desc="tracking", disable=args.no_progress, file=sys.stderr)
    sequences, results, per_frame = {}, {}, {}
    for name, src in zip(args.sequences, sources):
        bar.set_description(name)
        seq = make_sequence(src.mesh, name, args.frames, args.seed, name=name)
        runs = run_sequence(seq, src, refiner, args.tracker_config, icp, args.seed, bar)
        sequences[name] = _sequence_info(seq, runs)
        results[name] = summarise(seq, runs)
        per_frame[name] = {"hidden": seq.hidden.astype(int).tolist(), "visib": runs["visib"],
                           **{m: runs[m] for m in METHODS if m in runs}}
    bar.close()
    args.out.mkdir(parents=True, exist_ok=True)
    meta = {"command": command_line(PROG, argv), "date": datetime.now().astimezone().isoformat(timespec="seconds"),
            "model": shown_path(model), "config": dataclasses.asdict(args.tracker_config), "frames": args.frames, "fps": 30.0,
            "size": [480, 640], "seed": args.seed, "sequences": list(args.sequences), "icp_skipped": icp_skipped,
            "cpu_count": os.cpu_count(), "load_start": load_start, "load_end": os.getloadavg()[0],
            "threads": refiner.graphs.threads, "wall_s": time.perf_counter() - t_start,
            "peak_rss_mib": peak_rss_mib(), "software": software()}
    data = {"meta": meta, "sequences": sequences, "results": results}
    data["targets"] = targets(results)
    data["per_frame"] = per_frame
    (args.out / "track.json").write_text(json.dumps(data, indent=1))
    md = write_markdown(args.out, data)
    plot(args.out, data)
    print(md)
    return data


if __name__ == "__main__":
    main()
