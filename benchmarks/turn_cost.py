"""Paired cost of the turn check (HypothesisConfig.turn_deg): the default
refiner against the same with the turns screened by a cheap polish (turn_screen_stride=4, opt-in)
and without the check (turn_deg=0), in one process on the same onnxruntime sessions, interleaved,
on the demo frame from its own initial pose and from 10 deg / 10 mm and 45 deg / 20 mm off
(seeds 3 and 17). Prints median totals, the turn check's own median and which candidate won.

    python benchmarks/turn_cost.py [REPEATS]
"""
import sys
from dataclasses import replace

import numpy as np

import scflow2
from scflow2 import PoseRefiner
from scflow2.demo import sample_frame
from scflow2.geometry import perturb_pose

repeats = int(sys.argv[1]) if len(sys.argv) > 1 else 15
f = sample_frame(0)
ref = PoseRefiner.from_onnx(scflow2.default_model_dir())
variant = lambda **kw: PoseRefiner(ref.folder, ref.graphs, ref.manifest,  # noqa: E731
                                   replace(ref.config, hypotheses=replace(ref.config.hypotheses, **kw)))
refs = {"turn check (default)": ref, "turn_screen_stride=4": variant(turn_screen_stride=4), "turn_deg=0": variant(turn_deg=0.0)}
starts = {"demo T_init": f.T_init, "10 deg / 10 mm": perturb_pose(f.T_gt, 10.0, 0.01, np.random.default_rng(3)),
          "45 deg / 20 mm": perturb_pose(f.T_gt, 45.0, 0.02, np.random.default_rng(17))}
for name, T0 in starts.items():
    times = {k: [] for k in refs}
    for _ in range(repeats):
        for k, r in refs.items():
            res = r.refine(f.rgb, f.depth, f.K, f.mesh, T0)
            times[k].append((res.timings_ms["total"], res.timings_ms.get("turns_ms", 0.0), res.chosen, res.score))
    for k, v in times.items():
        a = np.array([x[:2] for x in v])
        print(f"{name:16s} {k:22s} total median {np.median(a[:, 0]):6.1f} ms, turn check {np.median(a[:, 1]):5.1f} ms,"
              f" chosen {v[-1][2]}, score {v[-1][3]:.3f}")
