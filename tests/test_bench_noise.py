"""Noise-level benchmark (scflow2_training.bench_noise): the quick sweep end to end, the
protocol of the initial poses, the metrics on exact poses, the ICP fallback, the BOP evaluation."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from scflow2.bop import BopDataset, read_results_csv
from scflow2.geometry.se3 import perturb_pose
from scflow2.metrics import rotation_error_deg, translation_error_m
from scflow2.render import PreparedMesh
from scflow2_training import bench_noise as bn

LMO_DIR = Path(__file__).parents[1].parent / "shared" / "data" / "lmo_real_frame"


def _copy_method(frame, T0):
    return np.array(T0)


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("noise_sweep")
    res = bn.main(["--quick", "--out", str(out), "--no-progress"], extra_methods={"copy": _copy_method})
    return out, res


@pytest.fixture(scope="module")
def bumpy_source():
    m = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    v = m.vertices * (1 + 0.2 * np.sin(7 * m.vertices[:, :1] / 0.05)) * [1.2, 0.9, 0.7]
    return bn.MeshSource("bumpy", 1, lambda: PreparedMesh(trimesh.Trimesh(v, m.faces, process=False), name="bumpy"))


def test_quick_sweep_writes_all_outputs(quick_run):
    out, res = quick_run
    for name in ("noise_sweep.md", "noise_sweep.json", "noise_sweep.png", "gt.csv", "init_L05.csv", "init_L30.csv"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert (out / "estimates" / "scflow2_L30.csv").is_file()
    data = json.loads((out / "noise_sweep.json").read_text())
    assert data["meta"]["n"] == bn.QUICK_N and data["meta"]["levels"] == list(bn.QUICK_LEVELS)
    assert set(data["aggregates"]) == {"initial", "scflow2", "copy"}
    assert len(data["instances"]) == bn.QUICK_N * len(bn.QUICK_LEVELS) * 3
    md = (out / "noise_sweep.md").read_text()
    assert "Command: `python -m scflow2_training.bench_noise --quick" in md and "peak memory" in md
    assert "| scflow2 |" in md and "paper Initialization" in md
    meta = data["meta"]
    assert meta["symmetries"].startswith("found") and 0 <= meta["symmetric_instances"] <= bn.QUICK_N
    assert f"{meta['symmetric_instances']} of {bn.QUICK_N} instances are symmetric" in md
    for L in bn.QUICK_LEVELS:
        a = data["aggregates"]["scflow2"][str(L)]
        assert 0.0 <= a["ar"] <= 1.0 and a["median_time_ms"] > 0 and a["failures"] == 0


def test_initial_poses_are_exactly_L_deg_and_L_mm_and_seeded(quick_run):
    out, _ = quick_run
    gt = {r.im_id: r.T_cam_obj for r in read_results_csv(out / "gt.csv")}
    for L in bn.QUICK_LEVELS:
        rows = read_results_csv(out / f"init_L{L:02d}.csv")
        assert len(rows) == bn.QUICK_N
        for r in rows:
            assert rotation_error_deg(r.T_cam_obj, gt[r.im_id]) == pytest.approx(L, abs=1e-9)
            assert translation_error_m(r.T_cam_obj, gt[r.im_id]) == pytest.approx(L / 1000, abs=1e-12)
            expected = perturb_pose(gt[r.im_id], L, L / 1000, np.random.default_rng([0, L, r.im_id]))
            np.testing.assert_array_equal(r.T_cam_obj, expected)  # CSV round trip is exact
        # every method started from these poses: the identity method returns them unchanged
        copied = read_results_csv(out / "estimates" / f"copy_L{L:02d}.csv")
        for a, b in zip(rows, copied):
            np.testing.assert_array_equal(a.T_cam_obj, b.T_cam_obj)


def test_pluggable_identity_method_matches_the_initial_row(quick_run):
    _, res = quick_run
    for L in bn.QUICK_LEVELS:
        a0, a1 = res["aggregates"]["initial"][str(L)], res["aggregates"]["copy"][str(L)]
        for k in ("ar", "ar_vsd", "ar_mssd", "ar_mspd", "add_recall", "median_rot_err_deg"):
            assert a1[k] == pytest.approx(a0[k], abs=1e-12), k
        assert a1["improved"] == 0.0 and a1["degraded"] == 0.0
        assert a0["median_rot_err_deg"] == pytest.approx(L) and a0["median_trans_err_mm"] == pytest.approx(L)


def test_gt_pose_scores_perfectly_and_perturbed_pose_does_not(bumpy_source):
    frame = bn.make_frame(np.random.default_rng(7), [bumpy_source], 0)
    assert frame.rgb.shape == (480, 640, 3) and frame.depth.shape == (480, 640) and frame.visib_fract >= 0.1
    rec = {**bn.evaluate_pose(frame, frame.T_gt), "diameter": frame.diameter, "time_s": 0.0}
    assert rec["mssd_m"] == 0.0 and rec["mspd_px"] == 0.0 and rec["add_m"] == 0.0
    assert max(rec["vsd"]) == 0.0
    agg = bn.aggregate([rec], [rec])
    assert agg["ar"] == 1.0 and agg["ar_vsd"] == 1.0 and agg["add_recall"] == 1.0
    assert bn.instance_ar(rec, frame.diameter) == 1.0
    (T20,) = bn.initial_poses([frame], 20, seed=0)
    r20 = {**bn.evaluate_pose(frame, T20), "diameter": frame.diameter, "time_s": 0.0}
    a20 = bn.aggregate([r20], [rec])
    assert a20["ar"] < 1.0 and a20["degraded"] == 1.0 and a20["improved"] == 0.0
    assert bn.instance_ar(r20, frame.diameter) == pytest.approx(a20["ar"], abs=1e-12)


def test_paper_jitter_mode(tmp_path):
    """--paper-jitter: initial poses drawn like the training jitter (seeded), identity method
    equal to the initial row, the report written."""
    res = bn.main(["--paper-jitter", "--n", "3", "--methods", "initial", "--out", str(tmp_path), "--no-progress"],
                  extra_methods={"copy": _copy_method})
    a0, a1 = res["aggregates"]["initial"], res["aggregates"]["copy"]
    assert a0["median_add_ratio"] == 1.0 and a1["median_add_mm"] == pytest.approx(a0["median_add_mm"], abs=1e-9)
    assert 5.0 < a0["median_add_mm"] < 200.0 and a1["degraded"] == 0.0
    md = (tmp_path / "paper_jitter.md").read_text()
    assert "| initial |" in md and "| copy |" in md and "N(0, 15 deg)" in md
    # the size table: one row per diameter bin plus "all", whose n is every instance
    size_rows = [ln for ln in md.splitlines() if ln.startswith("| all |")
                 or (ln.startswith("| ") and ln.split("|")[1].strip().endswith(" mm"))]
    assert len(size_rows) == 5 and size_rows[-1].startswith("| all | 3 |")
    again = bn.main(["--paper-jitter", "--n", "3", "--methods", "initial", "--out", str(tmp_path), "--no-progress"])
    assert again["aggregates"]["initial"]["median_add_mm"] == a0["median_add_mm"]


def test_icp_rows_skipped_with_a_warning_without_open3d(monkeypatch):
    monkeypatch.setitem(sys.modules, "open3d", None)  # import open3d -> ImportError
    with pytest.warns(UserWarning, match="open3d"):
        methods = bn.build_methods(["initial", "icp", "gicp"])
    assert list(methods) == ["initial"]


def test_icp_improves_a_small_error(bumpy_source):
    pytest.importorskip("open3d", exc_type=ImportError)  # a broken install (missing libusb) skips too
    # several frames: on a single cluttered frame point-to-plane ICP can end worse than it began
    frames = [bn.make_frame(np.random.default_rng(seed), [bumpy_source], seed) for seed in range(4)]
    T0s = bn.initial_poses(frames, 5, seed=1)
    e0 = np.array([bn.evaluate_pose(f, T0)["mssd_m"] for f, T0 in zip(frames, T0s)])
    for kind in ("point_to_plane", "gicp"):
        e = np.array([bn.evaluate_pose(f, bn.IcpMethod(kind)(f, T0))["mssd_m"] for f, T0 in zip(frames, T0s)])
        assert np.sum(e < e0) >= 3 and e.sum() < 0.75 * e0.sum(), (kind, e / e0)


@pytest.mark.skipif(not LMO_DIR.is_dir(), reason="shared LM-O frame not present")
def test_bop_evaluation_on_the_real_frame(tmp_path):
    csv = LMO_DIR / "inits" / "megapose_lmo_scene2_im3.csv"
    res = bn.bench_bop(LMO_DIR, csv, tmp_path, progress=False)
    for name in ("bop_eval.md", "bop_eval.json", "refined.csv"):
        assert (tmp_path / name).is_file()
    assert len(read_results_csv(tmp_path / "refined.csv")) == len(read_results_csv(csv))
    for k in ("before", "after"):
        assert res[k]["targets"] == 8 and 0.0 <= res[k]["ar"] <= 1.0
        assert set(res[k]["per_object"]) == {"1", "5", "6", "8", "9", "10", "11", "12"}
    assert res["before"]["per_object"]["11"]["estimates"] == 2  # two rows, one target: top score matched
    md = (tmp_path / "bop_eval.md").read_text()
    assert "| before |" in md and "| after |" in md and "eggbox" in md and "depth floor" in md
    # this frame's depth and GT disagree by a few mm: the depth floor is that, and the correctly
    # detected objects the refiner moved end within 2 mm of it
    for obj in ("5", "6", "8", "9", "12"):
        top = res["after"]["per_object"][obj]["top"][0]
        assert 1.0 < top["depth_floor_add_mm"] < 15.0
        assert top["add_mm"] < top["depth_floor_add_mm"] + 2.0, (obj, top)


@pytest.mark.skipif(not LMO_DIR.is_dir(), reason="shared LM-O frame not present")
def test_bop_evaluation_of_the_ground_truth_is_perfect():
    from scflow2.bop import BopEstimate

    ds = BopDataset(LMO_DIR)
    gt = [BopEstimate(2, 3, g.obj_id, 1.0, g.T_cam_obj) for g in ds.gt(2, 3)]
    wrong = BopEstimate(2, 3, 11, 0.5, gt[0].T_cam_obj)  # a lower-scored extra estimate is ignored
    res = bn.evaluate_bop(ds, gt + [wrong])
    assert res["targets"] == 8
    assert res["ar"] == pytest.approx(1.0) and res["add_recall"] == pytest.approx(1.0)


def test_mask_row_passes_the_frames_visible_mask(bumpy_source, monkeypatch):
    """Frames keep the object's visible mask ((H, W) bool, as many pixels as visib_fract implies
    it is not empty); 'scflow2+mask' (not a default row) hands it to refine(mask=)."""
    frame = bn.make_frame(np.random.default_rng(3), [bumpy_source], 0)
    assert frame.mask.shape == frame.depth.shape and frame.mask.dtype == bool and frame.mask.sum() >= 100
    assert "scflow2+mask" not in bn.DEFAULT_METHODS
    method = bn.build_methods(["scflow2+mask"])["scflow2+mask"]
    seen = []
    real = method.refiner.refine
    monkeypatch.setattr(method.refiner, "refine", lambda *a, **kw: seen.append(kw["mask"]) or real(*a, **kw))
    P, _ = method(frame, frame.T_gt)
    assert np.isfinite(P).all() and seen[0] is frame.mask
