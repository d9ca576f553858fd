"""`scflow2 track`: follow one object through a folder of BOP-style RGB-D frames.

    DIR/rgb/000000.png (or .jpg), DIR/depth/000000.png (16-bit, x depth_scale mm), optionally
    DIR/scene_camera.json (cam_K, depth_scale per image) and DIR/scene_gt.json (the first pose)

Frames run in increasing image id; each line of OUT/poses.jsonl is one frame (FORMAT below) and
OUT/track.mp4 shows each frame with the model's contour coloured by status.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from .cli_files import CliInputError, depth_scale, is_scene_file, load_value, read_camera, read_pose, read_rgbd

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
VIDEO_FPS = 30
STATUS_BGR = {"tracking": (0, 220, 0), "predicted": (0, 165, 255), "lost": (0, 0, 255)}  # green, orange, red
FORMAT = """\
OUT/poses.jsonl, one JSON object per frame: {"im_id", "status" (tracking | predicted | lost),
"score" (the refiner's, in [0, 1]), "ms" (update time), "message" (why not tracking, or the
directions a tracking pose did not observe; "" when none), "weak_dofs" (those directions, e.g. 1
for a mug's turn with its handle out of view), "cam_R_m2c" (9 numbers, row-major), "cam_t_m2c"
(3 numbers, mm) as in BOP's scene_gt.json, "T_cam_obj" (4x4, metres)}. Only "tracking" is a confident pose: "predicted" and
"lost" carry the predicted pose (lost: the depth has not supported it for several frames)."""


def add_track_parser(sub, formatter, epilog: str) -> None:
    from .track import TrackerConfig

    d = TrackerConfig()
    p = sub.add_parser("track", help="track one object through a folder of RGB-D frames", formatter_class=formatter,
                       allow_abbrev=False, epilog=epilog, description=f"""\
Track one object through DIR/rgb/*.png|jpg and DIR/depth/*.png (BOP names: the image id as the
file stem), in increasing id, from an initial pose for the first frame. Writes
{FORMAT}
OUT/track.mp4 (mp4v, {VIDEO_FPS} fps): each frame with the contour at the returned pose, green
tracking / orange predicted / red lost, tagged with the id, status, score and time.""")
    p.add_argument("--frames", required=True, help="folder holding rgb/ and depth/ (a BOP scene folder)")
    p.add_argument("--K", "--camera", dest="K", default=None,
                   help="intrinsics: a 3x3 matrix (nested JSON or 9 numbers, file or inline) or BOP camera JSON "
                        "(camera.json, or a scene_camera.json: its entry per image gives depth_scale) "
                        "(default: DIR/scene_camera.json)")
    p.add_argument("--depth-scale-mm", type=float, default=None,
                   help="millimetres per depth unit, as BOP's depth_scale (default: the camera file's, per image, else 1)")
    p.add_argument("--mesh", required=True, help="mesh file (.ply/.obj/.stl)")
    p.add_argument("--mesh-units", choices=["m", "mm"], default="m", help="units of the mesh vertices (BOP models: mm)")
    p.add_argument("--pose", default=None,
                   help="T_cam_obj in the first frame: a 4x4 or 3x4 [R | t] (JSON or numbers, t in --pose-units), BOP "
                        "JSON in mm {cam_R_m2c, cam_t_m2c}, or a scene_gt.json (its entry of the first frame) "
                        "(default: DIR/scene_gt.json)")
    p.add_argument("--pose-units", choices=["m", "mm"], default="m", help="units of a matrix pose's translation")
    p.add_argument("--obj-id", type=int, default=None, help="object id picking the pose from a BOP list (default: the "
                                                            "only one)")
    p.add_argument("--pose-index", type=int, default=None, help="position (0-based) of the pose in the image's list")
    p.add_argument("--out", default="scflow2_out/track", help="output folder")
    p.add_argument("--video", action=argparse.BooleanOptionalAction, default=True, help="write OUT/track.mp4")
    p.add_argument("--model", help="model folder (default: the bundled model)")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads (default: min(2, cores))")
    p.add_argument("--iterations", type=int, default=d.iterations, help="network iterations, on the frames where the polished "
                                                                      "prediction scores low (TrackerConfig.network_below)")
    p.set_defaults(func=cmd_track)


def frame_ids(folder: Path) -> list[tuple[int, Path, Path]]:
    """folder: DIR -> [(im_id, rgb path, depth path)] in increasing id."""
    rgb_dir, depth_dir = folder / "rgb", folder / "depth"
    for d in (folder, rgb_dir, depth_dir):
        if not d.is_dir():
            raise CliInputError(f"--frames: no folder {d}; pass a folder holding rgb/ and depth/ (BOP scene layout).")
    frames = []
    for f in rgb_dir.iterdir():
        if f.suffix.lower() in IMAGE_SUFFIXES and f.stem.isdigit():
            depth = depth_dir / f"{f.stem}.png"
            if not depth.is_file():
                raise CliInputError(f"--frames: {f.name} has no depth image {depth}; each rgb/ID needs depth/ID.png.")
            frames.append((int(f.stem), f, depth))
    if not frames:
        raise CliInputError(f"--frames: {rgb_dir} holds no images named by id (000000.png / .jpg).")
    frames.sort(key=lambda x: x[0])
    if len({i for i, _, _ in frames}) != len(frames):
        raise CliInputError(f"--frames: {rgb_dir} holds an image id twice (as .png and .jpg?).")
    return frames


def _default_file(value: str | None, folder: Path, name: str, flag: str) -> str:
    if value is not None:
        return value
    if (folder / name).is_file():
        return str(folder / name)
    raise CliInputError(f"{flag} is needed: {folder / name} does not exist.")


class _Cameras:
    """The stream's K (one for all frames) and each frame's depth scale (mm per unit)."""

    def __init__(self, text: str, first_id: int, scale_flag: float | None):
        self.text, self.scale_flag = text, scale_flag
        self.per_image = is_scene_file(load_value(text, "--K"))
        self.first = read_camera(text, "--K", im_id=first_id)
        depth_scale(scale_flag, self.first)  # a bad --depth-scale-mm fails before any frame

    def scale(self, im_id: int) -> tuple[float, str]:
        cam = read_camera(self.text, "--K", im_id=im_id) if self.per_image and self.scale_flag is None else self.first
        if not np.allclose(cam.K, self.first.K):
            raise CliInputError(f"--K: cam_K of image {im_id} differs from the first frame's; a track needs one camera.")
        return depth_scale(self.scale_flag, cam)


def frame_record(im_id: int, res) -> dict:
    """One line of poses.jsonl (FORMAT)."""
    from .bop import pose_to_bop

    return {"im_id": im_id, "status": res.status.value, "score": round(res.score, 4), "ms": round(res.ms, 2),
            "message": res.message, "weak_dofs": res.weak_dofs, **pose_to_bop(res.pose), "T_cam_obj": res.pose.tolist()}


def _video_frame(rgb, K, mesh, im_id: int, res):
    from .overlay import draw_overlay

    colour = STATUS_BGR[res.status.value]
    return draw_overlay(rgb, K, [(mesh, res.pose, colour, res.status.value)],
                        title=f"image {im_id}  {res.status.value}" + (f" ({res.weak_dofs} unobserved)" if res.weak_dofs else "")
                        + f"  score {res.score:.2f}  {res.ms:.0f} ms")


def cmd_track(args) -> int:
    from tqdm import tqdm

    from . import PoseRefiner, default_model_dir
    from .errors import InputError
    from .render import PreparedMesh
    from .track import PoseTracker, TrackerConfig

    folder = Path(args.frames)
    frames = frame_ids(folder)
    first = frames[0][0]
    cams = _Cameras(_default_file(args.K, folder, "scene_camera.json", "--K"), first, args.depth_scale_mm)
    pose = read_pose(_default_file(args.pose, folder, "scene_gt.json", "--pose"), "--pose", args.pose_units, im_id=first,
                     obj_id=args.obj_id, index=args.pose_index)
    try:
        mesh = PreparedMesh(args.mesh, units=args.mesh_units)
    except InputError as exc:
        raise CliInputError(f"--mesh: {exc}") from None
    if args.iterations < 0:
        raise CliInputError(f"--iterations must be 0 or more, got {args.iterations}.")
    config = TrackerConfig(iterations=args.iterations)
    K = cams.first.K
    tracker = PoseTracker(PoseRefiner.from_onnx(args.model or default_model_dir(), threads=args.threads), mesh, K,
                          pose.T_cam_obj, config)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    video, counts = None, {"tracking": 0, "predicted": 0, "lost": 0}
    with open(out / "poses.jsonl", "w") as lines, tqdm(frames, desc="track", unit="frame", file=sys.stderr,
                                                       disable=None) as bar:
        try:
            for im_id, rgb_path, depth_path in bar:
                rgb, depth = read_rgbd(str(rgb_path), str(depth_path), cams.scale(im_id), f"--frames {rgb_path.name}",
                                       f"--frames depth/{depth_path.name}")
                res = tracker.update(rgb, depth)
                lines.write(json.dumps(frame_record(im_id, res)) + "\n")
                lines.flush()
                counts[res.status.value] += 1
                bar.set_postfix_str(f"{res.status.value} {res.score:.2f}", refresh=False)
                if args.video:
                    if video is None:
                        video = _open_video(out / "track.mp4", rgb.shape[1], rgb.shape[0])
                    video.write(_video_frame(rgb, K, mesh, im_id, res))
        except InputError as exc:  # a frame the tracker rejects (size changed, depth in mm): the lines so far stay
            raise CliInputError(f"image {im_id}: {exc}") from None
        finally:
            if video is not None:
                video.release()
    wrote = [str(out / "poses.jsonl")] + ([str(out / "track.mp4")] if args.video else [])
    print(f"{len(frames)} frames: {counts['tracking']} tracking, {counts['predicted']} predicted, {counts['lost']} lost; "
          f"wrote {' and '.join(wrote)}")
    return 0


def _open_video(path: Path, width: int, height: int):
    import cv2

    video = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), VIDEO_FPS, (width, height))
    if not video.isOpened():
        raise OSError(f"OpenCV cannot write {path} (mp4v); pass --no-video or another --out.")
    return video
