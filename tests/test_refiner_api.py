"""PoseRefiner API details: mesh origin independence, per-object statuses, config and input
validation, manifest constants."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import trimesh

import scflow2
from scflow2 import GuardConfig, InputError, ModelLoadError, PoseRefiner, RefinerConfig, SelectionRule, Source, Status
from scflow2.geometry import make_pose
from scflow2.refine.candidate import Candidate
from scflow2.refine.context import Frame, make_context
from scflow2.refine.select import Selection, guard_reason, select, shift_ratio
from scflow2.render import Appearance, PreparedMesh


def _context(ref, frame, P, mesh=None):
    """The refiner's context of frame's object (bounding-box-centred mesh) at centred pose P."""
    pm = ref.prepare_mesh(mesh if mesh is not None else frame.mesh).centred[0]
    m = ref.manifest
    return make_context(Frame(frame.rgb, frame.depth, frame.K), pm, P, ref.config.rho, m.crop_size, m.stride)


def _centred(ref, frame, T, mesh=None):
    """T_cam_obj of the mesh's own origin -> the pose of its bounding-box-centred copy."""
    return T @ make_pose(np.eye(3), ref.prepare_mesh(mesh if mesh is not None else frame.mesh).centred[1])


def _propose(ref, ctx, sel, cands, rescue=False):
    return select(ctx, sel, cands, ref.config.selection, ref.config.guard, ref.min_confidence, rescue)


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
                                       ({"iterations": 2.5}, "iterations"), ({"passes": 0}, "passes"),
                                       ({"register_below": 1.5}, "register_below"),
                                       ({"multistart_below": -0.1}, "multistart_below"),
                                       ({"turn_below": float("nan")}, "turn_below"),
                                       ({"relocate_below": 2.0}, "relocate_below"),
                                       ({"mask_recentre_below": 1.5}, "mask_recentre_below"),
                                       ({"guard": "strict"}, "guard"), ({"selection": 0.03}, "selection")])
def test_config_is_validated(kw, match):
    with pytest.raises(InputError, match=match):
        RefinerConfig(**kw)


@pytest.mark.parametrize("cls, kw, match", [
    (GuardConfig, {"max_shift_diameters": 0}, "max_shift_diameters"), (GuardConfig, {"min_confidence": 1.5}, "min_confidence"),
    (GuardConfig, {"override_score": 0.0}, "override_score"), (GuardConfig, {"max_depth_shift": -0.1}, "max_depth_shift"),
    (GuardConfig, {"far_shift_diameters": 0.0}, "far_shift_diameters"), (SelectionRule, {"margin": -0.1}, "margin"),
    (SelectionRule, {"floor": 1.5}, "floor"), (SelectionRule, {"tolerance": -0.1}, "tolerance"),
    (SelectionRule, {"risky_floor": 1.5}, "risky_floor")])
def test_stage_configs_are_validated(cls, kw, match):
    with pytest.raises(InputError, match=match):
        cls(**kw)


def test_the_public_config_holds_at_most_25_settings():
    from scflow2.refine.config import count_settings

    assert count_settings(RefinerConfig()) <= 25


def test_config_iterations_zero_means_zero(frame):
    ref = PoseRefiner.from_onnx(scflow2.default_model_dir(), config=RefinerConfig(iterations=0, select_by_score=False))
    res = ref.refine(frame.rgb, frame.depth, frame.K, frame.mesh, frame.T_init)
    assert len(res.poses) == 1 and np.allclose(res.pose, frame.T_init)


def test_providers_are_names_or_name_and_options_pairs(frame, monkeypatch):
    """providers as onnxruntime takes them (options passed on to every session); anything else,
    or a provider this onnxruntime lacks, fails at load with a message naming it."""
    from scflow2.refine import graphs

    seen, real = [], graphs.ort.InferenceSession
    monkeypatch.setattr(graphs.ort, "InferenceSession", lambda *a, **k: seen.append(k["providers"]) or real(*a, **k))
    pair = ("CPUExecutionProvider", {"arena_extend_strategy": "kSameAsRequested"})
    ref = PoseRefiner.from_onnx(scflow2.default_model_dir(), providers=[pair])
    assert seen == [[pair]] * 3
    assert ref.refine(frame.rgb, frame.depth, frame.K, frame.mesh, frame.T_init).status is Status.OK
    with pytest.raises(ModelLoadError, match="must be a list"):
        PoseRefiner.from_onnx(scflow2.default_model_dir(), providers="CPUExecutionProvider")
    for bad in ([42], [("CPUExecutionProvider",)], [("CPUExecutionProvider", "fast")]):
        with pytest.raises(ModelLoadError, match="providers entries"):
            PoseRefiner.from_onnx(scflow2.default_model_dir(), providers=bad)
    with pytest.raises(ModelLoadError, match="NoSuchExecutionProvider"):
        PoseRefiner.from_onnx(scflow2.default_model_dir(), providers=[("NoSuchExecutionProvider", {})])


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


