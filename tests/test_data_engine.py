"""Synthetic data engine: SyntheticPoseDataset / make_sample against the runtime's conventions.

Hermetic and fast: procedural meshes only, nothing downloaded, ~50 samples in all.
The split by mesh and the exclusion patterns themselves are tested in tests/test_meshes.py;
here only their use on the dataset construction path.
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from scflow2.geometry.camera import project, scale_intrinsics
from scflow2.geometry.se3 import (
    apply_pose_update, make_pose, pose_update_target, random_rotation, rotation_angle_deg, se3_act,
)
from scflow2.refine.crop import dilate_mask
from scflow2.refine.induced_flow import pose_induced_flow
from scflow2.refine.inputs import DILATE_FRAC
from scflow2.render import render

try:
    from scflow2_training.data import dataset as D, meshes, sample as SM
    from scflow2_training.loop import preview
except ImportError:  # not installed: import the source folder
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from training.data import dataset as D, meshes, sample as SM
    from training.loop import preview

S, STRIDE = 128, 8
G = S // STRIDE
N_POINTS = SM.SampleConfig().n_model_points
N_SAMPLES = 40

# every key of make_sample: (shape, dtype)
EXPECTED = {
    "real_rgb": ((3, S, S), torch.float32),
    "real_xyz": ((4, S, S), torch.float32),
    "ren_rgb": ((3, S, S), torch.float32),
    "ren_xyz": ((4, S, S), torch.float32),
    "ren_mask": ((1, S, S), torch.float32),
    "grid_xyz_obj": ((G, G, 3), torch.float32),
    "grid_mask": ((G, G), torch.float32),
    "grid_ren_depth": ((G, G), torch.float32),
    "grid_real_depth": ((G, G), torch.float32),
    "K_grid": ((3, 3), torch.float32),
    "T0": ((4, 4), torch.float32),
    "T_gt": ((4, 4), torch.float32),
    "gt_flow": ((2, G, G), torch.float32),
    "gt_flow_valid": ((G, G), torch.float32),
    "model_points": ((N_POINTS, 3), torch.float32),
    "diameter": ((), torch.float32),
    "occlusion": ((), torch.float32),
}


@pytest.fixture(scope="module")
def zoo() -> list[meshes.ZooEntry]:
    return meshes.procedural_zoo(8, seed=0)


@pytest.fixture(scope="module")
def ds(zoo) -> D.SyntheticPoseDataset:
    """Full initial-pose noise (no curriculum), so the checks see the hard cases."""
    return D.SyntheticPoseDataset(zoo, seed=0, curriculum=None)


@pytest.fixture(scope="module")
def samples(ds) -> list[dict[str, np.ndarray]]:
    return [{k: v.numpy() for k, v in ds[i].items()} for i in range(N_SAMPLES)]


def _f64(*arrays):
    return [np.asarray(a, np.float64) for a in arrays]


def _K_crop(s: dict) -> np.ndarray:
    """Invert K_grid = scale_intrinsics(K_crop, 8)."""
    A = scale_intrinsics(np.eye(3), STRIDE)
    return np.linalg.solve(A, np.asarray(s["K_grid"], np.float64))


def _mesh_of(ds: D.SyntheticPoseDataset, s: dict):
    """The sample's mesh, found by its diameter (the sample carries no name)."""
    k = int(np.argmin([abs(e.diameter_m - float(s["diameter"])) for e in ds.entries]))
    assert abs(ds.entries[k].diameter_m - float(s["diameter"])) < 1e-5
    return ds._mesh(k)[0]


# ---------------------------------------------------------------- determinism, keys


def test_deterministic_by_seed_and_index(zoo, ds) -> None:
    again = D.SyntheticPoseDataset(zoo, seed=0, curriculum=None)
    other = D.SyntheticPoseDataset(zoo, seed=1, curriculum=None)
    for i in (0, 7):
        a, b, c = ds[i], again[i], other[i]
        for k in EXPECTED:
            assert torch.equal(a[k], b[k]), (i, k)
        assert not torch.equal(a["T_gt"], c["T_gt"]) and not torch.equal(a["real_rgb"], c["real_rgb"])
    assert not torch.equal(ds[0]["T_gt"], ds[1]["T_gt"])


