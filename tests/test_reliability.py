"""Reliability of the public refine API: generated bad inputs never crash, hang or return a
NaN pose; concurrency gives the sequential results; memory stays flat; output is repeatable."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from scflow2 import InputError, Status
from scflow2.geometry import make_pose, perturb_pose, so3_exp

SETTINGS = settings(max_examples=int(os.environ.get("SCFLOW2_HYPOTHESIS_EXAMPLES", "40")), deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def _check_outcome(call):
    """A documented exception (InputError, a ValueError) or a finite result with a status."""
    try:
        res = call()
    except InputError as exc:
        assert isinstance(exc, ValueError) and len(str(exc)) > 10
        return None
    results = res if isinstance(res, list) else [res]
    for r in results:
        assert isinstance(r.status, Status)
        assert r.pose.shape == (4, 4) and np.all(np.isfinite(r.pose))
        assert 0.0 <= r.score <= 1.0
    return res


depth_corruptions = st.sampled_from(["nan", "inf", "negative", "zero", "mm", "huge", "uint16", "float64", "shape"])


@SETTINGS
@given(kind=depth_corruptions, frac=st.floats(0.0, 1.0), seed=st.integers(0, 10_000))
def test_bad_depth_never_crashes(refiner, frame, kind, frac, seed):
    rng = np.random.default_rng(seed)
    d = frame.depth.copy()
    sel = rng.uniform(size=d.shape) < frac
    if kind == "nan":
        d[sel] = np.nan
    elif kind == "inf":
        d[sel] = np.inf
    elif kind == "negative":
        d[sel] = -d[sel]
    elif kind == "zero":
        d[:] = 0
    elif kind == "mm":
        d = d * 1000
    elif kind == "huge":
        d[sel] = 1e30
    elif kind == "uint16":
        d = np.round(d * 1000).astype(np.uint16)
    elif kind == "float64":
        d = d.astype(np.float64)
    elif kind == "shape":
        d = d[:, :-1]
    _check_outcome(lambda: refiner.refine(frame.rgb, d, frame.K, frame.mesh, frame.T_init, iterations=2))


@SETTINGS
@given(kind=st.sampled_from(["chw", "float", "gray", "bgra", "empty", "ok"]))
def test_bad_rgb_never_crashes(refiner, frame, kind):
    rgb = {"chw": frame.rgb.transpose(2, 0, 1), "float": frame.rgb / 255.0, "gray": frame.rgb[..., 0],
           "bgra": np.dstack([frame.rgb, frame.rgb[..., :1]]), "empty": np.zeros((0, 0, 3), np.uint8), "ok": frame.rgb}[kind]
    out = _check_outcome(lambda: refiner.refine(rgb, frame.depth, frame.K, frame.mesh, frame.T_init, iterations=2))
    assert (out is None) == (kind != "ok")


@SETTINGS
@given(fx=st.one_of(st.floats(-1000, 2000), st.sampled_from([np.nan, np.inf, 0.0])), cx=st.floats(-1e4, 1e4),
       skew=st.floats(-1, 1), last=st.sampled_from([1.0, 0.0, 2.0]))
def test_bad_intrinsics_never_crash(refiner, frame, fx, cx, skew, last):
    K = frame.K.copy()
    K[0, 0], K[0, 2], K[0, 1], K[2, 2] = fx, cx, skew, last
    _check_outcome(lambda: refiner.refine(frame.rgb, frame.depth, K, frame.mesh, frame.T_init, iterations=2))


@SETTINGS
@given(kind=st.sampled_from(["scale", "shear", "nan", "behind", "mm", "far_off_image", "tiny", "edge", "reflect"]),
       amount=st.floats(0.0, 1.0), seed=st.integers(0, 1000))
def test_bad_poses_never_crash(refiner, frame, kind, amount, seed):
    T = frame.T_init.copy()
    rng = np.random.default_rng(seed)
    if kind == "scale":
        T[:3, :3] *= 1 + amount
    elif kind == "shear":
        T[0, 1] += amount
    elif kind == "nan":
        T[rng.integers(0, 3), rng.integers(0, 4)] = np.nan
    elif kind == "behind":
        T[2, 3] = -abs(T[2, 3]) * (1 + amount)
    elif kind == "mm":
        T[:3, 3] *= 1000
    elif kind == "far_off_image":
        T[0, 3] += 2 + 10 * amount
    elif kind == "tiny":
        T[2, 3] = 50 + 500 * amount
    elif kind == "edge":
        T[0, 3] = 0.35 + 0.2 * amount  # partly outside the image
    elif kind == "reflect":
        T[:3, 0] *= -1
    _check_outcome(lambda: refiner.refine(frame.rgb, frame.depth, frame.K, frame.mesh, T, iterations=2))


@SETTINGS
@given(kind=st.sampled_from(["empty", "nan_vertex", "mm", "points", "degenerate", "wrong_type", "bad_index"]))
def test_bad_meshes_never_crash(refiner, frame, kind):
    box = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    mesh = {
        "empty": trimesh.Trimesh(),
        "nan_vertex": trimesh.Trimesh(np.where(np.arange(8)[:, None] == 3, np.nan, box.vertices), box.faces, process=False),
        "mm": trimesh.Trimesh(box.vertices * 1000, box.faces, process=False),
        "points": trimesh.Trimesh(box.vertices, np.zeros((0, 3), int), process=False),
        "degenerate": trimesh.Trimesh(np.zeros((3, 3)), [[0, 1, 2]], process=False),
        "wrong_type": np.zeros((10, 3)),
        "bad_index": trimesh.Trimesh(box.vertices, np.array([[0, 1, 99]]), process=False, validate=False),
    }[kind]
    out = _check_outcome(lambda: refiner.refine(frame.rgb, frame.depth, frame.K, mesh, frame.T_init, iterations=2))
    assert out is None


@SETTINGS
@given(n=st.integers(0, 4), bad=st.integers(-1, 3))
def test_refine_many_mixed_objects(refiner, frame, n, bad):
    poses = [perturb_pose(frame.T_gt, 5, 0.005, np.random.default_rng(i)) for i in range(n)]
    if 0 <= bad < n:
        poses[bad] = poses[bad].copy()
        poses[bad][0, 3] += 5.0  # far off-image: that object gets a status, the others are refined
    out = _check_outcome(lambda: refiner.refine_many(frame.rgb, frame.depth, frame.K, [frame.mesh] * n, poses, iterations=2))
    if n == 0:
        assert out is None
    elif 0 <= bad < n:
        assert out[bad].status is Status.OUT_OF_IMAGE


def test_cases_were_tried():
    """The module's SETTINGS let each property above try at least 6 generated cases."""
    tried = []

    @SETTINGS
    @given(kind=depth_corruptions, frac=st.floats(0.0, 1.0))
    def count(kind, frac):
        tried.append((kind, frac))

    count()
    print(f"\nreliability: {len(tried)} generated cases per property")
    assert len(tried) >= 6