def test_registration_only_adds_a_better_candidate(frame):
    """Forced (register_below = 1) the returned score is never lower than without it, and its time
    is reported; off (0) it never runs (multi-start off in both); with a risky floor no pose
    reaches, a registered pose is never returned."""
    from scflow2.geometry import perturb_pose

    T0 = perturb_pose(frame.T_init, 20.0, 0.02, np.random.default_rng(7))
    d = scflow2.default_model_dir()
    run = lambda **kw: PoseRefiner.from_onnx(d, config=RefinerConfig(multistart_below=0.0, relocate_below=0.0, **kw)).refine(  # noqa: E731
        frame.rgb, frame.depth, frame.K, frame.mesh, T0)
    a, b = run(register_below=1.0), run(register_below=0.0)
    assert a.score >= b.score and a.timings_ms["register"] > 0 and "register" not in b.timings_ms
    assert b.chosen is not Source.REGISTERED and isinstance(a.chosen, Source)
    c = run(register_below=1.0, selection=SelectionRule(risky_floor=1.0))
    assert c.timings_ms["register"] > 0 and c.chosen is not Source.REGISTERED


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
    assert not np.allclose(two.poses[4], two.poses[3]) and two.timings_ms["recrop"] > 0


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


def test_turn_check_polishes_a_pose_turned_about_the_principal_axis(refiner, frame):
    """A pose turned 25 deg about the mesh's principal axis from the truth, as the incumbent: the
    turn stage's proposal, selected, is its turned polish (TURNED, within 1 deg / 2 mm of the truth,
    a higher score); for a pose scoring above turn_below the stage does not apply."""
    from scflow2.geometry.se3 import rotation_angle_deg
    from scflow2.refine.hypotheses import turned_poses
    from scflow2.refine.stages import TurnStage

    Pg = _centred(refiner, frame, frame.T_gt)
    ctx = _context(refiner, frame, Pg)
    P = turned_poses(Pg, *ctx.mesh.principal_axis, 25.0)[1]
    sel = Selection.start(ctx.score(Candidate(P, Source.NETWORK)))
    stage = TurnStage(refiner.config)
    assert stage.applies(ctx, sel) and not TurnStage(RefinerConfig(turn_below=sel.best.score)).applies(ctx, sel)
    new = _propose(refiner, ctx, sel, stage.run([ctx], [sel])[0], rescue=True)
    Q = new.best.pose
    assert new.best.source is Source.TURNED and new.best.score >= sel.best.score + refiner.config.selection.margin
    assert rotation_angle_deg(Q[:3, :3] @ Pg[:3, :3].T) < 1.0 and np.linalg.norm(Q[:3, 3] - Pg[:3, 3]) < 0.002
    # from the truth itself, a turn scores lower: the incumbent stays
    sel_g = Selection.start(ctx.score(Candidate(Pg, Source.NETWORK)))
    assert _propose(refiner, ctx, sel_g, stage.run([ctx], [sel_g])[0], rescue=True).best is sel_g.best


def test_multistart_only_replaces_a_pose_with_a_clearly_better_one(frame):
    """Never triggered (multistart_below = 0): the stage does not run. Forced to run with a bar no
    pose reaches (multistart_below = 1): its time is reported, the result is exactly the one
    without it; refine_many of the same object twice gives refine's result for each (batched)."""
    from scflow2.geometry import perturb_pose

    d = scflow2.default_model_dir()
    make = lambda below: PoseRefiner.from_onnx(d, config=RefinerConfig(  # noqa: E731
        multistart_below=below, multistart_max_confidence=1.0, relocate_below=0.0))
    off, forced = make(0.0), make(1.0)
    for seed in (3, 4):
        T0 = perturb_pose(frame.T_init, 30.0, 0.02, np.random.default_rng(seed))
        a, c = (r.refine(frame.rgb, frame.depth, frame.K, frame.mesh, T0) for r in (off, forced))
        assert "multistart" not in a.timings_ms and c.timings_ms["multistart"] > 0
        assert c.chosen is not Source.MULTISTART and c.chosen is a.chosen
        np.testing.assert_allclose(c.pose, a.pose, atol=1e-9)
        many = forced.refine_many(frame.rgb, frame.depth, frame.K, [frame.mesh, frame.mesh], [T0, T0])
        for m in many:  # batched onnxruntime numerics differ by ~1e-7, the NN registration can grow that
            assert m.chosen is c.chosen
            np.testing.assert_allclose(m.pose, c.pose, atol=2e-4)