def test_size_bias_draws_small_objects_more_often(zoo, ds) -> None:
    assert ds.object_index(np.random.default_rng(5)) == np.random.default_rng(5).integers(len(zoo))  # bias 0: the old stream
    biased = D.SyntheticPoseDataset(zoo, seed=0, curriculum=None, size_bias=2.0)
    d = np.array([e.diameter_m for e in zoo])
    rng = np.random.default_rng(0)
    counts = np.bincount([biased.object_index(rng) for _ in range(20_000)], minlength=len(zoo)) / 20_000
    expected = d ** -2 / np.sum(d ** -2)
    assert np.allclose(counts, expected, atol=0.015), (counts, expected)
    assert counts[np.argmin(d)] > 1.5 / len(zoo) > counts[np.argmax(d)]  # the smallest drawn far more than uniformly
    with pytest.raises(ValueError, match="size_bias"):
        D.SyntheticPoseDataset(zoo, size_bias=-1)


def test_keys_shapes_dtypes_and_ranges(samples) -> None:
    for s in samples:
        assert set(s) == set(EXPECTED)
        for k, (shape, dtype) in EXPECTED.items():
            t = torch.from_numpy(np.asarray(s[k]))
            assert tuple(t.shape) == shape and t.dtype == dtype, (k, t.shape, t.dtype)
            assert np.isfinite(s[k]).all(), k
        for k in ("real_rgb", "ren_rgb"):
            assert s[k].min() >= 0 and s[k].max() <= 1, k
        for k in ("ren_mask", "grid_mask", "gt_flow_valid"):
            assert set(np.unique(s[k])) <= {0.0, 1.0}, k
        assert (s["gt_flow_valid"] <= s["grid_mask"]).all()
        np.testing.assert_array_equal(s["ren_xyz"][3], s["ren_mask"][0])  # rendered depth valid on the mask
        assert set(np.unique(s["real_xyz"][3])) <= {0.0, 1.0}
        assert ((s["grid_ren_depth"] > 0) == (s["grid_mask"] > 0)).all()
        assert meshes.MIN_DIAMETER_M <= s["diameter"] <= meshes.MAX_DIAMETER_M
        np.testing.assert_allclose(s["T0"][3], [0, 0, 0, 1])
        assert s["T0"][2, 3] > 0.1 and s["T_gt"][2, 3] > 0.1


# ---------------------------------------------------------------- ground truth vs the runtime


def test_gt_flow_equals_runtime_pose_induced_flow(samples) -> None:
    for s in samples:
        xyz, K, T0, T = _f64(s["grid_xyz_obj"], s["K_grid"], s["T0"], s["T_gt"])
        ref = pose_induced_flow(xyz, s["grid_mask"] > 0, K, T0, T)
        np.testing.assert_allclose(s["gt_flow"].transpose(1, 2, 0), ref, atol=1e-4)
        assert (s["gt_flow"][:, s["grid_mask"] == 0] == 0).all()


def test_gt_flow_moves_grid_points_onto_their_gt_projection(samples) -> None:
    """Grid cell (i, j) sees X_obj at T0 (its centre is grid coordinate (j, i)); cell + flow is
    where X_obj projects at T_gt."""
    jj, ii = np.meshgrid(np.arange(G), np.arange(G))
    for s in samples:
        m = s["grid_mask"] > 0
        xyz, K, T0, T = _f64(s["grid_xyz_obj"][m], s["K_grid"], s["T0"], s["T_gt"])
        cells = np.stack([jj[m], ii[m]], -1).astype(np.float64)
        np.testing.assert_allclose(project(K, se3_act(T0, xyz)), cells, atol=1e-3)
        np.testing.assert_allclose(cells + s["gt_flow"][:, m].T, project(K, se3_act(T, xyz)), atol=1e-3)
        # the grid render is the crop render sampled at the cell centres: depths agree
        np.testing.assert_allclose(s["grid_ren_depth"][m], se3_act(T0, xyz)[:, 2], rtol=1e-5)


def test_gt_pose_update_recovers_T_gt(samples) -> None:
    for s in samples:
        T0, T = _f64(s["T0"], s["T_gt"])
        dR, dt = pose_update_target(T0, T)
        assert np.isfinite(dt).all()
        # float32 poses are orthonormal to ~1e-7 only, so dR @ R0 = R R0^T R0 matches to that
        np.testing.assert_allclose(apply_pose_update(T0, dR, dt), T, atol=1e-6)


