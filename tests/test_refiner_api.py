"""PoseRefiner API details: mesh origin independence, per-object statuses, config and input
validation, manifest constants."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import trimesh

import scflow2
from scflow2 import InputError, ModelLoadError, PoseRefiner, RefinerConfig, RegisterConfig, Status
from scflow2.geometry import make_pose
from scflow2.refine.refiner import CHOSEN
from scflow2.render import Appearance, PreparedMesh


def test_result_does_not_depend_on_the_mesh_origin(refiner, frame):
    """The same object with its origin moved 10 cm: the refined object placement is the same."""
    off = np.array([0.1, -0.05, 0.02])
    moved = PreparedMesh(trimesh.Trimesh(frame.mesh.vertices + off, frame.mesh.faces, process=False),
                         appearance=frame.mesh.appearance)
    C = make_pose(np.eye(3), -off)  # T_obj_moved: x_obj = x_moved - off
    a = refiner.refine(frame.rgb, frame.depth, frame.K, frame.mesh, frame.T_init)
    b = refiner.refine(frame.rgb, frame.depth, frame.K, moved, frame.T_init @ C)
    np.testing.assert_allclose(b.pose @ np.linalg.inv(C), a.pose, atol=1e-6)
    assert b.status is a.status


def test_one_uncroppable_object_does_not_stop_the_others(refiner, frame):
    straddling = frame.T_init.copy()
    straddling[2, 3] = 0.05  # origin in front, but part of the mesh behind the camera
    res = refiner.refine_many(frame.rgb, frame.depth, frame.K, [frame.mesh] * 2, [straddling, frame.T_init])
    assert res[0].status is Status.INVALID_POSE and "behind" in res[0].message
    np.testing.assert_array_equal(res[0].pose, straddling)
    assert res[1].status is Status.OK


@pytest.mark.parametrize("kw, match", [({"rho": 0.0}, "rho"), ({"iterations": -2}, "iterations"),
                                       ({"guard_max_shift_diameters": 0}, "guard"),
                                       ({"guard_min_confidence": 1.5}, "confidence"),
                                       ({"guard_override_score": 0.0}, "guard_override_score"),
                                       ({"guard_max_depth_shift": -0.1}, "guard_max_depth_shift"),
                                       ({"guard_depth_shift_min_score": 1.5}, "guard_depth_shift_min_score"),
                                       ({"guard_far_shift_diameters": 0.0}, "guard_far_shift_diameters"),
                                       ({"select_margin": -0.1}, "select_margin"), ({"min_score": 1.5}, "min_score"), ({"passes": 0}, "passes"),
                                       ({"polish_initial_min_move": -1.0}, "polish_initial_min_move"),
                                       ({"repass_min_move": -0.1}, "repass_min_move"),
                                       ({"polish_tolerance": -0.1}, "polish_tolerance"),
                                       ({"polish_refined_below": 1.5}, "polish_refined_below")])
def test_config_is_validated(kw, match):
    with pytest.raises(InputError, match=match):
        RefinerConfig(**kw)


def test_config_iterations_zero_means_zero(frame):
    ref = PoseRefiner.from_onnx(scflow2.default_model_dir(), config=RefinerConfig(iterations=0, select_by_score=False))
    res = ref.refine(frame.rgb, frame.depth, frame.K, frame.mesh, frame.T_init)
    assert len(res.poses) == 1 and np.allclose(res.pose, frame.T_init)


def test_depth_scaled_twice_and_skewed_K_are_rejected(refiner, frame):
    with pytest.raises(InputError, match="twice"):
        refiner.refine(frame.rgb, frame.depth / 1000, frame.K, frame.mesh, frame.T_init)
    K = frame.K.copy()
    K[0, 1] = 2.0
    with pytest.raises(InputError, match="skew"):
        refiner.refine(frame.rgb, frame.depth, K, frame.mesh, frame.T_init)


def test_appearance_is_validated():
    box = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    with pytest.raises(InputError, match="one row per vertex"):
        PreparedMesh(box, appearance=Appearance(vertex_colors=np.ones((3, 3))))
    with pytest.raises(InputError, match="255"):
        PreparedMesh(box, appearance=Appearance(vertex_colors=np.full((8, 3), 200.0)))


def test_manifest_constants_must_match_the_sdk(tmp_path):
    dst = tmp_path / "m"
    shutil.copytree(scflow2.default_model_dir(), dst)
    man = json.loads((dst / "manifest.json").read_text())
    man["normalisation"]["pose_update_f"] = 5.0
    (dst / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(ModelLoadError, match="pose_update_f"):
        PoseRefiner.from_onnx(dst)


def test_registration_rescue_only_adds_a_better_candidate(frame):
    """With the rescue forced (rescue_below = 1) the returned score is never lower than
    without it, and its time is reported; disabled, it never runs (the multi-start rescue off in
    both, so that only the registration differs)."""
    from scflow2 import HypothesisConfig, RegisterConfig
    from scflow2.geometry import perturb_pose

    T0 = perturb_pose(frame.T_init, 20.0, 0.02, np.random.default_rng(7))
    d = scflow2.default_model_dir()
    no_hyp = HypothesisConfig(enabled=False)
    forced = PoseRefiner.from_onnx(d, config=RefinerConfig(register=RegisterConfig(rescue_below=1.0), hypotheses=no_hyp))
    off = PoseRefiner.from_onnx(d, config=RefinerConfig(register=RegisterConfig(enabled=False), hypotheses=no_hyp))
    a = forced.refine(frame.rgb, frame.depth, frame.K, frame.mesh, T0)
    b = off.refine(frame.rgb, frame.depth, frame.K, frame.mesh, T0)
    assert a.score >= b.score and a.timings_ms["register_ms"] > 0.5 and b.timings_ms["register_ms"] < 0.5
    assert b.chosen != "registered" and a.chosen in CHOSEN
    # accept_min: a registered pose scoring below it is no candidate (it runs, and adds nothing)
    c = PoseRefiner.from_onnx(d, config=RefinerConfig(register=RegisterConfig(rescue_below=1.0, accept_min=1.0),
                                                      hypotheses=no_hyp)).refine(frame.rgb, frame.depth, frame.K, frame.mesh, T0)
    assert c.timings_ms["register_ms"] > 0.5 and c.chosen == b.chosen and c.score == b.score
    np.testing.assert_array_equal(c.pose, b.pose)
    with pytest.raises(InputError, match="accept_min"):
        RegisterConfig(accept_min=1.5)


def test_two_passes_continue_from_the_first(frame):
    """passes=2: a second crop and render at the first pass's pose, iterations more poses."""
    from scflow2.geometry import perturb_pose

    T0 = perturb_pose(frame.T_init, 15.0, 0.015, np.random.default_rng(8))
    d = scflow2.default_model_dir()
    one = PoseRefiner.from_onnx(d, config=RefinerConfig(select_by_score=False)).refine(
        frame.rgb, frame.depth, frame.K, frame.mesh, T0, iterations=3)
    two = PoseRefiner.from_onnx(d, config=RefinerConfig(select_by_score=False, passes=2)).refine(
        frame.rgb, frame.depth, frame.K, frame.mesh, T0, iterations=3)
    assert len(one.poses) == 4 and len(two.poses) == 7
    np.testing.assert_allclose(two.poses[3], one.poses[3], atol=1e-9)  # pass 1 is the same
    assert not np.allclose(two.poses[4], two.poses[3]) and two.timings_ms["crop_render_passes"] > 0
    # repass_min_move: the second pass only where the first moved the object further than that
    moved = np.linalg.norm(one.poses[3][:3, 3] - one.poses[0][:3, 3]) / frame.mesh.diameter
    for min_move, n_poses in ((moved / 4, 7), (10.0, 4)):
        r = PoseRefiner.from_onnx(d, config=RefinerConfig(select_by_score=False, passes=2, repass_min_move=min_move)).refine(
            frame.rgb, frame.depth, frame.K, frame.mesh, T0, iterations=3)
        assert len(r.poses) == n_poses


