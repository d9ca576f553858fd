"""Refine an initial pose about a diameter off with the help of the object's mask (as a detector or
segmenter would give it): without the mask the refiner cannot reach the object; with it the pose is
first re-centred on the mask (res.recentred), then refined. Writes result.json and overlay.png.

    python samples/refine_with_mask.py --out out/sample_mask
"""

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

import scflow2
from scflow2.demo import sample_frame
from scflow2.overlay import AFTER_BGR, BEFORE_BGR, draw_overlay
from scflow2.render import render


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--model", default=None)
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    f = sample_frame(0)  # the bundled demo scene: rgb, depth (metres), K, mesh, ground truth
    mask = render(f.mesh, f.K, f.T_gt, f.depth.shape).mask  # stands in for a detector's mask
    T_init = f.T_gt.copy()
    T_init[0, 3] += 0.25  # 25 cm across the view and 20 cm too far: the object is 0.30 m across
    T_init[2, 3] += 0.20

    refiner = scflow2.PoseRefiner.from_onnx(args.model or scflow2.default_model_dir())
    plain = refiner.refine(f.rgb, f.depth, f.K, f.mesh, T_init)
    with_mask = refiner.refine(f.rgb, f.depth, f.K, f.mesh, T_init, mask=mask)

    err = lambda T: float(np.linalg.norm(T[:3, 3] - f.T_gt[:3, 3]) * 1000)  # noqa: E731
    summary = {"translation_error_mm": {"initial": err(T_init), "without mask": err(plain.pose), "with mask": err(with_mask.pose)},
               "recentred": with_mask.recentred, "chosen": {"without mask": plain.chosen, "with mask": with_mask.chosen}}
    (out / "result.json").write_text(json.dumps(summary, indent=2))
    img = draw_overlay(f.rgb, f.K, [(f.mesh, T_init, BEFORE_BGR, "initial"), (f.mesh, plain.pose, (0, 160, 255), "without mask"),
                                    (f.mesh, with_mask.pose, AFTER_BGR, "with mask")])
    cv2.imwrite(str(out / "overlay.png"), img)
    print(json.dumps(summary["translation_error_mm"]))


if __name__ == "__main__":
    main()
