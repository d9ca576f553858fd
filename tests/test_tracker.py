"""PoseTracker / MultiObjectTracker: tracking a short synthetic sequence, the motion prior,
the lost rule and reset, several objects, configuration and input errors."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from scflow2 import (
    InputError, MultiObjectTracker, PoseTracker, RefinerConfig, RefineResult, Source, Status, TrackerConfig, TrackStatus,
)
from scflow2.demo import DEMO_K, bundled_mesh, pose_errors
from scflow2.geometry.se3 import make_pose, rotation_angle_deg, se3_exp, se3_log, so3_exp
from scflow2.metrics import adds
from scflow2.refine.inputs import crop_inputs
from scflow2.render import Appearance, Light, PreparedMesh, render, render_scene
from scflow2.track import _Track

K_QVGA = np.diag([0.5, 0.5, 1.0]) @ DEMO_K  # 320 x 240: a quarter of the pixels to render
SIZE = (240, 320)
STEP_M, STEP_DEG = 0.01, 3.0  # the motion per frame
AXIS = np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])
DIRECTION = np.array([1.0, 0.3, 0.4]) / np.linalg.norm([1.0, 0.3, 0.4])


@pytest.fixture(scope="module")
def table():
    albedo = lambda x, n: 0.45 + 0.15 * np.sign(np.sin(x[:, :1] * 60)) * [1, 0.8, 0.6]  # noqa: E731
    return PreparedMesh(trimesh.creation.box(extents=(2.0, 2.0, 0.01)), appearance=Appearance(albedo_fn=albedo)), \
        make_pose(so3_exp([0.35, 0, 0]), [0, 0, 0.74])


@pytest.fixture(scope="module")
def mesh():
    return bundled_mesh()


def moving_pose(k: int, T0: np.ndarray) -> np.ndarray:
    """Frame k's pose: T0 turned k x STEP_DEG about its origin and shifted k x STEP_M."""
    return make_pose(so3_exp(AXIS * np.radians(STEP_DEG) * k) @ T0[:3, :3], T0[:3, 3] + DIRECTION * STEP_M * k)


def render_frame(objects, table, seed: int = 0, K=K_QVGA, size=SIZE):
    """objects: [(mesh, T_cam_obj)] over the table -> (rgb uint8, depth float32 metres) with
    sensor-like noise (1 mm + 0.2 %)."""
    rng = np.random.default_rng(seed)
    r = render_scene(list(objects) + [table], K, size, light=Light(direction=(0.3, -0.5, -0.8), ambient=0.35,
                                                                        diffuse=0.65, specular=0.15))
    rgb = np.clip(r.rgb * 255 + rng.normal(0, 3, r.rgb.shape), 0, 255).astype(np.uint8)
    depth = r.depth * (1 + rng.normal(0, 0.002, r.depth.shape)) + rng.normal(0, 0.001, r.depth.shape)
    return rgb, np.where(r.mask, depth, 0).astype(np.float32)


T0 = make_pose(so3_exp([0.9, 0.3, -0.4]), [-0.02, -0.01, 0.62])


@pytest.fixture(scope="module")
def sequence(mesh, table):
    """8 frames of the bundled mesh moving 1 cm / 3 deg per frame, with their poses."""
    poses = [moving_pose(k, T0) for k in range(8)]
    return [render_frame([(mesh, T)], table, seed=k) + (T,) for k, T in enumerate(poses)]


def test_tracks_a_small_motion(refiner, mesh, sequence):
    tracker = PoseTracker(refiner, mesh, K_QVGA, sequence[0][2])
    for k, (rgb, depth, T) in enumerate(sequence):
        res = tracker.update(rgb, depth)
        assert res.status is TrackStatus.TRACKING and res.message == "" and res.frame == k
        assert pose_errors(mesh, res.pose, T)["add_mm"] < 3.0, k
        assert 0.5 <= res.score <= 1.0 and res.ms > 0 and res.refine is not None
    # the prior's start is within a few mm of the truth (the refiner from a pose one frame old: 1 cm off)
    assert pose_errors(mesh, res.predicted, T)["add_mm"] < 5.0


def _measured(pose: np.ndarray, score: float = 1.0) -> RefineResult:
    return RefineResult(pose, pose, [pose], Status.OK, score)


