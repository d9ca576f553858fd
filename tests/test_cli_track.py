"""`scflow2 track` on a tiny BOP-style frames folder: poses.jsonl, track.mp4, exit codes."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from scflow2.bop import pose_to_bop
from scflow2.cli import EXIT_OK, EXIT_USAGE, main
from scflow2.demo import ASSETS, bundled_mesh, pose_errors
from test_tracker import K_QVGA, T0, moving_pose, render_frame, table  # noqa: F401 (table: a fixture)

N_FRAMES = 3
DEPTH_SCALE_MM = 0.1  # as YCB-V and T-LESS: the PNG holds 1/10 mm


@pytest.fixture(scope="module")
def frames_dir(tmp_path_factory, table):  # noqa: F811
    """DIR/rgb/00000k.png, DIR/depth/00000k.png (uint16, 0.1 mm), scene_camera.json, scene_gt.json."""
    d = tmp_path_factory.mktemp("frames")
    (d / "rgb").mkdir()
    (d / "depth").mkdir()
    mesh, cams, gts = bundled_mesh(), {}, {}
    for k in range(N_FRAMES):
        im_id = 2 * k + 1  # ids need not start at 0 or be consecutive
        T = moving_pose(k, T0)
        rgb, depth = render_frame([(mesh, T)], table, seed=k)
        cv2.imwrite(str(d / "rgb" / f"{im_id:06d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(d / "depth" / f"{im_id:06d}.png"), np.round(depth * 1000 / DEPTH_SCALE_MM).astype(np.uint16))
        cams[str(im_id)] = {"cam_K": K_QVGA.ravel().tolist(), "depth_scale": DEPTH_SCALE_MM}
        gts[str(im_id)] = [{"obj_id": 7, **pose_to_bop(T)}, {"obj_id": 3, **pose_to_bop(moving_pose(k, T0) @ T0)}]
    (d / "scene_camera.json").write_text(json.dumps(cams))
    (d / "scene_gt.json").write_text(json.dumps(gts))
    return d, gts


def test_track_writes_poses_and_video(frames_dir, tmp_path, capsys):
    d, gts = frames_dir
    out = tmp_path / "out"
    code = main(["track", "--frames", str(d), "--mesh", str(ASSETS / "demo_object.ply"), "--obj-id", "7",
                 "--out", str(out)])
    assert code == EXIT_OK, capsys.readouterr().err
    lines = [json.loads(line) for line in (out / "poses.jsonl").read_text().splitlines()]
    assert [r["im_id"] for r in lines] == [1, 3, 5]
    mesh = bundled_mesh()
    for r in lines:
        assert r["status"] == "tracking" and r["message"] == "" and r["weak_dofs"] == 0 and 0.5 <= r["score"] <= 1 and r["ms"] > 0
        T = np.array(r["T_cam_obj"])
        np.testing.assert_allclose(T[:3, 3] * 1000, r["cam_t_m2c"], atol=1e-9)  # the BOP fields: mm, row-major R
        np.testing.assert_allclose(T[:3, :3].ravel(), r["cam_R_m2c"], atol=1e-12)
        gt = next(g for g in gts[str(r["im_id"])] if g["obj_id"] == 7)
        T_gt = np.eye(4)
        T_gt[:3, :3], T_gt[:3, 3] = np.reshape(gt["cam_R_m2c"], (3, 3)), np.array(gt["cam_t_m2c"]) / 1000
        assert pose_errors(mesh, T, T_gt)["add_mm"] < 3.0
    video = cv2.VideoCapture(str(out / "track.mp4"))
    assert video.isOpened() and int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == N_FRAMES
    ok, img = video.read()
    assert ok and img.shape == (240, 320, 3)
    assert "3 frames: 3 tracking" in capsys.readouterr().out


def test_track_without_video_with_explicit_K_and_pose(frames_dir, tmp_path):
    d, gts = frames_dir
    out = tmp_path / "out"
    first = next(g for g in gts["1"] if g["obj_id"] == 7)
    code = main(["track", "--frames", str(d), "--K", json.dumps(K_QVGA.tolist()), "--depth-scale-mm",
                 str(DEPTH_SCALE_MM), "--pose", json.dumps(first), "--mesh", str(ASSETS / "demo_object.ply"),
                 "--no-video", "--iterations", "1", "--out", str(out)])
    assert code == EXIT_OK
    assert len((out / "poses.jsonl").read_text().splitlines()) == N_FRAMES and not (out / "track.mp4").exists()


@pytest.mark.parametrize("change, match", [
    (lambda a, d: a + ["--frames", str(d / "nowhere")], "no folder"),
    (lambda a, d: a + ["--frames", str(d)], "pick one with --obj-id"),  # two objects listed, none picked
    (lambda a, d: a + ["--frames", str(d), "--obj-id", "9"], "object 9 is not in this image"),
    (lambda a, d: a + ["--frames", str(d), "--obj-id", "7", "--depth-scale-mm", "100"], "median depth"),
    (lambda a, d: a + ["--frames", str(d), "--obj-id", "7", "--K", "1 0 0 0 1"], "3x3"),
])
def test_track_bad_input_exits_2(frames_dir, tmp_path, capsys, change, match):
    d, _ = frames_dir
    args = ["track", "--mesh", str(ASSETS / "demo_object.ply"), "--out", str(tmp_path / "out"), "--no-video"]
    assert main(change(args, d)) == EXIT_USAGE
    assert match in capsys.readouterr().err


def test_track_frames_without_depth_exits_2(tmp_path, capsys):
    (tmp_path / "rgb").mkdir()
    (tmp_path / "depth").mkdir()
    cv2.imwrite(str(tmp_path / "rgb" / "000000.png"), np.zeros((8, 8, 3), np.uint8))
    assert main(["track", "--frames", str(tmp_path), "--mesh", str(ASSETS / "demo_object.ply"), "--K",
                 json.dumps(K_QVGA.tolist()), "--pose", json.dumps(np.eye(4).tolist())]) == EXIT_USAGE
    assert "no depth image" in capsys.readouterr().err
