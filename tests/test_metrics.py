"""Pose metrics against hand-computed values: ADD / ADD-S, rotation and translation errors,
symmetry sets, MSSD / MSPD, VSD on tiny depth maps, recall, AR and matching."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

try:
    import scflow2.metrics  # noqa: F401  (installed with `pip install -e .`)
except ModuleNotFoundError:  # plain checkout: the package lives in sdk/
    sys.path.insert(0, str(Path(__file__).parents[1] / "sdk"))

from scflow2 import metrics as M
from scflow2.bop import ContinuousSymmetry, ModelInfo
from scflow2.errors import InputError
from scflow2.geometry.se3 import so3_exp

HALF = np.array([0.02, 0.03, 0.05])  # box half-extents, metres
CORNERS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * HALF
K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])


def pose(rotvec=(0.0, 0.0, 0.0), t=(0.0, 0.0, 1.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = so3_exp(np.asarray(rotvec, dtype=np.float64))
    T[:3, 3] = t
    return T


def sym(rotvec, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    return pose(rotvec, t)


T_GT = pose((0.3, -0.2, 0.1), (0.05, -0.02, 0.8))
RZ_PI = sym((0.0, 0.0, math.pi))
BOX_SYMS = np.stack([np.eye(4), sym((math.pi, 0, 0)), sym((0, math.pi, 0)), RZ_PI])


# ---------------------------------------------------------------- ADD, ADD-S, R/t errors


def test_add_of_pure_translation_is_its_norm() -> None:
    pts = np.random.default_rng(0).normal(size=(50, 3)) * 0.05
    shift = np.array([0.003, -0.004, 0.012])
    T_est = T_GT.copy()
    T_est[:3, 3] += shift
    assert M.add(pts, T_est, T_GT) == pytest.approx(0.013, rel=1e-12)
    assert M.adds(pts, T_GT, T_GT) == 0.0
    assert M.translation_error_m(T_est, T_GT) == pytest.approx(0.013, rel=1e-12)
    assert M.rotation_error_deg(T_est, T_GT) == pytest.approx(0.0, abs=1e-12)


def test_adds_is_zero_under_a_symmetry_but_add_is_not() -> None:
    T_est = T_GT @ RZ_PI
    assert M.adds(CORNERS, T_est, T_GT) == pytest.approx(0.0, abs=1e-15)
    # every corner (x, y, z) -> (-x, -y, z): distance 2 sqrt(x^2 + y^2)
    assert M.add(CORNERS, T_est, T_GT) == pytest.approx(2 * math.hypot(0.02, 0.03), rel=1e-12)


def test_adds_of_a_cylinder_under_any_turn_is_small() -> None:
    mesh = trimesh.creation.cylinder(radius=0.04, height=0.1, sections=64)
    pts = M.sample_model_points(mesh, 3000, seed=1)
    T_est = T_GT @ sym((0, 0, 0.7))
    assert M.adds(pts, T_est, T_GT) < 0.003
    assert M.add(pts, T_est, T_GT) > 0.015


def test_adds_never_exceeds_add() -> None:
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(200, 3)) * 0.05
    for _ in range(5):
        T_est = pose(rng.normal(size=3) * 0.3, T_GT[:3, 3] + rng.normal(size=3) * 0.01)
        assert M.adds(pts, T_est, T_GT) <= M.add(pts, T_est, T_GT) + 1e-15


@pytest.mark.parametrize("angle_deg", [1e-4, 5.0, 30.0, 179.0, 180.0])
def test_rotation_error_of_a_known_rotation(angle_deg: float) -> None:
    axis = np.array([1.0, 2.0, -2.0]) / 3.0
    T_est = T_GT @ sym(axis * math.radians(angle_deg))
    assert M.rotation_error_deg(T_est, T_GT) == pytest.approx(angle_deg, rel=1e-9, abs=1e-9)
    assert M.rotation_error_deg(T_est[:3, :3], T_GT[:3, :3]) == pytest.approx(angle_deg, rel=1e-9)


# ---------------------------------------------------------------- symmetries, MSSD, MSPD


def test_continuous_symmetry_set_size_and_content() -> None:
    cont = [ContinuousSymmetry(axis=np.array([0.0, 0.0, 2.0]), offset_m=np.array([0.01, 0.0, 0.0]))]
    S = M.symmetry_transforms(continuous=cont)
    assert S.shape == (315, 4, 4) and math.ceil(math.pi / 0.01) == 315
    np.testing.assert_allclose(S[0], np.eye(4), atol=1e-15)
    np.testing.assert_allclose(S[1][:3, :3], so3_exp(np.array([0, 0, 2 * math.pi / 315])), atol=1e-15)
    # points on the axis through the offset stay put
    on_axis = np.array([[0.01, 0.0, -0.3], [0.01, 0.0, 0.2]])
    moved = on_axis @ np.swapaxes(S[:, :3, :3], 1, 2) + S[:, None, :3, 3]
    np.testing.assert_allclose(moved, np.broadcast_to(on_axis, moved.shape), atol=1e-15)
    assert M.symmetry_transforms(continuous=cont, include_zero_step=False).shape == (314, 4, 4)
    both = M.symmetry_transforms(discrete=[sym((math.pi, 0, 0))], continuous=cont)
    assert both.shape == (630, 4, 4)
    np.testing.assert_allclose(np.linalg.det(both[:, :3, :3]), 1.0, atol=1e-12)


def test_discrete_symmetry_set_and_model_symmetries() -> None:
    S = M.symmetry_transforms(discrete=list(BOX_SYMS[1:]))
    np.testing.assert_array_equal(S, BOX_SYMS)
    np.testing.assert_array_equal(M.symmetry_transforms(), np.eye(4)[None])
    info = ModelInfo(obj_id=1, diameter_m=0.1, symmetries_discrete=tuple(BOX_SYMS[1:]))
    np.testing.assert_array_equal(M.model_symmetries(info), BOX_SYMS)


def test_mssd_box_is_zero_with_symmetry_and_positive_without() -> None:
    T_est = T_GT @ RZ_PI
    assert M.mssd(CORNERS, T_est, T_GT, BOX_SYMS) == pytest.approx(0.0, abs=1e-15)
    assert M.mssd(CORNERS, T_est, T_GT) == pytest.approx(2 * math.hypot(0.02, 0.03), rel=1e-12)


def test_mssd_cylinder_with_continuous_symmetry() -> None:
    ang = np.linspace(0, 2 * math.pi, 36, endpoint=False)
    pts = np.stack([0.04 * np.cos(ang), 0.04 * np.sin(ang), np.repeat([-0.05, 0.05], 18)], 1)
    syms = M.symmetry_transforms(continuous=[ContinuousSymmetry(np.array([0, 0, 1.0]), np.zeros(3))])
    on_grid = T_GT @ sym((0, 0, 7 * 2 * math.pi / 315))
    assert M.mssd(pts, on_grid, T_GT, syms) == pytest.approx(0.0, abs=1e-14)
    off_grid = T_GT @ sym((0, 0, 7.5 * 2 * math.pi / 315))  # half a step: chord of pi/315
    assert M.mssd(pts, off_grid, T_GT, syms) == pytest.approx(2 * 0.04 * math.sin(math.pi / 630), rel=1e-9)
    assert M.mssd(pts, off_grid, T_GT) == pytest.approx(2 * 0.04 * math.sin(7.5 * math.pi / 315), rel=1e-9)


def test_mssd_far_translation_is_inf_with_diameter() -> None:
    T_est = T_GT.copy()
    T_est[0, 3] += 0.2
    assert M.mssd(CORNERS, T_est, T_GT, diameter=0.2) == math.inf
    assert M.mssd(CORNERS, T_est, T_GT) == pytest.approx(0.2, rel=1e-12)


def test_mspd_of_a_known_pixel_shift() -> None:
    planar = CORNERS.copy()
    planar[:, 2] = 0.0  # all points at the same depth: shift = fx dx / Z for each
    T_gt, T_est = pose(t=(0.0, 0.0, 1.0)), pose(t=(0.01, 0.0, 1.0))
    assert M.mspd(planar, K, T_est, T_gt) == pytest.approx(5.0, rel=1e-12)
    T_gt2 = pose(t=(0.0, 0.0, 2.0))
    T_est2 = pose((0, 0, math.pi), (0.0, 0.0, 2.0))
    assert M.mspd(planar, K, T_est2, T_gt2, BOX_SYMS) == pytest.approx(0.0, abs=1e-9)
    assert M.mspd(planar, K, T_est2, T_gt2) == pytest.approx(500 * 2 * math.hypot(0.02, 0.03) / 2, rel=1e-12)


def test_metric_inputs_are_checked() -> None:
    with pytest.raises(InputError, match="pts_obj"):
        M.add(np.zeros((5, 2)), T_GT, T_GT)
    with pytest.raises(InputError, match="T_est"):
        M.mssd(CORNERS, np.eye(3), T_GT)
    with pytest.raises(InputError, match="symmetries"):
        M.mssd(CORNERS, T_GT, T_GT, np.eye(4))
    with pytest.raises(InputError, match="K"):
        M.mspd(CORNERS, np.eye(4), T_GT, T_GT)
    with pytest.raises(InputError, match="n must be"):
        M.sample_model_points(trimesh.creation.box(), 0)


def test_sample_model_points_uniform_on_surface() -> None:
    # a cube whose -x face is tessellated 256x finer: the vertex mean is biased, samples are not
    box = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    v, f = box.vertices, box.faces
    for _ in range(4):
        v, f = trimesh.remesh.subdivide(v, f, face_index=np.flatnonzero(v[f][:, :, 0].max(1) < -0.049))
    fine = trimesh.Trimesh(v, f, process=False)
    assert fine.area == pytest.approx(box.area) and v[:, 0].mean() < -0.03
    pts = M.sample_model_points(fine, 4000, seed=7)
    assert pts.shape == (4000, 3) and pts.dtype == np.float64
    np.testing.assert_allclose(np.abs(pts).max(axis=1), 0.05, atol=1e-12)  # on a face
    np.testing.assert_array_equal(pts, M.sample_model_points(fine, 4000, seed=7))
    np.testing.assert_allclose(pts.mean(axis=0), 0.0, atol=0.004)


# ---------------------------------------------------------------- VSD

K_TINY = np.array([[1e6, 0.0, 1.5], [0.0, 1e6, 0.0], [0.0, 0.0, 1.0]])  # 1 x 4 image, rays ~ Z


def test_depth_to_distance_by_hand() -> None:
    Kc = np.array([[1.0, 0.0, 1.0], [0.0, 1.0, 1.0], [0.0, 0.0, 1.0]])
    dist = M.depth_to_distance(np.array([[2.0, 0.0], [0.0, 3.0]]), Kc)
    np.testing.assert_allclose(dist, [[2 * math.sqrt(3), 0.0], [0.0, 3.0]], rtol=1e-15)


def test_vsd_identical_disjoint_and_empty() -> None:
    d = np.array([[1.0, 1.0, 0.0, 0.0]])
    zeros = np.zeros_like(d)
    np.testing.assert_array_equal(M.vsd(d, d, d, K_TINY, 0.1), np.zeros(10))
    np.testing.assert_array_equal(M.vsd(d, d, zeros, K_TINY, 0.1), np.zeros(10))
    np.testing.assert_array_equal(M.vsd(d[:, ::-1], d, zeros, K_TINY, 0.1), np.ones(10))
    np.testing.assert_array_equal(M.vsd(zeros, zeros, d, K_TINY, 0.1), np.ones(10))


def test_vsd_partial_overlap_by_hand() -> None:
    d_test = np.array([[1.0, 1.0, 0.0, 1.0]])
    d_gt = np.array([[1.0, 1.0, 1.0, 0.0]])
    d_est = np.array([[1.0, 1.023, 0.0, 1.0]])
    # V_gt = [1, 1, 1, 0] (pixel 2: no measurement); V_est = [1, 1, 0, 1] (pixel 1 is 23 mm
    # behind the scene but rescued by V_gt); I = 2, U = 4; |d_gt - d_est| / diam = [0, 0.23]
    # -> e = (1 + 2) / 4 for tau <= 0.20, (0 + 2) / 4 for tau >= 0.25
    e = M.vsd(d_est, d_gt, d_test, K_TINY, diameter=0.1)
    np.testing.assert_allclose(e, [0.75] * 4 + [0.5] * 6, rtol=1e-12)


def test_vsd_occluded_pixels_are_left_out() -> None:
    d_test = np.array([[1.0, 0.5, 0.5, 1.0]])  # an occluder 0.5 m in front at pixels 1, 2
    d_gt = np.array([[1.0, 1.0, 1.0, 1.0]])
    d_est = np.array([[1.0, 1.0, 1.2, 1.0]])
    # only pixels 0 and 3 are visible in both; they agree -> 0
    np.testing.assert_array_equal(M.vsd(d_est, d_gt, d_test, K_TINY, 0.1), np.zeros(10))
    with pytest.raises(InputError, match="one size"):
        M.vsd(d_est, d_gt, d_test[:, :3], K_TINY, 0.1)


def test_vsd_from_poses_renders_or_short_cuts() -> None:
    calls = []

    def render(T: np.ndarray) -> np.ndarray:
        calls.append(T)
        return np.full((1, 4), T[2, 3], dtype=np.float32)

    T_gt = pose(t=(0.0, 0.0, 1.0))
    e = M.vsd_from_poses(render, T_gt, T_gt, np.zeros((1, 4)), K_TINY, diameter=0.1)
    np.testing.assert_array_equal(e, np.zeros(10))
    assert len(calls) == 2
    far = pose(t=(0.5, 0.0, 1.0))  # centre projections 0.5 apart > 0.05 (1/1 + 1/1)
    e_far = M.vsd_from_poses(render, far, T_gt, np.zeros((1, 4)), K_TINY, 0.1)
    np.testing.assert_array_equal(e_far, np.ones(10))
    assert len(calls) == 2


# ---------------------------------------------------------------- thresholds, recall, AR


def test_thresholds_are_the_toolkits() -> None:
    np.testing.assert_array_equal(M.VSD_TAUS, np.arange(0.05, 0.51, 0.05))
    np.testing.assert_array_equal(M.MSSD_THETAS, np.arange(0.05, 0.51, 0.05))
    assert len(M.VSD_THETAS) == 10 and M.MSSD_THETAS[-1] == pytest.approx(0.5)
    np.testing.assert_array_equal(M.MSPD_THETAS_PX, [5, 10, 15, 20, 25, 30, 35, 40, 45, 50])


def test_recall_on_hand_made_lists() -> None:
    np.testing.assert_array_equal(M.recall([0.5, 1.0, 2.5, math.inf], [1.0, 2.0, 3.0]), [0.25, 0.5, 0.75])
    # MSSD: 0.012 / 0.1 = 0.12 (correct from theta 0.15), 0.034 / 0.2 = 0.17 (from 0.2), inf never
    r = M.recall_mssd([0.012, 0.034, math.inf], [0.1, 0.2, 0.1])
    np.testing.assert_allclose(r, [0, 0, 1 / 3] + [2 / 3] * 7)
    # MSPD: 12 px is correct from 15 px at width 640; at 1280 thresholds double (10, 20, ...)
    np.testing.assert_array_equal(M.recall_mspd([12.0], 640), [0, 0, 1, 1, 1, 1, 1, 1, 1, 1])
    np.testing.assert_array_equal(M.recall_mspd([12.0], 1280), [0, 1, 1, 1, 1, 1, 1, 1, 1, 1])
    with pytest.raises(InputError, match="one per target"):
        M.recall([], [1.0])


def test_average_recall_by_hand() -> None:
    vsd = np.array([[0.0] * 10, [0.3] * 10])  # target 2 correct for theta 0.35 .. 0.50: 4 / 10
    ar = M.average_recall(
        vsd_errors=vsd,
        mssd_errors_m=[0.0, math.inf],  # 1 of 2 for every theta
        mspd_errors_px=[7.0, 100.0],  # target 1 correct from 10 px: 9 / 10, target 2 never
        diameters_m=0.1,
        image_width=640,
    )
    assert ar.ar_vsd == pytest.approx((1.0 + 0.4) / 2)
    assert ar.ar_mssd == pytest.approx(0.5)
    assert ar.ar_mspd == pytest.approx(0.45)
    assert ar.ar == pytest.approx((0.7 + 0.5 + 0.45) / 3)


def test_match_greedy_bop_rule() -> None:
    scores = [0.2, 0.9, 0.8]
    errors = np.array([[0.01, 0.01], [0.02, 0.05], [0.03, 0.5]])
    # estimate 1 (top) takes GT 0 (lowest error); estimate 2 finds GT 1 over the threshold;
    # estimate 0 is outside the top-2 and is not considered
    assert M.match_greedy(scores, errors, 0.1) == [(1, 0)]
    assert M.match_greedy(scores, errors, 1.0) == [(1, 0), (2, 1)]
    assert M.match_greedy([0.5], np.array([[0.2, 0.1]]), 0.1) == []  # strictly below
    with pytest.raises(InputError, match="E = len"):
        M.match_greedy([0.5, 0.4], np.zeros((1, 2)), 0.1)


def test_auc_by_hand() -> None:
    assert M.auc([0.0, 0.05, 0.2, math.inf], max_m=0.1) == pytest.approx((1 + 0.5 + 0 + 0) / 4)


def test_megapose_estimate_on_the_real_frame_is_plausible() -> None:
    root = Path(__file__).parents[1] / ".." / "shared" / "data" / "lmo_real_frame"
    if not (root / "test" / "000002").is_dir():
        pytest.skip(f"real LM-O frame not found at {root}")
    from scflow2.bop import BopDataset, read_results_csv

    ds = BopDataset(root)
    est = next(e for e in read_results_csv(root / "inits" / "megapose_lmo_scene2_im3.csv") if e.obj_id == 5)
    gt = next(g for g in ds.gt(2, 3) if g.obj_id == 5)
    pts = M.sample_model_points(ds.load_mesh(5), 2000, seed=0)
    diameter = ds.model_info(5).diameter_m
    # measured when written: ADD 9.3 mm, MSSD 11.1 mm (0.055 d), MSPD 2.4 px, 1.4 deg
    assert 0.002 < M.add(pts, est.T_cam_obj, gt.T_cam_obj) < 0.1 * diameter
    assert M.adds(pts, est.T_cam_obj, gt.T_cam_obj) <= M.add(pts, est.T_cam_obj, gt.T_cam_obj)
    assert M.mssd(pts, est.T_cam_obj, gt.T_cam_obj, diameter=diameter) < 0.1 * diameter
    assert 0.5 < M.mspd(pts, ds.camera(2, 3), est.T_cam_obj, gt.T_cam_obj) < 10.0
    assert 0.5 < M.rotation_error_deg(est.T_cam_obj, gt.T_cam_obj) < 5.0
