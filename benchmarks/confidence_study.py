"""How well the network's confidence (mean Gauss-Newton weight, last iteration) flags refinements
that made the pose worse, on the noise sweep's frames (network only: no selection, no guard).
Prints the AUC and, per candidate threshold, how often a guard would fire and what it would catch;
used to set a model's divergence-guard threshold. --write T stores T (with the study's figures at
T) in the model's manifest.json as calibration.guard_min_confidence, which PoseRefiner uses when
GuardConfig.min_confidence is None (the default).

    python benchmarks/confidence_study.py MODEL_DIR [N] [--write T]
"""

import argparse
import json
import sys
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from scflow2 import GuardConfig, PoseRefiner, RefinerConfig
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


def main(model: str, n: int = 40, write: float | None = None) -> None:
    frames = make_frames(zoo_sources(registry_cache=Path("cache/meshes")), n, seed=0, progress=False)
    net = PoseRefiner.from_onnx(model, config=RefinerConfig(select_by_score=False, guard=GuardConfig(enabled=False, min_confidence=0.0)))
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
    if write is not None:
        fire = c < write
        path = Path(model) / "manifest.json"
        man = json.loads(path.read_text())
        man["calibration"] = {**man.get("calibration", {}), "guard_min_confidence": float(write), "guard_study": {
            "command": "python benchmarks/confidence_study.py " + " ".join(sys.argv[1:]),
            "date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "cases": int(len(c)),
            "auc_made_worse": round(auc(-c, w), 3), "fires": round(float(fire.mean()), 3),
            "fired_made_worse": int((w & fire).sum()), "fired": int(fire.sum()),
            "fired_refined_to_add_01d": int((g & fire).sum())}}
        path.write_text(json.dumps(man, indent=1))
        print(f"wrote calibration.guard_min_confidence = {write} to {path}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("model")
    ap.add_argument("n", nargs="?", type=int, default=40, help="frames per level")
    ap.add_argument("--write", type=float, default=None, help="store this threshold in the model's manifest")
    a = ap.parse_args()
    main(a.model, a.n, a.write)
