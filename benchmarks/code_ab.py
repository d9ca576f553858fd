"""Time the SDK of two revisions on the same refines, for changes that should only make it faster:
a process per revision, alternating (BASE, HEAD, BASE, HEAD, ...), so that the machine's drift falls on
both; each case's time is its best over the rounds. It also checks that both return the same poses.

    python benchmarks/code_ab.py BASE_REV [--rounds 4] [--n 12] [--reps 2] [--seed 1] [--out FILE.md]

BASE_REV is checked out into a temporary git worktree, and its `sdk/` is put first on the child's
PYTHONPATH (the data engine, the benchmark code and the bundled model are the working tree's; the
model folder must be the same in both). Cases: bench.latency's, N frames a level at L5 / L10 / L20 and
N paper-jitter starts (procedural meshes of the validation zoo), each refined once before it is timed,
then REPS times (best kept). Per group: the median refine of each revision, the ratio of the medians
and the median of the per-case ratios (HEAD / BASE).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def child(out: str, n: int, reps: int, seed: int) -> None:
    """Refine the cases with the scflow2 on the path; write [(group, best ms, pose)] to out."""
    from scflow2 import PoseRefiner, default_model_dir
    from scflow2_training.bench.frames import make_frames, zoo_sources
    from scflow2_training.bench.latency import build_cases, warm_up

    refiner = PoseRefiner.from_onnx(default_model_dir())
    frames = make_frames(zoo_sources(registry_cache=None), n, seed, False)
    cases = build_cases(frames, [5, 10, 20], n, n, seed)
    warm_up(refiner, frames, seed)
    rows = []
    for c in cases:
        refiner.refine(c.frame.rgb, c.frame.depth, c.frame.K, c.frame.mesh, c.T0)
        best = np.inf
        for _ in range(reps):
            t0 = time.perf_counter()
            res = refiner.refine(c.frame.rgb, c.frame.depth, c.frame.K, c.frame.mesh, c.T0)
            best = min(best, (time.perf_counter() - t0) * 1e3)
        rows.append((c.label, best, res.pose.tolist()))
    Path(out).write_text(json.dumps(rows))


def report(base: list[list], head: list[list], rev: str, head_rev: str, args) -> str:
    tb = np.min([[r[1] for r in run] for run in base], 0)
    th = np.min([[r[1] for r in run] for run in head], 0)
    labels = np.array([r[0] for r in base[0]])
    same = all(np.array_equal(np.array(a[2]), np.array(b[2])) for a, b in zip(base[0], head[0]))
    lines = [f"# Refine time of {head_rev} against {rev}", "",
             f"Command: `python benchmarks/code_ab.py {rev} --rounds {args.rounds} --n {args.n} --reps {args.reps} "
             f"--seed {args.seed}`; {len(labels)} cases, each the best of {args.reps} refines a round, best over "
             f"{args.rounds} rounds of alternating processes. Poses identical: {'yes' if same else '**no**'}.", "",
             "| cases | n | base p50 ms | head p50 ms | ratio of p50 | per-case ratio, median | per-case ratio, p10-p90 |",
             "|---|---|---|---|---|---|---|"]
    for g in dict.fromkeys(labels):
        m = labels == g
        r = th[m] / tb[m]
        lines.append(f"| {g} | {int(m.sum())} | {np.median(tb[m]):.1f} | {np.median(th[m]):.1f} | "
                     f"{np.median(th[m]) / np.median(tb[m]):.3f} | {np.median(r):.3f} | "
                     f"{np.percentile(r, 10):.2f}-{np.percentile(r, 90):.2f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("base", nargs="?", help="the revision to compare the working tree with")
    p.add_argument("--rounds", type=int, default=4, help="processes per revision (default 4)")
    p.add_argument("--n", type=int, default=12, help="frames a group (default 12)")
    p.add_argument("--reps", type=int, default=2, help="timed refines of a case a round (default 2)")
    p.add_argument("--seed", type=int, default=1, help="frame and start seed (default 1: held out)")
    p.add_argument("--out", help="write the table here as well")
    p.add_argument("--child", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        return child(args.child, args.n, args.reps, args.seed)
    if not args.base:
        p.error("BASE_REV is required")
    head_rev = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=ROOT, capture_output=True,
                              text=True, check=True).stdout.strip()
    with tempfile.TemporaryDirectory() as tmp:
        tree = Path(tmp) / "base"
        subprocess.run(["git", "worktree", "add", "--detach", "-q", str(tree), args.base], cwd=ROOT, check=True)
        try:
            runs: dict[str, list] = {"base": [], "head": []}
            for k in range(args.rounds):
                for side, sdk in (("base", tree / "sdk"), ("head", ROOT / "sdk")):
                    out = Path(tmp) / f"{side}_{k}.json"
                    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(sdk), os.environ.get("PYTHONPATH", "")])}
                    subprocess.run([sys.executable, __file__, "--child", str(out), "--n", str(args.n), "--reps",
                                    str(args.reps), "--seed", str(args.seed)], env=env, check=True)
                    runs[side].append(json.loads(out.read_text()))
                print(f"round {k + 1} of {args.rounds} done", flush=True)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=ROOT, check=False)
    text = report(runs["base"], runs["head"], args.base, head_rev, args)
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
