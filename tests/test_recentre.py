"""Re-centring the initial pose on a detector's mask (refine/recentre.py, refine(..., mask=))."""

from __future__ import annotations

import numpy as np
import pytest

from scflow2 import InputError, PoseRefiner, RefinerConfig, Status
from scflow2.refine.recentre import mask_coverage, recentre_on_mask
from scflow2.render import render

from conftest import far_pose


@pytest.fixture(scope="module")
def gt_mask(frame):
    return render(frame.mesh, frame.K, frame.T_gt, frame.depth.shape).mask



def test_mask_coverage_is_one_at_the_mask_pose_even_when_occluded_and_zero_far_from_it(frame, gt_mask):
    """The silhouette at the truth covers the whole mask, also when the mask is only the part of
    it left visible by an occluder (the left half cut away); far off it covers none."""
    assert mask_coverage(frame.mesh, frame.K, frame.T_gt, gt_mask) > 0.97  # stride-4 sampling of the same silhouette
    half = gt_mask.copy()
    cols = np.nonzero(gt_mask.any(axis=0))[0]
    half[:, : (cols[0] + cols[-1]) // 2] = False
    assert mask_coverage(frame.mesh, frame.K, frame.T_gt, half) > 0.97
    assert mask_coverage(frame.mesh, frame.K, far_pose(frame, dx=0.6, dz=0.0), gt_mask) == 0.0


def test_recentring_puts_the_silhouette_on_the_mask_and_its_depth_on_the_observed_one(frame, gt_mask):
    """From a pose ~1 diameter off, the re-centred pose is within 5 % of the diameter of the truth
    (same rotation), its silhouette overlaps the mask, and a pose off-image (no silhouette) is
    moved by its centre's projection onto the mask's centroid."""
    T = far_pose(frame)
    Q = recentre_on_mask(frame.mesh, frame.K, T, frame.depth, gt_mask)
    np.testing.assert_array_equal(Q[:3, :3], T[:3, :3])
    assert np.linalg.norm(Q[:3, 3] - frame.T_gt[:3, 3]) < 0.05 * frame.mesh.diameter  # from 1.1 diameters off
    assert mask_coverage(frame.mesh, frame.K, Q, gt_mask) > 0.8
    off = far_pose(frame, dx=2.0, dz=0.0)  # projects outside the image
    Q = recentre_on_mask(frame.mesh, frame.K, off, frame.depth, gt_mask)
    c = frame.K @ Q[:3, 3]
    vm, um = np.nonzero(gt_mask)
    np.testing.assert_allclose(c[:2] / c[2], [um.mean(), vm.mean()], atol=1e-6)


def test_refine_with_a_mask_recovers_a_pose_a_diameter_off(refiner, frame, gt_mask):
    """Without the mask the pose a diameter off is not recovered (or only partly); with it the
    refiner starts from the re-centred pose (recentred True, poses[0] the re-centred pose,
    initial_pose the input) and ends within 2 mm; a mask the initial pose already overlaps
    changes nothing."""
    T = far_pose(frame)
    plain = refiner.refine(frame.rgb, frame.depth, frame.K, frame.mesh, T)
    res = refiner.refine(frame.rgb, frame.depth, frame.K, frame.mesh, T, mask=gt_mask)
    err = lambda r: np.linalg.norm(r.pose[:3, 3] - frame.T_gt[:3, 3])  # noqa: E731
    assert res.recentred and not plain.recentred and res.status is Status.OK
    np.testing.assert_array_equal(res.initial_pose, T)
    assert not np.allclose(res.poses[0], T) and "mask_recentre" in res.timings_ms
    assert err(res) < 0.002 and err(res) < err(plain)
    near = refiner.refine(frame.rgb, frame.depth, frame.K, frame.mesh, frame.T_init, mask=gt_mask.astype(np.uint8) * 255)
    base = refiner.refine(frame.rgb, frame.depth, frame.K, frame.mesh, frame.T_init)
    assert not near.recentred
    np.testing.assert_array_equal(near.pose, base.pose)
    never = PoseRefiner(refiner.folder, refiner.graphs, refiner.manifest, RefinerConfig(mask_recentre_below=0.0))
    assert not never.refine(frame.rgb, frame.depth, frame.K, frame.mesh, T, mask=gt_mask).recentred


@pytest.mark.parametrize("make, match", [
    (lambda m: m[:, :-1], "shape"), (lambda m: np.zeros_like(m), "no object pixels"),
    (lambda m: np.where(m, np.nan, 0.0), "NaN"), (lambda m: m.astype(str), "dtype"), (lambda m: m[..., None], "shape"),
])
def test_bad_masks_are_rejected_with_a_clear_message(refiner, frame, gt_mask, make, match):
    with pytest.raises(InputError, match=match):
        refiner.refine(frame.rgb, frame.depth, frame.K, frame.mesh, frame.T_init, mask=make(gt_mask))


def test_refine_many_takes_one_mask_or_none_per_object(refiner, frame, gt_mask):
    T = far_pose(frame)
    res = refiner.refine_many(frame.rgb, frame.depth, frame.K, [frame.mesh] * 2, [T, T], masks=[gt_mask, None])
    assert [r.recentred for r in res] == [True, False]
    with pytest.raises(InputError, match="one mask"):
        refiner.refine_many(frame.rgb, frame.depth, frame.K, [frame.mesh] * 2, [T, T], masks=[gt_mask])


def test_mask_recentre_settings_are_validated():
    with pytest.raises(InputError, match="mask_recentre_below"):
        RefinerConfig(mask_recentre_below=1.5)
