"""Time the SDK of another revision against the working tree's on the same refines, in one process:
BASE_REV's `sdk/scflow2` is unpacked as the package `scflow2_base` (the SDK's own imports are relative),
both refiners share onnxruntime's thread pool, and each case is refined by both in turn, the order
alternating, so that the machine's drift falls on both alike. For changes that should only make the
SDK faster: it also says whether both return the same results (pose, score, confidence, status and
chosen candidate).

    python benchmarks/code_ab.py BASE_REV [--n 12] [--reps 3] [--seed 1] [--bop DATASET RESULTS] [--out FILE.md]

Cases: bench.latency's, N frames a level at L5 / L10 / L20 and N paper-jitter starts (procedural
meshes of the validation zoo; the bundled model of the working tree for both); with --bop, each
estimate of a BOP results file instead, refined alone (group "bop"). Each case is refined once by
both before it is timed, then REPS times by each (best kept). Per group: the median refine of each,
the ratio of the medians and the per-case ratios (HEAD / BASE).
"""

from __future__ import annotations

import argparse
import importlib
import io
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

import scflow2.refine.graphs as head_graphs
from scflow2 import PoseRefiner, default_model_dir
from scflow2.bop import BopDataset, read_results_csv
from scflow2_training.bench.bop_eval import bop_models
from scflow2_training.bench.frames import make_frames, zoo_sources
from scflow2_training.bench.latency import build_cases

ROOT = Path(__file__).resolve().parents[1]


def load_base(rev: str, folder: Path):
    """BASE_REV's sdk/scflow2 as the package scflow2_base (unpacked under folder)."""
    data = subprocess.run(["git", "archive", rev, "sdk/scflow2"], cwd=ROOT, capture_output=True, check=True).stdout
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        tar.extractall(folder, filter="data")
    (folder / "sdk" / "scflow2").rename(folder / "scflow2_base")
    sys.path.insert(0, str(folder))
    base = importlib.import_module("scflow2_base")
    # onnxruntime's thread pool is per process: the base's sessions use it as the head's do
    importlib.import_module("scflow2_base.refine.graphs")._SHARED_POOL["ready"] = head_graphs._SHARED_POOL["ready"]
    return base


def as_base_mesh(base, mesh, cache: dict):
    """The same mesh prepared by the base package (its own BVH and cached geometry, the same diameter)."""
    if id(mesh) not in cache:
        cache[id(mesh)] = base.PreparedMesh(mesh.trimesh, appearance=mesh.appearance, name=mesh.name, diameter=mesh.diameter)
    return cache[id(mesh)]


def outcome(res) -> tuple:
    """What both revisions must agree on: the pose, score, confidence, status and chosen candidate."""
    return res.pose.tobytes(), res.score, res.confidence, str(res.status.value), str(res.chosen.value)


def git(*cmd: str) -> str:
    return subprocess.run(["git", *cmd], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()


def bop_cases(dataset: str, results: str) -> list[SimpleNamespace]:
    """Each estimate of a BOP results file as a case (label "bop"; frame: rgb, depth, K, mesh)."""
    ds, estimates = BopDataset(dataset), read_results_csv(results)
    meshes = bop_models(ds, sorted({e.obj_id for e in estimates})).meshes  # as the BOP benchmark prepares them
    cases = []
    for e in estimates:
        frame = SimpleNamespace(rgb=ds.rgb(e.scene_id, e.im_id), depth=ds.depth(e.scene_id, e.im_id),
                                K=ds.camera(e.scene_id, e.im_id), mesh=meshes[e.obj_id])
        cases.append(SimpleNamespace(label="bop", frame=frame, T0=e.T_cam_obj))
    return cases


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("base", help="the revision to compare the working tree with")
    p.add_argument("--n", type=int, default=12, help="frames a group (default 12)")
    p.add_argument("--reps", type=int, default=3, help="timed refines of a case by each (default 3)")
    p.add_argument("--seed", type=int, default=1, help="frame and start seed (default 1: held out)")
    p.add_argument("--bop", nargs=2, metavar=("DATASET", "RESULTS"), help="a BOP dataset folder and a results CSV")
    p.add_argument("--out", help="write the table here as well")
    args = p.parse_args(argv)
    head_rev = git("describe", "--always") + ("-dirty" if git("status", "--porcelain", "--", "sdk") else "")  # the SDK's state
    args.base_commit = git("rev-parse", "--short", args.base)
    head = PoseRefiner.from_onnx(default_model_dir())
    cases = bop_cases(*args.bop) if args.bop else build_cases(
        make_frames(zoo_sources(registry_cache=None), args.n, args.seed, False), [5, 10, 20], args.n, args.n, args.seed)
    if not cases:
        raise SystemExit("no cases to time (an empty results file?)")
    with tempfile.TemporaryDirectory() as tmp:
        base_pkg = load_base(args.base, Path(tmp))
        base = base_pkg.PoseRefiner.from_onnx(default_model_dir())
        meshes: dict = {}
        rows = []  # (group, base ms, head ms, the same results)
        for k, c in enumerate(cases):
            f = c.frame
            sides = {"base": (base, as_base_mesh(base_pkg, f.mesh, meshes)), "head": (head, f.mesh)}
            first = {name: outcome(r.refine(f.rgb, f.depth, f.K, m, c.T0)) for name, (r, m) in sides.items()}
            best = {"base": np.inf, "head": np.inf}
            for rep in range(args.reps):
                for name in (("base", "head") if (k + rep) % 2 == 0 else ("head", "base")):
                    r, m = sides[name]
                    t0 = time.perf_counter()
                    r.refine(f.rgb, f.depth, f.K, m, c.T0)
                    best[name] = min(best[name], (time.perf_counter() - t0) * 1e3)
            rows.append((c.label, best["base"], best["head"], first["base"] == first["head"]))
    text = report(rows, args, head_rev)
    print(text)
    if args.out:
        Path(args.out).write_text(text)


def row(group: str, tb: np.ndarray, th: np.ndarray) -> str:
    r = th / tb
    return (f"| {group} | {len(tb)} | {np.median(tb):.1f} | {np.median(th):.1f} | {np.median(th) / np.median(tb):.3f} | "
            f"{tb.mean():.1f} | {th.mean():.1f} | {np.median(r):.3f} | {np.percentile(r, 10):.2f}-{np.percentile(r, 90):.2f} |")


def report(rows, args, head_rev: str) -> str:
    labels = np.array([r[0] for r in rows])
    tb, th = np.array([r[1] for r in rows]), np.array([r[2] for r in rows])
    same = sum(r[3] for r in rows)
    lines = [f"# Refine time of {head_rev} against {args.base} ({args.base_commit})", "",
             f"Command: `python benchmarks/code_ab.py {args.base} --n {args.n} --reps {args.reps} --seed {args.seed}"
             + (f" --bop {' '.join(args.bop)}" if args.bop else "") + "`; "
             f"{len(rows)} cases, each refined {args.reps} times by both in turn (best kept); the same pose, score, "
             f"confidence, status and chosen candidate on {same} of {len(rows)}.", "",
             "| cases | n | base p50 ms | head p50 ms | ratio of p50 | base mean ms | head mean ms | per-case ratio, median | per-case ratio, p10-p90 |",
             "|---|---|---|---|---|---|---|---|---|"]
    for g in dict.fromkeys(labels):
        m = labels == g
        lines.append(row(g, tb[m], th[m]))
    lines.append(row("all", tb, th))
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
