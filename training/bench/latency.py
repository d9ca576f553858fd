"""Latency benchmark of `PoseRefiner.refine` on the noise sweep's frames (640x480, novel meshes,
same seeds and initial poses), with Open3D ICP on the same cases in the same run:

    python -m scflow2_training.bench.latency --out benchmarks/latency [--n 24] [--seed 1]
    python -m scflow2_training.bench.latency --out DIR --baseline-model BEFORE_DIR [--baseline-config JSON]
    python -m scflow2_training.bench.latency --compare BEFORE.json AFTER.json [--out DIR]

Per case (a noise level's instance, or a paper-jitter instance): the warm refine (every mesh was
prepared and refined once from another start before any timing), timed as the wall time of the
call, with its stage times (`RefineResult.timings_ms`), its `chosen` and the rows the three graphs
ran; ICP from the same start; the first refine of a newly built `PreparedMesh` of the same mesh
(its build timed apart); ADD(-S) and BOP AR of each pose. Aggregates and reports:
latency_report.py; graph FLOPs: flops.py. Times in ms, poses (4, 4) T_cam_obj in metres.
With --baseline-model (or --baseline-config) a second refiner refines every case in the same run,
the two alternating which goes first case by case; its report is latency_before.json / .md and
latency_compare.md the before / after table (ICP runs once a case and is shared).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
import warnings
from datetime import datetime
from pathlib import Path
from typing import Sequence

import numpy as np
import trimesh

from scflow2 import PoseRefiner, RefinerConfig, default_model_dir
from scflow2.geometry.se3 import perturb_pose
from scflow2.render import PreparedMesh

from .flops import graph_cost, numpy_matmul_peak_gflops
from .frames import Frame, initial_poses, make_frames, paper_jitter_pose, zoo_sources
from .methods import IcpMethod
from .report import command_line, peak_rss_mib, shown_path, software
from .sweep import evaluate_pose, instance_ar

LATENCY_LEVELS = (5, 10, 20, 50)
DEFAULT_N = 24
PAPER = "paper"  # the label of the paper-jitter cases
WARMUP_TAG = 271_828  # warm-up start of a mesh: perturb_pose(T_gt, 10 deg, 10 mm, default_rng([seed, WARMUP_TAG, i]))
WARMUP_LEVEL = 10
PROG = "python -m scflow2_training.bench.latency"


class CountingSession:
    """An onnxruntime session that counts the batch rows it has run (the first feed's first dim)."""

    def __init__(self, session):
        self.session, self.rows = session, 0

    def run(self, output_names, feeds, *args, **kwargs):
        self.rows += int(np.shape(next(iter(feeds.values())))[0]) if feeds else 0
        return self.session.run(output_names, feeds, *args, **kwargs)

    def __getattr__(self, name):
        return getattr(self.session, name)


def count_graph_rows(refiner: PoseRefiner) -> dict[str, CountingSession]:
    """Wrap the refiner's graph sessions in place (a counter per graph); {} when it has none."""
    sessions = getattr(refiner.graphs, "sessions", None)
    if not isinstance(sessions, dict):
        return {}
    for g, s in list(sessions.items()):
        if not isinstance(s, CountingSession):
            sessions[g] = CountingSession(s)
    return dict(sessions)


def config_from_json(text: str | None) -> RefinerConfig:
    """A RefinerConfig from JSON (a string or a file path): top-level fields, nested configs
    (guard, selection) as objects of their own fields. None: the defaults."""
    if not text:
        return RefinerConfig()
    data = json.loads(Path(text).read_text() if Path(text).is_file() else text)
    kw = {}
    for f in dataclasses.fields(RefinerConfig):
        if f.name in data:
            default = getattr(RefinerConfig(), f.name)
            v = data.pop(f.name)
            kw[f.name] = type(default)(**v) if dataclasses.is_dataclass(default) and isinstance(v, dict) else v
    if data:
        raise ValueError(f"--config: unknown RefinerConfig fields {sorted(data)}")
    return RefinerConfig(**kw)


@dataclasses.dataclass
class Case:
    label: str  # "L5" .. "L50", or PAPER
    frame: Frame
    T0: np.ndarray


def build_cases(frames: Sequence[Frame], levels: Sequence[int], n: int, paper_n: int, seed: int) -> list[Case]:
    """The level cases (the first n frames, initial_poses as the noise sweep), then paper jitter
    (the first paper_n frames, paper_jitter_pose)."""
    cases = [Case(f"L{L}", f, T0) for L in levels for f, T0 in zip(frames[:n], initial_poses(frames[:n], L, seed))]
    return cases + [Case(PAPER, f, paper_jitter_pose(f, seed)) for f in frames[:paper_n]]


def warm_up(refiner: PoseRefiner, frames: Sequence[Frame], seed: int) -> int:
    """Refine each distinct mesh once from a start that no case uses -> the number of meshes."""
    seen: set[int] = set()
    for f in frames:
        if id(f.mesh) not in seen:
            seen.add(id(f.mesh))
            T = perturb_pose(f.T_gt, WARMUP_LEVEL, WARMUP_LEVEL / 1000, np.random.default_rng([seed, WARMUP_TAG, f.index]))
            refiner.refine(f.rgb, f.depth, f.K, f.mesh, T)
    return len(seen)


def fresh_mesh(mesh: PreparedMesh) -> PreparedMesh:
    """A new PreparedMesh of the same geometry and appearance (nothing built lazily yet)."""
    return PreparedMesh(trimesh.Trimesh(mesh.vertices.copy(), mesh.faces.copy(), process=False),
                        appearance=mesh.appearance, name=mesh.name)


def _timed_refine(refiner: PoseRefiner, frame: Frame, mesh, T0: np.ndarray, counters: dict) -> tuple:
    """-> (RefineResult, wall ms, {graph: rows run})."""
    before = {g: c.rows for g, c in counters.items()}
    t0 = time.perf_counter()
    res = refiner.refine(frame.rgb, frame.depth, frame.K, mesh, T0)
    ms = (time.perf_counter() - t0) * 1e3
    return res, ms, {g: c.rows - before[g] for g, c in counters.items()}


def _outcome(res, ms: float, rows: dict) -> dict:
    out = {"ms": ms, "timings_ms": dict(res.timings_ms), "chosen": getattr(res.chosen, "value", res.chosen), "status": res.status.value,
           "score": float(res.score), "iterations": max(len(res.poses) - 1, 0), "graph_rows": rows}
    skipped = getattr(res, "budget_skipped", None)
    if skipped is not None:
        out["budget_skipped"] = list(skipped)
    return out


def _accuracy(frame: Frame, T: np.ndarray) -> dict:
    rec = {**evaluate_pose(frame, T), "diameter": frame.diameter}
    rec["ar"] = instance_ar(rec, frame.diameter, frame.size[1])
    return rec


def run_case(refiner: PoseRefiner, icp: IcpMethod | None, case: Case, repeats: int, counters: dict) -> dict:
    """One case: the warm refine (repeats times; the case's time is their median), ICP from the
    same start, the first refine of a fresh PreparedMesh, and the accuracy of each pose."""
    f, T0 = case.frame, np.array(case.T0)
    runs = [_timed_refine(refiner, f, f.mesh, T0, counters) for _ in range(repeats)]
    res, _, rows = runs[-1]
    times = [ms for _, ms, _ in runs]
    rec = {"label": case.label, "instance": f.index, "mesh": f.name, "diameter_m": f.diameter,
           "scflow2": {**_outcome(res, float(np.median(times)), rows), "ms_repeats": times,
                       "accuracy": _accuracy(f, res.pose)},
           "initial": {"accuracy": _accuracy(f, T0)}}
    if icp is not None:
        t0 = time.perf_counter()
        try:
            P = np.asarray(icp(f, T0), np.float64)
        except Exception as exc:  # counted as returning the start, as the noise sweep does
            warnings.warn(f"icp failed on {case.label} instance {f.index}: {exc}", stacklevel=2)
            P = T0
        rec["icp"] = {"ms": (time.perf_counter() - t0) * 1e3, "accuracy": _accuracy(f, P)}
    t0 = time.perf_counter()
    mesh = refiner.prepare_mesh(fresh_mesh(f.mesh))  # built now (PreparedMesh.warm), not in the first refine
    prepare_ms = (time.perf_counter() - t0) * 1e3
    res1, ms1, rows1 = _timed_refine(refiner, f, mesh, T0, counters)
    rec["first"] = {**_outcome(res1, ms1, rows1), "prepare_ms": prepare_ms}
    return rec


def graph_costs(refiner: PoseRefiner) -> dict[str, dict]:
    """FLOPs at batch 1 of each graph file of the refiner's model folder (manifest names)."""
    out = {}
    for g, spec in refiner.manifest.graphs.items():
        c = graph_cost(refiner.folder / spec.file)
        out[g] = {"file": spec.file, "flops": c.flops, "macs": c.macs, "by_op": c.by_op}
    return out


def run(frames: Sequence[Frame], refiner: PoseRefiner, levels: Sequence[int], n: int, paper_n: int, seed: int,
        repeats: int = 1, icp: bool = True, progress: bool = True, baseline: PoseRefiner | None = None) -> dict:
    """Warm up, then every case in order -> {"records", "icp_skipped" (None or the reason),
    "meshes_warmed", "baseline_records" (with a baseline refiner: its records of the same cases,
    the two refiners alternating which goes first)}."""
    from tqdm import tqdm

    icp_method, icp_skipped = None, None
    if icp:
        try:
            icp_method = IcpMethod("point_to_plane")
        except ImportError as exc:
            icp_skipped = (f"open3d is not importable ({exc}); install: apt-get install -y libusb-1.0-0; "
                           "pip install open3d")
            print(f"warning: ICP rows skipped: {icp_skipped}", file=sys.stderr)
    else:
        icp_skipped = "--no-icp"
    refiners = [refiner] + ([baseline] if baseline is not None else [])
    counters = [count_graph_rows(r) for r in refiners]
    cases = build_cases(frames, levels, n, paper_n, seed)
    warmed = warm_up(refiner, frames[:max(n, paper_n)], seed)
    if baseline is not None:
        warm_up(baseline, frames[:max(n, paper_n)], seed)
    records: list[list[dict]] = [[] for _ in refiners]
    for i, c in enumerate(tqdm(cases, desc="latency", disable=not progress, file=sys.stderr)):
        first, *rest = list(range(len(refiners)))[::(-1) ** i]  # who goes first alternates case by case
        done = {first: run_case(refiners[first], icp_method, c, repeats, counters[first])}
        for j in rest:  # the same start: ICP's result is shared
            done[j] = run_case(refiners[j], None, c, repeats, counters[j])
            if "icp" in done[first]:
                done[j]["icp"] = done[first]["icp"]
        for j, rec in done.items():
            records[j].append(rec)
    out = {"records": records[0], "icp_skipped": icp_skipped, "meshes_warmed": warmed}
    if baseline is not None:
        out["baseline_records"] = records[1]
    return out


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog=PROG, description="\n\n".join(__doc__.split("\n\n")[:2]),
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=None, help="output folder (required unless --compare)")
    p.add_argument("--n", type=int, default=DEFAULT_N, help=f"instances per noise level (default {DEFAULT_N})")
    p.add_argument("--seed", type=int, default=1, help="base seed of frames and initial poses, as the noise sweep's (default 1)")
    p.add_argument("--levels", type=int, nargs="*", default=list(LATENCY_LEVELS), help=f"noise levels, deg = mm (default {' '.join(map(str, LATENCY_LEVELS))})")
    p.add_argument("--paper-n", type=int, default=DEFAULT_N, help=f"paper-jitter instances (default {DEFAULT_N}; 0: none)")
    p.add_argument("--repeats", type=int, default=1, help="warm refines per case (its time: their median)")
    p.add_argument("--no-icp", action="store_true", help="skip the Open3D ICP rows")
    p.add_argument("--model", type=Path, default=None, help="model folder (default: the bundled model)")
    p.add_argument("--config", default=None, help="RefinerConfig as JSON, or a JSON file (default: the defaults)")
    p.add_argument("--registry-cache", type=Path, default=None, help="registry mesh cache to add to the zoo")
    p.add_argument("--no-symmetries", action="store_true", help="ADD-S / MSSD with the identity only")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--baseline-model", type=Path, default=None,
                   help="a second model folder refining the same cases in the same run (the 'before')")
    p.add_argument("--baseline-config", default=None,
                   help="RefinerConfig of the baseline as JSON or a JSON file (default: --config's)")
    p.add_argument("--compare", type=Path, nargs=2, metavar=("BEFORE", "AFTER"), default=None,
                   help="print a before / after table of two latency.json (written to --out when given)")
    args = p.parse_args(argv)
    if args.compare is None and args.out is None:
        p.error("--out is required (unless --compare)")
    if args.compare is not None and (args.baseline_model or args.baseline_config):
        p.error("--compare reads two reports; --baseline-model / --baseline-config make them in one run")
    if args.repeats < 1 or args.n < 0 or args.paper_n < 0:
        p.error("--repeats must be >= 1, --n and --paper-n >= 0")
    return args