def test_prior_predicts_constant_velocity_exactly(mesh):
    """T_k = D^k T_0 (a screw motion about an axis off the camera centre): after two measured
    frames the prediction is D T_k, to float64 rounding; damping d predicts exp(d log D) T_k."""
    D = se3_exp([0.01, -0.004, 0.006, 0.02, -0.05, 0.03])
    poses = [np.linalg.matrix_power(D, k) @ T0 for k in range(6)]
    for damping in (1.0, 0.5):
        cfg = TrackerConfig(damping=damping)
        track = _Track(mesh, poses[0].copy())
        np.testing.assert_array_equal(track.predict(damping), poses[0])  # no motion known yet
        track.observe(poses[0], _measured(poses[0]), cfg, 1.0)
        for k in range(1, 5):
            res = track.observe(track.predict(damping), _measured(poses[k]), cfg, 1.0)
            assert res.status is TrackStatus.TRACKING and res.frame == k
            np.testing.assert_allclose(track.predict(damping), se3_exp(damping * se3_log(D)) @ poses[k], atol=1e-12)
        if damping == 1.0:
            np.testing.assert_allclose(track.predict(damping), poses[5], atol=1e-12)


def test_prior_decays_and_restarts_from_rest(mesh):
    """Unsupported frames: the prior's own pose, its step damped each frame; a re-lock starts at rest."""
    cfg = TrackerConfig(damping=0.5, min_score=0.5, lost_after=2)
    D = se3_exp([0.02, 0.0, 0.0, 0.0, 0.03, 0.0])
    track = _Track(mesh, T0.copy())
    track.observe(T0, _measured(T0), cfg, 1.0)
    track.observe(track.predict(0.5), _measured(D @ T0), cfg, 1.0)
    step = se3_log(D)
    statuses = []
    for k in range(3):
        P = track.predict(0.5)
        np.testing.assert_allclose(P, se3_exp(0.5 ** (k + 1) * step) @ track.pose, atol=1e-12)
        res = track.observe(P, _measured(P @ D, score=0.1), cfg, 1.0)  # the refinement scores low: not taken
        np.testing.assert_array_equal(res.pose, P)
        statuses.append(res.status)
        assert "below min_score" in res.message
    assert statuses == [TrackStatus.PREDICTED, TrackStatus.LOST, TrackStatus.LOST]
    Q = D @ track.pose
    res = track.observe(track.predict(0.5), _measured(Q), cfg, 1.0)
    assert res.status is TrackStatus.TRACKING
    np.testing.assert_array_equal(track.predict(0.5), Q)  # the jump into the re-lock is no velocity


def test_prior_stops_short_of_the_camera(mesh):
    track = _Track(mesh, make_pose(np.eye(3), [0, 0, 0.05]), velocity=np.array([0, 0, -0.06, 0, 0, 0]))
    np.testing.assert_array_equal(track.predict(1.0), track.pose)  # not behind the camera
    assert not track.velocity.any()


def test_lost_when_the_object_leaves_and_reset_clears_it(refiner, mesh, table, sequence):
    cfg = TrackerConfig(lost_after=3)
    tracker = PoseTracker(refiner, mesh, K_QVGA, sequence[0][2], cfg)
    for rgb, depth, _ in sequence[:3]:
        assert tracker.update(rgb, depth).status is TrackStatus.TRACKING
    empty = render_frame([], table)  # the object gone: the table alone
    gone = [tracker.update(*empty) for _ in range(4)]
    assert [r.status for r in gone] == [TrackStatus.PREDICTED] * 2 + [TrackStatus.LOST] * 2
    for r in gone:  # no confident pose: the prior's own, and a low score
        np.testing.assert_array_equal(r.pose, r.predicted)
        assert r.score < cfg.min_score and "below min_score" in r.message
    rgb, depth, T = sequence[3]
    tracker.reset(T)
    res = tracker.update(rgb, depth)
    assert res.status is TrackStatus.TRACKING and res.frame == 0
    np.testing.assert_array_equal(res.predicted, T)  # the motion prior was cleared
    assert tracker.update(*empty).status is TrackStatus.PREDICTED  # the count of low frames was cleared too


def test_relocks_through_the_prediction(refiner, mesh, sequence):
    """A lost object that is back where it was predicted: tracking again, without a reset."""
    tracker = PoseTracker(refiner, mesh, K_QVGA, sequence[0][2], TrackerConfig(lost_after=1))
    rgb, depth, T = sequence[0]
    assert tracker.update(rgb, depth).status is TrackStatus.TRACKING
    assert tracker.update(rgb, np.zeros_like(depth)).status is TrackStatus.LOST  # no depth at all
    res = tracker.update(rgb, depth)
    assert res.status is TrackStatus.TRACKING and pose_errors(mesh, res.pose, T)["add_mm"] < 3.0