def test_multistart_rescues_a_wrong_basin(frame):
    """Demo frame, starts 45 deg / 20 mm off the ground truth (seeds 0-19): with the multi-start
    (the default) some start that ends in a wrong basin without it (ADD > 0.1 d) is returned as a
    MULTISTART pose within ADD < 0.1 d, and no success without it becomes a failure."""
    from scflow2.geometry import perturb_pose

    d = scflow2.default_model_dir()
    # (without the re-location, which, run after a failed pipeline, also solves seed 17)
    on = PoseRefiner.from_onnx(d, config=RefinerConfig(relocate_below=0.0))
    off = PoseRefiner.from_onnx(d, config=RefinerConfig(multistart_below=0.0, relocate_below=0.0))
    pm = on.prepare_mesh(frame.mesh)
    pts = pm.sample_points
    add = lambda T: np.linalg.norm(pts @ (T[:3, :3] - frame.T_gt[:3, :3]).T + (T[:3, 3] - frame.T_gt[:3, 3]), axis=1).mean()  # noqa: E731
    ok_on, ok_off, rescued = [], [], []
    for seed in range(20):
        T0 = perturb_pose(frame.T_gt, 45.0, 0.02, np.random.default_rng(seed))
        a, b = off.refine(frame.rgb, frame.depth, frame.K, frame.mesh, T0), on.refine(frame.rgb, frame.depth, frame.K, frame.mesh, T0)
        ok_off.append(add(a.pose) < 0.1 * pm.diameter)
        ok_on.append(add(b.pose) < 0.1 * pm.diameter)
        rescued.append(b.chosen is Source.MULTISTART and ok_on[-1] and not ok_off[-1])
    assert all(on_ or not off_ for on_, off_ in zip(ok_on, ok_off)) and any(rescued)


def test_multistart_does_not_run_when_the_network_is_confident(frame):
    """The multi-start's confidence gate: with a bar every network confidence clears (0) it never
    runs, even when every pose scores below multistart_below (1); with none (1) it runs; by default
    the gate is the model's calibrated value."""
    from scflow2.geometry import perturb_pose

    d = scflow2.default_model_dir()
    T0 = perturb_pose(frame.T_gt, 30.0, 0.02, np.random.default_rng(3))
    make = lambda gate: PoseRefiner.from_onnx(d, config=RefinerConfig(  # noqa: E731
        multistart_below=1.0, multistart_max_confidence=gate, relocate_below=0.0))
    gated, open_ = make(0.0), make(1.0)
    a, b = (r.refine(frame.rgb, frame.depth, frame.K, frame.mesh, T0) for r in (gated, open_))
    assert a.confidence is not None and "multistart" not in a.timings_ms and b.timings_ms["multistart"] > 0
    assert PoseRefiner.from_onnx(d).multistart_max_confidence == pytest.approx(gated.manifest.multistart_max_confidence)


def test_multistart_runs_after_the_guard_rejected_the_network_pose(frame):
    """A guard that rejects every network pose (confidence threshold 0.999, no depth override):
    the network's pose fails it, the multi-start (made to run: multistart_below 1) still runs from
    the input, its ends fail it too, and the result is DIVERGED, the input or its polish, with a
    message naming the reason."""
    from scflow2.geometry import perturb_pose

    T0 = perturb_pose(frame.T_gt, 30.0, 0.02, np.random.default_rng(5))
    guard = GuardConfig(min_confidence=0.999, override_score=None)
    ref = PoseRefiner.from_onnx(scflow2.default_model_dir(), config=RefinerConfig(
        guard=guard, multistart_below=1.0, multistart_max_confidence=1.0, relocate_below=0.0))
    res = ref.refine(frame.rgb, frame.depth, frame.K, frame.mesh, T0)
    assert res.timings_ms["multistart"] > 0 and res.status is Status.DIVERGED and "confidence" in res.message
    assert res.chosen in (Source.INITIAL, Source.POLISHED_INITIAL, Source.REGISTERED)


