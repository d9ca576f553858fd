"""A frame-by-frame trace of the tracker on one sequence of the tracking benchmark (`bench/track.py`:
the same mesh, trajectory, noise and start for the same seed), to see how a track goes wrong.

    python benchmarks/track_probe.py SEQUENCE [--seed S] [--config JSON]
    python benchmarks/track_probe.py fast-camera --seed 1

Per frame: status, score, ADD(-S) mm of the pose and of its prediction, the rotation from the
prediction to the pose and the pose's rotation error (deg), whether the network ran, the chosen
candidate and the weak directions. Where the pose is not good (ADD(-S) >= 0.1 d), the tracker's own
refiner is also run from the ground truth: the score it reaches there says whether the score could
have told the two apart (a higher score at the truth) or not.
"""

import argparse
import json

from scflow2 import PoseRefiner, PoseTracker, TrackerConfig, default_model_dir
from scflow2.geometry.se3 import rotation_angle_deg
from scflow2_training.bench.track import frame_add_s_m, initial_pose, render_frames
from scflow2_training.data.sequence import make_sequence, profile_sources


def main(name: str, seed: int = 0, config: str = "{}") -> None:
    refiner = PoseRefiner.from_onnx(default_model_dir())
    src = profile_sources([name], seed)[0]
    seq = make_sequence(src.mesh, name, 300, seed, name=name)
    frames, _ = render_frames(seq)
    tracker = PoseTracker(refiner, seq.mesh, seq.K, initial_pose(seq, seed), TrackerConfig(**json.loads(config)))
    inner, mesh = tracker._multi._refiner, refiner.prepare_mesh(seq.mesh)  # the tracker's refiner settings
    limit_mm = 100 * seq.mesh.diameter
    print(f"{name} (seed {seed}): {src.obj_id}, diameter {1e3 * seq.mesh.diameter:.0f} mm; good: ADD(-S) < {limit_mm:.1f} mm")
    print("frame status     score  ADD mm  pred mm  pred->pose deg  rot err deg  net  chosen            weak")
    for i, fr in enumerate(frames):
        r = tracker.update(fr.rgb, fr.depth)
        e = 1e3 * frame_add_s_m(src, r.pose, fr.T_cam_obj)
        line = (f"{i:5d} {r.status.value:10s} {r.score:5.3f}  {e:6.1f}  {1e3 * frame_add_s_m(src, r.predicted, fr.T_cam_obj):7.1f}"
                f"  {rotation_angle_deg(r.predicted[:3, :3].T @ r.pose[:3, :3]):14.2f}"
                f"  {rotation_angle_deg(r.pose[:3, :3].T @ fr.T_cam_obj[:3, :3]):11.2f}"
                f"  {int('network' in r.refine.timings_ms):3d}  {r.refine.chosen.value:16s}  {r.weak_dofs}")
        if e >= limit_mm and fr.visib_fract > 0:
            g = inner.refine(fr.rgb, fr.depth, seq.K, mesh, fr.T_cam_obj)
            line += f"   from the truth: score {g.score:.3f}, ADD {1e3 * frame_add_s_m(src, g.pose, fr.T_cam_obj):.1f} mm"
        print(line, flush=True)


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("sequence", help="a profile of the tracking benchmark (slow-object ... hidden)")
    p.add_argument("--seed", type=int, default=0, help="the sequences' seed (default 0)")
    p.add_argument("--config", default="{}", help="JSON: TrackerConfig keyword arguments (default: the defaults)")
    a = p.parse_args()
    main(a.sequence, a.seed, a.config)
