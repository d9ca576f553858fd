"""Depth polish (refine/polish.py) and pose score (refine/score.py) on synthetic RGB-D frames.

Frames: the object (asymmetric: box + bump, L-shape, bumpy blob) at ~0.6 m in front of a
background plane, rendered at 640 x 480 with exact depth (optionally 1 mm Gaussian noise and
a box occluder in front of ~30 % of the object); the 128 x 128 crop is built with
crop_box_from_pose at the *initial* pose, exactly as the refiner does. The frames are the
benchmark's (scflow2_training.bench.polish, which measures timing, accuracy vs steps and the
ranking rate).
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import trimesh

from scflow2.geometry import make_pose, perturb_pose, random_rotation, se3_act
from scflow2.refine.polish import PolishConfig, PolishStatus, polish_pose
from scflow2.refine.register import RegisterConfig, register_pose
from scflow2.refine.score import pose_score
from scflow2.render import PreparedMesh, render, render_strided, subsample
from scflow2_training.bench.polish import CROP, Frame, add_m, crop_for, make_frame, mesh, ranking_cases


def polish_case(frame: Frame, T_init: np.ndarray, cfg: PolishConfig = PolishConfig()):
    K_crop, depth_crop = crop_for(frame, T_init)
    t0 = time.perf_counter()
    res = polish_pose(frame.mesh, K_crop, T_init, depth_crop, cfg)
    return res, time.perf_counter() - t0


# -- polish --------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["box_bump", "bumpy", "l_shape"])
def test_polish_recovers_small_error_exact_depth(name):
    m = mesh(name)
    rng = np.random.default_rng(7)
    for _ in range(4):
        fr = make_frame(m, rng)
        T0 = perturb_pose(fr.T_gt, 3.0, 0.003, rng)
        res, _ = polish_case(fr, T0)
        assert res.status is PolishStatus.OK
        assert np.all(np.isfinite(res.pose))
        assert add_m(m, res.pose, fr.T_gt) < 0.0005, (name, add_m(m, T0, fr.T_gt), add_m(m, res.pose, fr.T_gt))
        assert res.inlier_fraction > 0.5 and res.residual_rms_m < 0.001 and res.weak_dofs == 0


def test_polish_improves_with_noise_and_occluder():
    rng = np.random.default_rng(11)
    before, after = [], []
    for name in ("box_bump", "bumpy", "l_shape"):
        for _ in range(3):
            fr = make_frame(mesh(name), rng, noise_m=0.001, occlude=0.3)
            assert 0.15 < fr.occluded_fraction < 0.45
            T0 = perturb_pose(fr.T_gt, 3.0, 0.003, rng)
            res, _ = polish_case(fr, T0)
            assert res.status is PolishStatus.OK
            b, a = add_m(fr.mesh, T0, fr.T_gt), add_m(fr.mesh, res.pose, fr.T_gt)
            before.append(b)
            after.append(a)
            assert a < b, (name, b, a)
    assert np.median(after) < 0.3 * np.median(before)


def test_polish_degenerate_directions_stay_put():
    """A sphere (fine enough that facets carry almost no rotation signal): rotation is
    unobservable; the solve recovers the translation and leaves the rotation alone instead of
    fitting noise (it drifted 3-8 deg before the weak directions were frozen)."""
    from scflow2.geometry import rotation_angle_deg

    m = PreparedMesh(trimesh.creation.icosphere(subdivisions=4, radius=0.05), name="sphere")
    rng = np.random.default_rng(4)
    for _ in range(3):
        fr = make_frame(m, rng, noise_m=0.001)
        T0 = perturb_pose(fr.T_gt, 3.0, 0.003, rng)
        res, _ = polish_case(fr, T0)
        assert res.status is PolishStatus.OK
        assert np.linalg.norm(res.pose[:3, 3] - fr.T_gt[:3, 3]) < 0.0005
        assert rotation_angle_deg(res.pose[:3, :3] @ T0[:3, :3].T) < 0.5
        assert res.weak_dofs == 3


def test_polish_in_the_crop_of_the_initial_pose():
    """The refiner's usage: the crop (K_crop, depth_crop) comes from the initial pose P0; the
    network's pose P_net, which differs from P0, is polished in that same crop."""
    rng = np.random.default_rng(17)
    for name in ("box_bump", "bumpy"):
        fr = make_frame(mesh(name), rng, noise_m=0.001)
        P0 = perturb_pose(fr.T_gt, 10.0, 0.01, rng)
        P_net = perturb_pose(fr.T_gt, 2.0, 0.002, rng)
        K_crop, depth_crop = crop_for(fr, P0)
        res = polish_pose(fr.mesh, K_crop, P_net, depth_crop)
        assert res.status is PolishStatus.OK
        assert add_m(fr.mesh, res.pose, fr.T_gt) < 0.5 * add_m(fr.mesh, P_net, fr.T_gt)


