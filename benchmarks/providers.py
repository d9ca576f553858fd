"""Compare onnxruntime execution providers on the same refines: one PoseRefiner per provider, each case
refined by all of them in turn (the order rotating from case to case, each case refined once by each
before it is timed), so that their times compare within the run.

    python benchmarks/providers.py CPUExecutionProvider OpenVINOExecutionProvider [--n 12] [--seed 1]

Cases: the noise sweep's frames of SEED at L5 and L20 and their paper-jitter starts (`bench_noise`),
N frames each, novel meshes of the validation zoo, the bundled model, default RefinerConfig but the network on every call (network_below=0). Per group:
the median refine, encoder and iteration times of each provider and its median per-case ratio to the
first, ADD < 0.1 d, and the largest difference of its returned poses from the first provider's.
A provider is only listed by onnxruntime when its build has it (onnxruntime-openvino, onnxruntime-gpu).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from scflow2 import PoseRefiner, RefinerConfig, default_model_dir
from scflow2.metrics import add
from scflow2_training.bench.frames import make_frames, zoo_sources
from scflow2_training.bench.latency import PAPER, build_cases


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("providers", nargs="+", help="onnxruntime execution provider names; the first is the reference")
    p.add_argument("--n", type=int, default=12, help="frames a group (default 12)")
    p.add_argument("--seed", type=int, default=1, help="frame and start seed (default 1: held out)")
    args = p.parse_args(argv)
    frames = make_frames(zoo_sources(registry_cache=None), args.n, seed=args.seed, progress=False)
    cases = [(c.label, c.frame, c.T0) for c in build_cases(frames, (5, 20), args.n, args.n, args.seed)]
    cfg = RefinerConfig(network_below=0.0)  # the network on every call: its graphs are what the providers run
    refiners = {name: PoseRefiner.from_onnx(default_model_dir(), providers=[name], config=cfg) for name in args.providers}
    names, ref = list(refiners), args.providers[0]
    rows = []  # (group, {provider: (total ms, encoder ms, iterations ms, ADD / d, pose)})
    for k, (group, f, T0) in enumerate(cases):
        pm = refiners[ref].prepare_mesh(f.mesh)
        for r in refiners.values():
            r.refine(f.rgb, f.depth, f.K, pm, T0)
        out = {}
        for name in names[k % len(names):] + names[:k % len(names)]:
            t0 = time.perf_counter()
            res = refiners[name].refine(f.rgb, f.depth, f.K, pm, T0)
            ms = (time.perf_counter() - t0) * 1e3
            out[name] = (ms, res.timings_ms.get("encoder", 0.0), res.timings_ms.get("iterations", 0.0),
                         add(f.points, res.pose, f.T_gt) / f.diameter, res.pose)
        rows.append((group, out))
    print("group  provider                      refine ms (x first)   encoder ms (x)   iterations ms (x)   ADD<0.1d %   max |dpose|")
    for group in ("L5", "L20", PAPER):
        rs = [o for g, o in rows if g == group]
        for name in names:
            t = np.array([[o[name][i] for i in range(4)] for o in rs])
            t0 = np.array([[o[ref][i] for i in range(3)] for o in rs])
            x = [np.median(t[:, i] / np.maximum(t0[:, i], 1e-9)) for i in range(3)]
            dpose = max(float(np.abs(o[name][4] - o[ref][4]).max()) for o in rs)
            print(f"{group:6s} {name:28s} {np.median(t[:, 0]):7.1f} ({x[0]:.2f})        {np.median(t[:, 1]):6.1f} ({x[1]:.2f})"
                  f"     {np.median(t[:, 2]):6.1f} ({x[2]:.2f})        {100 * np.mean(t[:, 3] < 0.1):5.1f}       {dpose:.2e}")


if __name__ == "__main__":
    main()
