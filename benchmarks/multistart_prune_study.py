"""Which multi-start starts must run to the end? Where the multi-start runs (the refiner's
default stages, unpruned), every start's pose is judged after each iteration; then, for keeping
the k best-scoring starts of each object after j iterations (stages.MULTISTART_PRUNE_AFTER = j,
MULTISTART_KEEP = k; here the starts that stopped before j compete for the k too, which is
stricter), how often the winner (the best-scoring end the guard passes) is still among them,
and the cases where a winner that the refine would accept (above the incumbent and
multistart_below) and within ADD(-S) < 0.1 d would be lost.

    python benchmarks/multistart_prune_study.py [--seed 0] [--n 24] [--paper-n 32]
"""

from __future__ import annotations

import argparse

import numpy as np

import scflow2.refine.stages as stages
from scflow2 import PoseRefiner, default_model_dir
from scflow2.geometry import make_pose
from scflow2.metrics import add, adds
from scflow2.refine.candidate import Candidate, Source
from scflow2_training.bench.frames import make_frames, zoo_sources
from scflow2_training.bench.latency import build_cases, warm_up

LEVELS = (30, 40, 50)
PRUNES = [(j, k) for j in (2, 3, 4) for k in (2, 3, 4, 5)]


def record(refiner: PoseRefiner, cases) -> list[dict]:
    """Per multi-start run: the incumbent's score and per start its judged (score, rejected) after
    each iteration and the final pose's ADD(-S) over the diameter."""
    runs, seen = [], {}
    net_run, ms_run = stages.Network.run, stages.MultiStartStage.run

    def capture(self, ctxs, crops, passes, prune=None):
        out = net_run(self, ctxs, crops, passes)  # unpruned
        seen["runs"] = (list(ctxs), out)
        return out

    def multistart(self, ctxs, sels):
        stages.Network.run = capture
        try:
            out = ms_run(self, ctxs, sels)
        finally:
            stages.Network.run = net_run
        sctxs, nets = seen.pop("runs")
        floor = refiner.config.multistart_below
        starts = [None if not r.ran else [refiner.judge(c, Candidate(T, Source.MULTISTART, floor=floor,
                                                                     confidence=r.confidences[j - 1] if j and r.confidences else None))
                                          for j, T in enumerate(r.trajectory)] for c, r in zip(sctxs, nets)]
        runs.append({"incumbent": sels[0].best.score, "starts": starts, "ends": [r.trajectory[-1] for r in nets]})
        return out

    stages.MultiStartStage.run = multistart
    try:
        for c in cases:
            n = len(runs)
            refiner.refine(c.frame.rgb, c.frame.depth, c.frame.K, c.frame.mesh, c.T0)
            for r in runs[n:]:
                f = c.frame
                to_obj = np.linalg.inv(make_pose(np.eye(3), refiner.prepare_mesh(f.mesh).centred[1]))
                err = adds if len(f.symmetries) > 1 else add
                r["case"] = c.label
                r["err_d"] = [err(f.points, T @ to_obj, f.T_gt) / f.diameter for T in r.pop("ends")]
    finally:
        stages.MultiStartStage.run = ms_run
    return runs


def winner(run: dict, idx) -> int | None:
    ok = [(run["starts"][i][-1].score, i) for i in idx if run["starts"][i] is not None and not run["starts"][i][-1].rejected]
    return max(ok)[1] if ok else None


def analyse(runs: list[dict], bar: float) -> None:
    useful = 0
    for r in runs:
        w = winner(r, range(len(r["starts"])))
        r["useful"] = w is not None and r["err_d"][w] < 0.1 and r["starts"][w][-1].score > max(r["incumbent"], bar)
        useful += r["useful"]
    print(f"{len(runs)} multi-start runs, {useful} with a winner the refine accepts within ADD(-S) < 0.1 d")
    for j, k in PRUNES:
        same, lost = 0, []
        for r in runs:
            ran = [i for i, s in enumerate(r["starts"]) if s is not None]
            at = sorted(ran, key=lambda i: (not r["starts"][i][min(j, len(r["starts"][i]) - 1)].rejected,
                                            r["starts"][i][min(j, len(r["starts"][i]) - 1)].score), reverse=True)
            w, full = winner(r, at[:k]), winner(r, ran)
            same += w == full
            if r["useful"] and w != full and (w is None or r["err_d"][w] >= 0.1):
                lost.append(r["case"])
        print(f"after {j} iterations keep {k}: the same winner in {same} of {len(runs)}, accepted good winners lost {len(lost)} {lost}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n", type=int, default=24, help="frames a noise level (L30, L40, L50)")
    ap.add_argument("--paper-n", type=int, default=32, help="paper-jitter frames")
    a = ap.parse_args()
    refiner = PoseRefiner.from_onnx(default_model_dir())
    frames = make_frames(zoo_sources(), max(a.n, a.paper_n), a.seed, False)
    warm_up(refiner, frames, a.seed)
    analyse(record(refiner, build_cases(frames, LEVELS, a.n, a.paper_n, a.seed)), refiner.config.multistart_below)


if __name__ == "__main__":
    main()
