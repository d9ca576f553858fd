"""Picture of the tracker's image flow on the tracking benchmark's hidden sequence: a mug turning
about its axis with its handle out of view, so that its depth does not show the turn. Each panel
is one frame, cropped around the mug: the ground truth's contour (blue) and, from the mug's axis,
an arrow towards where each pose puts the handle: ground truth (blue, wide), the tracker with the
flow (green, the default) and without it (orange, `TrackerConfig(flow=False)`).

    python benchmarks/flow_overlay.py [OUT.png] [SEED] [FRAMES]
    (defaults benchmarks/tracking/hidden_flow_overlay.png, 0, 60,200,290)
"""

import sys

import cv2
import numpy as np

from scflow2 import PoseRefiner, PoseTracker, TrackerConfig, default_model_dir
from scflow2.geometry.camera import project
from scflow2.geometry.se3 import rotation_angle_deg, se3_act
from scflow2.overlay import AFTER_BGR, GT_BGR, contour_mask, crop_square, draw_overlay
from scflow2_training.bench.track import initial_pose, render_frames
from scflow2_training.data.sequence import make_sequence, profile_sources

NO_FLOW_BGR = (0, 160, 255)  # orange
SIDE = 360


def handle_arrow(img, K, T, centre_obj, handle_obj, colour, box, width):
    """An arrow from the mug's centre towards its handle at pose T, in the panel's crop coordinates."""
    x0, y0, scale = box
    a, b = project(K, se3_act(T, np.stack([centre_obj, handle_obj])))
    p = lambda q: (int(round((q[0] - x0) * scale)), int(round((q[1] - y0) * scale)))  # noqa: E731
    cv2.arrowedLine(img, p(a), p(b), colour, width, cv2.LINE_AA, tipLength=0.25)


def main(out: str = "benchmarks/tracking/hidden_flow_overlay.png", seed: int = 0, frames: str = "60,200,290") -> None:
    src = profile_sources(["hidden"], seed)[0]
    seq = make_sequence(src.mesh, "hidden", 300, seed, name="hidden")
    shown = [int(k) for k in frames.split(",")]
    rendered, _ = render_frames(seq)
    refiner = PoseRefiner.from_onnx(default_model_dir())
    trackers = {flow: PoseTracker(refiner, seq.mesh, seq.K, initial_pose(seq, seed), TrackerConfig(flow=flow))
                for flow in (True, False)}
    poses = {True: [], False: []}
    for fr in rendered[:max(shown) + 1]:
        for flow, tr in trackers.items():
            poses[flow].append(tr.update(fr.rgb, fr.depth).pose)
    mesh = refiner.prepare_mesh(seq.mesh)
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)  # this mug: a cup about z, its handle towards +x
    centre = np.array([lo[0] + (hi[1] - lo[1]) / 2, (hi[1] + lo[1]) / 2, (hi[2] + lo[2]) / 2])
    handle = np.array([hi[0], centre[1], centre[2]])
    panels = []
    for k in shown:
        fr = rendered[k]
        G = fr.T_cam_obj
        turn = {f: rotation_angle_deg(poses[f][k][:3, :3] @ G[:3, :3].T) for f in (True, False)}
        layers = [(mesh, G, GT_BGR, "ground truth"), (mesh, poses[True][k], AFTER_BGR, f"with flow ({turn[True]:.0f} deg off)"),
                  (mesh, poses[False][k], NO_FLOW_BGR, f"without ({turn[False]:.0f} deg off)")]
        img = draw_overlay(fr.rgb, seq.K, layers[:1], title=f"frame {k}", crop_side=SIDE)
        x0, y0, side = crop_square(contour_mask(mesh, seq.K, G, fr.rgb.shape[:2]))  # draw_overlay's crop, for the arrows
        box = (x0, y0, SIDE / side)
        for (_, T, colour, _label), width in zip(layers, (7, 3, 3)):  # the truth's wide, beneath the others
            handle_arrow(img, seq.K, T, centre, handle, colour, box, width)
        y = 44
        for _, _, colour, label in layers[1:]:
            y += 22
            cv2.putText(img, label, (10, y), cv2.FONT_HERSHEY_SIMPLEX, 0.55, colour, 2, cv2.LINE_AA)
        panels.append(img)
    cv2.imwrite(out, np.concatenate(panels, axis=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    a = sys.argv[1:]
    main(a[0] if a else "benchmarks/tracking/hidden_flow_overlay.png", int(a[1]) if len(a) > 1 else 0,
         a[2] if len(a) > 2 else "60,200,290")
