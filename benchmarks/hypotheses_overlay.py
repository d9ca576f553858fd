"""Picture of the multi-start rescue (or of the turn check, the re-centring on a mask, or the re-location on the
depth edges): paper-jitter frames where the refiner
without it ends in a wrong rotation basin and the default (with it) does not. Contours: ground truth
(blue), initial (red), without it (orange), default scflow2 (green, drawn last), each panel cropped
around the object; the scores are the refiner's (score.pose_score).

    python benchmarks/hypotheses_overlay.py [N_FRAMES] [OUT.png] [rescue|turn|mask|relocate] [SEED]
    (defaults 64, benchmarks/hypotheses_overlay.png, rescue, 0; the turn check's picture:
     python benchmarks/hypotheses_overlay.py 128 benchmarks/turn_check_overlay.png turn 4;
     the re-centring on a mask (the frame's ground-truth visible mask, "without it" = no mask):
     python benchmarks/hypotheses_overlay.py 128 benchmarks/mask_recentre_overlay.png mask 4;
     the re-location: python benchmarks/hypotheses_overlay.py 64 benchmarks/relocate_overlay.png relocate 3)
"""

import sys
from pathlib import Path

import cv2
import numpy as np

from scflow2 import PoseRefiner, RefinerConfig, Source, default_model_dir
from scflow2.overlay import AFTER_BGR, BEFORE_BGR, GT_BGR, draw_overlay
from scflow2_training.bench.frames import make_frames, paper_jitter_pose, zoo_sources
from scflow2_training.bench.sweep import evaluate_pose

NO_RESCUE_BGR = (0, 160, 255)  # orange
PANELS, SIDE = 4, 320


def main(n: int = 64, out: str = "benchmarks/hypotheses_overlay.png", mode: str = "rescue", seed: int = 0) -> None:
    frames = make_frames(zoo_sources(registry_cache=Path("cache/meshes")), n, seed=seed, progress=False)
    on = PoseRefiner.from_onnx(default_model_dir())
    off_cfg, chosen, label = {"rescue": (RefinerConfig(multistart_below=0.0), Source.MULTISTART, "no rescue"),
                              "turn": (RefinerConfig(turn_below=0.0), Source.TURNED, "no turn check"),
                              "mask": (RefinerConfig(), None, "no mask"),
                              "relocate": (RefinerConfig(relocate_below=0.0), Source.RELOCATED, "no re-location")}[mode]
    off = PoseRefiner.from_onnx(default_model_dir(), config=off_cfg)
    panels = []
    for f in frames:
        T0 = paper_jitter_pose(f, seed)
        a = off.refine(f.rgb, f.depth, f.K, f.mesh, T0)
        b = on.refine(f.rgb, f.depth, f.K, f.mesh, T0, mask=f.mask if mode == "mask" else None)
        ok = lambda T: evaluate_pose(f, T)["add_m"] < 0.1 * f.diameter  # noqa: E731
        fired = b.recentred if mode == "mask" else b.chosen is chosen
        if not fired or ok(a.pose) or not ok(b.pose):
            continue
        layers = [(f.mesh, f.T_gt, GT_BGR, "ground truth"), (f.mesh, T0, BEFORE_BGR, "initial"),
                  (f.mesh, a.pose, NO_RESCUE_BGR, f"{label} ({a.score:.2f})"), (f.mesh, b.pose, AFTER_BGR, f"scflow2{' + mask' if mode == 'mask' else ''} ({b.score:.2f})")]
        crop = draw_overlay(f.rgb, f.K, layers, title=f.name, crop_side=SIDE)
        panels.append(crop)
        if len(panels) == PANELS:
            break
    if not panels:
        raise SystemExit(f"no frame where the {mode} turned a miss into ADD < 0.1 d")
    cv2.imwrite(out, np.concatenate(panels, axis=1))
    print(f"wrote {out} ({len(panels)} panels)")


if __name__ == "__main__":
    a = sys.argv[1:]
    main(int(a[0]) if a else 64, a[1] if len(a) > 1 else "benchmarks/hypotheses_overlay.png",
         a[2] if len(a) > 2 else "rescue", int(a[3]) if len(a) > 3 else 0)
