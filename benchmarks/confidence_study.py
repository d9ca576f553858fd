"""How well the network's confidence (mean Gauss-Newton weight, last iteration) flags refinements
that made the pose worse, on the noise sweep's frames (network only: no selection, no guard).
Prints the AUC and, per candidate threshold, how often a guard would fire and what it would catch;
used to set RefinerConfig.guard_min_confidence for a model.

    python benchmarks/confidence_study.py MODEL_DIR [N]
"""

import sys
from pathlib import Path

import numpy as np

from scflow2 import PoseRefiner, RefinerConfig
from scflow2_training.bench.frames import initial_poses, make_frames, zoo_sources
from scflow2_training.bench.protocol import DEGRADED_MARGIN
from scflow2_training.bench.sweep import evaluate_pose

LEVELS = (5, 10, 20, 30, 40, 50)


def auc(score: np.ndarray, pos: np.ndarray) -> float:
    """P(score of a positive > score of a negative), ties count half."""
    sp, sn = score[pos], score[~pos]
    if not len(sp) or not len(sn):
        return float("nan")
    return float(np.mean([(s > sn).mean() + 0.5 * (s == sn).mean() for s in sp]))


def main(model: str, n: int = 40) -> None:
    frames = make_frames(zoo_sources(registry_cache=Path("cache/meshes")), n, seed=0, progress=False)
    net = PoseRefiner.from_onnx(model, config=RefinerConfig(select_by_score=False, guard=False))
    conf, worse, good, level = [], [], [], []
    for L in LEVELS:
        for f, T0 in zip(frames, initial_poses(frames, L, 0)):
            r = net.refine(f.rgb, f.depth, f.K, f.mesh, T0)
            e0, e1 = evaluate_pose(f, T0), evaluate_pose(f, r.pose)
            conf.append(r.confidence)
            worse.append(e1["mssd_m"] > e0["mssd_m"] + DEGRADED_MARGIN * f.diameter)
            good.append(e1["add_m"] < 0.1 * f.diameter)
            level.append(L)
    c, w, g, lv = np.array(conf), np.array(worse), np.array(good), np.array(level)
    print(f"{len(c)} cases ({n} frames x levels {LEVELS}); made worse: {w.sum()}; confidence quantiles "
          f"0/10/50/90/100 %: {np.quantile(c, [0, .1, .5, .9, 1]).round(3).tolist()}")
    print(f"AUC(low confidence -> made worse) {auc(-c, w):.3f}; AUC(low confidence -> not ADD < 0.1 d) {auc(-c, ~g):.3f}")
    for th in (0.01, 0.015, 0.02, 0.03, 0.04):
        fire = c < th
        print(f"threshold {th:.3f}: fires {100 * fire.mean():.1f} %; of those made worse {(w & fire).sum()}/{fire.sum()}, "
              f"refined to ADD < 0.1 d {(g & fire).sum()}")
    for L in LEVELS:
        m = lv == L
        print(f"L{L}: made worse {w[m].sum()}/{m.sum()}, median confidence {np.median(c[m]):.3f}")


if __name__ == "__main__":
    main(sys.argv[1], *(int(a) for a in sys.argv[2:3]))
