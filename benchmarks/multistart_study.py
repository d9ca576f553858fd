"""When does the multi-start rescue pay? Per case, the refiner with and without it, beside the
network's own confidence in its pose: the confidences of the cases it mended against those of the
cases where it ran for nothing (and, with --bop, of a real BOP results file's estimates, where it
never is the returned pose). Used to set a model's calibration.multistart_max_confidence, the
confidence at or above which the rescue does not run. --write T stores T, with the study's
figures, in the model's manifest.json.

    python benchmarks/multistart_study.py MODEL_DIR [N] [--seed 0] [--bop DATASET RESULTS_CSV] [--write T]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from scflow2 import PoseRefiner, RefinerConfig
from scflow2_training.bench.frames import initial_poses, make_frames, paper_jitter_pose, zoo_sources
from scflow2_training.bench.protocol import DEGRADED_MARGIN
from scflow2_training.bench.sweep import evaluate_pose

LEVELS = (20, 50)


def _ungated(model: str, config: RefinerConfig) -> PoseRefiner:
    return PoseRefiner.from_onnx(model, config=replace(config, multistart_max_confidence=1.0))


def synthetic_cases(model: str, n: int, seed: int, levels=LEVELS) -> list[dict]:
    """Noise levels (default 20 and 50) and paper jitter on n frames of `seed`: per case the network's
    confidence and whether the rescue ran, was returned and mended the pose (ADD(-S) < 0.1 d only
    with it) or made it worse (MSSD grew by more than DEGRADED_MARGIN d)."""
    on, off = _ungated(model, RefinerConfig()), _ungated(model, RefinerConfig(multistart_below=0))
    frames = make_frames(zoo_sources(registry_cache=None), n, seed, progress=False)
    cases = []
    starts = [(f"L{L}", initial_poses(frames, L, seed)) for L in levels] + [("paper", [paper_jitter_pose(f, seed) for f in frames])]
    for label, T0s in starts:
        for f, T0 in zip(frames, T0s):
            a, b = off.refine(f.rgb, f.depth, f.K, f.mesh, T0), on.refine(f.rgb, f.depth, f.K, f.mesh, T0)
            if "multistart" not in b.timings_ms:
                continue
            ea, eb = evaluate_pose(f, a.pose), evaluate_pose(f, b.pose)
            cases.append({"case": f"{label}/{f.index}", "confidence": a.confidence, "returned": b.chosen.value == "multistart",
                          "mended": eb["add_s_m"] < 0.1 * f.diameter <= ea["add_s_m"],
                          "worse": eb["mssd_m"] > ea["mssd_m"] + DEGRADED_MARGIN * f.diameter,
                          "ms_with": b.timings_ms["total"], "ms_without": a.timings_ms["total"]})
    return cases


def bop_confidences(model: str, dataset: Path, results: Path) -> list[dict]:
    """The network's confidence of each estimate of a BOP results file (rescues off), and whether
    the rescue is returned when it runs."""
    from scflow2.refine_bop import refine_bop

    seen: list[dict] = []
    for name, cfg in (("without", RefinerConfig(multistart_below=0, relocate_below=0)), ("with", RefinerConfig(relocate_below=0))):
        r = _ungated(model, cfg)
        inner = r.refine_many

        def spy(*a, _inner=inner, _name=name, **k):
            out = _inner(*a, **k)
            seen.extend({"pass": _name, "confidence": x.confidence, "status": x.status.value, "chosen": x.chosen.value,
                         "ran": "multistart" in x.timings_ms} for x in out)
            return out

        r.refine_many = spy
        with tempfile.TemporaryDirectory() as d:
            refine_bop(r, dataset, results, Path(d) / "refined.csv", quiet=True)
    without = [s for s in seen if s["pass"] == "without"]
    return [{**a, "ran": b["ran"], "returned": b["chosen"] == "multistart"} for a, b in zip(without, [s for s in seen if s["pass"] == "with"])]


def _fmt(c):
    return "none" if c is None else f"{c:.3f}"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model")
    p.add_argument("n", type=int, nargs="?", default=32)
    p.add_argument("--seed", type=int, default=0, help="frames and starts (0: the tuning seed)")
    p.add_argument("--levels", type=int, nargs="+", default=list(LEVELS), help="noise levels (deg = mm)")
    p.add_argument("--bop", nargs=2, type=Path, metavar=("DATASET", "RESULTS_CSV"), default=None)
    p.add_argument("--write", type=float, default=None, help="store this threshold in the model's manifest")
    args = p.parse_args(argv)
    cases = synthetic_cases(args.model, args.n, args.seed, args.levels)
    for c in cases:
        print(f"{c['case']:10s} confidence {_fmt(c['confidence'])}  returned {c['returned']!s:5s} mended {c['mended']!s:5s} "
              f"worse {c['worse']!s:5s} {c['ms_without']:.0f} -> {c['ms_with']:.0f} ms")
    conf = np.array([np.inf if c["confidence"] is None else c["confidence"] for c in cases])
    mended = np.array([c["mended"] for c in cases], bool)
    returned = np.array([c["returned"] for c in cases], bool)
    print(f"{len(cases)} runs of the rescue; returned {returned.sum()}, mended {mended.sum()}; "
          f"highest confidence of a mend {conf[mended].max() if mended.any() else float('nan'):.3f}")
    real = bop_confidences(args.model, *args.bop) if args.bop else []
    for r in real:
        print(f"bop estimate: status {r['status']:11s} confidence {_fmt(r['confidence'])} rescue ran {r['ran']!s:5s} returned {r['returned']}")
    for th in (0.04, 0.05, 0.06, 0.08, 0.1):
        keep = conf < th
        line = (f"threshold {th:.2f}: the rescue runs in {keep.sum()}/{len(cases)} synthetic runs, keeps {(mended & keep).sum()}/{mended.sum()} "
                f"mends and {(returned & keep).sum()}/{returned.sum()} returned")
        if real:
            rc = [r for r in real if r["ran"]]
            line += f"; real: runs on {sum(1 for r in rc if r['confidence'] is None or r['confidence'] < th)}/{len(rc)}"
        print(line)
    if args.write is not None:
        keep = conf < args.write
        path = Path(args.model) / "manifest.json"
        m = json.loads(path.read_text())
        m.setdefault("calibration", {})["multistart_max_confidence"] = args.write
        m["calibration"]["multistart_study"] = {
            "command": "python benchmarks/multistart_study.py " + " ".join(sys.argv[1:] if argv is None else argv),
            "date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "runs": len(cases),
            "mends": int(mended.sum()), "mends_kept": int((mended & keep).sum()), "runs_kept": int(keep.sum()),
            "real_runs": sum(1 for r in real if r["ran"]),
            "real_runs_kept": sum(1 for r in real if r["ran"] and (r["confidence"] is None or r["confidence"] < args.write))}
        path.write_text(json.dumps(m, indent=1) + "\n")
        print(f"wrote calibration.multistart_max_confidence = {args.write} to {path}")


if __name__ == "__main__":
    main()
