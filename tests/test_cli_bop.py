"""The command line with BOP-native files: camera / pose JSON, 3x4 poses, depth scale in mm per
unit, hints naming the flag, exit codes by status, refine-bop's report, help with defaults."""

from __future__ import annotations

import argparse
import csv
import json
import re
import subprocess
import sys

import cv2
import numpy as np
import pytest

from scflow2.bop import CSV_HEADER, BopEstimate, write_results_csv
from scflow2.cli import EXIT_NOT_OK, EXIT_OK, EXIT_USAGE, build_parser
from scflow2.cli import main as cli_main
from scflow2.cli_files import read_camera, read_pose
from scflow2.demo import sample_frame
from scflow2.refine_bop import REPORT_HEADER, refined_name

IM_ID = 3


def _bop_pose(T: np.ndarray, obj_id: int = 1) -> dict:
    return {"cam_R_m2c": T[:3, :3].ravel().tolist(), "cam_t_m2c": (T[:3, 3] * 1000).tolist(), "obj_id": obj_id}


def _far(T: np.ndarray) -> np.ndarray:
    """T moved 2 m to the side: its crop misses the image."""
    F = T.copy()
    F[0, 3] += 2.0
    return F


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """The demo frame as a BOP scene: depth PNG in 0.1 mm units (depth_scale 0.1, as YCB-V), the
    mesh in mm, scene_camera.json with two images, scene_gt.json holding the initial poses."""
    f = sample_frame(0)
    root = tmp_path_factory.mktemp("bop")
    s = root / "test" / "000001"
    for sub in ("rgb", "depth"):
        (s / sub).mkdir(parents=True)
    cv2.imwrite(str(s / "rgb" / f"{IM_ID:06d}.png"), cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(s / "depth" / f"{IM_ID:06d}.png"), np.round(f.depth * 10000).astype(np.uint16))
    other = {"cam_K": [500.0, 0, 320, 0, 500, 240, 0, 0, 1], "depth_scale": 1.0}
    (s / "scene_camera.json").write_text(json.dumps({str(IM_ID): {"cam_K": f.K.ravel().tolist(), "depth_scale": 0.1},
                                                     "7": other}))
    (s / "scene_gt.json").write_text(json.dumps({str(IM_ID): [_bop_pose(_far(f.T_init), 2), _bop_pose(f.T_init, 1)],
                                                 "7": [_bop_pose(f.T_gt, 1)]}))
    (root / "models").mkdir()
    mesh_mm = f.mesh.trimesh.copy()
    mesh_mm.apply_scale(1000.0)
    mesh_mm.export(root / "models" / "obj_000001.ply")
    (root / "camera.json").write_text(json.dumps({"fx": f.K[0, 0], "fy": f.K[1, 1], "cx": f.K[0, 2], "cy": f.K[1, 2],
                                                  "depth_scale": 0.1, "width": 640, "height": 480}))
    return f, root, s


def _args(scene, *extra: str) -> list[str]:
    f, root, s = scene
    return ["refine", "--rgb", str(s / "rgb" / f"{IM_ID:06d}.png"), "--depth", str(s / "depth" / f"{IM_ID:06d}.png"),
            "--mesh", str(root / "models" / "obj_000001.ply"), "--mesh-units", "mm", *extra]


def _run(args: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "scflow2", *args], capture_output=True, text=True, timeout=300)


def _add_mm(T: np.ndarray, T_gt: np.ndarray, pts: np.ndarray) -> float:
    return float(np.linalg.norm((pts @ T[:3, :3].T + T[:3, 3]) - (pts @ T_gt[:3, :3].T + T_gt[:3, 3]), axis=1).mean() * 1000)


# ---------------------------------------------------------------- the file forms, read in-process


def test_every_camera_form_gives_the_same_intrinsics(scene, tmp_path):
    f, root, s = scene
    (tmp_path / "K.txt").write_text(" ".join(map(str, f.K.ravel())))
    entry = json.dumps({"cam_K": f.K.ravel().tolist(), "depth_scale": 0.1})
    forms = [(json.dumps(f.K.tolist()), None), (str(tmp_path / "K.txt"), None), (" , ".join(map(str, f.K.ravel())), None),
             (str(root / "camera.json"), 0.1), (entry, 0.1), (str(s / "scene_camera.json"), 0.1)]
    for text, scale in forms:
        cam = read_camera(text, im_id=IM_ID)
        np.testing.assert_allclose(cam.K, f.K, rtol=1e-12, err_msg=text)
        assert cam.depth_scale_mm == scale, text
    assert read_camera(str(s / "scene_camera.json"), im_id=7).K[0, 0] == 500.0