def test_guard_along_the_viewing_ray_allows_a_share_of_the_distance():
    """A 50 mm object at 0.8 m: a 100 mm move along the viewing ray passes the guard (0.2 x 0.8 m
    = 160 mm allowed), and a 60 mm one across it (1.5 d allowed); the 100 mm move across the ray,
    or 200 mm along it, does not; with max_depth_shift 0 and far_shift_diameters 1 the guard is
    the sphere of one diameter."""
    g, sphere = GuardConfig(), GuardConfig(max_depth_shift=0.0, far_shift_diameters=1.0)
    c0 = np.array([0.1, -0.05, 0.8])
    ray, across = c0 / np.linalg.norm(c0), np.cross(c0, [0.0, 0.0, 1.0])
    side = across / np.linalg.norm(across)
    P0 = make_pose(np.eye(3), c0)
    moved = lambda v: make_pose(np.eye(3), c0 + v)  # noqa: E731
    why = lambda cfg, v: guard_reason(cfg, None, P0, Candidate(moved(v), Source.NETWORK), 0.05)  # noqa: E731
    assert why(g, 0.1 * ray) == why(g, -0.1 * ray) == why(g, 0.06 * side) == ""
    assert why(g, 0.1 * side) == why(g, 0.2 * ray) == "moved"
    assert shift_ratio(g, P0, moved(0.1 * ray), 0.05, sphere=True) == pytest.approx(2.0)
    assert shift_ratio(g, P0, moved(0.06 * side), 0.05) == pytest.approx(0.8)
    assert shift_ratio(g, P0, moved(0.06 * side), 0.05, sphere=True) == pytest.approx(1.2)  # (needs the risky floor)
    assert why(sphere, 0.1 * ray) == why(sphere, 0.06 * side) == "moved" and why(sphere, 0.04 * ray) == ""
    # a rotation beyond max_rotation_deg, and a non-finite pose
    from scflow2.geometry.se3 import so3_exp
    turned = make_pose(so3_exp([0.0, 0.0, np.deg2rad(120)]), c0)
    assert guard_reason(g, None, P0, Candidate(turned, Source.NETWORK), 0.05) == "rotated"
    assert guard_reason(g, None, P0, Candidate(np.full((4, 4), np.nan), Source.NETWORK), 0.05) == "non-finite"


def test_a_proposal_below_its_floor_is_not_returned(refiner, frame):
    """select(): the truth proposed with floor 0 replaces a 30 deg-off input; with a floor no pose
    reaches it does not, and the input stays."""
    from scflow2.geometry import perturb_pose

    P0 = _centred(refiner, frame, perturb_pose(frame.T_gt, 30.0, 0.02, np.random.default_rng(1)))
    Pg = _centred(refiner, frame, frame.T_gt)
    ctx = _context(refiner, frame, P0)
    sel = Selection.start(ctx.score(Candidate(P0, Source.INITIAL)))
    free = _propose(refiner, ctx, sel, [Candidate(Pg, Source.NETWORK)])
    barred = _propose(refiner, ctx, sel, [Candidate(Pg, Source.NETWORK, floor=1.01)])
    assert free.best.source is Source.NETWORK and free.best.score > 0.7
    assert barred.best is sel.initial


def test_the_best_refined_pose_is_polished_even_when_the_initial_one_scores_higher(refiner, frame):
    """Initial pose 80 mm behind the truth, the network's 15 mm behind: both score ~0 (beyond the
    10 mm tolerance) and the initial one slightly higher. The polish stage polishes the network's
    pose too (the input scores below the risky floor) and its polish reaches the truth; with a
    risky floor of 0 only the input is polished, which stays far off."""
    from scflow2.refine.stages import PolishStage

    Pg = _centred(refiner, frame, frame.T_gt)
    P0, Pn = Pg.copy(), Pg.copy()
    P0[2, 3] += 0.08
    Pn[2, 3] += 0.015
    ctx = _context(refiner, frame, P0)
    sel = _propose(refiner, ctx, Selection.start(ctx.score(Candidate(P0, Source.INITIAL))), [Candidate(Pn, Source.NETWORK)])
    err = lambda T: np.linalg.norm(T[:3, 3] - Pg[:3, 3])  # noqa: E731
    for cfg, reaches in ((refiner.config, True), (RefinerConfig(selection=SelectionRule(risky_floor=0.0)), False)):
        new = select(ctx, sel, PolishStage(cfg).run_one(ctx, sel), cfg.selection, cfg.guard, None)
        if reaches:
            assert new.best.source is Source.POLISHED and new.best.score > 0.8 and err(new.best.pose) < 0.002
        else:
            assert err(new.best.pose) > 0.02 and new.best.score < 0.8


def test_a_second_polish_stage_polishes_the_network_pose_not_the_polished_start(refiner, frame):
    """The polish-first order (network_below: polish, network, polish): the input 3 mm off is polished first; the
    network's pose, 6 mm off, scores below that polish, yet the second polish stage polishes the
    network's pose (the best not yet polished), and a stage with nothing left to polish does not run."""
    from scflow2.refine.stages import PolishStage

    Pg = _centred(refiner, frame, frame.T_gt)
    P0, Pn = Pg.copy(), Pg.copy()
    P0[0, 3] += 0.003
    Pn[0, 3] += 0.006
    ctx = _context(refiner, frame, P0)
    stage, cfg = PolishStage(refiner.config), refiner.config
    sel = Selection.start(ctx.score(Candidate(P0, Source.INITIAL)))
    sel = select(ctx, sel, stage.run_one(ctx, sel), cfg.selection, cfg.guard, None)
    polished_start = next(c for c in sel.pool if c.source is Source.POLISHED_INITIAL)
    assert not stage.applies(ctx, sel)  # the start is polished: nothing left
    sel = _propose(refiner, ctx, sel, [Candidate(Pn, Source.NETWORK)])
    net = next(c for c in sel.pool if c.source is Source.NETWORK)
    assert sel.eligible()[0] is polished_start and net.score < polished_start.score
    assert stage.applies(ctx, sel)
    out = stage.run_one(ctx, sel)
    assert [c.base for c in out] == [net] and out[0].source is Source.POLISHED


