"""Re-locating a lost pose on the depth edges (refine/relocate.py, the relocate stage)."""

from __future__ import annotations

import numpy as np
import pytest

from scflow2 import InputError, PoseRefiner, RefinerConfig, Source, Status
from scflow2.refine.relocate import depth_edges, relocation_masks
from scflow2.render import render

from conftest import far_pose



def test_depth_edges_lie_on_depth_steps_and_hole_borders():
    """A plane at 1 m with a 40 x 40 px square 50 mm nearer and a 10 x 10 px hole: edges on the
    square's outline (within 2 px) and around the hole, none on the flat plane or inside the square."""
    d = np.full((120, 160), 1.0, np.float32)
    d[40:80, 40:80] = 0.95
    d[20:30, 120:130] = 0.0
    e = depth_edges(d)
    ring = np.zeros_like(e)
    ring[38:82, 38:82] = True
    ring[42:78, 42:78] = False
    assert e[ring].mean() > 0.3 and not e[45:75, 45:75].any()
    assert e[18:32, 118:132].any() and not e[20:30, 120:130].any()  # only valid pixels next to the hole
    far = np.ones_like(e)
    far[30:90, 30:90] = False
    far[15:35, 115:135] = False
    assert not e[far].any()


def test_the_best_placement_lies_on_the_object(frame):
    """From a pose 0.25 m across and 0.2 m along z off (the object's silhouette there overlaps
    the truth's by < 5 %), one of the two best placements overlaps the truth's silhouette."""
    gt = render(frame.mesh, frame.K, frame.T_gt, frame.depth.shape).mask
    T = far_pose(frame)
    r0 = render(frame.mesh, frame.K, T, frame.depth.shape).mask
    assert (r0 & gt).sum() / (r0 | gt).sum() < 0.05
    found = relocation_masks(frame.mesh, frame.K, T, frame.depth, n=2)
    assert len(found) == 2 and found[0][0] <= found[1][0]
    assert all(M.shape == gt.shape and M.dtype == bool and M.any() for _, M in found)
    assert max((M & gt).sum() / (M | gt).sum() for _, M in found) > 0.5
    assert relocation_masks(frame.mesh, frame.K, far_pose(frame, dx=5.0, dz=0.0), frame.depth) == []  # off-image


def test_refine_relocates_a_lost_pose_and_leaves_a_good_one_alone(refiner, frame):
    """The far pose: without the re-location the refiner returns a pose > 0.2 m off; with it
    (the default) chosen is "relocated", status OK, within 2 mm, and its poses start at the
    re-located start. A pose the pipeline solves is not re-located (no relocate timing)."""
    T = far_pose(frame)
    off = PoseRefiner(refiner.folder, refiner.graphs, refiner.manifest, RefinerConfig(relocate_below=0.0))
    err = lambda r: np.linalg.norm(r.pose[:3, 3] - frame.T_gt[:3, 3])  # noqa: E731
    plain, res = off.refine(frame.rgb, frame.depth, frame.K, frame.mesh, T), refiner.refine(frame.rgb, frame.depth, frame.K, frame.mesh, T)
    assert err(plain) > 0.2 and plain.score < refiner.config.relocate_below
    assert res.chosen is Source.RELOCATED and res.status is Status.OK and not res.message and err(res) < 0.002
    assert res.score >= refiner.config.selection.risky_floor and res.timings_ms["relocate"] > 0
    np.testing.assert_array_equal(res.initial_pose, T)
    assert np.linalg.norm(res.poses[0][:3, 3] - T[:3, 3]) > 0.1  # the trajectory from the re-located start
    good = refiner.refine(frame.rgb, frame.depth, frame.K, frame.mesh, frame.T_init)
    assert good.chosen is not Source.RELOCATED and "relocate" not in good.timings_ms


def test_a_relocation_that_finds_nothing_better_keeps_the_pose(frame):
    """Made to run on a pose the stages before it solve (relocate_below 1): the re-location runs
    (its time reported), finds the object where it already is, nothing clearly better, and the pose
    stands as the stages before it returned it."""
    from scflow2 import default_model_dir

    on = PoseRefiner.from_onnx(default_model_dir(), config=RefinerConfig(relocate_below=1.0))
    off = PoseRefiner(on.folder, on.graphs, on.manifest, RefinerConfig(relocate_below=0.0))
    plain, res = (r.refine(frame.rgb, frame.depth, frame.K, frame.mesh, frame.T_init) for r in (off, on))
    assert res.timings_ms["relocate"] > 0 and res.chosen is plain.chosen is not Source.RELOCATED
    np.testing.assert_allclose(res.pose, plain.pose, atol=1e-9)


def test_a_mask_takes_precedence_over_the_relocation(refiner, frame):
    gt = render(frame.mesh, frame.K, frame.T_gt, frame.depth.shape).mask
    res = refiner.refine(frame.rgb, frame.depth, frame.K, frame.mesh, far_pose(frame), mask=gt)
    assert res.recentred and res.chosen is not Source.RELOCATED and "relocate" not in res.timings_ms


def test_relocate_settings_are_validated():
    with pytest.raises(InputError, match="relocate_below"):
        RefinerConfig(relocate_below=1.5)