# ---------------------------------------------------------------- initial pose noise


def _jitter_errors(noise_scale: float, n: int = 300) -> tuple[np.ndarray, np.ndarray]:
    cfg = SM.SampleConfig(noise_scale=noise_scale)
    rng = np.random.default_rng(5)
    T_gt = make_pose(random_rotation(rng), [0.05, -0.03, 0.7])
    angles, shifts = [], []
    for _ in range(n):
        T0 = SM.jitter_pose(rng, T_gt, cfg)
        np.testing.assert_allclose(T0[:3, :3] @ T0[:3, :3].T, np.eye(3), atol=1e-9)
        angles.append(rotation_angle_deg(T0[:3, :3] @ T_gt[:3, :3].T))
        shifts.append(T0[:3, 3] - T_gt[:3, 3])
    return np.array(angles), np.array(shifts)


def test_jitter_statistics() -> None:
    angles, shifts = _jitter_errors(1.0)
    assert angles.max() <= 45.0 + 1e-6 and np.linalg.norm(shifts, axis=1).max() <= 0.2 + 1e-9
    assert (angles > 0).all()  # never the fallback T0 = T_gt
    assert 15 < np.median(angles) < 30  # three N(0, 15 deg) axis angles: median ~23 deg
    std_mm = shifts.std(0) * 1000
    assert 11 < std_mm[0] < 19 and 11 < std_mm[1] < 19 and 40 < std_mm[2] < 60, std_mm
    assert (np.abs(shifts.mean(0)) * 1000 < [4, 4, 12]).all()
    half_angles, half_shifts = _jitter_errors(0.5)
    assert 0.4 < np.median(half_angles) / np.median(angles) < 0.6
    np.testing.assert_allclose(half_shifts.std(0) / shifts.std(0), 0.5, rtol=0.2)


def test_curriculum_grows_noise_to_full(zoo) -> None:
    cur = D.Curriculum(start=0.35, ramp_samples=1000)
    scales = [cur.scale(i) for i in range(0, 3000, 50)]
    assert scales[0] == pytest.approx(0.35) and cur.scale(1000) == 1.0 and cur.scale(10**7) == 1.0
    assert all(b >= a for a, b in zip(scales, scales[1:]))
    assert cur.scale(500) == pytest.approx(0.675)
    assert D.Curriculum().scale(0) < 0.5 and D.Curriculum().scale(D.Curriculum().ramp_samples) == 1.0
    # through the dataset: same draws, the translation jitter scaled by the curriculum factor
    staged = D.SyntheticPoseDataset(zoo, seed=3, curriculum=cur)
    full = D.SyntheticPoseDataset(zoo, seed=3, curriculum=None)
    matched = 0
    for i in (0, 500, 2000):
        a, b = staged[i], full[i]
        assert torch.equal(a["T_gt"], b["T_gt"])  # drawn before the jitter
        da = (a["T0"][:3, 3] - a["T_gt"][:3, 3]).double().numpy()
        db = (b["T0"][:3, 3] - b["T_gt"][:3, 3]).double().numpy()
        matched += np.allclose(da, cur.scale(i) * db, atol=1e-6)  # unless a jitter draw was rejected
    assert matched >= 2
    # resuming at start = k reproduces the stream (sample index = start + i)
    resumed = D.SyntheticPoseDataset(zoo, seed=3, curriculum=cur, start=500)
    assert len(resumed) == len(staged) - 500
    for k, v in resumed[0].items():
        assert torch.equal(v, staged[500][k]), k


# ---------------------------------------------------------------- crop, occlusion, depth


def test_crop_is_made_from_the_initial_pose(samples) -> None:
    """The reference render at T0 fills the crop, centred (side = extent * rho, rho in [1, 1.25])."""
    rho_lo, rho_hi = SM.SampleConfig().rho_range
    for s in samples:
        ys, xs = np.nonzero(s["ren_mask"][0])
        centre = np.array([xs.min() + xs.max(), ys.min() + ys.max()]) / 2
        np.testing.assert_allclose(centre, (S - 1) / 2, atol=2.0)
        extent = max(xs.max() - xs.min(), ys.max() - ys.min()) + 1
        assert S / rho_hi - 6 <= extent <= S / rho_lo + 1, extent