@pytest.mark.parametrize("order, first, second", [
    ("default_then_threads", "shared pool of", "not applied"),
    ("threads_then_default", "per-session pools of 1", "per-session pools of 1 (the shared pool must come first"),
])
def test_thread_pool_modes_in_a_fresh_process(order, first, second):
    """The process-wide onnxruntime pool: made by the first default refiner; explicit threads
    before it give per-session pools; either way both refiners load and refine."""
    import subprocess
    import sys
    import textwrap

    a, b = ("None", "1") if order == "default_then_threads" else ("1", "None")
    code = textwrap.dedent(f"""
        import scflow2
        from scflow2.demo import sample_frame
        f = sample_frame(0)
        out = []
        for threads in ({a}, {b}):
            ref = scflow2.PoseRefiner.from_onnx(scflow2.default_model_dir(), threads=threads)
            ref.refine(f.rgb, f.depth, f.K, f.mesh, f.T_init)
            out.append(ref.graphs.threads)
        print("|".join(out))
    """)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    got_first, got_second = res.stdout.strip().splitlines()[-1].split("|")
    assert got_first.startswith(first) and second in got_second, (got_first, got_second)


def test_bench_refine_compares_settings_in_subprocesses():
    from scflow2.bench import SETTINGS, bench_refine

    out = bench_refine(repeats=1, iterations=1)
    assert len(out["settings"]) == len(SETTINGS) and out["refine_many_8_ms"] > 0
    default = next(v for k, v in out["settings"].items() if k.startswith("default"))
    assert default["total"] > 0 and "iterations" in default
    assert any("per-session pools of 2" in k for k in out["settings"])  # a fresh process each


