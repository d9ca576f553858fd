"""The CLI (demo, refine, refine-bop) and the samples, over the bundled default model."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import cv2
import numpy as np
import pytest

import scflow2
from scflow2 import RefinerConfig
from scflow2.bop import read_results_csv
from scflow2.cli import main as cli_main
from scflow2.demo import sample_frame

from conftest import LMO_DIR, REPO

BLOCK_TORCH = """
import sys
class _Block:
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ImportError("torch blocked")
sys.meta_path.insert(0, _Block())
"""


def _run_cli_without_torch(args: list[str]) -> subprocess.CompletedProcess:
    code = BLOCK_TORCH + textwrap.dedent(f"""
        from scflow2.cli import main
        rc = main({args!r})
        assert "torch" not in sys.modules
        sys.exit(rc)
    """)
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)


def test_default_model_is_bundled():
    folder = scflow2.default_model_dir()
    assert (folder / "manifest.json").exists()
    scflow2.PoseRefiner.from_onnx(folder)


def test_demo_without_torch(tmp_path):
    out = _run_cli_without_torch(["demo", "--out", str(tmp_path)])
    assert out.returncode == 0, out.stderr
    result = json.loads((tmp_path / "result.json").read_text())
    assert result["status"] == "ok" and np.isfinite(np.array(result["refined_pose"])).all()
    assert cv2.imread(str(tmp_path / "overlay.png")).shape == (480, 640, 3)


def test_refine_command_from_files_without_torch(tmp_path):
    f = sample_frame(1)
    cv2.imwrite(str(tmp_path / "rgb.png"), cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(tmp_path / "depth.png"), np.round(f.depth * 1000).astype(np.uint16))
    (tmp_path / "K.json").write_text(json.dumps(f.K.tolist()))
    (tmp_path / "pose.json").write_text(json.dumps(f.T_init.tolist()))
    f.mesh.trimesh.export(tmp_path / "mesh.ply")
    out = _run_cli_without_torch(["refine", "--rgb", str(tmp_path / "rgb.png"), "--depth", str(tmp_path / "depth.png"),
                                  "--K", str(tmp_path / "K.json"), "--mesh", str(tmp_path / "mesh.ply"),
                                  "--pose", str(tmp_path / "pose.json"), "--out", str(tmp_path / "out")])
    assert out.returncode == 0, out.stderr
    res = json.loads((tmp_path / "out" / "result.json").read_text())
    assert res["status"] == "ok" and (tmp_path / "out" / "overlay.png").exists()


def test_refine_command_takes_a_mask(tmp_path, capsys):
    """--mask PNG (nonzero = object): a pose 25 cm across and 20 cm deeper (about a diameter) is re-centred on it ("recentred" in
    result.json) and ends within 2 mm; an unreadable mask file is a clear error."""
    from scflow2.render import render

    f = sample_frame(0)
    cv2.imwrite(str(tmp_path / "rgb.png"), cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(tmp_path / "depth.png"), np.round(f.depth * 1000).astype(np.uint16))
    cv2.imwrite(str(tmp_path / "mask.png"), render(f.mesh, f.K, f.T_gt, f.depth.shape).mask.astype(np.uint8) * 255)
    f.mesh.trimesh.export(tmp_path / "mesh.ply")
    pose = f.T_gt.copy()
    pose[0, 3] += 0.25
    pose[2, 3] += 0.2
    args = ["refine", "--rgb", str(tmp_path / "rgb.png"), "--depth", str(tmp_path / "depth.png"), "--K", json.dumps(f.K.tolist()),
            "--mesh", str(tmp_path / "mesh.ply"), "--pose", json.dumps(pose.tolist()), "--out", str(tmp_path / "out")]
    assert cli_main(args + ["--mask", str(tmp_path / "mask.png")]) == 0
    res = json.loads((tmp_path / "out" / "result.json").read_text())
    assert res["recentred"] and np.linalg.norm(np.array(res["pose"])[:3, 3] - f.T_gt[:3, 3]) < 0.002
    assert cli_main(args + ["--mask", str(tmp_path / "missing.png")]) == 2
    assert "--mask: no such file" in capsys.readouterr().err


def test_refine_command_reports_bad_input_cleanly(tmp_path, capsys):
    """A mesh in millimetres without --mesh-units mm: exit 2, the hint names the flag."""
    f = sample_frame(1)
    cv2.imwrite(str(tmp_path / "rgb.png"), cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(tmp_path / "depth.png"), np.round(f.depth * 1000).astype(np.uint16))
    mesh_mm = f.mesh.trimesh.copy()
    mesh_mm.apply_scale(1000.0)
    mesh_mm.export(tmp_path / "mesh.ply")
    rc = cli_main(["refine", "--rgb", str(tmp_path / "rgb.png"), "--depth", str(tmp_path / "depth.png"),
                   "--K", json.dumps(f.K.tolist()), "--mesh", str(tmp_path / "mesh.ply"),
                   "--pose", json.dumps(f.T_init.tolist()), "--out", str(tmp_path / "out")])
    assert rc == 2 and "looks like millimetres: pass --mesh-units mm" in capsys.readouterr().err


@pytest.mark.skipif(not LMO_DIR.exists(), reason="shared LM-O frame not available")
def test_refine_bop_on_real_frame(tmp_path):
    src = LMO_DIR / "inits" / "megapose_lmo_scene2_im3.csv"
    out_csv = tmp_path / "refined.csv"
    rc = cli_main(["refine-bop", "--dataset", str(LMO_DIR), "--results", str(src), "--out", str(out_csv),
                   "--overlays", str(tmp_path / "ov")])
    rows_in, rows_out = read_results_csv(src), read_results_csv(out_csv)
    report = (tmp_path / "refined.report.csv").read_text().splitlines()
    assert len(report) == len(rows_in) + 1
    assert rc == (0 if all(line.split(",")[3] == "ok" for line in report[1:]) else 3)
    assert len(rows_out) == len(rows_in)
    for a, b in zip(rows_in, rows_out):
        assert (a.scene_id, a.im_id, a.obj_id, a.score) == (b.scene_id, b.im_id, b.obj_id, b.score)
        assert b.time_s > 0 and np.isfinite(b.T_cam_obj).all()
        R = b.T_cam_obj[:3, :3]
        assert np.abs(R.T @ R - np.eye(3)).max() < 1e-6
    assert (tmp_path / "ov" / "000002_000003.png").exists()


def test_no_relocate_and_network_below_set_the_refiners_config_for_refine_and_refine_bop():
    from scflow2.cli import _config, _model, build_parser

    for cmd in (["refine", "--rgb", "a", "--depth", "b", "--K", "c", "--mesh", "d", "--pose", "e", "--out", "f"],
                ["refine-bop", "--dataset", "a", "--results", "b", "--out", "c"]):
        on, off = build_parser().parse_args(cmd), build_parser().parse_args(cmd + ["--no-relocate"])
        assert not on.no_relocate and off.no_relocate
        assert _model(on).config.relocate_below == 0.5 and _model(off).config.relocate_below == 0.0
        fast, every = (build_parser().parse_args(cmd + ["--network-below", v]) for v in ("0.8", "0"))
        assert _model(on).config.network_below == RefinerConfig().network_below == 0.85
        assert _model(fast).config.network_below == 0.8 and _model(every).config.network_below == 0.0
        assert _config(fast).network_below == 0.8  # (the Ray engine's workers get the same config)
        for bad in ("1.5", "-0.1", "fast", "nan"):  # a bad flag: exit 2 before any input is read
            with pytest.raises(SystemExit) as exit_:
                build_parser().parse_args(cmd + ["--network-below", bad])
            assert exit_.value.code == 2


SAMPLES = [
    ("refine_synthetic.py", []),
    ("refine_many_objects.py", []),
    ("refine_with_mask.py", []),
    ("refine_lmo_frame.py", ["--data", str(LMO_DIR)]),
    ("refine_bop_file.py", ["--dataset", str(LMO_DIR), "--results", str(LMO_DIR / "inits" / "megapose_lmo_scene2_im3.csv")]),
]


@pytest.mark.parametrize("script, extra", SAMPLES)
def test_samples_run(tmp_path, script, extra):
    if "lmo" in script or "bop" in script:
        if not LMO_DIR.exists():
            pytest.skip("shared LM-O frame not available")
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, str(REPO / "samples" / script), *extra, "--out", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert out.is_dir() and any(out.iterdir())


def test_overlay_crop_around_the_silhouettes():
    """draw_overlay(crop_side=S): an S x S picture around the contours, also for an object cut by
    the image border (padded, not clipped); without it the full frame."""
    from scflow2.demo import sample_frame
    from scflow2.overlay import AFTER_BGR, BEFORE_BGR, draw_overlay

    f = sample_frame(0)
    layers = [(f.mesh, f.T_init, BEFORE_BGR, "before"), (f.mesh, f.T_gt, AFTER_BGR, "after")]
    full = draw_overlay(f.rgb, f.K, layers)
    assert full.shape == (*f.rgb.shape[:2], 3)
    crop = draw_overlay(f.rgb, f.K, layers, crop_side=200)
    assert crop.shape == (200, 200, 3)
    below_legend = crop[60:]  # both contours are in the picture, not only the legend's text
    assert np.any(np.all(below_legend == AFTER_BGR, axis=-1)) and np.any(np.all(below_legend == BEFORE_BGR, axis=-1))
    edge = f.T_gt.copy()
    edge[0, 3] += edge[2, 3] * (f.rgb.shape[1] - f.K[0, 2]) / f.K[0, 0]  # centre on the right image border
    assert draw_overlay(f.rgb, f.K, [(f.mesh, edge, AFTER_BGR, "at the border")], crop_side=128).shape == (128, 128, 3)
