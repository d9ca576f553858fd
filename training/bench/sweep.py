"""The noise sweep and the iteration sweep: per-instance metrics, pooled aggregates (BOP AR
with a bootstrap interval), the runs over levels and methods, and the command line (`main`).

Conventions: metres, T_cam_obj (4, 4); AR and rates in [0, 1]; aggregate errors in deg / mm,
times in ms.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import warnings
from collections import defaultdict
from datetime import datetime
from pathlib import Path
from typing import Sequence

import numpy as np

from scflow2.bop import write_results_csv
from scflow2.refine.refiner import CHOSEN
from scflow2.metrics import (
    MSPD_REF_WIDTH_PX, MSPD_THETAS_PX, MSSD_THETAS, VSD_TAUS, VSD_THETAS, add, adds, average_recall, mspd, mssd,
    rotation_error_deg, sphere_projections_overlap, translation_error_m, vsd,
)

from .frames import (
    Frame, MeshSource, file_sources, frame_estimates, initial_poses, make_frames, paper_jitter_pose, write_initial_csv,
    zoo_sources,
)
from .methods import Method, Scflow2Method, build_methods, initial_method
from .protocol import (
    ADD_THRESHOLD, DEFAULT_METHODS, EXTRA_METHODS, DEFAULT_N, DEGRADED_MARGIN, FULL_SIZE, LEVELS, N_BOOTSTRAP, QUICK_LEVELS,
    QUICK_METHODS, QUICK_N, SWEEP_ITERATIONS, SWEEP_LEVEL,
)
from .bop_eval import main_bop
from .report import (
    command_line, peak_rss_mib, sanity_lines, shown_path, software, write_iteration_report, write_paper_jitter_report,
    write_sweep_report,
)

DESCRIPTION = ("Noise-level benchmark of pose refiners on full 640x480 synthetic RGB-D frames of novel meshes,\n"
               "and a before/after evaluation of a BOP results file.")


# ---------------------------------------------------------------- metrics


def evaluate_pose(frame: Frame, T_est: np.ndarray) -> dict:
    """Per-instance errors of T_est against frame.T_gt: vsd (10,) per tau, mssd_m (raw, no
    diameter shortcut), mspd_px, add_m, adds_m, add_s_m (ADD-S if the object has symmetries,
    else ADD), rot_err_deg, trans_err_m."""
    T_est = np.asarray(T_est, np.float64)
    diam, syms, pts = frame.diameter, frame.symmetries, frame.points
    if sphere_projections_overlap(T_est, frame.T_gt, 0.5 * diam) and T_est[2, 3] > 0:
        e_vsd = vsd(frame.render_depth(T_est), frame.gt_depth, frame.depth, frame.K, diam)
    else:
        e_vsd = np.ones(len(VSD_TAUS))
    sym = len(syms) > 1
    a = add(pts, T_est, frame.T_gt)
    a_s = adds(pts, T_est, frame.T_gt)
    return {
        "vsd": [float(x) for x in e_vsd],
        "mssd_m": mssd(pts, T_est, frame.T_gt, syms),
        "mspd_px": mspd(pts, frame.K, T_est, frame.T_gt, syms),
        "add_m": a, "adds_m": a_s, "add_s_m": a_s if sym else a,
        "rot_err_deg": rotation_error_deg(T_est, frame.T_gt),
        "trans_err_m": translation_error_m(T_est, frame.T_gt),
    }


def instance_ar(rec: dict, diameter: float, width: int = FULL_SIZE[1]) -> float:
    """The per-instance contribution to BOP AR: (mean VSD, MSSD, MSPD correctness) / 3."""
    v = np.mean(np.asarray(rec["vsd"])[:, None] < VSD_THETAS[None, :])
    m_err = math.inf if rec["trans_err_m"] >= diameter else rec["mssd_m"]
    m = np.mean(m_err < MSSD_THETAS * diameter)
    p = np.mean(rec["mspd_px"] < MSPD_THETAS_PX * width / MSPD_REF_WIDTH_PX)
    return float((v + m + p) / 3)


def aggregate(records: Sequence[dict], init_records: Sequence[dict] | None = None, width: int = FULL_SIZE[1],
              seed: int = 0) -> dict:
    """records: evaluate_pose dicts + 'diameter', 'time_s' (+ 'failed'); init_records: the same
    instances at the initial pose (improved / degraded rates) -> the aggregate numbers (AR in
    [0, 1], rates in [0, 1], errors in deg / mm, time in ms)."""
    diam = np.array([r["diameter"] for r in records])
    trans = np.array([r["trans_err_m"] for r in records])
    mssd_raw = np.array([r["mssd_m"] for r in records])
    mssd_rec = np.where(trans >= diam, np.inf, mssd_raw)  # the toolkit's shortcut
    ar = average_recall(np.array([r["vsd"] for r in records]), mssd_rec,
                        np.array([r["mspd_px"] for r in records]), diam, width)
    per = np.array([instance_ar(r, d, width) for r, d in zip(records, diam)])
    rng = np.random.default_rng(seed)
    boot = per[rng.integers(len(per), size=(N_BOOTSTRAP, len(per)))].mean(1)
    out = {
        "n": len(records), "ar": ar.ar, "ar_vsd": ar.ar_vsd, "ar_mssd": ar.ar_mssd, "ar_mspd": ar.ar_mspd,
        "ar_ci95": [float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))],
        "add_recall": float(np.mean(np.array([r["add_s_m"] for r in records]) < ADD_THRESHOLD * diam)),
        "median_rot_err_deg": float(np.median([r["rot_err_deg"] for r in records])),
        "median_trans_err_mm": float(np.median(trans) * 1000),
        "median_time_ms": float(np.median([r["time_s"] for r in records]) * 1000),
        "failures": int(sum(bool(r.get("failed")) for r in records)),
    }
    if init_records is not None:
        m0 = np.array([r["mssd_m"] for r in init_records])
        out["improved"] = float(np.mean(mssd_raw < m0))
        out["degraded"] = float(np.mean(mssd_raw > m0 + DEGRADED_MARGIN * diam))
    return out


def _call(method: Method, frame: Frame, T0: np.ndarray, name: str) -> tuple[np.ndarray, float, bool]:
    """Run one method; a method that raises (or returns a non-finite pose) counts as returning
    the initial pose, flagged 'failed'."""
    t0 = time.perf_counter()
    try:
        out = method(frame, np.array(T0))
        P, dt = out if isinstance(out, tuple) else (out, time.perf_counter() - t0)
        P = np.asarray(P, np.float64)
        if P.shape != (4, 4) or not np.all(np.isfinite(P)):
            raise ValueError(f"returned {P.shape} / non-finite pose")
        return P, float(dt), False
    except Exception as exc:  # a benchmark keeps going; the failure is counted and reported
        warnings.warn(f"{name} failed on instance {frame.index}: {type(exc).__name__}: {exc}", stacklevel=2)
        return np.asarray(T0, np.float64), time.perf_counter() - t0, True


# ---------------------------------------------------------------- the sweeps


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name.replace("+", "_plus_"))


def run_sweep(frames: Sequence[Frame], methods: dict[str, Method], levels: Sequence[float] = LEVELS, seed: int = 0,
              out: Path | None = None, progress: bool = True) -> dict:
    """Evaluate every method at every level on the same frames and initial poses. Writes
    init_LXX.csv (and estimates/<method>_LXX.csv) into `out` when given. -> {"aggregates":
    {method: {level: {...}}}, "instances": [per-instance records]}."""
    from tqdm import tqdm

    records: list[dict] = []
    agg: dict[str, dict[str, dict]] = {m: {} for m in methods}
    bar = tqdm(total=len(levels) * len(frames), desc="sweep", disable=not progress, file=sys.stderr)
    for L in levels:
        if out is not None:
            T0s = write_initial_csv(Path(out) / f"init_L{int(L):02d}.csv", frames, L, seed)
        else:
            T0s = initial_poses(frames, L, seed)
        per_method: dict[str, list[dict]] = defaultdict(list)
        poses: dict[str, list[np.ndarray]] = defaultdict(list)
        init_recs = []
        for f, T0 in zip(frames, T0s):
            r0 = {**evaluate_pose(f, T0), "diameter": f.diameter, "time_s": 0.0}
            init_recs.append(r0)
            for name, method in methods.items():
                if method is initial_method:
                    P, dt, failed = np.asarray(T0), 0.0, False
                    rec = dict(r0)
                else:
                    P, dt, failed = _call(method, f, T0, name)
                    rec = {**evaluate_pose(f, P), "diameter": f.diameter, "time_s": dt}
                rec.update(method=name, level=L, instance=f.index, mesh=f.name, failed=failed,
                           ar=instance_ar(rec, f.diameter, f.size[1]))
                per_method[name].append(rec)
                poses[name].append((P, dt))
                records.append(rec)
            bar.update(1)
        for name in methods:
            agg[name][str(L)] = aggregate(per_method[name], init_recs, frames[0].size[1] if frames else 640, seed)
            if out is not None:
                write_results_csv(Path(out) / "estimates" / f"{_slug(name)}_L{int(L):02d}.csv",
                                  frame_estimates(frames, [p for p, _ in poses[name]], [t for _, t in poses[name]]))
    bar.close()
    return {"aggregates": agg, "instances": records}


def run_paper_jitter(frames: Sequence[Frame], methods: dict[str, Method], seed: int = 0, progress: bool = True) -> dict:
    """Initial poses drawn like the paper's training jitter (sample.jitter_pose, SampleConfig()
    defaults: rotation N(0, 15 deg) per axis, translation N(0, (15, 15, 50) mm)) instead of a
    fixed level -> {"aggregates": {method: {... as run_sweep, + median_add_mm,
    median_add_ratio (refined / initial ADD per instance)}}, "instances": [...]}."""
    from tqdm import tqdm

    T0s = [paper_jitter_pose(f, seed) for f in frames]
    init_recs = [{**evaluate_pose(f, T0), "diameter": f.diameter, "time_s": 0.0} for f, T0 in zip(frames, T0s)]
    per_method: dict[str, list[dict]] = {}
    for name, method in tqdm(methods.items(), desc="paper jitter", disable=not progress, file=sys.stderr):
        recs = []
        for f, T0, r0 in zip(frames, T0s, init_recs):
            if method is initial_method:
                rec = dict(r0)
            else:
                P, dt, failed = _call(method, f, T0, name)
                rec = {**evaluate_pose(f, P), "diameter": f.diameter, "time_s": dt, "failed": failed}
            rec.update(method=name, instance=f.index, mesh=f.name)
            recs.append(rec)
        per_method[name] = recs
    agg = {}
    add0 = np.array([r["add_m"] for r in init_recs])
    for name, recs in per_method.items():
        a = aggregate(recs, init_recs, frames[0].size[1] if frames else 640, seed)
        add1 = np.array([r["add_m"] for r in recs])
        a.update(median_add_mm=float(np.median(add1) * 1000), median_add_ratio=float(np.median(add1 / np.maximum(add0, 1e-9))))
        agg[name] = a
    return {"aggregates": agg, "instances": [r for recs in per_method.values() for r in recs]}


def run_iteration_sweep(frames: Sequence[Frame], level: float = SWEEP_LEVEL, iterations: Sequence[int] = SWEEP_ITERATIONS,
                        model_dir: str | Path | None = None, seed: int = 0, out: Path | None = None,
                        progress: bool = True) -> dict:
    """AR and median time of scflow2 vs its iteration count, at one noise level (plus the
    'initial' row as iterations = 0)."""
    from scflow2 import PoseRefiner, RefinerConfig, default_model_dir

    refiner = PoseRefiner.from_onnx(Path(model_dir) if model_dir is not None else default_model_dir(),
                                    config=RefinerConfig(network_below=0.0))  # the network on every call: a row per count
    methods: dict[str, Method] = {"initial": initial_method}
    for k in iterations:
        methods[f"scflow2 x{k}"] = Scflow2Method(model_dir, k, refiner=refiner)
    res = run_sweep(frames, methods, (level,), seed, out, progress)
    rows = {0: res["aggregates"]["initial"][str(level)]}
    for k in iterations:
        rows[int(k)] = res["aggregates"][f"scflow2 x{k}"][str(level)]
    return {"level": level, "rows": {str(k): v for k, v in rows.items()}, "instances": res["instances"]}


# ---------------------------------------------------------------- CLI


def parse_args(argv: Sequence[str] | None = None, prog: str | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog=prog, description=DESCRIPTION,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("benchmarks/noise_sweep"), help="output folder")
    p.add_argument("--n", type=int, default=None, help=f"instances per level (default {DEFAULT_N}; --quick {QUICK_N})")
    p.add_argument("--seed", type=int, default=0, help="base seed of frames and initial poses")
    p.add_argument("--levels", type=float, nargs="+", default=None, help=f"noise levels, deg = mm (default {LEVELS})")
    p.add_argument("--methods", nargs="+", default=None, choices=DEFAULT_METHODS + EXTRA_METHODS,
                   help="rows (default: all but scflow2+mask, which is given the ground truth's visible mask)")
    p.add_argument("--model", type=Path, default=None, help="scflow2 model folder (default: the bundled model)")
    p.add_argument("--iterations", type=int, default=None, help="scflow2 iterations (default: the model's)")
    p.add_argument("--meshes", nargs="+", default=None, help="mesh files to use instead of the validation zoo")
    p.add_argument("--mesh-units", choices=("m", "mm"), default="m", help="units of --meshes")
    p.add_argument("--zoo", type=int, default=2000, help="procedural zoo size of build_zoo (as in training)")
    p.add_argument("--zoo-seed", type=int, default=0, help="zoo seed of build_zoo (as in training)")
    p.add_argument("--registry-cache", type=Path, default=Path("cache/meshes"), help="registry mesh cache (optional)")
    p.add_argument("--icp-tukey-k-mm", type=float, default=None, help="fixed Tukey k (default 2.5 x sensor sigma)")
    p.add_argument("--quick", action="store_true", help=f"CI size: n={QUICK_N}, levels {QUICK_LEVELS}, {QUICK_METHODS}")
    p.add_argument("--iteration-sweep", action="store_true", help="AR / time vs scflow2 iterations at one level")
    p.add_argument("--paper-jitter", action="store_true",
                   help="initial poses drawn like the paper's training jitter instead of the levels")
    p.add_argument("--sweep-iterations", type=int, nargs="+", default=list(SWEEP_ITERATIONS))
    p.add_argument("--sweep-level", type=float, default=SWEEP_LEVEL)
    p.add_argument("--no-symmetries", action="store_true",
                   help="MSSD / MSPD / ADD-S with the identity only (default: each mesh's symmetries, found by "
                        "aligning it with itself, bench/symmetry.py)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p.parse_args(argv)


def _registry_cache(path: Path | None) -> Path | None:
    """--registry-cache as given when it exists, else the repository's cache/meshes, else None."""
    if path is not None and Path(path).exists():
        return Path(path)
    repo_cache = Path(__file__).resolve().parents[2] / "cache" / "meshes"
    return repo_cache if path == Path("cache/meshes") and repo_cache.exists() else None


