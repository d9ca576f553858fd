"""BOP I/O: a generated BOP folder (mm on disk -> metres out), results-CSV round trips, error
paths, and the real LM-O frame in shared/data."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

try:
    import scflow2.bop  # noqa: F401  (installed with `pip install -e .`)
except ModuleNotFoundError:  # plain checkout: the package lives in sdk/
    sys.path.insert(0, str(Path(__file__).parents[1] / "sdk"))

from scflow2.bop import BopDataset, BopEstimate, read_results_csv, write_results_csv
from scflow2.errors import InputError
from scflow2.geometry.se3 import so3_exp

LMO = Path(__file__).parents[1] / ".." / "shared" / "data" / "lmo_real_frame"

K_LIST = [500.0, 0.0, 32.0, 0.0, 510.0, 24.0, 0.0, 0.0, 1.0]
R_GT = so3_exp(np.array([0.1, -0.2, 0.3]))
T_GT_MM = [10.0, -20.0, 700.0]
SYM_Z_PI_MM = [-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 5.0, 0, 0, 0, 1]  # R_z(pi), t = (0, 0, 5 mm)


def _write_json(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))


@pytest.fixture()
def bop_root(tmp_path: Path) -> Path:
    """A one-scene, one-image BOP folder in mm: 64 x 48 images, a 40 x 60 x 80 mm box model."""
    scene = tmp_path / "test" / "000001"
    _write_json(scene / "scene_camera.json", {"0": {"cam_K": K_LIST, "depth_scale": 0.1}})
    gt = {"obj_id": 3, "cam_R_m2c": R_GT.ravel().tolist(), "cam_t_m2c": T_GT_MM}
    _write_json(scene / "scene_gt.json", {"0": [gt]})
    _write_json(scene / "scene_gt_info.json", {"0": [{"bbox_visib": [1, 2, 3, 4], "visib_fract": 0.5}]})
    info = {
        "diameter": 107.703,
        "symmetries_discrete": [SYM_Z_PI_MM],
        "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 12.0]}],
    }
    _write_json(tmp_path / "models" / "models_info.json", {"3": info})
    trimesh.creation.box(extents=(40.0, 60.0, 80.0)).export(tmp_path / "models" / "obj_000003.ply")
    bgr = np.zeros((48, 64, 3), np.uint8)
    bgr[..., 2] = 200  # red in OpenCV's BGR order
    (scene / "rgb").mkdir()
    cv2.imwrite(str(scene / "rgb" / "000000.png"), bgr)
    raw = np.zeros((48, 64), np.uint16)
    raw[10, 20] = 7000  # x depth_scale 0.1 = 700 mm
    (scene / "depth").mkdir()
    cv2.imwrite(str(scene / "depth" / "000000.png"), raw)
    return tmp_path


# ---------------------------------------------------------------- generated dataset


def test_dataset_reads_camera_gt_and_images(bop_root: Path) -> None:
    ds = BopDataset(bop_root)
    assert ds.scene_ids() == [1] and ds.im_ids(1) == [0]
    np.testing.assert_array_equal(ds.camera(1, 0), np.reshape(K_LIST, (3, 3)))
    (inst,) = ds.gt(1, 0)
    assert inst.obj_id == 3 and inst.T_cam_obj.dtype == np.float64
    np.testing.assert_allclose(inst.T_cam_obj[:3, :3], R_GT, atol=1e-15)
    np.testing.assert_allclose(inst.T_cam_obj[:3, 3], [0.01, -0.02, 0.7], rtol=1e-15)
    np.testing.assert_array_equal(inst.T_cam_obj[3], [0, 0, 0, 1])
    assert ds.gt_info(1, 0)[0]["visib_fract"] == 0.5
    rgb = ds.rgb(1, 0)
    assert rgb.shape == (48, 64, 3) and rgb.dtype == np.uint8
    assert rgb[0, 0].tolist() == [200, 0, 0]
    depth = ds.depth(1, 0)
    assert depth.dtype == np.float32 and depth.shape == (48, 64)
    assert depth[10, 20] == np.float32(0.7) and np.count_nonzero(depth) == 1


def test_dataset_models_in_metres(bop_root: Path) -> None:
    ds = BopDataset(bop_root)
    assert ds.obj_ids() == [3]
    info = ds.model_info(3)
    assert info.diameter_m == pytest.approx(0.107703, rel=1e-15)
    (S,) = info.symmetries_discrete
    np.testing.assert_array_equal(S[:3, :3], np.diag([-1.0, -1.0, 1.0]))
    np.testing.assert_allclose(S[:3, 3], [0.0, 0.0, 0.005])
    (C,) = info.symmetries_continuous
    np.testing.assert_array_equal(C.axis, [0, 0, 1])
    np.testing.assert_allclose(C.offset_m, [0.0, 0.0, 0.012])
    mesh = ds.load_mesh(3)
    np.testing.assert_allclose(mesh.extents, [0.04, 0.06, 0.08], rtol=1e-12)
    assert ds.model_path(3).name == "obj_000003.ply"


def test_gt_info_absent_is_none(bop_root: Path) -> None:
    (bop_root / "test" / "000001" / "scene_gt_info.json").unlink()
    assert BopDataset(bop_root).gt_info(1, 0) is None


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda ds: ds.camera(1, 5), "image 5 is not listed"),
        (lambda ds: ds.camera(2, 0), "scene_camera.json not found"),
        (lambda ds: ds.load_mesh(4), "model of object 4 not found"),
        (lambda ds: ds.model_info(4), "object 4 is not in"),
    ],
)
def test_dataset_missing_entries_raise(bop_root: Path, call, match: str) -> None:
    with pytest.raises(InputError, match=match):
        call(BopDataset(bop_root))


def test_dataset_missing_split_and_images(bop_root: Path) -> None:
    with pytest.raises(InputError, match="split folder"):
        BopDataset(bop_root, split="val")
    (bop_root / "test" / "000001" / "depth" / "000000.png").unlink()
    with pytest.raises(InputError, match="no depth image"):
        BopDataset(bop_root).depth(1, 0)


def test_dataset_malformed_json_raise(bop_root: Path) -> None:
    cam = bop_root / "test" / "000001" / "scene_camera.json"
    _write_json(cam, {"0": {"cam_K": [1.0, 2.0], "depth_scale": 1.0}})
    with pytest.raises(InputError, match="cam_K must be a list of 9 numbers"):
        BopDataset(bop_root).camera(1, 0)
    cam.write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        BopDataset(bop_root).camera(1, 0)
    info = bop_root / "models" / "models_info.json"
    _write_json(info, {"3": {"diameter": 1.0, "symmetries_discrete": [[1, 0, 0]]}})
    with pytest.raises(InputError, match=r"symmetries_discrete\[0\] must be a list of 16"):
        BopDataset(bop_root).model_info(3)


def test_depth_must_be_uint16(bop_root: Path) -> None:
    path = bop_root / "test" / "000001" / "depth" / "000000.png"
    cv2.imwrite(str(path), np.zeros((4, 4), np.uint8))
    with pytest.raises(InputError, match="uint16"):
        BopDataset(bop_root).depth(1, 0)


# ---------------------------------------------------------------- results CSV


def _estimate(rotvec, t_m, score: float, time_s: float, ids=(1, 2, 3)) -> BopEstimate:
    T = np.eye(4)
    T[:3, :3] = so3_exp(np.asarray(rotvec, dtype=np.float64))
    T[:3, 3] = t_m
    return BopEstimate(*ids, score=score, T_cam_obj=T, time_s=time_s)


def _assert_same(a: list[BopEstimate], b: list[BopEstimate]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert (x.scene_id, x.im_id, x.obj_id) == (y.scene_id, y.im_id, y.obj_id)
        assert x.score == y.score and x.time_s == y.time_s
        np.testing.assert_array_equal(x.T_cam_obj, y.T_cam_obj)  # bit-identical floats


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    rotvec=st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
    t_m=st.lists(finite, min_size=3, max_size=3),
    score=finite,
    time_s=st.one_of(st.just(-1.0), st.floats(0.0, 1e4)),
)
def test_csv_write_read_is_exact(tmp_path: Path, rotvec, t_m, score, time_s) -> None:
    est = [
        _estimate(rotvec, t_m, score, time_s),
        _estimate([0, 0, 0], [0.0, -0.0, 1.0], 0.5, -1.0, (7, 8, 9)),
    ]
    path = tmp_path / "out" / "res.csv"
    write_results_csv(path, est)
    _assert_same(read_results_csv(path), est)


def test_csv_file_layout(tmp_path: Path) -> None:
    path = tmp_path / "res.csv"
    write_results_csv(path, [_estimate([0, 0, 0], [0.1, -0.02, 1.5], 0.25, -1.0)])
    header, row = path.read_text().splitlines()
    assert header == "scene_id,im_id,obj_id,score,R,t,time"
    fields = row.split(",")
    assert fields[:4] == ["1", "2", "3", "0.25"]
    assert fields[4].split() == ["1.0", "0.0", "0.0", "0.0", "1.0", "0.0", "0.0", "0.0", "1.0"]
    assert [float(v) for v in fields[5].split()] == [100.0, -20.0, 1500.0]  # mm on disk
    assert float(fields[6]) == -1.0


def test_csv_without_header_and_blank_lines(tmp_path: Path) -> None:
    path = tmp_path / "res.csv"
    path.write_text("\n1,2,3,0.5,1 0 0 0 1 0 0 0 1,1 2 3000,0.1\n\n")
    (e,) = read_results_csv(path)
    np.testing.assert_array_equal(e.T_cam_obj[:3, 3], [0.001, 0.002, 3.0])
    assert e.time_s == 0.1


@pytest.mark.parametrize(
    "row, match",
    [
        ("1,2,3,0.5,1 0 0 0 1 0 0 0 1,1 2 3", "has 6 comma-separated fields"),
        ("1,2,3,0.5,1 0 0 0 1 0 0 0,1 2 3,0.1", "R needs 9 numbers"),
        ("1,2,3,0.5,1 0 0 0 1 0 0 0 1,1 2,0.1", "R needs 9 numbers"),
        ("1,2,x,0.5,1 0 0 0 1 0 0 0 1,1 2 3,0.1", "must be integers"),
        ("1,2,3,high,1 0 0 0 1 0 0 0 1,1 2 3,0.1", "must be numbers"),
        ("1,2,3,0.5,1 0 0 0 1 0 0 0 1,1 2 abc,0.1", "must be numbers"),
        ("1,2,3,0.5,1 0 0 0 1 0 0 0 nan,1 2 3,0.1", "NaN or inf"),
    ],
)
def test_csv_malformed_raise(tmp_path: Path, row: str, match: str) -> None:
    path = tmp_path / "bad.csv"
    path.write_text("scene_id,im_id,obj_id,score,R,t,time\n" + row + "\n")
    with pytest.raises(InputError, match=match) as info:
        read_results_csv(path)
    assert "line 2" in str(info.value)


def test_csv_missing_file_and_bad_pose_raise(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="results CSV not found"):
        read_results_csv(tmp_path / "nope.csv")
    bad = BopEstimate(1, 2, 3, 0.5, np.eye(3), -1.0)
    with pytest.raises(InputError, match=r"estimates\[0\].T_cam_obj"):
        write_results_csv(tmp_path / "x.csv", [bad])
    assert isinstance(InputError("x"), ValueError)


# ---------------------------------------------------------------- the real LM-O frame


@pytest.fixture(scope="module")
def lmo() -> BopDataset:
    if not (LMO / "test" / "000002").is_dir():
        pytest.skip(f"real LM-O frame not found at {LMO}")
    return BopDataset(LMO)


def test_lmo_frame_gt_camera_depth(lmo: BopDataset) -> None:
    gt = lmo.gt(2, 3)
    assert sorted(g.obj_id for g in gt) == [1, 5, 6, 8, 9, 10, 11, 12]
    for g in gt:
        R = g.T_cam_obj[:3, :3]
        # LM-O's published GT rotations are off orthonormal by up to 2e-3 (obj 8); kept as read
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=5e-3)
        assert 0.3 < g.T_cam_obj[2, 3] < 2.0
    K = lmo.camera(2, 3)
    assert 500 < K[0, 0] < 650 and 500 < K[1, 1] < 650
    assert 300 < K[0, 2] < 340 and 220 < K[1, 2] < 260
    depth, rgb = lmo.depth(2, 3), lmo.rgb(2, 3)
    assert depth.shape == (480, 640) and rgb.shape == (480, 640, 3)
    valid = depth[depth > 0]
    assert valid.size > 0.5 * depth.size
    assert 0.3 < valid.min() and valid.max() < 2.0 and 0.8 < np.median(valid) < 1.5


def test_lmo_models_in_metres(lmo: BopDataset) -> None:
    info = lmo.model_info(5)
    assert info.diameter_m == pytest.approx(0.201404)
    mesh = lmo.load_mesh(5)
    np.testing.assert_allclose(mesh.extents, [0.100792, 0.181796, 0.193734], rtol=1e-4)


def test_lmo_megapose_csv(lmo: BopDataset, tmp_path: Path) -> None:
    est = read_results_csv(LMO / "inits" / "megapose_lmo_scene2_im3.csv")
    assert len(est) == 9
    assert {(e.scene_id, e.im_id) for e in est} == {(2, 3)}
    assert sorted(e.obj_id for e in est) == [1, 5, 6, 8, 9, 10, 11, 11, 12]
    first = est[0]
    assert first.obj_id == 5 and first.score == pytest.approx(0.9999997615814209)
    np.testing.assert_allclose(first.T_cam_obj[:3, 3], [0.13489975, 0.04380922, 0.97393713], atol=1e-8)
    assert all(0.3 < e.T_cam_obj[2, 3] < 2.0 for e in est if e.score > 0.9)
    assert all(0.3 < e.T_cam_obj[2, 3] < 3.5 for e in est)  # one false positive sits at 2.96 m
    gt5 = next(g for g in lmo.gt(2, 3) if g.obj_id == 5)
    assert np.linalg.norm(first.T_cam_obj[:3, 3] - gt5.T_cam_obj[:3, 3]) < 0.02
    path = tmp_path / "megapose_again.csv"
    write_results_csv(path, est)
    again = read_results_csv(path)
    _assert_same(again, est)
    write_results_csv(path, again)
    _assert_same(read_results_csv(path), est)
