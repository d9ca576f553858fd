"""Symmetries found by aligning a mesh with itself (training/bench/symmetry.py)."""

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from scflow2.geometry.se3 import make_pose, random_rotation, rotation_angle_deg, so3_exp
from scflow2.metrics import mssd, sample_model_points, symmetry_transforms
from scflow2_training.bench.symmetry import find_symmetries


def _diameter(m: trimesh.Trimesh) -> float:
    return float(np.linalg.norm(m.bounds[1] - m.bounds[0]))


def _cross() -> trimesh.Trimesh:
    return trimesh.util.concatenate([trimesh.creation.box((0.06, 0.02, 0.01)), trimesh.creation.box((0.02, 0.06, 0.01))])


def _l_shape() -> trimesh.Trimesh:
    return trimesh.util.concatenate([trimesh.creation.box((0.09, 0.03, 0.015)).apply_translation([0.045, 0.015, 0]),
                                     trimesh.creation.box((0.03, 0.03, 0.015)).apply_translation([0.015, 0.045, 0])])


@pytest.mark.parametrize("name, mesh, n_discrete, angles, n_continuous", [
    ("box", trimesh.creation.box((0.1, 0.06, 0.03)), 3, [180] * 3, 0),
    ("cube", trimesh.creation.box((0.05, 0.05, 0.05)), 23, [90] * 6 + [120] * 8 + [180] * 9, 0),
    ("cross", _cross(), 7, [90, 90] + [180] * 5, 0),
    ("cylinder", trimesh.creation.cylinder(0.03, 0.1, sections=64), 1, [180], 1),
    ("cone", trimesh.creation.cone(0.03, 0.08, sections=64), 0, [], 1),
    ("L-shape", _l_shape(), 0, [], 0),
])
def test_found_symmetry_groups(name, mesh, n_discrete, angles, n_continuous):
    """The rotation groups of simple shapes: a box's three flips, the cube's 23 turns (6 x 90,
    8 x 120, 9 x 180 deg), the cross's D4, a cylinder's axis (+ one flip standing for all), a
    cone's axis, and nothing for an L-shape; each discrete symmetry maps the surface onto itself."""
    # turned and moved off the origin, so that nothing rests on the mesh's own frame
    T = make_pose(random_rotation(np.random.default_rng(3)), [0.2, -0.1, 0.05])
    mesh = mesh.copy().apply_transform(T)
    discrete, continuous = find_symmetries(mesh, _diameter(mesh))
    assert len(discrete) == n_discrete and len(continuous) == n_continuous
    assert sorted(round(rotation_angle_deg(S[:3, :3]) / 10) * 10 for S in discrete) == sorted(angles)
    surface = cKDTree(sample_model_points(mesh, 40000, seed=1))  # (another sample than the search's)
    pts = sample_model_points(mesh, 1000, seed=2)
    for S in discrete:
        assert surface.query(pts @ S[:3, :3].T + S[:3, 3])[0].max() < 0.025 * _diameter(mesh)
    if continuous:  # the axis of the shape, through its centre
        axis = T[:3, :3] @ [0, 0, 1.0]
        assert abs(abs(float(np.dot(continuous[0].axis, axis))) - 1) < 1e-3
        assert np.linalg.norm(np.cross(np.asarray(continuous[0].offset_m) - T[:3, 3], axis)) < 2e-3


def test_symmetric_pose_scores_as_correct_under_mssd():
    """A cylinder turned 40 deg about its axis, a cross turned 90 deg: MSSD ~ 0 with the found set,
    large with the identity alone."""
    for mesh, turn in ((trimesh.creation.cylinder(0.03, 0.1, sections=64), 40.0), (_cross(), 90.0)):
        discrete, continuous = find_symmetries(mesh, _diameter(mesh))
        syms = symmetry_transforms(discrete, continuous)
        pts = sample_model_points(mesh, 2000, seed=0)
        T_gt = make_pose(np.eye(3), [0, 0, 0.6])
        T_est = T_gt @ make_pose(so3_exp([0, 0, np.radians(turn)]), [0, 0, 0])
        assert mssd(pts, T_est, T_gt, syms) < 0.02 * _diameter(mesh)
        assert mssd(pts, T_est, T_gt, np.eye(4)[None]) > 0.1 * _diameter(mesh)


def test_benchmark_frames_carry_their_mesh_symmetries():
    """make_frame gives a frame its mesh's found symmetry set (identity first), or the identity
    alone with symmetries=False; MeshSource finds them once."""
    from scflow2.render import PreparedMesh
    from scflow2_training.bench.frames import MeshSource, make_frame

    calls = []

    def build():
        calls.append(1)
        return PreparedMesh(trimesh.creation.box((0.1, 0.06, 0.03)), name="box")

    src = MeshSource("box", 1, build)
    f = make_frame(np.random.default_rng(0), [src], 0)
    assert f.symmetries.shape == (4, 4, 4) and np.allclose(f.symmetries[0], np.eye(4))
    assert src.symmetries is src.symmetries and len(calls) == 1
    g = make_frame(np.random.default_rng(0), [src], 0, symmetries=False)
    assert g.symmetries.shape == (1, 4, 4)
    np.testing.assert_array_equal(f.T_gt, g.T_gt)


def test_symmetries_are_cached_by_mesh_content(tmp_path):
    from scflow2_training.bench.symmetry import mesh_symmetries

    cache = tmp_path / "symmetries"
    m = trimesh.creation.box((0.1, 0.06, 0.03))
    d1, c1 = mesh_symmetries(m, _diameter(m), cache)
    assert len(list(cache.glob("*.npz"))) == 1
    d2, c2 = mesh_symmetries(m, _diameter(m), cache)
    np.testing.assert_array_equal(np.stack(d1), np.stack(d2))
    assert c1 == c2 == []
    other = trimesh.creation.box((0.1, 0.06, 0.031))
    mesh_symmetries(other, _diameter(other), cache)
    assert len(list(cache.glob("*.npz"))) == 2
    assert mesh_symmetries(m, _diameter(m), tmp_path / "absent" / "symmetries")[0]  # no cache: computed
