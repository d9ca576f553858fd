"""Paired cost of the multi-start rescue where it runs (the default 10 starts against 6 starts,
without the shifted starts and not after the guard, and no rescue), in one process on the same
onnxruntime sessions, interleaved: the demo frame from 45 deg / 20 mm off (seed 17, as
`scflow2 bench refine`'s "rescue" key), then from its own initial pose (no rescue runs there).

    python benchmarks/rescue_cost.py
"""
import numpy as np
from dataclasses import replace
import scflow2
from scflow2 import PoseRefiner, HypothesisConfig
from scflow2.demo import sample_frame
from scflow2.geometry import perturb_pose
f = sample_frame(0)
ref = PoseRefiner.from_onnx(scflow2.default_model_dir())
T0 = perturb_pose(f.T_gt, 45.0, 0.02, np.random.default_rng(17))
cfgs = {"default (10 starts)": ref.config.hypotheses, "6 starts": HypothesisConfig(shift_diameters=0.0, after_guard=False),
        "off": HypothesisConfig(enabled=False)}
refs = {k: PoseRefiner(ref.folder, ref.graphs, ref.manifest, replace(ref.config, hypotheses=h)) for k, h in cfgs.items()}
times = {k: [] for k in refs}
for rep in range(15):
    for k, r in refs.items():
        res = r.refine(f.rgb, f.depth, f.K, f.mesh, T0)
        times[k].append((res.timings_ms["total"], res.timings_ms.get("hypotheses_network_ms", 0.0), res.chosen))
for k, v in times.items():
    a = np.array([x[:2] for x in v])
    print(k.ljust(24), "total median %.0f ms, hypotheses network %.0f ms, chosen %s" % (np.median(a[:, 0]), np.median(a[:, 1]), v[-1][2]))
T1 = f.T_init
for k, r in refs.items():
    tt = [r.refine(f.rgb, f.depth, f.K, f.mesh, T1).timings_ms["total"] for _ in range(10)]
    print("demo T_init", k.ljust(24), "%.1f ms" % np.median(tt))