def test_polish_never_nan_on_bad_inputs():
    m = mesh("bumpy")
    rng = np.random.default_rng(3)
    fr = make_frame(m, rng)
    T0 = perturb_pose(fr.T_gt, 3.0, 0.003, rng)
    K_crop, depth_crop = crop_for(fr, T0)
    cases = {
        "zeros": np.zeros_like(depth_crop),
        "garbage": rng.uniform(0.0, 5.0, depth_crop.shape).astype(np.float32),
        "far_plane": np.full_like(depth_crop, 3.0),
        "sparse": np.where(rng.random(depth_crop.shape) < 0.002, depth_crop, 0.0).astype(np.float32),
        "nan_inf": np.where(rng.random(depth_crop.shape) < 0.5, np.nan, np.inf).astype(np.float32),
    }
    for what, d in cases.items():
        res = polish_pose(m, K_crop, T0, d)
        assert np.all(np.isfinite(res.pose)), what
        assert np.isfinite(res.inlier_fraction) and not np.isnan(res.residual_rms_m), what
        if res.status is not PolishStatus.OK:
            np.testing.assert_array_equal(res.pose, T0)
        # whatever it did, the pose stays near the input (trust region: at most the gates)
        assert np.linalg.norm(res.pose[:3, 3] - T0[:3, 3]) < 0.05, what
    assert polish_pose(m, K_crop, T0, cases["zeros"]).status is PolishStatus.NO_DEPTH
    assert polish_pose(m, K_crop, T0, cases["sparse"]).status is PolishStatus.DEGENERATE
    # object not visible in the crop: pose far to the side / disabled
    T_away = T0.copy()
    T_away[0, 3] += 1.0
    res = polish_pose(m, K_crop, T_away, depth_crop)
    assert res.status is PolishStatus.NOT_VISIBLE and np.array_equal(res.pose, T_away)
    res = polish_pose(m, K_crop, T0, depth_crop, PolishConfig(enabled=False))
    assert res.status is PolishStatus.DISABLED and res.renders == 0


def test_polish_refuses_mostly_occluded_and_diverging():
    rng = np.random.default_rng(8)
    fr = make_frame(mesh("box_bump"), rng, noise_m=0.001, occlude=0.9)
    assert fr.occluded_fraction > 0.8
    T0 = perturb_pose(fr.T_gt, 3.0, 0.003, rng)
    K_crop, depth_crop = crop_for(fr, T0)
    res = polish_pose(fr.mesh, K_crop, T0, depth_crop)
    assert res.status is PolishStatus.DEGENERATE and np.array_equal(res.pose, T0)
    fr = make_frame(mesh("box_bump"), rng, noise_m=0.001)
    K_crop, depth_crop = crop_for(fr, T0 := perturb_pose(fr.T_gt, 3.0, 0.003, rng))
    res = polish_pose(fr.mesh, K_crop, T0, depth_crop, PolishConfig(max_motion_m=1e-4, max_motion_frac=0.0))
    assert res.status is PolishStatus.DIVERGED and np.array_equal(res.pose, T0)