def test_nan_depth_is_missing_depth(refiner, mesh, sequence):
    """NaN depth counts as no measurement (scflow2's convention): not an error, and no confident pose."""
    tracker = PoseTracker(refiner, mesh, K_QVGA, sequence[0][2])
    rgb, depth, _ = sequence[0]
    res = tracker.update(rgb, np.full_like(depth, np.nan))
    assert res.status is TrackStatus.PREDICTED and "no valid depth" in res.message


def test_several_objects_in_one_call(refiner, mesh, table):
    box = PreparedMesh(trimesh.creation.box(extents=(0.08, 0.05, 0.12)), appearance=Appearance(color=(0.2, 0.4, 0.8)))
    T_box0 = make_pose(so3_exp([0.2, 0.6, 0.1]), [0.2, 0.05, 0.7])
    T_obj0 = make_pose(T0[:3, :3], [-0.08, -0.01, 0.62])
    frames = []
    for k in range(3):
        T_obj, T_box = moving_pose(k, T_obj0), moving_pose(k, T_box0)
        frames.append(render_frame([(mesh, T_obj), (box, T_box)], table, seed=k) + (T_obj, T_box))
    multi = MultiObjectTracker(refiner, K_QVGA, {"obj": (mesh, T_obj0), "box": (box, T_box0)})
    singles = {"obj": PoseTracker(refiner, mesh, K_QVGA, T_obj0), "box": PoseTracker(refiner, box, K_QVGA, T_box0)}
    for rgb, depth, T_obj, T_box in frames:
        out = multi.update(rgb, depth)
        assert set(out) == {"obj", "box"}
        for key, T, m in (("obj", T_obj, mesh), ("box", T_box, box)):
            one = singles[key].update(rgb, depth)
            assert out[key].status is one.status is TrackStatus.TRACKING
            assert pose_errors(m, out[key].pose, T)["add_mm"] < 3.0
            np.testing.assert_allclose(out[key].pose, one.pose, atol=2e-4)  # batched or not: the same refinement
    multi.remove("box")
    assert list(multi.update(*frames[-1][:2])) == ["obj"]
    multi.add("box", box, frames[-1][3])
    res = multi.update(*frames[-1][:2])["box"]
    assert res.frame == 0 and res.status is TrackStatus.TRACKING
    with pytest.raises(InputError, match="already tracked"):
        multi.add("box", box, T_box0)
    with pytest.raises(InputError, match="not tracked"):
        multi.reset("cup", T_box0)
    with pytest.raises(InputError, match="not tracked"):
        multi.remove("cup")
    assert MultiObjectTracker(refiner, K_QVGA).update(*frames[0][:2]) == {}


def test_tracker_settings_become_a_refiner_config():
    base = RefinerConfig()
    cfg = TrackerConfig(iterations=3, polish=False, budget_ms=30.0).refiner_config(base)
    assert (cfg.iterations, cfg.polish, cfg.budget_ms) == (3, False, 30.0)
    assert cfg.register_below == cfg.multistart_below == cfg.turn_below == cfg.relocate_below == 0.0
    assert cfg.mask_recentre_below == 0.0 and cfg.guard == base.guard and cfg.rho == base.rho
    kept = TrackerConfig(rescue=True).refiner_config(base)
    assert (kept.relocate_below, kept.multistart_below) == (base.relocate_below, base.multistart_below)
    assert cfg.network_below == TrackerConfig().network_below
    for below in (0.0, 0.7):  # the tracker's own, whatever the refiner's
        assert TrackerConfig(network_below=below).refiner_config(RefinerConfig(network_below=0.5)).network_below == below


def test_the_network_runs_only_where_the_polished_prediction_scores_low(refiner, mesh, sequence, monkeypatch):
    """One refine per frame: the prediction polished, the network only below network_below (all
    from the one crop made at the start), then the best pose's polish; a frame without the
    network never builds the network's inputs."""
    from scflow2.refine import context

    built, shaded = [], []  # the network's inputs, and the crop's full (shaded) renders
    monkeypatch.setattr(context, "crop_inputs", lambda *a: built.append(1) or crop_inputs(*a))
    monkeypatch.setattr(context, "render", lambda *a, **k: ("light" in k and shaded.append(1)) or render(*a, **k))
    multi = MultiObjectTracker(refiner, K_QVGA, {}, TrackerConfig())
    assert [s.name for s in multi._refiner.stages(2, {})] == ["polish", "network", "polish", "register"]
    every = MultiObjectTracker(refiner, K_QVGA, {}, TrackerConfig(network_below=0.0))
    assert [s.name for s in every._refiner.stages(2, {})] == ["network", "polish", "register"]
    for below, runs, polish in ((1.0, True, True), (0.01, False, True), (0.01, False, False), (1.0, True, False)):
        tracker = PoseTracker(refiner, mesh, K_QVGA, sequence[0][2], TrackerConfig(network_below=below, polish=polish))
        for rgb, depth, T in sequence[:3]:
            built.clear(), shaded.clear()
            tracker._multi._tracks[0].network_lost = False  # (the frame after a lost network run waits: tested below)
            res = tracker.update(rgb, depth)
            assert ("network" in res.refine.timings_ms) is runs and ("polish" in res.refine.timings_ms) is polish
            assert len(built) == len(shaded) == runs
            if polish or runs:  # (neither: the prediction is returned unrefined)
                assert res.status is TrackStatus.TRACKING and pose_errors(mesh, res.pose, T)["add_mm"] < (3.0 if polish else 8.0)


