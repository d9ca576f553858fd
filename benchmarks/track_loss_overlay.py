"""Picture of where a tracking-benchmark sequence loses its object: per chosen frame, the colour crop
with the ground truth's contour (blue) and the tracker's pose (green while TRACKING, orange otherwise),
and below it the observed depth of the same crop (one scale for all panels: near blue to far red, black
where invalid).

    python benchmarks/track_loss_overlay.py [OUT.jpg] [SEQUENCE] [SEED] [FRAMES]
    (defaults benchmarks/tracking/seed2_occluder_loss.jpg, occluder, 2, 176,179,186,188)

The default is seed 2's occluder, a 79 mm handle seen almost edge-on: a sliver ~10 px wide, half of
whose pixels have no depth, so a prediction a few millimetres off leaves the depth that would pull it
back; the track is lost at frames 186-188, before the occluder covers the object.
"""

import sys

import cv2
import numpy as np

from scflow2 import PoseRefiner, PoseTracker, TrackStatus, default_model_dir
from scflow2.overlay import AFTER_BGR, GT_BGR, NOT_OK_BGR, contour_mask, crop_square, draw_overlay
from scflow2.render import render
from scflow2_training.bench.track import frame_add_s_m, initial_pose, render_frames
from scflow2_training.data.sequence import make_sequence, profile_sources

SIDE = 300


def depth_panel(depth: np.ndarray, box: tuple[int, int, int], z_near: float, z_far: float) -> np.ndarray:
    """The (SIDE, SIDE) BGR colour map of depth inside box (x0, y0, side), black where invalid."""
    x0, y0, side = box
    pad = side // 2 + 1
    d = cv2.copyMakeBorder(depth.astype(np.float32), pad, pad, pad, pad, cv2.BORDER_CONSTANT)[
        y0 + pad:y0 + pad + side, x0 + pad:x0 + pad + side]
    v = np.clip((d - z_near) / max(z_far - z_near, 1e-6), 0, 1)
    img = cv2.applyColorMap((v * 255).astype(np.uint8), cv2.COLORMAP_JET)
    img[d <= 0] = 0
    return cv2.resize(img, (SIDE, SIDE), interpolation=cv2.INTER_NEAREST)


def main(out: str = "benchmarks/tracking/seed2_occluder_loss.jpg", name: str = "occluder", seed: int = 2,
         frames: str = "176,179,186,188") -> None:
    src = profile_sources([name], seed)[0]
    seq = make_sequence(src.mesh, name, 300, seed, name=name)
    shown = [int(k) for k in frames.split(",")]
    rendered, _ = render_frames(seq)
    refiner = PoseRefiner.from_onnx(default_model_dir())
    tracker = PoseTracker(refiner, seq.mesh, seq.K, initial_pose(seq, seed))
    results = [tracker.update(fr.rgb, fr.depth) for fr in rendered[:max(shown) + 1]]
    mesh = refiner.prepare_mesh(seq.mesh)
    z_gt = np.concatenate([render(mesh, seq.K, rendered[k].T_cam_obj, seq.size, shade=False).depth.ravel() for k in shown])
    near, far = float(z_gt[z_gt > 0].min()) - 0.05, float(z_gt.max()) + 0.1  # the object's depths, and a margin
    panels = []
    for k in shown:
        fr, res = rendered[k], results[k]
        ok = res.status is TrackStatus.TRACKING
        add_mm = frame_add_s_m(src, res.pose, fr.T_cam_obj) * 1e3
        layers = [(mesh, fr.T_cam_obj, GT_BGR, "ground truth"),
                  (mesh, res.pose, AFTER_BGR if ok else NOT_OK_BGR, f"{res.status.value}, score {res.score:.2f}")]
        top = draw_overlay(fr.rgb, seq.K, layers, title=f"frame {k}: ADD(-S) {add_mm:.1f} mm", crop_side=SIDE)
        box = crop_square(contour_mask(mesh, seq.K, fr.T_cam_obj, fr.rgb.shape[:2])
                          | contour_mask(mesh, seq.K, res.pose, fr.rgb.shape[:2]))
        panels.append(np.concatenate([top, depth_panel(fr.depth, box, near, far)], axis=0))
    cv2.imwrite(out, np.concatenate(panels, axis=1), [cv2.IMWRITE_JPEG_QUALITY, 70])
    print(f"wrote {out}")


if __name__ == "__main__":
    a = sys.argv[1:]
    main(a[0] if a else "benchmarks/tracking/seed2_occluder_loss.jpg", a[1] if len(a) > 1 else "occluder",
         int(a[2]) if len(a) > 2 else 2, a[3] if len(a) > 3 else "176,179,186,188")