def test_polish_bounded_time():
    m = mesh("bumpy")
    rng = np.random.default_rng(5)
    fr = make_frame(m, rng, noise_m=0.001)
    T0 = perturb_pose(fr.T_gt, 10.0, 0.01, rng)
    K_crop, depth_crop = crop_for(fr, T0)
    polish_pose(m, K_crop, T0, depth_crop)  # warm-up (BVH build)
    times = []
    for _ in range(7):
        t0 = time.perf_counter()
        polish_pose(m, K_crop, T0, depth_crop)
        times.append(time.perf_counter() - t0)
    assert np.median(times) < 0.05


def test_object_frame_step_is_the_camera_frame_step():
    """The polish solves its Gauss-Newton step in the object frame (fixed Jacobian rows while a
    render is reused); register.py in the camera frame. Same residuals, same step: the two poses
    agree to rounding, the weak directions too, and a clipped (trust-region) step alike."""
    from scflow2.geometry.se3 import so3_exp
    from scflow2.refine.polish import _cross, _object_frame_step, point_to_plane_step

    rng = np.random.default_rng(3)
    T = make_pose(random_rotation(rng), [0.05, -0.02, 0.7])
    p = rng.uniform(-0.05, 0.05, (500, 3))
    n_obj = rng.normal(size=(500, 3))
    n_obj /= np.linalg.norm(n_obj, axis=1, keepdims=True)
    centre, radius = np.array([0.004, -0.003, 0.01]), 0.06
    # observed points: the model moved by a small rigid motion, plus noise along the normal
    M = make_pose(so3_exp([0.02, -0.01, 0.03]), [0.002, 0.001, -0.003])
    x_obs = se3_act(T @ M, p) + 1e-4 * rng.normal(size=(500, 1)) * (n_obj @ T[:3, :3].T)
    x, n = se3_act(T, p), n_obj @ T[:3, :3].T
    r = np.einsum("ij,ij->i", n, x - x_obs)
    wt = rng.uniform(0.2, 1.0, 500)
    J_obj = np.concatenate([n_obj, _cross(p - centre, n_obj) / radius], 1)
    for max_step in (0.05, 0.002):  # unclipped, clipped
        cam = point_to_plane_step(T, x, n, r, wt, centre, radius, max_step, 1e-4, 1e-3)
        obj = _object_frame_step(T, J_obj, r, wt, centre, radius, max_step, 1e-4, 1e-3)
        np.testing.assert_allclose(obj[0], cam[0], atol=1e-12)
        assert obj[1] == pytest.approx(cam[1], rel=1e-9) and obj[2] == cam[2]
    flat = np.c_[n_obj[:, :2], np.zeros((500, 1))]  # all normals in one plane: a weak direction
    flat /= np.linalg.norm(flat, axis=1, keepdims=True)
    J_flat = np.concatenate([flat, _cross(p - centre, flat) / radius], 1)
    n_flat = flat @ T[:3, :3].T
    r_flat = np.einsum("ij,ij->i", n_flat, x - x_obs)
    cam = point_to_plane_step(T, x, n_flat, r_flat, wt, centre, radius, 0.05, 1e-4, 1e-3)
    obj = _object_frame_step(T, J_flat, r_flat, wt, centre, radius, 0.05, 1e-4, 1e-3)
    np.testing.assert_allclose(obj[0], cam[0], atol=1e-12)
    assert obj[2] == cam[2] >= 1


# -- score ---------------------------------------------------------------------------------

@pytest.mark.parametrize("background", [True, False], ids=["plane", "no-depth-background"])
def test_score_ranks_ground_truth_above_perturbed(background):
    wins, n = 0, 0
    for m, T_gt, Tp, K_crop, depth_crop in ranking_cases(20, seed=21, background=background):
        s_gt = pose_score(m, K_crop, T_gt, depth_crop)
        s_p = pose_score(m, K_crop, Tp, depth_crop)
        assert 0.0 <= s_p.score <= 1.0 and 0.0 <= s_gt.score <= 1.0
        wins += s_gt.score > s_p.score
        n += 1
    assert n == 60
    assert wins / n > 0.95