def test_a_pose_the_depth_does_not_support_comes_back_unchanged_as_unsupported(frame):
    """A floor no candidate reaches (1.0): the input comes back exactly, chosen INITIAL, status
    UNSUPPORTED with a message, and its own score; the default returns a refined pose, OK."""
    from scflow2.geometry import perturb_pose

    T0 = perturb_pose(frame.T_init, 5.0, 0.005, np.random.default_rng(2))
    d = scflow2.default_model_dir()
    strict = PoseRefiner.from_onnx(d, config=RefinerConfig(selection=SelectionRule(floor=1.0))).refine(
        frame.rgb, frame.depth, frame.K, frame.mesh, T0)
    default = PoseRefiner.from_onnx(d).refine(frame.rgb, frame.depth, frame.K, frame.mesh, T0)
    np.testing.assert_array_equal(strict.pose, T0)
    assert strict.chosen is Source.INITIAL and strict.status is Status.UNSUPPORTED and "depth" in strict.message
    assert 0 < strict.score < default.score and default.chosen is not Source.INITIAL and default.status is Status.OK


def test_guard_override_keeps_a_guarded_pose_the_depth_supports(frame):
    """A guard forced to fire (confidence threshold 0.999) on a pose the network refines well: with
    override_score the depth's support (score >= it) keeps the network's result as a candidate
    (status OK, refined); without it, or with a bar no pose reaches, the result is DIVERGED and
    comes from the initial pose (itself or its depth polish)."""
    from scflow2.geometry import perturb_pose

    T0 = perturb_pose(frame.T_init, 5.0, 0.005, np.random.default_rng(2))
    d = scflow2.default_model_dir()

    def run(override):
        cfg = RefinerConfig(guard=GuardConfig(min_confidence=0.999, override_score=override), network_below=0.0)
        return PoseRefiner.from_onnx(d, config=cfg).refine(frame.rgb, frame.depth, frame.K, frame.mesh, T0)

    kept = run(0.4)
    assert kept.status is Status.OK and kept.chosen is not Source.INITIAL and kept.score >= 0.4
    assert np.linalg.norm(kept.pose[:3, 3] - frame.T_gt[:3, 3]) < np.linalg.norm(T0[:3, 3] - frame.T_gt[:3, 3])
    for off in (run(None), run(1.0)):
        assert off.status is Status.DIVERGED and "confidence" in off.message
        assert off.chosen in (Source.INITIAL, Source.POLISHED_INITIAL, Source.REGISTERED)


def test_the_inputs_polish_keeps_a_small_input_error_against_a_pose_that_only_scores_alike(refiner):
    """A square prism seen so that a 90 deg turn about its axis gives the same depth: a network
    pose at that turn of the truth scores like the truth. The polish stage polishes the input
    too, which then scores as well, so the turned pose is not clearly better and the input's
    polish is returned; without the polish stage the turned pose beats the unpolished input and
    comes back 90 deg off."""
    from scflow2.demo import DEMO_K, pose_errors
    from scflow2.geometry import perturb_pose, so3_exp
    from scflow2.refine.stages import PolishStage
    from scflow2.render import Light, render_scene

    prism = PreparedMesh(trimesh.creation.box(extents=(0.06, 0.06, 0.10)))
    T_gt = make_pose(so3_exp([0.5, 0.2, 0.1]), [0.0, 0.0, 0.6])
    table = PreparedMesh(trimesh.creation.box(extents=(2.0, 2.0, 0.01)))
    r = render_scene([(prism, T_gt), (table, make_pose(so3_exp([0.3, 0, 0]), [0, 0, 0.7]))], DEMO_K, (480, 640),
                     light=Light(direction=(0.3, -0.5, -0.8)))
    rng = np.random.default_rng(0)
    rgb = (r.rgb * 255).astype(np.uint8)
    depth = np.where(r.mask, r.depth + rng.normal(0, 0.0005, r.depth.shape), 0).astype(np.float32)

    class View:  # the frame the helpers read
        pass
    f = View()
    f.rgb, f.depth, f.K, f.mesh = rgb, depth, DEMO_K, prism
    T0 = perturb_pose(T_gt, 3.0, 0.003, np.random.default_rng(1))
    T_turned = T_gt @ make_pose(so3_exp([0, 0, np.pi / 2]), [0, 0, 0])
    C = make_pose(np.eye(3), refiner.prepare_mesh(prism).centred[1])
    ctx = _context(refiner, f, T0 @ C, prism)
    sel = _propose(refiner, ctx, Selection.start(ctx.score(Candidate(T0 @ C, Source.INITIAL))),
                   [Candidate(T_turned @ C, Source.NETWORK)])
    assert sel.best.source is Source.NETWORK  # unpolished, the input loses to the turned pose
    assert pose_errors(prism, sel.best.pose @ np.linalg.inv(C), T_gt)["rot_deg"] > 80.0
    on = _propose(refiner, ctx, sel, PolishStage(refiner.config).run_one(ctx, sel))
    assert on.best.source is Source.POLISHED_INITIAL and pose_errors(prism, on.best.pose @ np.linalg.inv(C), T_gt)["rot_deg"] < 2.0