def _level_list(levels) -> list:
    return [int(L) if float(L).is_integer() else float(L) for L in levels]


def _mesh_sources(args: argparse.Namespace) -> tuple[list[MeshSource], str]:
    """The meshes of --meshes, else the validation split of the training zoo -> (sources, description)."""
    if args.meshes:
        return file_sources(args.meshes, args.mesh_units), f"{len(args.meshes)} user files"
    cache = _registry_cache(args.registry_cache)
    sources = zoo_sources(args.zoo, args.zoo_seed, cache)
    mesh_desc = (f"validation split of build_zoo({args.zoo}, {args.zoo_seed}, {cache}): {len(sources)} novel meshes"
                 + ("" if cache else " (procedural only: no registry cache)"))
    return sources, mesh_desc


def _run_meta(args: argparse.Namespace, command: str, n: int, levels: list, mesh_desc: str,
              frames: Sequence[Frame]) -> dict:
    """The report's facts of this run: command, date, model, sizes, seeds and every frame."""
    from scflow2 import default_model_dir

    model = args.model or default_model_dir()
    return {"command": command,
            "date": datetime.now().astimezone().isoformat(timespec="seconds"), "model": shown_path(model),
            "iterations": args.iterations if args.iterations is not None else "model default",
            "n": n, "seed": args.seed, "meshes": mesh_desc, "levels": levels,
            "symmetries": "identity only" if args.no_symmetries else "found (bench/symmetry.py)",
            "symmetric_instances": sum(len(f.symmetries) > 1 for f in frames), "software": software(),
            "frames": [{"instance": f.index, "mesh": f.name, "obj_id": f.obj_id, "diameter_m": f.diameter,
                        "K": f.K.tolist(), "T_gt": f.T_gt.tolist(), "occlusion": f.occlusion,
                        "visib_fract": f.visib_fract} for f in frames]}


