"""SE(3) group laws, 6D rotations, the pose update and camera maths (float64)."""

import numpy as np
import pytest

from scflow2.geometry import (
    apply_pose_update, backproject, depth_to_xyz, make_pose, matrix_to_rot6d, perturb_pose,
    pose_update_target, project, random_rotation, rot6d_to_matrix, rotation_angle_deg,
    scale_intrinsics, se3_act, se3_adjoint, se3_exp, se3_inverse, se3_log, so3_exp, so3_log,
)


def random_twists(rng, n, max_angle=np.pi - 1e-3):
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    ang = rng.uniform(0, max_angle, size=(n, 1))
    return np.concatenate([rng.normal(scale=0.3, size=(n, 3)), axis * ang], 1)


def test_exp_log_roundtrip_random_batch(rng):
    xi = random_twists(rng, 500)
    T = se3_exp(xi)
    np.testing.assert_allclose(se3_exp(se3_log(T)), T, atol=1e-10)
    np.testing.assert_allclose(se3_log(T), xi, atol=1e-8)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-8, 1e-5, 1e-3, np.pi - 1e-6, np.pi - 1e-4, np.pi])
def test_exp_log_small_and_near_pi(rng, angle):
    axis = rng.normal(size=(20, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    xi = np.concatenate([rng.normal(size=(20, 3)), axis * angle], 1)
    T = se3_exp(xi)
    R = T[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(se3_exp(se3_log(T)), T, atol=1e-8)
    np.testing.assert_allclose(np.linalg.norm(so3_log(R), axis=1), angle, atol=1e-8)


@pytest.mark.parametrize("scale", [0.0, 1e-9, 5e-5, 2e-4, 0.1, 1.0, 3.0])
def test_exp_of_one_twist_equals_the_batched_path(rng, scale):
    """se3_exp's scalar fast path for a (6,) twist (both Taylor branches) against the batch."""
    xi = random_twists(rng, 50) * scale
    one = np.stack([se3_exp(x) for x in xi])
    np.testing.assert_allclose(one, se3_exp(xi), rtol=0, atol=1e-14)
    assert se3_exp(list(xi[0])).shape == (4, 4)
    with np.errstate(invalid="ignore", over="ignore"):  # inf arithmetic warns on the way to NaN
        assert np.isnan(se3_exp(np.array([0, 0, 0, np.inf, 0, 0]))).any()  # non-finite in: NaN out, no raise


def test_inverse_and_compose(rng):
    T = se3_exp(random_twists(rng, 200))
    np.testing.assert_allclose(T @ se3_inverse(T), np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    np.testing.assert_allclose(se3_inverse(T), np.linalg.inv(T), atol=1e-12)


def test_adjoint_identity(rng):
    T = se3_exp(random_twists(rng, 100))
    xi = random_twists(rng, 100, max_angle=1.0)
    lhs = T @ se3_exp(xi) @ se3_inverse(T)
    rhs = se3_exp((se3_adjoint(T) @ xi[..., None])[..., 0])
    np.testing.assert_allclose(lhs, rhs, atol=1e-10)


def test_act_equals_matrix_product(rng):
    T = se3_exp(random_twists(rng, 10))
    pts = rng.normal(size=(10, 50, 3))
    homo = np.concatenate([pts, np.ones((10, 50, 1))], -1)
    np.testing.assert_allclose(se3_act(T, pts), (homo @ np.swapaxes(T, 1, 2))[..., :3], atol=1e-12)


def test_so3_exp_matches_rodrigues_known_case():
    R = so3_exp(np.array([0, 0, np.pi / 2]))
    np.testing.assert_allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)


def test_rot6d_roundtrip_and_gram_schmidt(rng):
    R = random_rotation(rng, 100)
    np.testing.assert_allclose(rot6d_to_matrix(matrix_to_rot6d(R)), R, atol=1e-12)
    noisy = rot6d_to_matrix(matrix_to_rot6d(R) + rng.normal(scale=0.1, size=(100, 6)))
    np.testing.assert_allclose(noisy @ np.swapaxes(noisy, 1, 2), np.broadcast_to(np.eye(3), noisy.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(noisy), 1.0, atol=1e-12)


def test_rot6d_identity():
    np.testing.assert_allclose(rot6d_to_matrix(np.array([1.0, 0, 0, 0, 1, 0])), np.eye(3))


def test_pose_update_and_its_inverse_roundtrip(rng):
    P = make_pose(random_rotation(rng, 50), np.c_[rng.uniform(-0.2, 0.2, (50, 2)), rng.uniform(0.3, 1.5, 50)])
    Q = make_pose(random_rotation(rng, 50), np.c_[rng.uniform(-0.2, 0.2, (50, 2)), rng.uniform(0.3, 1.5, 50)])
    dR, dt = pose_update_target(P, Q)
    np.testing.assert_allclose(apply_pose_update(P, dR, dt), Q, atol=1e-12)


def test_pose_update_identity_and_known_values():
    P = make_pose(np.eye(3), [0.1, -0.05, 0.8])
    np.testing.assert_allclose(apply_pose_update(P, np.eye(3), np.zeros(3)), P)
    # dz = log 2 halves the depth and keeps the projection of the origin.
    Q = apply_pose_update(P, np.eye(3), np.array([0.0, 0.0, np.log(2.0)]))
    np.testing.assert_allclose(Q[:3, 3], [0.05, -0.025, 0.4])
    # dx = f * 0.1 moves x / z by 0.1 at constant depth.
    Q = apply_pose_update(P, np.eye(3), np.array([1.0, 0.0, 0.0]))
    np.testing.assert_allclose(Q[:3, 3], [0.1 + 0.08, -0.05, 0.8])


def test_perturb_pose_exact_magnitudes(rng):
    P = make_pose(random_rotation(rng), [0.0, 0.0, 0.7])
    for level in (3, 10, 50):
        Q = perturb_pose(P, level, level / 1000, rng)
        assert rotation_angle_deg(Q[:3, :3] @ P[:3, :3].T) == pytest.approx(level, abs=1e-9)
        assert np.linalg.norm(Q[:3, 3] - P[:3, 3]) == pytest.approx(level / 1000, abs=1e-12)


def test_project_backproject_roundtrip(rng, K_vga):
    pts = np.c_[rng.uniform(-0.3, 0.3, (100, 2)), rng.uniform(0.3, 2.0, 100)]
    uv = project(K_vga, pts)
    np.testing.assert_allclose(backproject(K_vga, uv, pts[:, 2]), pts, atol=1e-12)


def test_depth_to_xyz_pixel_centres(K_vga):
    depth = np.zeros((480, 640), np.float32)
    depth[242, 325] = 1.0  # near the principal point
    depth[10, 20] = np.nan
    xyz = depth_to_xyz(depth, K_vga)
    np.testing.assert_allclose(xyz[242, 325], [(325 - 325.3) / 572.4, 0.0, 1.0], atol=1e-7)
    assert np.all(xyz[10, 20] == 0) and np.all(xyz[0, 0] == 0)
    # every pixel: the back-projection of (u, v) at its depth, also for a skewed K
    rng = np.random.default_rng(3)
    d = rng.uniform(0.3, 2.0, (30, 40))
    K = np.array([[500.0, 2.0, 19.5], [0, 480.0, 14.5], [0, 0, 1]])
    v, u = np.mgrid[0:30, 0:40]
    uv = np.stack([u.ravel(), v.ravel()], 1).astype(np.float64)
    np.testing.assert_allclose(depth_to_xyz(d, K).reshape(-1, 3), backproject(K, uv, d.ravel()), atol=1e-12)


def test_scale_intrinsics_maps_cell_centres(K_vga):
    Kg = scale_intrinsics(K_vga, 8)
    pt = np.array([[0.02, -0.01, 0.5]])
    uv = project(K_vga, pt)[0]
    np.testing.assert_allclose(project(Kg, pt)[0], (uv + 0.5) / 8 - 0.5, atol=1e-12)