def test_score_edge_cases():
    m = mesh("bumpy")
    rng = np.random.default_rng(2)
    fr = make_frame(m, rng)
    K_crop, depth_crop = crop_for(fr, fr.T_gt)
    gt = pose_score(m, K_crop, fr.T_gt, depth_crop)
    assert gt.score > 0.9 and gt.depth_agreement > 0.9 and gt.robust_residual_m < 0.001 and gt.n_pixels > 1000
    zero = pose_score(m, K_crop, fr.T_gt, np.zeros_like(depth_crop))
    assert zero.score == 0.0 and np.isfinite(zero.robust_residual_m)
    # model floating 3 cm in front of the visible surface (object missing): low
    T_front = fr.T_gt.copy()
    T_front[2, 3] -= 0.03
    assert pose_score(m, K_crop, T_front, depth_crop).score < 0.2
    # model sunk 3 cm behind the visible surface (looks 'occluded' everywhere): low as well
    T_back = fr.T_gt.copy()
    T_back[2, 3] += 0.03
    assert pose_score(m, K_crop, T_back, depth_crop).score < 0.2
    # not visible in the crop
    T_away = fr.T_gt.copy()
    T_away[0, 3] += 1.0
    away = pose_score(m, K_crop, T_away, depth_crop)
    assert away.score == 0.0 and away.n_pixels == 0
    # the observed-mask term: the true mask keeps the score, an empty mask zeroes it
    true_mask = render(m, K_crop, fr.T_gt, depth_crop.shape).mask
    with_mask = pose_score(m, K_crop, fr.T_gt, depth_crop, obs_mask=true_mask)
    assert with_mask.mask_agreement > 0.95 and with_mask.score > 0.9
    assert pose_score(m, K_crop, fr.T_gt, depth_crop, obs_mask=np.zeros_like(true_mask)).score == 0.0


def test_score_edge_term_without_background_depth():
    """No depth around the object (dark or out-of-range background): the few ring pixels with
    depth are the object's own edge pixels; they must not zero the edge term at the true pose,
    and a pose pulled 2 cm towards the camera (a larger silhouette that covers every object
    pixel) must not win."""
    m = mesh("box_bump")
    for seed in range(4):
        fr = make_frame(m, np.random.default_rng(40 + seed), noise_m=0.001, background=False)
        K_crop, depth_crop = crop_for(fr, fr.T_gt)
        gt = pose_score(m, K_crop, fr.T_gt, depth_crop)
        assert gt.edge_agreement > 0.9 and gt.score > 0.85
        T_near = fr.T_gt.copy()
        T_near[:3, 3] *= 1 - 0.02 / T_near[2, 3]
        assert pose_score(m, K_crop, T_near, depth_crop).score < gt.score


def test_polish_then_score_never_worse():
    """The selection rule of the refiner: best score among (initial, polished) wins."""
    rng = np.random.default_rng(31)
    for name in ("box_bump", "bumpy"):
        fr = make_frame(mesh(name), rng, noise_m=0.001)
        T0 = perturb_pose(fr.T_gt, 3.0, 0.003, rng)
        K_crop, depth_crop = crop_for(fr, T0)
        res = polish_pose(fr.mesh, K_crop, T0, depth_crop)
        s0 = pose_score(fr.mesh, K_crop, T0, depth_crop).score
        s1 = pose_score(fr.mesh, K_crop, res.pose, depth_crop).score
        assert s1 > s0