def main(argv: Sequence[str] | None = None) -> dict:
    from .latency_report import compare_markdown, summarise, write_compare, write_report

    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    if args.compare:
        before, after = (json.loads(Path(p).read_text()) for p in args.compare)
        md = compare_markdown(before, after, *(str(p) for p in args.compare))
        if args.out:
            write_compare(args.out, md)
        print(md)
        return {"before": before, "after": after, "markdown": md}
    t_start = time.perf_counter()
    model = args.model or default_model_dir()
    config = config_from_json(args.config)
    refiner = PoseRefiner.from_onnx(model, config=config)
    paired = args.baseline_model is not None or args.baseline_config is not None
    base_model = args.baseline_model or model
    base_config = config_from_json(args.baseline_config) if args.baseline_config is not None else config
    baseline = PoseRefiner.from_onnx(base_model, config=base_config) if paired else None
    sources = zoo_sources(registry_cache=args.registry_cache)
    frames = make_frames(sources, max(args.n, args.paper_n), args.seed, not args.no_progress,
                         symmetries=not args.no_symmetries)
    res = run(frames, refiner, args.levels, args.n, args.paper_n, args.seed, args.repeats, not args.no_icp,
              not args.no_progress, baseline)
    costs = graph_costs(refiner)
    meta = {"command": command_line(PROG, argv), "date": datetime.now().astimezone().isoformat(timespec="seconds"),
            "model": shown_path(model), "config": dataclasses.asdict(config), "n": args.n, "paper_n": args.paper_n,
            "seed": args.seed, "levels": list(args.levels), "repeats": args.repeats,
            "meshes": f"validation split of build_zoo(2000, 0, {args.registry_cache}): {len(sources)} novel meshes",
            "symmetries": not args.no_symmetries, "threads": refiner.graphs.threads,
            "meshes_warmed": res["meshes_warmed"], "icp_skipped": res["icp_skipped"],
            "numpy_peak_gflops": numpy_matmul_peak_gflops(), "wall_s": time.perf_counter() - t_start,
            "peak_rss_mib": peak_rss_mib(), "software": software()}
    if paired:
        meta["paired_with"] = {"model": shown_path(base_model), "config": dataclasses.asdict(base_config)}
    out = {"meta": meta, "graphs": costs, "aggregates": summarise(res["records"], costs), "records": res["records"]}
    md = write_report(args.out, out)
    if paired:
        base_costs = graph_costs(baseline)
        bmeta = {**meta, "model": shown_path(base_model), "config": dataclasses.asdict(base_config),
                 "paired_with": {"model": shown_path(model), "config": dataclasses.asdict(config)}}
        before = {"meta": bmeta, "graphs": base_costs, "aggregates": summarise(res["baseline_records"], base_costs),
                  "records": res["baseline_records"]}
        write_report(args.out, before, "latency_before", plot_it=False)
        cmp = compare_markdown(before, out, str(args.out / "latency_before.json"), str(args.out / "latency.json"))
        write_compare(args.out, cmp)
        md += "\n" + cmp
        out["before"] = before
    print(md)
    return out


if __name__ == "__main__":
    main()