def test_polish_tolerance_lets_the_polish_replace_the_network_pose(frame):
    """With tolerance 1 a successful polish of the network pose always replaces it (the network
    pose never comes back as such), and the result is still scored and finite; with 0 the polish
    has to score higher than the network pose to be kept."""
    from scflow2.geometry import perturb_pose

    d = scflow2.default_model_dir()
    make = lambda tol: PoseRefiner.from_onnx(d, config=RefinerConfig(selection=SelectionRule(tolerance=tol), register_below=0.0,  # noqa: E731
                                                                      network_below=0.0))
    always, strict = make(1.0), make(0.0)
    for seed in range(4):
        T0 = perturb_pose(frame.T_init, 15.0, 0.015, np.random.default_rng(seed))
        a = always.refine(frame.rgb, frame.depth, frame.K, frame.mesh, T0)
        b = strict.refine(frame.rgb, frame.depth, frame.K, frame.mesh, T0)
        assert a.chosen is not Source.NETWORK and np.all(np.isfinite(a.pose)) and 0.0 <= a.score <= 1.0
        if b.chosen is Source.POLISHED:  # it scored higher than the network pose: kept either way
            assert a.chosen is Source.POLISHED and a.score == pytest.approx(b.score)


def test_chosen_names_the_returned_pose_for_every_status(refiner, frame):
    """For OK, UNSUPPORTED, DIVERGED and the unusable-crop statuses, chosen says which pose came
    back: INITIAL means the input itself, and every non-OK status has a message."""
    from scflow2.geometry import perturb_pose

    T0 = perturb_pose(frame.T_init, 5.0, 0.005, np.random.default_rng(2))
    behind = frame.T_init.copy()
    behind[2, 3] = 0.05
    far = frame.T_init.copy()
    far[:2, 3] += 5.0  # off the image
    no_depth = np.zeros_like(frame.depth)
    cases = [(refiner, frame.depth, T0), (refiner, frame.depth, behind), (refiner, frame.depth, far),
             (refiner, no_depth, T0),
             (PoseRefiner.from_onnx(scflow2.default_model_dir(), config=RefinerConfig(selection=SelectionRule(floor=1.0))),
              frame.depth, T0)]
    seen = set()
    for ref, depth, T in cases:
        res = ref.refine(frame.rgb, depth, frame.K, frame.mesh, T)
        seen.add(res.status)
        if res.chosen is Source.INITIAL:
            np.testing.assert_array_equal(res.pose, T)
        else:
            assert not np.allclose(res.pose, T, atol=1e-9)
        assert (res.status is Status.OK) == (res.message == "")
    assert {Status.OK, Status.INVALID_POSE, Status.OUT_OF_IMAGE, Status.NO_DEPTH, Status.UNSUPPORTED} <= seen


def test_a_time_budget_skips_the_stages_that_would_not_fit(frame):
    """A budget no stage fits: every stage that applied is named in budget_skipped and the
    input's own (scored) version comes back; a budget everything fits: the same result as none."""
    from scflow2.geometry import perturb_pose

    T0 = perturb_pose(frame.T_init, 5.0, 0.005, np.random.default_rng(2))
    ref = PoseRefiner.from_onnx(scflow2.default_model_dir())
    tight = ref.refine(frame.rgb, frame.depth, frame.K, frame.mesh, T0, budget_ms=1.0)
    assert "network" in tight.budget_skipped and "polish" in tight.budget_skipped
    assert tight.chosen is Source.INITIAL and "network" not in tight.timings_ms
    np.testing.assert_array_equal(tight.pose, T0)
    free, none = (ref.refine(frame.rgb, frame.depth, frame.K, frame.mesh, T0, budget_ms=b) for b in (1e6, None))
    assert free.budget_skipped == () and free.chosen is none.chosen
    np.testing.assert_allclose(free.pose, none.pose, atol=1e-12)
    gated = PoseRefiner.from_onnx(scflow2.default_model_dir(), config=RefinerConfig(network_below=0.8))
    skipped = gated.refine(frame.rgb, frame.depth, frame.K, frame.mesh, T0, budget_ms=1.0).budget_skipped
    assert skipped[:2] == ("polish", "network") and len(set(skipped)) == len(skipped)  # each stage named once
    for bad in (0.0, -5.0, "fast"):
        with pytest.raises(InputError, match="budget_ms"):
            ref.refine(frame.rgb, frame.depth, frame.K, frame.mesh, T0, budget_ms=bad)
    with pytest.raises(InputError, match="budget_ms"):
        RefinerConfig(budget_ms=0.0)