def test_shared_renders_give_identical_results():
    """The refiner reuses renders (the crop render at P0 subsampled for the initial pose's
    score; the score's render as the polish's first model): exactly what fresh renders give."""
    rng = np.random.default_rng(41)
    fr = make_frame(mesh("l_shape"), rng, noise_m=0.001)
    T0 = perturb_pose(fr.T_gt, 5.0, 0.005, rng)
    K_crop, depth_crop = crop_for(fr, T0)
    full = render(fr.mesh, K_crop, T0, depth_crop.shape)
    strided = render_strided(fr.mesh, K_crop, T0, depth_crop.shape, 2)
    sub = subsample(full, 2)
    assert strided.rgb is None and sub.depth.shape == strided.depth.shape == (CROP // 2, CROP // 2)
    np.testing.assert_array_equal(sub.mask, strided.mask)
    np.testing.assert_allclose(sub.depth, strided.depth, rtol=1e-6)
    assert pose_score(fr.mesh, K_crop, T0, depth_crop, ren=sub).score == pytest.approx(
        pose_score(fr.mesh, K_crop, T0, depth_crop).score, abs=1e-9)
    a = polish_pose(fr.mesh, K_crop, T0, depth_crop, ren=strided)
    b = polish_pose(fr.mesh, K_crop, T0, depth_crop)
    np.testing.assert_array_equal(a.pose, b.pose)
    with pytest.raises(ValueError, match="stride"):
        pose_score(fr.mesh, K_crop, T0, depth_crop, ren=full)


# -- registration rescue (nearest-neighbour ICP) ------------------------------------------

def test_register_reaches_beyond_the_polish_basin():
    """From 20 deg / 20 mm (outside the projective polish's basin) the NN-ICP rescue brings
    most cases under 0.1 d ADD (which candidate is returned is the refiner's score-based
    choice; here only the reach is checked)."""
    rng = np.random.default_rng(51)
    reg_ok, pol_ok, n = 0, 0, 0
    for name in ("box_bump", "bumpy", "l_shape"):
        for _ in range(4):
            fr = make_frame(mesh(name), rng, noise_m=0.001)
            T0 = perturb_pose(fr.T_gt, 20.0, 0.02, rng)
            K_crop, depth_crop = crop_for(fr, T0)
            reg = register_pose(fr.mesh, K_crop, T0, depth_crop)
            pol = polish_pose(fr.mesh, K_crop, T0, depth_crop)
            d = fr.mesh.diameter
            reg_ok += add_m(fr.mesh, reg.pose, fr.T_gt) < 0.1 * d
            pol_ok += add_m(fr.mesh, pol.pose, fr.T_gt) < 0.1 * d
            n += 1
            assert np.all(np.isfinite(reg.pose)) and reg.steps_run <= 3 * RegisterConfig().steps_per_distance
    print(f"ADD < 0.1 d from 20 deg / 20 mm: register {reg_ok}/{n}, polish {pol_ok}/{n}")
    assert reg_ok >= 0.75 * n and reg_ok > pol_ok, (reg_ok, pol_ok, n)


def test_register_never_nan_and_flags_failures():
    fr = make_frame(mesh("bumpy"), np.random.default_rng(52))
    K_crop, depth_crop = crop_for(fr, fr.T_gt)
    res = register_pose(fr.mesh, K_crop, fr.T_gt, np.zeros_like(depth_crop))
    assert res.status is PolishStatus.NO_DEPTH and np.array_equal(res.pose, fr.T_gt)
    away = fr.T_gt.copy()
    away[0, 3] += 1.0
    assert register_pose(fr.mesh, K_crop, away, depth_crop).status is PolishStatus.NOT_VISIBLE
    noisy = np.where(np.random.default_rng(0).random(depth_crop.shape) < 0.5, np.nan, depth_crop)
    assert np.all(np.isfinite(register_pose(fr.mesh, K_crop, fr.T_gt, noisy).pose))
    assert register_pose(fr.mesh, K_crop, fr.T_gt, depth_crop, RegisterConfig(enabled=False)).status is PolishStatus.DISABLED
    for bad in ({"distances_m": ()}, {"steps_per_distance": 0}, {"render_stride": 0}):
        with pytest.raises(ValueError):
            RegisterConfig(**bad)
