"""Picture of the multi-start rescue: paper-jitter frames where the refiner without it ends in a
wrong rotation basin and the default (with it) does not. Contours: ground truth (blue), initial
(red), without the rescue (orange), default scflow2 (green, drawn last), each panel cropped around
the object; the scores are the refiner's (score.pose_score).

    python benchmarks/hypotheses_overlay.py [N_FRAMES] [OUT.png]    (default 64, benchmarks/hypotheses_overlay.png)
"""

import sys
from pathlib import Path

import cv2
import numpy as np

from scflow2 import HypothesisConfig, PoseRefiner, RefinerConfig, default_model_dir
from scflow2.overlay import AFTER_BGR, BEFORE_BGR, GT_BGR, contour_mask
from scflow2_training.bench import sweep
from scflow2_training.bench.frames import make_frames, zoo_sources
from scflow2_training.bench.sweep import evaluate_pose
from scflow2_training.sample import SampleConfig, jitter_pose

NO_RESCUE_BGR = (0, 160, 255)  # orange
PANELS, SIDE = 4, 320


def main(n: int = 64, out: str = "benchmarks/hypotheses_overlay.png") -> None:
    frames = make_frames(zoo_sources(registry_cache=Path("cache/meshes")), n, seed=0, progress=False)
    on = PoseRefiner.from_onnx(default_model_dir())
    off = PoseRefiner.from_onnx(default_model_dir(), config=RefinerConfig(hypotheses=HypothesisConfig(enabled=False)))
    panels = []
    for f in frames:
        T0 = jitter_pose(np.random.default_rng([0, sweep.PAPER_JITTER_TAG, f.index]), f.T_gt, SampleConfig())
        a, b = off.refine(f.rgb, f.depth, f.K, f.mesh, T0), on.refine(f.rgb, f.depth, f.K, f.mesh, T0)
        ok = lambda T: evaluate_pose(f, T)["add_m"] < 0.1 * f.diameter  # noqa: E731
        if b.chosen != "hypothesis" or ok(a.pose) or not ok(b.pose):
            continue
        layers = [(f.mesh, f.T_gt, GT_BGR, "ground truth"), (f.mesh, T0, BEFORE_BGR, "initial"),
                  (f.mesh, a.pose, NO_RESCUE_BGR, f"no rescue ({a.score:.2f})"), (f.mesh, b.pose, AFTER_BGR, f"scflow2 ({b.score:.2f})")]
        masks = [contour_mask(m, f.K, T, f.size) for m, T, _, _ in layers]
        ys, xs = np.nonzero(np.any(masks, axis=0))
        c, r = np.array([xs.mean(), ys.mean()]), 0.6 * max(np.ptp(xs), np.ptp(ys)) + 10
        pad = int(r) + 1  # pad so that a crop near the border stays square
        img = cv2.copyMakeBorder((cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR) * 0.75).astype(np.uint8), pad, pad, pad, pad,
                                 cv2.BORDER_CONSTANT)
        for mask, (_, _, colour, _) in zip(masks, layers):
            cnt, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            cv2.drawContours(img, [q + pad for q in cnt], -1, colour, 2, cv2.LINE_AA)
        x0, y0 = int(c[0] - r) + pad, int(c[1] - r) + pad
        crop = cv2.resize(img[y0:y0 + int(2 * r), x0:x0 + int(2 * r)], (SIDE, SIDE), interpolation=cv2.INTER_AREA)
        for k, (_, _, colour, label) in enumerate(layers):
            cv2.putText(crop, label, (8, 20 + 20 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1, cv2.LINE_AA)
        cv2.putText(crop, f.name, (8, SIDE - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        panels.append(crop)
        if len(panels) == PANELS:
            break
    if not panels:
        raise SystemExit("no frame where the rescue turned a miss into ADD < 0.1 d")
    cv2.imwrite(out, np.concatenate(panels, axis=1))
    print(f"wrote {out} ({len(panels)} panels)")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 64, sys.argv[2] if len(sys.argv) > 2 else "benchmarks/hypotheses_overlay.png")
