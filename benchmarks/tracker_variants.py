"""Compare TrackerConfig variants on the tracking benchmark's sequences (`bench/track.py`: the same
meshes, trajectories, noise and starts for the same seed). Each sequence is rendered once; one
tracker per variant then follows it in lockstep (every variant updates on frame k, in an order
rotated from frame to frame, before any sees frame k + 1), so that a change in the CPU's
load or speed during the run falls on all variants alike and their times compare within the run.

    python benchmarks/tracker_variants.py VARIANTS_JSON [--seed S | --seeds S,T,..] [--sequences A,B] [--out FILE.json]
    python benchmarks/tracker_variants.py '{"default": {}, "it1": {"iterations": 1}}' --seed 1 --sequences slow-object,occluder

VARIANTS_JSON maps a name to TrackerConfig keyword arguments. Per variant and sequence: the share
of good frames (ADD(-S) < 0.1 d over the visible frames), median ADD(-S) mm, drift mm, median /
p99 update ms, frames to LOST after the full occlusion, confident wrong poses while hidden; then
per variant the pooled figures over all sequences and the per-sequence p99 ratio to the first
variant (median over sequences). With --seeds, every seed's sequences in turn and the pooled
figures over all of them, with each variant's largest loss and gain against the first on one
sequence (single sequences swing by tens of points with a small change: judge on many).
"""

import argparse
import json
from pathlib import Path
from typing import Sequence

import numpy as np

from scflow2 import PoseRefiner, TrackerConfig, default_model_dir
from scflow2_training.bench.track import DEFAULT_SEQUENCES, render_frames, sequence_metrics, track_lockstep
from scflow2_training.data.sequence import make_sequence, profile_sources


def main(variants: str, seeds: Sequence[int] = (1,), sequences: str = ",".join(DEFAULT_SEQUENCES), out: str | None = None) -> dict:
    configs = {name: TrackerConfig(**kw) for name, kw in json.loads(variants).items()}
    if not configs:
        raise SystemExit("VARIANTS_JSON names no variant: give at least one, e.g. '{\"default\": {}}'")
    names = sequences.split(",")
    refiner = PoseRefiner.from_onnx(default_model_dir())
    results: dict = {v: {} for v in configs}  # variant -> "sequence" (one seed) or "sequence/seed" -> metrics
    for seed in seeds:
        for name, src in zip(names, profile_sources(names, seed)):
            seq = make_sequence(src.mesh, name, 300, seed, name=name)
            frames, _ = render_frames(seq)
            recs = track_lockstep(seq, frames, src, refiner, configs, seed)
            key = name if len(seeds) == 1 else f"{name}/{seed}"
            for v, rec in recs.items():
                results[v][key] = sequence_metrics(np.asarray(rec["add_s_mm"]) / 1e3, seq.mesh.diameter, seq.hidden,
                                                   rec["status"], rec["ms"])
                _print_sequence(key, v, results[v][key])
            del frames, recs  # ~0.7 GB of rendered frames a sequence: gone before the next renders
    first = next(iter(configs))
    print("\nvariant       good (all seq)  sequences >= 98 %  median ms  worst p99 ms  p99 / first (median)"
          + ("  largest loss / gain vs first (points)" if len(configs) > 1 else ""))
    for v, per in results.items():
        good = np.mean([m["share_good"] for m in per.values()])
        ok = sum(m["share_good"] >= 0.98 for m in per.values())
        ratio = np.median([per[s]["p99_ms"] / results[first][s]["p99_ms"] for s in per])
        delta = [100 * (per[s]["share_good"] - results[first][s]["share_good"]) for s in per]
        print(f"{v:12s}  {100 * good:6.1f} %        {ok} of {len(per)}            "
              f"{np.median([m['median_ms'] for m in per.values()]):6.1f}     "
              f"{max(m['p99_ms'] for m in per.values()):6.1f}        {ratio:.3f}"
              + (f"           {min(delta):+6.1f} / {max(delta):+6.1f}" if len(configs) > 1 else ""))
    data = {"seeds": list(seeds), "sequences": names, "variants": json.loads(variants), "results": results}
    if out:
        Path(out).write_text(json.dumps(data, indent=1))
    return data


def _print_sequence(key: str, v: str, m: dict) -> None:
    print(f"{key:16s} {v:12s} good {100 * m['share_good']:5.1f} %  median {m['median_add_s_mm']:5.1f} mm  "
          f"drift {m['drift_mm']:6.2f} mm  {m['median_ms']:5.1f} / {m['p99_ms']:5.1f} ms"
          + (f"  lost after {m['frames_to_lost']}  confident wrong {m['confident_wrong_hidden']}"
             if "frames_to_lost" in m else ""), flush=True)


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("variants", help="JSON: variant name -> TrackerConfig keyword arguments (the first is the reference)")
    p.add_argument("--seed", type=int, default=1, help="the sequences' seed (default 1)")
    p.add_argument("--seeds", default=None, help="comma-separated seeds, run in turn and pooled (instead of --seed)")
    p.add_argument("--sequences", default=",".join(DEFAULT_SEQUENCES), help="comma-separated profiles (default: all seven)")
    p.add_argument("--out", default=None, help="write the figures as JSON here")
    a = p.parse_args()
    main(a.variants, [int(x) for x in a.seeds.split(",")] if a.seeds else [a.seed], a.sequences, a.out)