def test_every_pose_form_gives_the_same_pose_in_metres(scene, tmp_path):
    f, root, s = scene
    T = f.T_init
    T_mm = T.copy()
    T_mm[:3, 3] *= 1000
    (tmp_path / "pose.txt").write_text(" ".join(map(str, T_mm.ravel())))
    forms = [(json.dumps(T.tolist()), {}), (json.dumps(T[:3].tolist()), {}), (" ".join(map(str, T[:3].ravel())), {}),
             (str(tmp_path / "pose.txt"), {"units": "mm"}), (json.dumps(_bop_pose(T)), {}),
             (json.dumps([_bop_pose(_far(T), 2), _bop_pose(T)]), {"obj_id": 1}),
             (json.dumps([_bop_pose(T), _bop_pose(T)]), {"index": 1}),
             (str(s / "scene_gt.json"), {"im_id": IM_ID, "obj_id": 1})]
    for text, kw in forms:
        got = read_pose(text, **kw)
        np.testing.assert_allclose(got.T_cam_obj, T, atol=1e-9, err_msg=text)
        assert got.rotation_deviation < 1e-9
    assert read_pose(str(s / "scene_gt.json"), im_id=7).T_cam_obj[2, 3] == pytest.approx(f.T_gt[2, 3])


def test_a_rounded_rotation_is_projected_and_its_deviation_reported(scene):
    T = scene[0].T_init
    text = " ".join(f"{v:.5g}" for v in T[:3].ravel())
    got = read_pose(text)
    assert 1e-7 < got.rotation_deviation < 1e-3
    R = got.T_cam_obj[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)


# ---------------------------------------------------------------- refine through `python -m scflow2`


def test_refine_from_bop_camera_and_gt_files(scene, tmp_path):
    """scene_camera.json (--im-id picks the entry, its depth_scale 0.1 is used) and scene_gt.json
    (--obj-id picks the entry, mm): refined (status ok, exit 0), output in metres and BOP mm."""
    f, root, s = scene
    out = tmp_path / "out"
    proc = _run(_args(scene, "--camera", str(s / "scene_camera.json"), "--im-id", str(IM_ID),
                      "--pose", str(s / "scene_gt.json"), "--obj-id", "1", "--out", str(out)))
    assert proc.returncode == EXIT_OK, proc.stderr
    printed = json.loads(proc.stdout.strip().splitlines()[-1])
    res = json.loads((out / "result.json").read_text())
    assert printed["status"] == res["status"] == "ok" and printed["pose_units"] == res["pose_units"] == "m"
    T = np.array(res["pose"])
    pts = f.mesh.sample_points
    assert _add_mm(T, f.T_gt, pts) < 0.5 * _add_mm(f.T_init, f.T_gt, pts)
    np.testing.assert_allclose(np.array(res["pose_bop_mm"]["cam_t_m2c"]), T[:3, 3] * 1000, rtol=1e-12)
    assert (out / "overlay.png").is_file()


def test_refine_from_camera_json_and_a_3x4_pose_with_a_status_not_ok(scene, tmp_path):
    """camera.json ({fx, fy, cx, cy, depth_scale}) and a 3x4 in metres; a pose whose crop misses
    the image ends out_of_image: exit 3 with the status and message on stderr, 0 with --exit-zero."""
    f, root, s = scene
    pose = json.dumps(_far(f.T_init)[:3].tolist())
    args = _args(scene, "--K", str(root / "camera.json"), "--pose", pose, "--no-relocate", "--out", str(tmp_path))
    proc = _run(args)
    assert proc.returncode == EXIT_NOT_OK, proc.stderr
    res = json.loads((tmp_path / "result.json").read_text())
    assert res["status"] != "ok" and f"status {res['status']}" in proc.stderr and res["message"].replace("mask=", "--mask") in proc.stderr
    assert cli_main(args + ["--exit-zero"]) == EXIT_OK


def test_a_pose_in_millimetres_passed_as_metres_gets_the_flag_hint(scene, tmp_path):
    f, root, s = scene
    T = f.T_init.copy()
    T[:3, 3] *= 1000
    proc = _run(_args(scene, "--K", str(root / "camera.json"), "--pose", json.dumps(T.tolist()), "--out", str(tmp_path)))
    assert proc.returncode == EXIT_USAGE and "Traceback" not in proc.stderr
    assert "looks like millimetres: pass --pose-units mm" in proc.stderr