def test_the_network_waits_a_frame_where_it_lost_the_last_one(refiner, mesh, sequence):
    """A frame that ran the network and returned the polished prediction anyway: the next frame
    runs it only below min_score, the one after as network_below says again; network_below 0
    keeps it on every frame."""
    T = sequence[0][2]
    track = _Track(mesh, T.copy())
    cfg = TrackerConfig()
    for timings, chosen, lost in (({"network": 1.0}, Source.POLISHED_INITIAL, True), ({"network": 1.0}, Source.POLISHED, False),
                                  ({"network": 1.0}, Source.INITIAL, True), ({}, Source.POLISHED_INITIAL, False)):
        track.observe(T, RefineResult(T, T, [T], Status.OK, 0.9, chosen, timings), cfg, 1.0)
        assert track.network_lost is lost
    tracker = PoseTracker(refiner, mesh, K_QVGA, T, TrackerConfig(network_below=1.0))  # the network wherever it can run
    track = tracker._multi._tracks[0]
    ran = []
    for rgb, depth, _ in sequence[:3]:
        track.network_lost = bool(ran) and ran[-1]  # as if each frame that ran it had lost
        res = tracker.update(rgb, depth)
        ran.append("network" in res.refine.timings_ms)
        assert res.status is TrackStatus.TRACKING and res.score >= 0.5
    assert ran == [True, False, True]
    every = MultiObjectTracker(refiner, K_QVGA, {}, TrackerConfig(network_below=0.0))
    assert every._after_loss is every._refiner


def test_objects_where_the_network_lost_are_refined_apart(refiner, mesh, table):
    """In one frame of several objects, only those whose network lost last frame wait."""
    box = PreparedMesh(trimesh.creation.box(extents=(0.08, 0.05, 0.12)), appearance=Appearance(color=(0.2, 0.4, 0.8)))
    T_box, T_obj = make_pose(so3_exp([0.2, 0.6, 0.1]), [0.2, 0.05, 0.7]), make_pose(T0[:3, :3], [-0.08, -0.01, 0.62])
    rgb, depth = render_frame([(mesh, T_obj), (box, T_box)], table)
    multi = MultiObjectTracker(refiner, K_QVGA, {"obj": (mesh, T_obj), "box": (box, T_box)}, TrackerConfig(network_below=1.0))
    multi._tracks["box"].network_lost = True
    out = multi.update(rgb, depth)
    assert "network" in out["obj"].refine.timings_ms and "network" not in out["box"].refine.timings_ms
    assert out["obj"].status is out["box"].status is TrackStatus.TRACKING


@pytest.mark.parametrize("kw, match", [({"damping": 1.5}, "damping"), ({"lost_after": 0}, "lost_after"),
                                       ({"iterations": -1}, "iterations"), ({"min_score": float("nan")}, "min_score"),
                                       ({"network_below": 2.0}, "network_below"), ({"budget_ms": 0.0}, "budget_ms"),
                                       ({"polish": "yes"}, "polish"), ({"lost_after": 2.5}, "lost_after"),
                                       ({"flow": 1}, "flow")])
def test_config_is_validated(kw, match):
    with pytest.raises(InputError, match=match):
        TrackerConfig(**kw)