def test_rotated_starts_are_rigid_rotations_about_the_object_origin():
    from scflow2.geometry import rotation_angle_deg
    from scflow2.refine.hypotheses import rotated_starts

    T = make_pose(np.eye(3), np.array([0.02, -0.01, 0.6]))
    starts = rotated_starts(T, 30.0)
    assert len(starts) == 6
    for H in starts:
        np.testing.assert_allclose(H[:3, :3] @ H[:3, :3].T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(H[:3, 3], T[:3, 3])  # rotation about the (centred) object's origin
        assert abs(rotation_angle_deg(H[:3, :3] @ T[:3, :3].T) - 30.0) < 1e-9
    assert len({np.round(H, 9).tobytes() for H in starts}) == 6


def test_shifted_starts_are_translations_along_the_camera_axes():
    from scflow2.refine.hypotheses import shifted_starts

    T = make_pose(np.eye(3), np.array([0.02, -0.01, 0.6]))
    starts = shifted_starts(T, 0.03, "xyz")
    assert len(starts) == 6 and len(shifted_starts(T, 0.03)) == 4  # default axes "xy"
    for k, H in enumerate(starts):
        np.testing.assert_array_equal(H[:3, :3], T[:3, :3])
        expect = T[:3, 3].copy()
        expect[k // 2] += (-1.0, 1.0)[k % 2] * 0.03
        np.testing.assert_allclose(H[:3, 3], expect)


def test_turned_poses_turn_about_the_object_axis_through_its_centre():
    from scflow2.geometry.se3 import rotation_angle_deg, se3_act, so3_exp
    from scflow2.refine.hypotheses import turned_poses

    T = make_pose(so3_exp([0.4, -0.2, 0.9]), np.array([0.02, -0.01, 0.6]))
    centre, axis = np.array([0.01, 0.02, -0.03]), np.array([0.0, 0.6, 0.8])
    minus, plus = turned_poses(T, centre, axis, 30.0)
    for H, sign in ((minus, -1), (plus, 1)):
        np.testing.assert_allclose(se3_act(H, centre[None]), se3_act(T, centre[None]), atol=1e-12)  # the centre stays
        np.testing.assert_allclose(H[:3, :3] @ axis, T[:3, :3] @ axis, atol=1e-12)  # and so does the axis
        assert rotation_angle_deg(H[:3, :3] @ T[:3, :3].T) == pytest.approx(30.0)
    other = se3_act(plus, (centre + [0.05, 0, 0])[None])  # a point off the axis moves
    assert not np.allclose(other, se3_act(T, (centre + [0.05, 0, 0])[None]))


def test_turn_check_polishes_a_pose_turned_about_the_principal_axis(frame):
    """A pose turned 25 deg about the mesh's principal axis from the truth, as the selected pick:
    the turn check returns its turned polish ("turned", within 1 deg / 2 mm of the truth, a
    higher score); with turn_deg 0, or for a pick scoring above turn_below, the pick stays."""
    from scflow2 import HypothesisConfig
    from scflow2.geometry.se3 import rotation_angle_deg
    from scflow2.refine.hypotheses import turned_poses
    from scflow2.refine.score import pose_score

    d = scflow2.default_model_dir()
    make = lambda **kw: PoseRefiner.from_onnx(d, config=RefinerConfig(hypotheses=HypothesisConfig(**kw)))  # noqa: E731
    ref = make()
    pm, c = ref.prepare_mesh(frame.mesh).centred
    Pg = frame.T_gt @ make_pose(np.eye(3), c)
    P = turned_poses(Pg, *pm.principal_axis, 25.0)[1]
    p = ref._prepare(frame.rgb, frame.depth, frame.K, pm, P)
    s = pose_score(pm, p.K_crop, P, p.depth_crop).score
    for r, expect in ((ref, "turned"), (make(turn_screen_stride=4), "turned"), (make(turn_deg=0.0), "network"),
                      (make(turn_below=s), "network")):
        picks = [(Status.OK, P, s, "network", {})]
        r._turns([pm], [p], [P], picks)
        status, Q, sq, chosen, t = picks[0]
        assert chosen == expect and status is Status.OK
        if expect == "turned":
            assert sq >= s + 0.05 and t["turns_ms"] > 0
            assert rotation_angle_deg(Q[:3, :3] @ Pg[:3, :3].T) < 1.0 and np.linalg.norm(Q[:3, 3] - Pg[:3, 3]) < 0.002
        else:
            np.testing.assert_array_equal(Q, P)
            assert sq == s


def test_turn_check_gives_the_full_polish_only_to_a_screened_turn_that_beats_the_pose(frame, monkeypatch):
    """With turn_screen_stride 4 (opt-in), both turns get a cheap polish at that stride and
    one render; only the better one, and only if it already scores above the pose, gets the full
    polish: 3 polishes from a turned pose (the screen passes), 2 from the true pose (a turn of it
    scores lower), 2 full ones without screening."""
    import scflow2.refine.refiner as refiner_mod
    from scflow2 import HypothesisConfig
    from scflow2.refine.hypotheses import turned_poses
    from scflow2.refine.score import pose_score

    calls = []
    real = refiner_mod.polish_pose
    monkeypatch.setattr(refiner_mod, "polish_pose", lambda *a, **kw: calls.append(a[4]) or real(*a, **kw))
    d = scflow2.default_model_dir()
    ref = PoseRefiner.from_onnx(d, config=RefinerConfig(hypotheses=HypothesisConfig(turn_below=1.0, turn_screen_stride=4)))
    pm, c = ref.prepare_mesh(frame.mesh).centred
    Pg = frame.T_gt @ make_pose(np.eye(3), c)
    for P, n_full in ((turned_poses(Pg, *pm.principal_axis, 25.0)[1], 1), (Pg, 0)):
        p = ref._prepare(frame.rgb, frame.depth, frame.K, pm, P)
        calls.clear()
        ref._turns([pm], [p], [P], [(Status.OK, P, pose_score(pm, p.K_crop, P, p.depth_crop).score, "network", {})])
        assert [c.render_stride for c in calls] == [4, 4] + [ref.config.polish.render_stride] * n_full
        assert all(c.max_renders == 1 for c in calls[:2])
    unscreened = PoseRefiner.from_onnx(d, config=RefinerConfig(hypotheses=HypothesisConfig(turn_below=1.0)))  # the default
    calls.clear()
    unscreened._turns([pm], [p], [Pg], [(Status.OK, Pg, 0.5, "network", {})])
    assert calls == [unscreened.config.polish] * 2


@pytest.mark.parametrize("kw, match", [({"below": 1.5}, "below"), ({"accept_min": -0.1}, "accept_min"),
                                       ({"angle_deg": 0.0}, "angle_deg"), ({"passes": 0}, "passes"),
                                       ({"shift_diameters": -0.5}, "shift_diameters"), ({"shift_axes": "xw"}, "shift_axes"),
                                       ({"turn_deg": 120.0}, "turn_deg"), ({"turn_below": 1.5}, "turn_below"),
                                       ({"turn_margin": -0.1}, "turn_margin"), ({"turn_screen_stride": 9}, "turn_screen_stride"),
                                       ({"turn_screen_stride": 2.0}, "turn_screen_stride")])
def test_hypothesis_config_is_validated(kw, match):
    from scflow2 import HypothesisConfig

    with pytest.raises(InputError, match=match):
        HypothesisConfig(**kw)


def test_hypotheses_rescue_only_replaces_a_pose_with_a_clearly_better_one(frame):
    """Never triggered (below = 0): exactly the result without the rescue. Forced (below = 1,
    accept_min = 0): it runs (its time is reported) and the returned score is never lower;
    refine_many of the same object twice gives refine's result for each (batched rescue)."""
    from scflow2 import HypothesisConfig
    from scflow2.geometry import perturb_pose

    d = scflow2.default_model_dir()
    make = lambda **kw: PoseRefiner.from_onnx(d, config=RefinerConfig(hypotheses=HypothesisConfig(**kw)))  # noqa: E731
    off, never, forced = make(enabled=False), make(below=0.0), make(below=1.0, accept_min=0.0)
    for seed in (3, 4):
        T0 = perturb_pose(frame.T_init, 30.0, 0.02, np.random.default_rng(seed))
        a, b, c = (r.refine(frame.rgb, frame.depth, frame.K, frame.mesh, T0) for r in (off, never, forced))
        np.testing.assert_array_equal(a.pose, b.pose)
        assert "hypotheses_network_ms" not in a.timings_ms and c.timings_ms["hypotheses_network_ms"] > 0
        assert c.score >= a.score - 1e-12 and np.all(np.isfinite(c.pose))
        assert c.chosen in CHOSEN
        many = forced.refine_many(frame.rgb, frame.depth, frame.K, [frame.mesh, frame.mesh], [T0, T0])
        for m in many:  # batched onnxruntime numerics differ by ~1e-7, the NN registration can grow that
            assert m.chosen == c.chosen
            np.testing.assert_allclose(m.pose, c.pose, atol=2e-4)


def test_hypotheses_rescue_a_wrong_basin(frame):
    """Demo frame, start 45 deg / 20 mm off the ground truth (seed 17): without the rescue the
    refiner ends in a wrong basin (ADD > 0.1 d); with it (the default) a rotated start wins
    and reaches ADD < 0.1 d. Across seeds 0-19 it never turns a success into a failure. (Which
    starts need the rescue depends on the model: for the step-26500 model seed 1 did; the
    step-30544 model solves seed 1 without it.)"""
    from scflow2 import HypothesisConfig
    from scflow2.geometry import perturb_pose

    d = scflow2.default_model_dir()
    # (without the re-location, which, run after a failed pipeline, also solves seed 17)
    on = PoseRefiner.from_onnx(d, config=RefinerConfig(relocate_below=0.0))
    off = PoseRefiner.from_onnx(d, config=RefinerConfig(hypotheses=HypothesisConfig(enabled=False), relocate_below=0.0))
    pm = on.prepare_mesh(frame.mesh)
    pts = pm.sample_points
    add = lambda T: np.linalg.norm(pts @ (T[:3, :3] - frame.T_gt[:3, :3]).T + (T[:3, 3] - frame.T_gt[:3, 3]), axis=1).mean()  # noqa: E731
    ok_on, ok_off = [], []
    for seed in range(20):
        T0 = perturb_pose(frame.T_gt, 45.0, 0.02, np.random.default_rng(seed))
        a, b = off.refine(frame.rgb, frame.depth, frame.K, frame.mesh, T0), on.refine(frame.rgb, frame.depth, frame.K, frame.mesh, T0)
        ok_off.append(add(a.pose) < 0.1 * pm.diameter)
        ok_on.append(add(b.pose) < 0.1 * pm.diameter)
        if seed == 17:  # (the gauss_newton model solves every 35 deg start of seeds 0-19 without it)
            assert b.chosen == "hypothesis" and ok_on[-1] and not ok_off[-1]
    assert all(on_ or not off_ for on_, off_ in zip(ok_on, ok_off)) and sum(ok_on) > sum(ok_off)


def test_hypotheses_after_guard_rescue_a_pose_the_guard_rejected(frame, monkeypatch):
    """The guard made to reject the network's own pose only (not the rescue's ends): without
    after_guard the result is DIVERGED and the rescue never runs; with it the rescue runs from
    the initial pose, and a rescued pose comes back with status OK and a score >= accept_min."""
    from scflow2 import HypothesisConfig
    from scflow2.geometry import perturb_pose

    T0 = perturb_pose(frame.T_gt, 30.0, 0.02, np.random.default_rng(5))
    d = scflow2.default_model_dir()
    out = {}
    for after in (False, True):
        ref = PoseRefiner.from_onnx(d, config=RefinerConfig(register=RegisterConfig(enabled=False),  # (it solves this start)
                                                            hypotheses=HypothesisConfig(after_guard=after, shift_diameters=0.3,
                                                                                        turn_deg=0.0),  # (its guard calls)
                                                            relocate_below=0.0))
        guard, calls = ref._guard, []

        def first_rejected(P0, P, diameter, status, confidence=None, guard=guard, calls=calls):
            calls.append(1)
            return (P0.copy(), Status.DIVERGED, "moved") if len(calls) == 1 else guard(P0, P, diameter, status, confidence)

        monkeypatch.setattr(ref, "_guard", first_rejected)
        out[after] = ref.refine(frame.rgb, frame.depth, frame.K, frame.mesh, T0)
        assert len(calls) == (1 + 10 if after else 1)  # 6 rotated + 4 shifted starts guarded
    off, on = out[False], out[True]
    assert off.status is Status.DIVERGED and "hypotheses_network_ms" not in off.timings_ms
    assert on.timings_ms["hypotheses_network_ms"] > 0
    assert on.chosen == "hypothesis" and on.status is Status.OK and on.score >= 0.7 and not on.message
    err = lambda T: np.linalg.norm(T[:3, 3] - frame.T_gt[:3, 3])  # noqa: E731
    assert err(on.pose) < 0.3 * err(T0)


def test_guard_along_the_viewing_ray_allows_a_share_of_the_distance():
    """A 50 mm object at 0.8 m: a 100 mm move along the viewing ray passes the guard (0.2 x 0.8 m
    = 160 mm allowed), and a 60 mm one across it (1.5 d allowed); the 100 mm move across the ray,
    or 200 mm along it, does not; with guard_max_depth_shift 0 and guard_far_shift_diameters 1
    the guard is the old sphere of one diameter."""
    ref = PoseRefiner.from_onnx(scflow2.default_model_dir())
    sphere = PoseRefiner.from_onnx(scflow2.default_model_dir(),
                                   config=RefinerConfig(guard_max_depth_shift=0.0, guard_far_shift_diameters=1.0))
    c0 = np.array([0.1, -0.05, 0.8])
    ray, across = c0 / np.linalg.norm(c0), np.cross(c0, [0.0, 0.0, 1.0])
    P0 = make_pose(np.eye(3), c0)
    moved = lambda v: make_pose(np.eye(3), c0 + v)  # noqa: E731
    assert ref._guard(P0, moved(0.1 * ray), 0.05, Status.OK)[2] == ""
    assert ref._guard(P0, moved(-0.1 * ray), 0.05, Status.OK)[2] == ""
    assert ref._shift_ratio(P0, moved(0.1 * ray), 0.05, sphere=True) == pytest.approx(2.0)
    for v in (0.1 * across / np.linalg.norm(across), 0.2 * ray):
        assert ref._guard(P0, moved(v), 0.05, Status.OK)[1:] == (Status.DIVERGED, "moved")
    side = across / np.linalg.norm(across)
    assert ref._guard(P0, moved(0.06 * side), 0.05, Status.OK)[2] == ""
    assert ref._shift_ratio(P0, moved(0.06 * side), 0.05) == pytest.approx(0.8)
    assert ref._shift_ratio(P0, moved(0.06 * side), 0.05, sphere=True) == pytest.approx(1.2)  # (needs the floor)
    assert sphere._guard(P0, moved(0.1 * ray), 0.05, Status.OK)[2] == "moved"
    assert sphere._guard(P0, moved(0.06 * side), 0.05, Status.OK)[2] == "moved"
    assert sphere._guard(P0, moved(0.04 * ray), 0.05, Status.OK)[2] == ""


def test_a_proposal_below_its_floor_is_not_returned(frame):
    """_select's proposal floor (guard_depth_shift_min_score for a far depth move): the network's
    good pose with floor 0 is returned; with a floor no pose reaches, neither it nor its polish
    is, and the input's best version comes back."""
    from scflow2.geometry import perturb_pose

    ref = PoseRefiner.from_onnx(scflow2.default_model_dir())
    pm, c = ref.prepare_mesh(frame.mesh).centred
    C = make_pose(np.eye(3), c)
    P0 = perturb_pose(frame.T_gt, 30.0, 0.02, np.random.default_rng(1)) @ C  # (its polish cannot get there)
    Pg = frame.T_gt @ C
    p = ref._prepare(frame.rgb, frame.depth, frame.K, pm, P0)
    free = ref._select(pm, p, P0, [("network", Pg, 0.0)], Status.OK)
    barred = ref._select(pm, p, P0, [("network", Pg, 1.01)], Status.OK)
    assert free[2] in ("network", "polished") and free[1] > 0.7
    assert barred[2] in ("initial", "polished initial") and barred[1] < free[1]


def test_the_best_refined_pose_is_polished_even_when_the_initial_one_scores_higher(frame):
    """Initial pose 80 mm behind the truth, the network's 15 mm behind: both score ~0 (beyond the
    10 mm tolerance) and the initial one slightly higher. With polish_refined_below (default) the
    network pose's polish is a candidate and reaches the truth; without it only the initial pose
    is polished (and registered), ending far off."""
    ref = PoseRefiner.from_onnx(scflow2.default_model_dir())
    off = PoseRefiner.from_onnx(scflow2.default_model_dir(), config=RefinerConfig(polish_refined_below=0.0))
    pm, c = ref.prepare_mesh(frame.mesh).centred
    Pg = frame.T_gt @ make_pose(np.eye(3), c)
    P0, Pn = Pg.copy(), Pg.copy()
    P0[2, 3] += 0.08
    Pn[2, 3] += 0.015
    p = ref._prepare(frame.rgb, frame.depth, frame.K, pm, P0)
    err = lambda T: np.linalg.norm(T[:3, 3] - Pg[:3, 3])  # noqa: E731
    pose, score, chosen, _ = ref._select(pm, p, P0, [("network", Pn)], Status.OK)
    assert chosen == "polished" and score > 0.8 and err(pose) < 0.002
    pose, score, chosen, _ = off._select(pm, p, P0, [("network", Pn)], Status.OK)
    assert err(pose) > 0.02 and score < 0.8


def test_min_score_keeps_the_input_when_the_depth_supports_no_candidate(frame):
    """min_score = 1 (no candidate can reach it): the initial pose comes back exactly, chosen
    "initial", with its own score; the default returns a refined pose from the same start."""
    from scflow2.geometry import perturb_pose

    T0 = perturb_pose(frame.T_init, 5.0, 0.005, np.random.default_rng(2))
    d = scflow2.default_model_dir()
    strict = PoseRefiner.from_onnx(d, config=RefinerConfig(min_score=1.0)).refine(frame.rgb, frame.depth, frame.K, frame.mesh, T0)
    default = PoseRefiner.from_onnx(d).refine(frame.rgb, frame.depth, frame.K, frame.mesh, T0)
    np.testing.assert_array_equal(strict.pose, T0)
    assert strict.chosen == "initial" and 0 < strict.score < default.score and default.chosen != "initial"


def test_guard_override_keeps_a_guarded_pose_the_depth_supports(frame):
    """A guard forced to fire (confidence threshold 0.999) on a pose the network refines well: with
    guard_override_score the depth's support (score >= it) keeps the network's result as a
    candidate (status OK, refined); without it, or with a bar no pose reaches, the result is
    DIVERGED and comes from the initial pose (itself or its depth polish)."""
    from scflow2.geometry import perturb_pose

    T0 = perturb_pose(frame.T_init, 5.0, 0.005, np.random.default_rng(2))
    d = scflow2.default_model_dir()

    def run(**kw):
        return PoseRefiner.from_onnx(d, config=RefinerConfig(guard_min_confidence=0.999, **kw)).refine(
            frame.rgb, frame.depth, frame.K, frame.mesh, T0)

    kept = run(guard_override_score=0.4)
    assert kept.status is Status.OK and kept.chosen != "initial" and kept.score >= 0.4
    assert np.linalg.norm(kept.pose[:3, 3] - frame.T_gt[:3, 3]) < np.linalg.norm(T0[:3, 3] - frame.T_gt[:3, 3])
    for off in (run(guard_override_score=None), run(guard_override_score=1.0)):
        assert off.status is Status.DIVERGED and "confidence" in off.message
        assert off.chosen in ("initial", "polished", "registered")


def test_polish_initial_keeps_a_small_input_error_against_a_pose_that_only_scores_alike():
    """A square prism seen so that a 90 deg turn about its axis gives the same depth: the
    network's pose (forced to that turn of the truth) scores like the truth. With polish_initial
    (default) the initial pose's own polish (3 deg / 3 mm start, RefinerConfig.initial_polish's
    cheaper settings) scores as well, so the turned
    pose is not clearly better and the input's polish is returned; without it, the turned pose
    beats the unpolished input and comes back 90 deg off."""
    from scflow2.demo import DEMO_K, pose_errors
    from scflow2.geometry import perturb_pose, so3_exp
    from scflow2.render import Light, render_scene

    prism = PreparedMesh(trimesh.creation.box(extents=(0.06, 0.06, 0.10)))
    T_gt = make_pose(so3_exp([0.5, 0.2, 0.1]), [0.0, 0.0, 0.6])
    table = PreparedMesh(trimesh.creation.box(extents=(2.0, 2.0, 0.01)))
    r = render_scene([(prism, T_gt), (table, make_pose(so3_exp([0.3, 0, 0]), [0, 0, 0.7]))], DEMO_K, (480, 640),
                     light=Light(direction=(0.3, -0.5, -0.8)))
    rng = np.random.default_rng(0)
    rgb = (r.rgb * 255).astype(np.uint8)
    depth = np.where(r.mask, r.depth + rng.normal(0, 0.0005, r.depth.shape), 0).astype(np.float32)
    T0 = perturb_pose(T_gt, 3.0, 0.003, np.random.default_rng(1))
    T_turned = T_gt @ make_pose(so3_exp([0, 0, np.pi / 2]), [0, 0, 0])
    d = scflow2.default_model_dir()

    def run(on: bool, **kw):
        ref = PoseRefiner.from_onnx(d, config=RefinerConfig(polish_initial=on, **kw))
        C = make_pose(np.eye(3), ref.prepare_mesh(prism).centred[1])
        network = ref._network

        def turned(*a, **k):  # the network "lands" on the turned pose
            traj, conf = network(*a, **k)
            traj[0][-1] = T_turned @ C
            return traj, conf
        ref._network = turned
        return ref.refine(rgb, depth, DEMO_K, prism, T0)

    on, off = run(True), run(False)
    assert on.chosen == "polished initial" and pose_errors(prism, on.pose, T_gt)["rot_deg"] < 2.0
    assert off.chosen in ("network", "polished") and pose_errors(prism, off.pose, T_gt)["rot_deg"] > 80.0
    assert on.score >= off.score - 0.03  # (within the margin of the turned pose)
    # the input's polish runs with RefinerConfig.initial_polish: disabled there, it is as if off
    from scflow2 import PolishConfig
    no_input_polish = run(True, initial_polish=PolishConfig(enabled=False))
    assert no_input_polish.chosen == off.chosen and np.allclose(no_input_polish.pose, off.pose)


def test_polish_tolerance_lets_the_polish_replace_the_network_pose(frame):
    """With polish_tolerance 1 a successful polish of the network pose always replaces it (the
    network pose never comes back as such), and the result is still scored and finite; with 0 the
    polish has to score higher than the network pose to be kept."""
    from scflow2.geometry import perturb_pose

    d = scflow2.default_model_dir()
    always = PoseRefiner.from_onnx(d, config=RefinerConfig(polish_tolerance=1.0, register=RegisterConfig(enabled=False)))
    strict = PoseRefiner.from_onnx(d, config=RefinerConfig(polish_tolerance=0.0, register=RegisterConfig(enabled=False)))
    for seed in range(4):
        T0 = perturb_pose(frame.T_init, 15.0, 0.015, np.random.default_rng(seed))
        a = always.refine(frame.rgb, frame.depth, frame.K, frame.mesh, T0)
        b = strict.refine(frame.rgb, frame.depth, frame.K, frame.mesh, T0)
        assert a.chosen != "network" and np.all(np.isfinite(a.pose)) and 0.0 <= a.score <= 1.0
        if b.chosen == "polished":  # it scored higher than the network pose: kept either way
            assert a.chosen == "polished" and a.score == pytest.approx(b.score)