def test_same_input_gives_bit_identical_output(network_refiner, frame):
    a = network_refiner.refine(frame.rgb, frame.depth, frame.K, frame.mesh, frame.T_init)
    b = network_refiner.refine(frame.rgb, frame.depth, frame.K, frame.mesh, frame.T_init)
    assert np.array_equal(a.pose, b.pose) and "network" in a.timings_ms


def test_threads_give_sequential_results(network_refiner, frame):
    calls = int(os.environ.get("SCFLOW2_THREAD_CALLS", "40"))
    inits = [perturb_pose(frame.T_gt, 3 + i % 7, 0.003 + 0.001 * (i % 5), np.random.default_rng(i)) for i in range(calls)]
    want = [network_refiner.refine(frame.rgb, frame.depth, frame.K, frame.mesh, P, iterations=2).pose for P in inits]
    got = [None] * calls
    errors = []

    def work(idx):
        try:
            for i in idx:
                got[i] = network_refiner.refine(frame.rgb, frame.depth, frame.K, frame.mesh, inits[i], iterations=2).pose
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(range(k, calls, 4),)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=600)
    assert not errors
    for w, g in zip(want, got):
        assert np.array_equal(w, g)


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS"):
                return int(line.split()[1]) / 1024
    return float("nan")


def test_memory_stays_flat(network_refiner, frame):
    calls = int(os.environ.get("SCFLOW2_MEMORY_CALLS", "150"))
    for _ in range(20):  # warm-up: arenas, caches
        network_refiner.refine(frame.rgb, frame.depth, frame.K, frame.mesh, frame.T_init, iterations=1)
    before = _rss_mb()
    for i in range(calls):
        network_refiner.refine(frame.rgb, frame.depth, frame.K, frame.mesh, frame.T_init, iterations=1)
    grown = _rss_mb() - before
    print(f"\nRSS grew {grown:.1f} MB over {calls} calls")
    assert grown < 50 * calls / 2000 + 15


@pytest.mark.slow
def test_one_million_face_mesh_finishes(refiner, frame):
    big = trimesh.creation.icosphere(subdivisions=8, radius=0.06)  # 1.3 M faces
    T = make_pose(so3_exp([0.1, 0.2, 0.3]), [0.0, 0.0, 0.6])
    t0 = time.perf_counter()
    res = refiner.refine(frame.rgb, frame.depth, frame.K, big, T, iterations=2)
    elapsed = time.perf_counter() - t0
    print(f"\n{len(big.faces)} faces: refine took {elapsed:.1f} s (first call, BVH build included)")
    assert np.isfinite(res.pose).all() and elapsed < 120