def test_occlusion_mostly_within_range(samples) -> None:
    occ = np.array([float(s["occlusion"]) for s in samples])
    assert (occ >= -0.05).all() and (occ <= 1.0).all()  # a 1/4-resolution estimate: a bit below 0
    assert np.mean((occ >= -0.05) & (occ <= 0.6)) >= 0.85, np.round(occ, 2)
    assert (occ > 0.05).sum() >= 3  # occluders do hide parts of the object


def test_no_sample_hides_the_object_entirely(samples) -> None:
    empty = [i for i, s in enumerate(samples) if s["gt_flow_valid"].sum() == 0]
    assert not empty, f"samples with the object fully hidden (no valid flow): {empty}"


def test_real_depth_has_holes_and_background_and_aligns_with_gt(ds, samples) -> None:
    holes = background = 0
    for s in samples:
        mesh = _mesh_of(ds, s)
        alone = render(mesh, _K_crop(s), np.asarray(s["T_gt"], np.float64), (S, S))  # object only, at GT
        keep = dilate_mask(s["ren_mask"][0] > 0, int(round(DILATE_FRAC * S)))
        valid = s["real_xyz"][3] > 0
        assert not (valid & ~keep).any()  # the network sees depth only inside the dilated mask
        radius = float(s["diameter"]) / 2
        depth = s["real_xyz"][2] * radius + s["T0"][2, 3]  # undo the normalisation
        on_obj = valid & alone.mask & (np.abs(depth - alone.depth) < 0.01)
        holes += (keep & alone.mask & ~valid).any()  # dropout on the object (occluders have depth)
        background += (valid & ~on_obj).any()
        if on_obj.sum() > 50:  # sensor depth sits on the GT surface (noise <= 0.45 % + 1.5 mm, 1 mm steps)
            assert np.median(np.abs(depth - alone.depth)[on_obj]) < 0.006 * s["T_gt"][2, 3] + 0.002
    assert holes >= 0.5 * len(samples), holes
    assert background >= 0.6 * len(samples), background


# ---------------------------------------------------------------- split, exclusion, loader


def test_datasets_are_built_from_one_split() -> None:
    zoo = meshes.procedural_zoo(60, seed=2)
    train, val = meshes.split_zoo(zoo)
    assert val and not {e.name for e in train} & {e.name for e in val}
    ds_train, ds_val = D.SyntheticPoseDataset(train), D.SyntheticPoseDataset(val)
    assert {e.name for e in ds_train.entries} == {e.name for e in train}
    assert {e.name for e in ds_val.entries} == {e.name for e in val}
    with pytest.raises(ValueError, match="at least one mesh"):
        D.SyntheticPoseDataset([])


def test_dataset_refuses_excluded_mesh_names(zoo) -> None:
    ycb = replace(zoo[0], name="002_master_chef_can")
    with pytest.raises(ValueError, match="excluded from training"):
        D.SyntheticPoseDataset([ycb])


def test_dataloader_with_two_workers_matches_indexing(ds) -> None:
    idx = list(range(100, 108))
    loader = torch.utils.data.DataLoader(torch.utils.data.Subset(ds, idx), batch_size=4, num_workers=2)
    batches = list(loader)
    assert len(batches) == 2
    for b, chunk in zip(batches, (idx[:4], idx[4:])):
        ref = [ds[i] for i in chunk]
        for k, (shape, dtype) in EXPECTED.items():
            assert b[k].shape == (4, *shape) and b[k].dtype == dtype, k
            assert torch.equal(b[k], torch.stack([r[k] for r in ref])), k


# ---------------------------------------------------------------- preview command


def test_preview_replica_and_contact_sheet(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    preview.main(["--out", str(tmp_path), "--n", "2", "--zoo-size", "8", "--tile", "64",
                  "--throughput-samples", "0"])
    out = capsys.readouterr().out
    assert "staged replica equals the dataset: yes" in out
    import cv2

    img = cv2.imread(str(tmp_path / "contact_sheet.png"))
    assert img is not None and img.shape[0] > 2 * 64 and img.shape[1] > len(preview.COLUMNS) * 64
    assert preview.pose_errors(np.eye(4), make_pose(np.eye(3), [0, 0, 0.01]))[1] == pytest.approx(10.0)