def test_a_depth_scale_left_wrong_gets_a_note(scene, tmp_path, capsys):
    """The 0.1-mm depth read at 1 mm per unit (a YCB-V depth with the default scale): a note
    naming --depth-scale-mm and the value that fits the pose."""
    f, root, s = scene
    args = _args(scene, "--K", json.dumps(f.K.tolist()), "--pose", json.dumps(f.T_init.tolist()), "--out", str(tmp_path),
                 "--iterations", "0", "--exit-zero")
    assert cli_main(args) == EXIT_OK
    note = re.search(r"--depth-scale-mm should be about ([0-9.]+) \(now 1\)", capsys.readouterr().err)
    assert note and 0.08 < float(note.group(1)) < 0.13
    assert cli_main(args + ["--depth-scale-mm", "0.1"]) == EXIT_OK
    assert "--depth-scale-mm" not in capsys.readouterr().err


def _write(path, text: str | bytes) -> str:
    path.write_bytes(text) if isinstance(text, bytes) else path.write_text(text)
    return str(path)


MALFORMED = [  # (flag, file content or None = inline value, extra flags, expected words)
    ("--K", '{"foo": 1}', [], "needs 'cam_K'"),
    ("--K", '{"cam_K": [1, 2', [], "is not valid JSON"),
    ("--K", "[1, 2, 3, 4, 5, 6, 7, 8]", [], "expected a 3x3 matrix"),
    ("--K", '{"1": {"cam_K": [1]}, "2": {"cam_K": [1]}}', [], "pick one with --im-id"),
    ("--K", '{"1": {"cam_K": [1]}}', ["--im-id", "5"], "image 5 is not in this scene_camera.json"),
    ("--K", '{"cam_K": [572, 0, 325, 0, 573, 242, 0, 0, 1], "depth_scale": "x"}', [], "depth_scale must be a finite number"),
    ("--K", "[[0, 0, 325], [0, 573, 242], [0, 0, 1]]", [], "non-positive focal length"),
    ("--pose", '{"cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1]}', [], "needs 'cam_R_m2c' (9 numbers) and 'cam_t_m2c'"),
    ("--pose", " ".join(["1"] * 15), [], "expected a 4x4 or 3x4"),
    ("--pose", "[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, 0.6]]", [], "reflection"),
    ("--pose", "[[2, 0, 0, 0], [0, 2, 0, 0], [0, 0, 2, 0.6]]", [], "is not rigid"),
    ("--pose", "[[1, 0, 0, NaN], [0, 1, 0, 0], [0, 0, 1, 0.6]]", [], "NaN or inf"),
    ("--pose", '[{"cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0, 0, 600], "obj_id": 1}, '
               '{"cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0, 0, 600], "obj_id": 1}]', ["--obj-id", "1"],
     "appears 2 times"),
    ("--pose", b"\xff\xfe\x00binary", [], "cannot read"),
    ("--pose", None, [], "no such file"),
    ("--pose", "[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, -0.5]]", [], "--pose puts the object at Z = -0.5000 m, behind"),
    ("--rgb", None, [], "--rgb: no such file"),
    ("--depth", cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))[1].tobytes(), [], "--depth has 3 channels"),
    ("--depth", cv2.imencode(".png", np.full((4, 4), 1000, np.uint16))[1].tobytes(), [], "--depth is 4x4 but --rgb is 640x480"),
    ("--depth", "not an image", [], "OpenCV cannot decode"),
    ("--mesh", "ply\nnot a mesh", [], "--mesh: mesh file"),
]


@pytest.mark.parametrize("flag, content, extra, words", MALFORMED)
def test_malformed_inputs_exit_2_with_a_message(scene, tmp_path, capsys, flag, content, extra, words):
    f, root, s = scene
    args = {"--K": str(root / "camera.json"), "--pose": json.dumps(f.T_init.tolist())}
    value = str(tmp_path / "missing.json") if content is None else _write(tmp_path / "input.ply", content)
    argv = _args(scene, "--out", str(tmp_path / "out"))
    if flag in ("--rgb", "--depth", "--mesh"):
        argv[argv.index(flag) + 1] = value
    else:
        args[flag] = value
    argv += [x for kv in args.items() for x in kv] + extra
    assert cli_main(argv) == EXIT_USAGE
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err