def test_network_below_runs_the_network_only_where_the_polished_input_scores_low(refiner, frame, monkeypatch):
    """network_below: the input is given its own (cheaper) polish first and the network runs only
    where that scores below it (a value between the input's score and its polish's skips it); a call
    without the network builds no network inputs and no full crop render. 0: the network for
    every object, first (the default: 0.85). A re-located start runs the stages ungated."""
    from scflow2.demo import pose_errors
    from scflow2.geometry import perturb_pose
    from scflow2.refine import context
    from scflow2.refine.stages import InputPolishStage, RelocateStage

    built, shaded = [], []  # the network's inputs, and the crop's full (shaded) renders
    monkeypatch.setattr(context, "crop_inputs", lambda *a, _f=context.crop_inputs: built.append(1) or _f(*a))
    monkeypatch.setattr(context, "render", lambda *a, _f=context.render, **k: ("light" in k and shaded.append(1)) or _f(*a, **k))
    T0 = perturb_pose(frame.T_init, 3.0, 0.003, np.random.default_rng(4))
    ctx = _context(refiner, frame, _centred(refiner, frame, T0))
    sel = Selection.start(ctx.score(Candidate(ctx.initial, Source.INITIAL)))
    polished = _propose(refiner, ctx, sel, InputPolishStage(refiner.config).run([ctx], [sel])[0]).best
    assert polished.source is Source.POLISHED_INITIAL and polished.score > sel.best.score + 0.01
    between = round((sel.best.score + polished.score) / 2, 4)

    def make(**kw):
        return PoseRefiner.from_onnx(scflow2.default_model_dir(), config=RefinerConfig(**kw))

    names = lambda ref: [s.name for s in ref.stages(6, {})]
    assert names(make(network_below=0.0))[:3] == ["network", "polish", "register"]
    assert names(make())[:2] == ["polish", "network"] and make().config.network_below == 0.85
    fast = make(network_below=0.8)
    assert names(fast) == ["polish", "network", "polish", "register", "multistart", "turn", "relocate"]
    assert [s.name for s in next(s for s in fast.stages(6, {}) if isinstance(s, RelocateStage)).sub_stages] == \
        ["network", "polish", "register", "turn"]
    assert names(make(network_below=0.8, select_by_score=False)) == ["network"]
    assert make(select_by_score=False).stages(6, {})[0].below is None  # the network's pose alone: never gated
    assert (make(network_below=0.0).lazy_crops, fast.lazy_crops, make(network_below=1.0).lazy_crops) == (False, True, False)
    assert not make(select_by_score=False).lazy_crops  # (the network always runs there)
    for below, runs in ((between, False), (1.0, True)):
        built.clear(), shaded.clear()
        res = make(network_below=below).refine(frame.rgb, frame.depth, frame.K, frame.mesh, T0)
        assert ("network" in res.timings_ms) is runs and len(built) == len(shaded) == runs
        assert res.status is Status.OK and pose_errors(frame.mesh, res.pose, frame.T_gt)["add_mm"] < 3.0
        assert (res.chosen is Source.POLISHED_INITIAL and len(res.poses) == 1) is not runs  # (poses: the network's trajectory)
    with pytest.raises(InputError, match="network_below"):
        RefinerConfig(network_below=1.5)


def test_early_stop_ends_the_iterations_once_the_update_has_converged(frame, monkeypatch):
    """With a convergence bar of 5 % of the diameter: from the ground truth (updates of ~3-5 %)
    the network stops after its first iteration, from 30 deg off (updates of ~25 %) it goes on;
    early_stop=False always runs the model's 6 iterations."""
    import scflow2.refine.network as network
    from scflow2.geometry import perturb_pose

    monkeypatch.setattr(network, "CONVERGED_MOVE", 0.05)
    d = scflow2.default_model_dir()
    on, off = (PoseRefiner.from_onnx(d, config=RefinerConfig(select_by_score=False, early_stop=e)) for e in (True, False))
    far = perturb_pose(frame.T_gt, 30.0, 0.02, np.random.default_rng(4))
    a, b, c = (r.refine(frame.rgb, frame.depth, frame.K, frame.mesh, T) for r, T in ((on, frame.T_gt), (off, frame.T_gt), (on, far)))
    assert len(a.poses) == 2 and len(b.poses) == 7 and len(c.poses) > 2
    np.testing.assert_allclose(a.poses[1], b.poses[1], atol=1e-9)  # the same first iteration
    # in a batch, a converged object leaves it and the other goes on as it would alone
    m = on.refine_many(frame.rgb, frame.depth, frame.K, [frame.mesh] * 2, [frame.T_gt, far])
    assert len(m[0].poses) == 2 and len(m[1].poses) == len(c.poses)
    np.testing.assert_allclose(m[1].pose, c.pose, atol=1e-4)  # (batched onnxruntime numerics)


