"""check_pose: near-rigid poses (files, float32, text precision) are projected onto SO(3); gross
non-rigidity, reflections, NaN / inf and wrong shapes are rejected with a message."""

from __future__ import annotations

import numpy as np
import pytest

from scflow2 import InputError
from scflow2.bop import read_results_csv
from scflow2.geometry.se3 import make_pose, random_rotation, so3_exp
from scflow2.validate import ROTATION_TOL, check_pose, rotation_deviation


def _poses(n: int = 16, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [make_pose(random_rotation(rng), rng.uniform([-0.2, -0.2, 0.3], [0.2, 0.2, 1.5])) for _ in range(n)]


def _stretched(T: np.ndarray, dev: float, rng: np.random.Generator) -> np.ndarray:
    """T with R -> R (I + S), S symmetric with max |S| = dev / 2: R^T R - I = 2 S + S^2 (about dev),
    and the nearest rotation of R (I + S) is R itself (polar decomposition)."""
    A = rng.normal(size=(3, 3))
    S = (A + A.T) / 2
    S *= dev / 2 / np.abs(S).max()
    out = T.copy()
    out[:3, :3] = T[:3, :3] @ (np.eye(3) + S)
    return out


def test_rotation_deviation_by_hand():
    assert rotation_deviation(np.eye(4)) == 0.0
    e = 1e-4
    assert rotation_deviation(np.diag([1.0, 1.0, 1.0 + e])) == pytest.approx(2 * e + e * e, rel=1e-9)
    assert rotation_deviation(make_pose(so3_exp([0.1, -0.4, 2.0]), [0, 0, 1])) < 1e-15
    with pytest.raises(InputError, match=r"\(4, 4\) pose or a \(3, 3\) rotation"):
        rotation_deviation(np.eye(2))


def test_rigid_pose_is_returned_unchanged_as_a_float64_copy():
    T = _poses(1)[0]
    out = check_pose(T)
    assert out.dtype == np.float64 and out is not T
    np.testing.assert_array_equal(out, T)


@pytest.mark.parametrize("dev", [1e-7, 1e-6, 1e-5, 1e-4, 9.9e-4])
def test_near_rigid_rotation_is_projected_onto_so3(dev):
    rng = np.random.default_rng(1)
    for T in _poses():
        noisy = _stretched(T, dev, rng)
        before = noisy.copy()
        assert 0.9 * dev < rotation_deviation(noisy) <= ROTATION_TOL
        out = check_pose(noisy)
        np.testing.assert_array_equal(noisy, before)  # the caller's array is not changed
        assert rotation_deviation(out) < 1e-14 and np.linalg.det(out[:3, :3]) == pytest.approx(1.0, abs=1e-14)
        np.testing.assert_allclose(out[:3, :3], T[:3, :3], atol=1e-13)  # the polar factor: R itself
        np.testing.assert_array_equal(out[:3, 3], T[:3, 3])
        np.testing.assert_array_equal(out[3], [0, 0, 0, 1])


def test_float32_rounded_poses_are_accepted():
    for T in _poses():
        T32 = T.astype(np.float32)
        assert rotation_deviation(T32) > 0
        out = check_pose(T32)
        assert out.dtype == np.float64 and rotation_deviation(out) < 1e-14
        np.testing.assert_allclose(out, T, atol=1e-6)


@pytest.mark.parametrize("digits, atol", [(5, 1e-4), (6, 1e-5)])
def test_bop_csv_rows_with_few_significant_digits_are_accepted(tmp_path, digits, atol):
    """A BOP results CSV written with `%.5g` / `%.6g` (a common writer default): every row passes
    check_pose, projected to within the text's precision of the pose written."""
    poses = _poses(64, seed=2)
    lines = ["scene_id,im_id,obj_id,score,R,t,time"]
    for k, T in enumerate(poses):
        R = " ".join(f"{v:.{digits}g}" for v in T[:3, :3].ravel())
        t = " ".join(f"{v:.{digits}g}" for v in T[:3, 3] * 1000)
        lines.append(f"1,{k},1,0.5,{R},{t},-1")
    path = tmp_path / f"digits{digits}.csv"
    path.write_text("\n".join(lines) + "\n")
    rows = read_results_csv(path)
    devs = [rotation_deviation(r.T_cam_obj) for r in rows]
    assert max(devs) > 1e-7  # the text precision really made them non-rigid
    for T, row in zip(poses, rows):
        out = check_pose(row.T_cam_obj)
        assert rotation_deviation(out) < 1e-14
        np.testing.assert_allclose(out[:3, :3], T[:3, :3], atol=atol)


@pytest.mark.parametrize("bad, match", [
    (np.diag([1.0, 1.0, -1.0, 1.0]), r"reflection \(det\(R\) = -1.0000\)"),
    (np.diag([1.0, 1.0, 1.01, 1.0]), r"not rigid: R\^T R deviates from I by 2.01e-02"),
    (np.diag([2.0, 2.0, 2.0, 1.0]), "not a scaled or sheared one"),
    (np.full((4, 4), np.nan), "NaN or inf"),
    (np.where(np.eye(4) > 0, np.inf, 0.0), "NaN or inf"),
    (np.eye(4)[:3], r"got shape \(3, 4\) \(a 3x4 \[R \| t\]\? append the row \[0, 0, 0, 1\]\)"),
    (np.eye(3), r"must be a \(4, 4\) matrix T_cam_obj, got shape \(3, 3\)"),
    (np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]], dtype=float), "last row"),
    (np.array([["a"] * 4] * 4), "numeric"),
])
def test_gross_non_rigidity_reflections_and_nan_are_rejected(bad, match):
    with pytest.raises(InputError, match=match):
        check_pose(bad, "pose")


def test_just_above_the_tolerance_is_rejected():
    T = _stretched(_poses(1)[0], 1.5 * ROTATION_TOL, np.random.default_rng(3))
    with pytest.raises(InputError, match="accepted up to 0.001"):
        check_pose(T)