@pytest.mark.parametrize("case", [0, 7, len(MALFORMED) - 1])
def test_malformed_inputs_exit_2_without_a_traceback_in_a_subprocess(scene, tmp_path, case):
    flag, content, extra, words = MALFORMED[case]
    f, root, s = scene
    args = {"--K": str(root / "camera.json"), "--pose": json.dumps(f.T_init.tolist())}
    argv = _args(scene, "--out", str(tmp_path / "out"))
    value = _write(tmp_path / "input.ply", content)
    if flag == "--mesh":
        argv[argv.index(flag) + 1] = value
    else:
        args[flag] = value
    proc = _run(argv + [x for kv in args.items() for x in kv] + extra)
    assert proc.returncode == EXIT_USAGE and words in proc.stderr and "Traceback" not in proc.stderr


def test_the_old_metres_per_unit_flag_says_what_replaced_it(scene, capsys):
    f, root, s = scene
    argv = _args(scene, "--K", str(root / "camera.json"), "--pose", json.dumps(f.T_init.tolist()), "--depth-scale", "0.001")
    assert cli_main(argv) == EXIT_USAGE
    assert "--depth-scale 0.001 is --depth-scale-mm 1" in capsys.readouterr().err


# ---------------------------------------------------------------- refine-bop


def test_refine_bop_writes_the_bop_csv_a_report_and_a_summary(scene, tmp_path):
    """Two rows of one image: one refined (ok, moved), one whose crop misses the image (not ok):
    the BOP CSV keeps BOP's columns, the report says what happened per row, the summary counts
    them, the exit status is 3; overlays are tagged with the object id and status."""
    f, root, s = scene
    results = tmp_path / "megapose_synth-test.csv"
    write_results_csv(results, [BopEstimate(1, IM_ID, 1, 0.9, f.T_init, 0.5), BopEstimate(1, IM_ID, 1, 0.4, _far(f.T_init))])
    proc = _run(["refine-bop", "--dataset", str(root), "--results", str(results), "--out", str(tmp_path / "out"),
                 "--overlays", str(tmp_path / "ov"), "--no-relocate"])
    assert proc.returncode == EXIT_NOT_OK, proc.stderr
    out_csv = tmp_path / "out" / "megapose-scflow2_synth-test.csv"
    with out_csv.open() as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == CSV_HEADER and len(rows) == 3
    with (tmp_path / "out" / "megapose-scflow2_synth-test.report.csv").open() as fh:
        report = list(csv.DictReader(fh))
    assert tuple(report[0]) == REPORT_HEADER and len(report) == 2
    assert report[0]["status"] == "ok" and float(report[0]["moved_mm"]) > 0.1 and float(report[0]["score"]) > 0
    assert report[1]["status"] != "ok" and float(report[1]["moved_mm"]) == 0.0
    assert f"2 estimates: 1 moved, 0 kept, 1 not OK ({report[1]['status']} 1)" in proc.stdout
    assert "2/2 estimates" in proc.stderr and f"scene 1 image {IM_ID} (2 estimates)" in proc.stderr
    assert (tmp_path / "ov" / f"000001_{IM_ID:06d}.png").is_file()


def test_refined_name_marks_the_method():
    from pathlib import Path

    assert refined_name(Path("x/megapose_lmo-test.csv")) == "megapose-scflow2_lmo-test.csv"
    assert refined_name(Path("inits.csv")) == "inits-scflow2.csv"


# ---------------------------------------------------------------- help


def _parsers(parser: argparse.ArgumentParser):
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from _parsers(sub)


def test_every_option_has_help_and_shows_its_default():
    for parser in _parsers(build_parser()):
        if not parser.add_help:  # the pass-through benchmarks print their own help
            continue
        text = parser.format_help()
        for action in parser._actions:
            if not action.option_strings or argparse.SUPPRESS in (action.help, action.default):
                continue
            assert action.help, (parser.prog, action.option_strings)
            if not (action.required or action.default is None or action.default is False):
                assert f"(default: {action.default})" in " ".join(text.split()), (parser.prog, action.option_strings)


def test_help_in_a_subprocess_states_units_and_exit_codes():
    proc = _run(["refine", "--help"])
    text = " ".join(proc.stdout.split())
    assert proc.returncode == 0 and "(default: m)" in text and "T_cam_obj in metres" in text
    assert "exit status: 0 every object's status is ok; 3" in text and "--depth-scale-mm" in text


def test_demo_without_out_writes_into_the_default_folder(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "scflow2", "demo", "--iterations", "1", "--threads", "1"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    res = json.loads((tmp_path / "scflow2_out" / "demo" / "result.json").read_text())
    assert res["pose_units"] == "m" and len(res["refined_pose"]) == 4

