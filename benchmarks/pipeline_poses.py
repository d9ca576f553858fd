"""Record the refiner's returned poses on a fixed set of held-out frames, and compare two records:
the behaviour check for changes to the refine pipeline that should not change what it returns.

    python benchmarks/pipeline_poses.py record OUT.json [--paper-n 64] [--sweep-n 24] [--seed 1] [--config JSON]
    python benchmarks/pipeline_poses.py compare BEFORE.json AFTER.json

The set: the paper-jitter frames of seed 1 (`bench_noise --paper-jitter --seed 1`, held out) and the
noise-sweep frames of seed 1 at L5, L20 and L50 (`bench_noise --seed 1`), novel meshes of the validation
zoo, default RefinerConfig, the bundled model. `compare` lists every instance whose pose, status or
chosen candidate differs, and the set's figures (ADD / ADD(-S) < 0.1 d, made worse) side by side.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from scflow2 import GuardConfig, PoseRefiner, RefinerConfig, SelectionRule, default_model_dir
from scflow2.geometry.se3 import rotation_angle_deg
from scflow2.metrics import add, adds
from scflow2_training.bench.frames import initial_poses, make_frames, zoo_sources
from scflow2_training.bench.protocol import PAPER_JITTER_TAG
from scflow2_training.data.sample import SampleConfig, jitter_pose

LEVELS = (5, 20, 50)
POSE_ATOL_M = 1e-9  # poses equal to this (metres, and the rotation's matrix entries)
RENAMED = {"hypothesis": "multistart"}  # chosen values of earlier records


def _cases(args) -> list[tuple[str, object, np.ndarray]]:
    sources = zoo_sources(registry_cache=None)
    cases = []
    paper = make_frames(sources, args.paper_n, seed=args.seed, progress=False)
    for f in paper:
        cases.append((f"paper/{f.index}", f, jitter_pose(np.random.default_rng([args.seed, PAPER_JITTER_TAG, f.index]),
                                                         f.T_gt, SampleConfig())))
    sweep = make_frames(sources, args.sweep_n, seed=args.seed, progress=False)
    for L in LEVELS:
        for f, T0 in zip(sweep, initial_poses(sweep, L, args.seed)):
            cases.append((f"L{L:02d}/{f.index}", f, T0))
    return cases


def record(args) -> None:
    from tqdm import tqdm

    kw = {k: {"guard": GuardConfig, "selection": SelectionRule}[k](**v) if k in ("guard", "selection") else v
          for k, v in json.loads(args.config).items()}
    refiner = PoseRefiner.from_onnx(default_model_dir(), config=RefinerConfig(**kw))
    rows = []
    for key, f, T0 in tqdm(_cases(args), desc="refine", file=sys.stderr):
        res = refiner.refine(f.rgb, f.depth, f.K, f.mesh, T0)
        sym = len(f.symmetries) > 1
        err = (lambda T: adds(f.points, T, f.T_gt) if sym else add(f.points, T, f.T_gt))
        rows.append({"case": key, "mesh": f.name, "diameter_m": f.diameter, "pose": res.pose.tolist(),
                     "status": res.status.value, "chosen": str(getattr(res.chosen, "value", res.chosen)),
                     "score": res.score, "add_m": add(f.points, res.pose, f.T_gt), "adds_m": err(res.pose),
                     "initial_adds_m": err(T0), "total_ms": res.timings_ms.get("total", float("nan")),
                     "network_poses": len(res.poses) - 1})
    Path(args.out).write_text(json.dumps({"seed": args.seed, "paper_n": args.paper_n, "sweep_n": args.sweep_n,
                                          "rows": rows}, indent=1))
    _summary(rows, Path(args.out).name)


def _summary(rows: list[dict], name: str) -> dict:
    out = {}
    for group in sorted({r["case"].split("/")[0] for r in rows}):
        rs = [r for r in rows if r["case"].startswith(group + "/")]
        d = np.array([r["diameter_m"] for r in rs])
        out[group] = {"n": len(rs),
                      "add_0.1d": float(np.mean([r["add_m"] < 0.1 * r["diameter_m"] for r in rs])),
                      "adds_0.1d": float(np.mean(np.array([r["adds_m"] for r in rs]) < 0.1 * d)),
                      "worse": int(sum(r["adds_m"] > r["initial_adds_m"] + 0.02 * r["diameter_m"] for r in rs)),
                      "median_ms": float(np.median([r["total_ms"] for r in rs])),
                      "network_poses": float(np.mean([r.get("network_poses", np.nan) for r in rs]))}
    print(f"{name}: " + "; ".join(f"{g} n {s['n']} ADD<0.1d {100 * s['add_0.1d']:.1f} % ADD(-S) {100 * s['adds_0.1d']:.1f} %"
                                  f" worse {s['worse']} median {s['median_ms']:.0f} ms, {s['network_poses']:.1f} network poses"
                                  for g, s in out.items()))
    return out


def compare(args) -> None:
    a, b = (json.loads(Path(p).read_text())["rows"] for p in (args.before, args.after))
    if [r["case"] for r in a] != [r["case"] for r in b]:
        sys.exit("the two records are of different cases (record both with the same --seed/--paper-n/--sweep-n)")
    changed = 0
    for ra, rb in zip(a, b):
        Pa, Pb = np.array(ra["pose"]), np.array(rb["pose"])
        same = np.allclose(Pa, Pb, rtol=0, atol=POSE_ATOL_M)
        if same and ra["status"] == rb["status"] and RENAMED.get(ra["chosen"], ra["chosen"]) == rb["chosen"]:
            continue
        changed += 1
        d = ra["diameter_m"]
        print(f"{ra['case']:8s} {ra['mesh'][:24]:24s} pose moved {1e3 * np.linalg.norm(Pa[:3, 3] - Pb[:3, 3]):7.3f} mm "
              f"{rotation_angle_deg(Pa[:3, :3].T @ Pb[:3, :3]):6.3f} deg | ADD(-S) {ra['adds_m'] / d:.3f} -> {rb['adds_m'] / d:.3f} d"
              f" | {ra['status']}/{ra['chosen']} -> {rb['status']}/{rb['chosen']} | score {ra['score']:.3f} -> {rb['score']:.3f}")
    print(f"{changed} of {len(a)} instances differ (pose beyond {POSE_ATOL_M} m, status or chosen)")
    _summary(a, Path(args.before).name)
    _summary(b, Path(args.after).name)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record", help="refine the set and write its poses")
    r.add_argument("out", help="output JSON")
    r.add_argument("--seed", type=int, default=1, help="frame and initial-pose seed (default 1: held out)")
    r.add_argument("--paper-n", type=int, default=64, help="paper-jitter frames (default 64)")
    r.add_argument("--sweep-n", type=int, default=24, help="noise-sweep frames per level (default 24)")
    r.add_argument("--config", default="{}", help="RefinerConfig keyword arguments as JSON (guard, selection nested)")
    c = sub.add_parser("compare", help="list the instances whose returned pose differs")
    c.add_argument("before")
    c.add_argument("after")
    args = p.parse_args(argv)
    record(args) if args.cmd == "record" else compare(args)


if __name__ == "__main__":
    main()