def test_input_errors(refiner, mesh, sequence):
    rgb, depth, T = sequence[0]
    for K, match in ((K_QVGA[:2], r"\(3, 3\)"), (np.diag([-1.0, 1.0, 1.0]), "focal")):
        with pytest.raises(InputError, match=match):
            PoseTracker(refiner, mesh, K, T)
    for pose, match in ((T[:3], "append the row"), (np.full((4, 4), np.nan), "NaN"),
                        (make_pose(np.eye(3), [0, 0, -0.5]), "behind")):
        with pytest.raises(InputError, match=match):
            PoseTracker(refiner, mesh, K_QVGA, pose)
    with pytest.raises(InputError, match="PoseRefiner"):
        PoseTracker(object(), mesh, K_QVGA, T)
    with pytest.raises(InputError, match="TrackerConfig"):
        PoseTracker(refiner, mesh, K_QVGA, T, config=RefinerConfig())
    with pytest.raises(InputError, match="mesh"):
        PoseTracker(refiner, 42, K_QVGA, T)
    tracker = PoseTracker(refiner, mesh, K_QVGA, T)
    with pytest.raises(InputError, match="millimetres"):
        tracker.update(rgb, depth * 1000)
    with pytest.raises(InputError, match="uint8"):
        tracker.update(rgb.astype(np.float32), depth)
    with pytest.raises(InputError, match="has shape"):
        tracker.update(rgb, depth[:-1])
    tracker.update(rgb, depth)
    with pytest.raises(InputError, match="320x240"):
        tracker.update(np.zeros((480, 640, 3), np.uint8), np.zeros((480, 640), np.float32))
    with pytest.raises(InputError, match="rigid"):
        tracker.reset(np.diag([2.0, 1.0, 1.0, 1.0]) + make_pose(np.eye(3), [0, 0, 0.5]) - np.eye(4))


def test_a_turn_the_depth_cannot_see_is_reported(refiner, table):
    """A cylinder turning about its own axis: the depth cannot observe that turn, so a TRACKING
    frame says so (weak_dofs, message) while the shape stays tracked."""
    cyl = PreparedMesh(trimesh.creation.cylinder(radius=0.04, height=0.12, sections=64))
    axis_cam = make_pose(so3_exp([1.2, 0.0, 0.0]), [0.0, 0.0, 0.6])
    poses = [axis_cam @ make_pose(so3_exp([0, 0, np.radians(4.0 * k)]), [0, 0, 0]) for k in range(3)]
    tracker = PoseTracker(refiner, cyl, K_QVGA, poses[0])
    for k, T in enumerate(poses):
        res = tracker.update(*render_frame([(cyl, T)], table, seed=k))
        assert res.status is TrackStatus.TRACKING
        assert res.weak_dofs == res.refine.weak_dofs >= 1 and "cannot observe" in res.message, k
        assert adds(cyl.sample_points, res.pose, T) < 0.003


def test_the_flow_follows_a_turn_the_depth_cannot_see(refiner, table, textured_cylinder):
    """The same turn on a textured cylinder: with the flow (TrackerConfig.flow) the track turns
    with the texture; without it the pose stays where the depth leaves it."""
    K, size = DEMO_K, (480, 640)
    axis_cam = make_pose(so3_exp([1.2, 0.0, 0.0]), [0.0, 0.0, 0.6])
    poses = [axis_cam @ make_pose(so3_exp([0, 0, np.radians(3.0 * k)]), [0, 0, 0]) for k in range(6)]
    frames = [render_frame([(textured_cylinder, T)], table, k, K, size) for k, T in enumerate(poses)]
    turn = {}
    for flow in (True, False):
        tracker = PoseTracker(refiner, textured_cylinder, K, poses[0], TrackerConfig(flow=flow))
        for rgb, depth in frames:
            res = tracker.update(rgb, depth)
            assert res.status is TrackStatus.TRACKING and res.weak_dofs >= 1
        turn[flow] = rotation_angle_deg(res.pose[:3, :3] @ poses[-1][:3, :3].T)
    assert turn[True] < 2.0 and turn[False] > 10.0, turn  # the truth turned 15 deg


def test_a_failed_polish_is_not_tried_again(refiner, mesh, sequence, monkeypatch):
    """Every polish fails (as on a frame whose depth misses the object): the tracker's second polish
    stage does not repeat the first one's polish of the same pose."""
    import scflow2.refine.stages as stages
    from scflow2.refine.polish import PolishResult, PolishStatus

    tried = []

    def failing(mesh, K, T, depth, cfg, ren=None):
        tried.append(np.array(T))
        return PolishResult(np.array(T), 0, 0.0, float("inf"), 1, PolishStatus.DEGENERATE)

    monkeypatch.setattr(stages, "polish_pose", failing)
    for below in (0.85, 0.01):
        tried.clear()
        PoseTracker(refiner, mesh, K_QVGA, sequence[0][2], TrackerConfig(network_below=below)).update(*sequence[0][:2])
        assert tried and all(not np.array_equal(a, b) for i, a in enumerate(tried) for b in tried[:i]), below