def selection_rates(methods: dict[str, Method]) -> dict:
    """Per scflow2-based row and level: how often the refiner returned the initial, network,
    polished or registered pose, and how often the divergence guard fired (status 'diverged')."""
    out = {}
    for name, m in methods.items():
        outcomes = getattr(m, "outcomes", None)
        if not outcomes:
            continue
        out[name] = {}
        for level, rows in sorted(outcomes.items()):
            chosen = [c for c, _ in rows]
            out[name][level] = {k: chosen.count(k) / len(rows) for k in CHOSEN}
            out[name][level]["guard"] = sum(st == "diverged" for _, st in rows) / len(rows)
    return out


def selection_overall(methods: dict[str, Method]) -> dict:
    """selection_rates over all levels together: {method: {chosen: share, "guard": share}}."""
    out = {}
    for name, m in methods.items():
        rows = [r for rows in getattr(m, "outcomes", {}).values() for r in rows]
        if rows:
            out[name] = {k: sum(c == k for c, _ in rows) / len(rows) for k in CHOSEN}
            out[name]["guard"] = sum(st == "diverged" for _, st in rows) / len(rows)
    return out


def main(argv: Sequence[str] | None = None, prog: str | None = None, extra_methods: dict[str, Method] | None = None) -> dict:
    """Run the noise sweep (or --iteration-sweep); `bop` as the first argument runs main_bop.
    extra_methods: more rows (name -> callable(frame, T_init) -> pose) added to the standard ones."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "bop":
        return main_bop(argv[1:], prog=f"{prog or 'python -m scflow2_training.bench_noise'} bop")
    args = parse_args(argv, prog)
    t_start = time.perf_counter()
    n = args.n if args.n is not None else (QUICK_N if args.quick else DEFAULT_N)
    levels = _level_list(args.levels or (QUICK_LEVELS if args.quick else LEVELS))
    names = args.methods or list(QUICK_METHODS if args.quick else DEFAULT_METHODS)
    progress = not args.no_progress
    args.out.mkdir(parents=True, exist_ok=True)
    sources, mesh_desc = _mesh_sources(args)
    frames = make_frames(sources, n, args.seed, progress, symmetries=not args.no_symmetries)
    meta = _run_meta(args, command_line(prog or "python -m scflow2_training.bench_noise", argv), n, levels,
                     mesh_desc, frames)
    write_results_csv(args.out / "gt.csv", frame_estimates(frames, [f.T_gt for f in frames]))
    if args.iteration_sweep:
        res = run_iteration_sweep(frames, args.sweep_level, args.sweep_iterations, args.model, args.seed, None, progress)
        meta.update(wall_s=time.perf_counter() - t_start, peak_rss_mib=peak_rss_mib(), iterations="swept")
        write_iteration_report(args.out, res, meta)
        print((args.out / "iteration_sweep.md").read_text())
        return res
    icp_kwargs = {"tukey_k_m": args.icp_tukey_k_mm / 1000} if args.icp_tukey_k_mm else None
    methods = build_methods(names, args.model, args.iterations, icp_kwargs)
    methods.update(extra_methods or {})
    meta["methods"] = list(methods)
    meta["skipped"] = [m for m in names if m not in methods]
    if args.paper_jitter:
        res = run_paper_jitter(frames, methods, args.seed, progress)
        res["selection"] = selection_overall(methods)
        meta.update(wall_s=time.perf_counter() - t_start, peak_rss_mib=peak_rss_mib(), levels="paper jitter")
        write_paper_jitter_report(args.out, res, meta)
        print((args.out / "paper_jitter.md").read_text())
        return res
    res = run_sweep(frames, methods, levels, args.seed, args.out, progress)
    res["selection"] = selection_rates(methods)
    meta.update(wall_s=time.perf_counter() - t_start, peak_rss_mib=peak_rss_mib())
    write_sweep_report(args.out, res, meta)
    if "initial" in res["aggregates"]:
        print("sanity check, 'initial' vs the paper's Initialization row (AR x 100):")
        print("\n".join(sanity_lines(res["aggregates"]["initial"])))
    print(f"wrote {args.out / 'noise_sweep.md'} ({meta['wall_s']:.0f} s, peak {meta['peak_rss_mib']:.0f} MiB)")
    return res