def test_a_pruned_row_leaves_the_batch_and_the_others_go_on_as_before(frame):
    """network.Prune: after 2 iterations only the row it keeps goes on. keep sees the caller's
    indices of the rows that run (a crop that cannot run is not among them), their poses and
    confidences after iteration 2; the dropped row ends there, marked pruned, the kept one ends
    where it ends without pruning. A prune at the last iteration does nothing."""
    from scflow2.geometry import perturb_pose
    from scflow2.refine.network import Prune
    from scflow2.refine.stages import Network

    ref = PoseRefiner.from_onnx(scflow2.default_model_dir(), config=RefinerConfig(early_stop=False))
    net = Network(ref.graphs, ref.manifest, ref.config, 6, {})
    starts = [_centred(ref, frame, perturb_pose(frame.T_gt, 20.0, 0.01, np.random.default_rng(s))) for s in (1, 2)]
    ctxs = [_context(ref, frame, P) for P in starts]
    crops = [None] + [c.crop for c in ctxs]
    seen = []

    def keep(rows, P, confidence):
        seen.append((list(rows), P.copy(), confidence))
        return np.array([r == 2 for r in rows])

    a = net.run([ctxs[0]] + ctxs, crops, passes=1)
    b = net.run([ctxs[0]] + ctxs, crops, passes=1, prune=Prune(2, keep))
    assert [r for r, _, _ in seen] == [[1, 2]]
    np.testing.assert_allclose(seen[0][1], [a[1].trajectory[2], a[2].trajectory[2]], atol=1e-9)
    assert seen[0][2] is None or seen[0][2].shape == (2,)
    assert not b[0].ran and b[1].pruned and not b[2].pruned
    assert len(a[1].trajectory) == len(a[2].trajectory) == len(b[2].trajectory) == 7 and len(b[1].trajectory) == 3
    np.testing.assert_allclose(b[2].trajectory[-1], a[2].trajectory[-1], atol=1e-4)  # (batched onnxruntime numerics)
    late = net.run(ctxs, [c.crop for c in ctxs], passes=1, prune=Prune(6, lambda rows, P, c: np.zeros(len(rows), bool)))
    assert [len(r.trajectory) for r in late] == [7, 7] and not any(r.pruned for r in late)


def test_the_multistart_runs_only_its_best_starts_to_the_end(frame, monkeypatch):
    """The multi-start (made to run, every iteration) proposes the network ends of its ten starts'
    MULTISTART_KEEP best after MULTISTART_PRUNE_AFTER iterations (the best scores, among those the
    guard passes), besides the best one's polish / registration; with the pruning moved past the
    last iteration it proposes all ten."""
    import scflow2.refine.stages as stages
    from scflow2.geometry import perturb_pose

    ref = PoseRefiner.from_onnx(scflow2.default_model_dir(), config=RefinerConfig(multistart_below=1.0, early_stop=False))
    ctx = _context(ref, frame, _centred(ref, frame, perturb_pose(frame.T_gt, 40.0, 0.02, np.random.default_rng(5))))
    sel = Selection.start(ctx.score(Candidate(ctx.initial, Source.INITIAL)))
    stage = stages.MultiStartStage(stages.Network(ref.graphs, ref.manifest, ref.config, 6, {}), ref.judge)
    ends = lambda out: [c for c in out if c.source is Source.MULTISTART and c.via == ""]  # noqa: E731
    pruned, j, kept = ends(stage.run([ctx], [sel])[0]), stages.MULTISTART_PRUNE_AFTER, stages.MULTISTART_KEEP
    monkeypatch.setattr(stages, "MULTISTART_PRUNE_AFTER", 99)
    full = ends(stage.run([ctx], [sel])[0])
    assert 0 < j < 6 and 0 < kept < 10 and len(pruned) == kept and len(full) == 10
    at_j = [ref.judge(ctx, Candidate(f.trajectory[j], Source.MULTISTART, floor=ref.config.multistart_below)) for f in full]
    best = sorted(range(10), key=lambda i: (not at_j[i].rejected, at_j[i].score), reverse=True)[:kept]
    assert sorted(np.round(c.trajectory[0], 9).tobytes() for c in pruned) == \
        sorted(np.round(full[i].trajectory[0], 9).tobytes() for i in best)
    for c in pruned:  # and end where they end without the pruning
        f = next(f for f in full if np.array_equal(f.trajectory[0], c.trajectory[0]))
        np.testing.assert_allclose(c.pose, f.pose, atol=1e-4)
