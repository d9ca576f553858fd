"""SE(3) and SO(3) in float64 numpy, plus the refiner's pose update.

Convention:
    - A pose T_a_b is a (..., 4, 4) float64 matrix mapping points of frame b into frame a:
      x_a = T_a_b[:3, :3] @ x_b + T_a_b[:3, 3]. Column vectors, multiplied on the right.
    - Metres for every translation.
    - A twist xi is (..., 6) ordered [v, w]: translation part first, rotation vector second.
      exp(xi) is the group element; the rotation vector w is axis * angle (radians,
      right-handed). exp/log follow the left-Jacobian form T = [[exp(w), V(w) v], [0, 1]].
    - 6D rotation: the first two columns of R, (..., 6) = [c0, c1], turned back into a matrix
      by Gram-Schmidt (one function, `rot6d_to_matrix`).
    - Pose update (DeepIM-style, object origin as pivot, normaliser f = POSE_UPDATE_F):
          R_k = dR @ R_{k-1}
          z_k = z_{k-1} / exp(dz)
          x_k = z_k * (dx / f + x_{k-1} / z_{k-1}),  y_k likewise
      where (x, y, z) = t_cam_obj. `pose_update_target` is its exact inverse.
All functions accept batches: leading dimensions broadcast as in numpy.
"""

from __future__ import annotations

import math

import numpy as np

POSE_UPDATE_F = 10.0  # fixed translation normaliser of the pose update (official: 10)
_SMALL_ANGLE = 1e-6


def _skew(w: np.ndarray) -> np.ndarray:
    """w: (..., 3) -> (..., 3, 3) cross-product matrix [w]_x."""
    z = np.zeros_like(w[..., 0])
    return np.stack(
        [
            np.stack([z, -w[..., 2], w[..., 1]], -1),
            np.stack([w[..., 2], z, -w[..., 0]], -1),
            np.stack([-w[..., 1], w[..., 0], z], -1),
        ],
        -2,
    )


def _so3_coeffs(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """theta: (...) angle -> (A, B, C) = sin/t, (1-cos)/t^2, (t-sin)/t^3, Taylor near 0."""
    t2 = theta * theta
    small = theta < 1e-4
    ts = np.where(small, 1.0, theta)
    a = np.where(small, 1 - t2 / 6 + t2 * t2 / 120, np.sin(ts) / ts)
    b = np.where(small, 0.5 - t2 / 24 + t2 * t2 / 720, (1 - np.cos(ts)) / ts**2)
    c = np.where(small, 1 / 6 - t2 / 120 + t2 * t2 / 5040, (ts - np.sin(ts)) / ts**3)
    return a, b, c


def so3_exp(w: np.ndarray) -> np.ndarray:
    """w: (..., 3) rotation vector, radians -> (..., 3, 3) rotation matrix (Rodrigues)."""
    w = np.asarray(w, dtype=np.float64)
    theta = np.linalg.norm(w, axis=-1)
    a, b, _ = _so3_coeffs(theta)
    W = _skew(w)
    eye = np.broadcast_to(np.eye(3), W.shape)
    return eye + a[..., None, None] * W + b[..., None, None] * (W @ W)


def so3_log(R: np.ndarray) -> np.ndarray:
    """R: (..., 3, 3) rotation -> (..., 3) rotation vector with angle in [0, pi].

    Stable near 0 (first-order) and near pi (from the symmetric part of R).
    """
    R = np.asarray(R, dtype=np.float64)
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    vee = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        -1,
    )
    theta = np.arctan2(np.linalg.norm(vee, axis=-1) / 2, cos)  # well conditioned at 0 and pi
    sin = np.sin(theta)
    generic = np.where(
        (sin > 1e-8)[..., None], vee * (theta / (2 * np.where(sin > 1e-8, sin, 1.0)))[..., None],
        vee / 2,
    )
    # Near pi: sym(R) - cos I = (1 - cos) a a^T; the largest column gives the axis.
    near_pi = theta > np.pi - 1e-3
    if np.any(near_pi):
        Rp = R[near_pi]
        c = cos[near_pi][:, None, None]
        B = ((Rp + np.swapaxes(Rp, -1, -2)) / 2 - c * np.eye(3)) / (1 - c)
        col = np.argmax(np.diagonal(B, axis1=-2, axis2=-1), axis=-1)
        axis = np.take_along_axis(B, col[:, None, None].repeat(3, 1), axis=2)[..., 0]
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        # Sign of the axis from the antisymmetric part (vee = 2 sin(theta) axis).
        sign = np.where(np.sum(axis * vee[near_pi], -1) < 0, -1.0, 1.0)
        generic[near_pi] = axis * (sign * theta[near_pi])[..., None]
    return generic


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """xi: (..., 6) twist [v, w] -> (..., 4, 4) pose."""
    xi = np.asarray(xi, dtype=np.float64)
    if xi.shape == (6,) and np.isfinite(xi).all():  # (inf: the batched path gives NaN, math.sin raises)
        return _se3_exp_one(xi)
    v, w = xi[..., :3], xi[..., 3:]
    theta = np.linalg.norm(w, axis=-1)
    a, b, c = _so3_coeffs(theta)
    W = _skew(w)
    W2 = W @ W
    eye = np.broadcast_to(np.eye(3), W.shape)
    R = eye + a[..., None, None] * W + b[..., None, None] * W2
    V = eye + b[..., None, None] * W + c[..., None, None] * W2
    T = np.zeros(xi.shape[:-1] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = (V @ v[..., None])[..., 0]
    T[..., 3, 3] = 1.0
    return T


def _se3_exp_one(xi: np.ndarray) -> np.ndarray:
    """se3_exp of one (6,) twist in scalar arithmetic: the same formulas (and Taylor branch) as
    the batched path at a quarter of its per-call overhead (the polish and the refine loop call
    it once a step)."""
    v0, v1, v2, w0, w1, w2 = (float(x) for x in xi)
    theta = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    t2 = theta * theta
    if theta < 1e-4:
        a, b, c = 1 - t2 / 6 + t2 * t2 / 120, 0.5 - t2 / 24 + t2 * t2 / 720, 1 / 6 - t2 / 120 + t2 * t2 / 5040
    else:
        a, b, c = math.sin(theta) / theta, (1 - math.cos(theta)) / t2, (theta - math.sin(theta)) / (t2 * theta)
    W = np.array([[0.0, -w2, w1], [w2, 0.0, -w0], [-w1, w0, 0.0]])
    W2 = W @ W
    T = np.eye(4)
    T[:3, :3] += a * W + b * W2
    T[:3, 3] = (np.eye(3) + b * W + c * W2) @ np.array([v0, v1, v2])
    return T


def se3_log(T: np.ndarray) -> np.ndarray:
    """T: (..., 4, 4) pose -> (..., 6) twist [v, w]."""
    T = np.asarray(T, dtype=np.float64)
    w = so3_log(T[..., :3, :3])
    theta = np.linalg.norm(w, axis=-1)
    a, b, _ = _so3_coeffs(theta)
    W = _skew(w)
    small = theta < 1e-4
    ts = np.where(small, 1.0, theta)
    # V^-1 = I - W/2 + (1/t^2)(1 - A/(2B)) W^2, Taylor coefficient 1/12 near 0.
    d = np.where(small, 1 / 12 + theta**2 / 720, (1 - a / (2 * np.where(small, 1.0, b))) / ts**2)
    eye = np.broadcast_to(np.eye(3), W.shape)
    V_inv = eye - 0.5 * W + d[..., None, None] * (W @ W)
    v = (V_inv @ T[..., :3, 3, None])[..., 0]
    return np.concatenate([v, w], -1)


def se3_inverse(T: np.ndarray) -> np.ndarray:
    """T: (..., 4, 4) pose T_a_b -> (..., 4, 4) T_b_a (closed form R^T, -R^T t)."""
    T = np.asarray(T, dtype=np.float64)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ T[..., :3, 3, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def se3_compose(T_a_b: np.ndarray, T_b_c: np.ndarray) -> np.ndarray:
    """T_a_b: (..., 4, 4), T_b_c: (..., 4, 4) -> (..., 4, 4) T_a_c = T_a_b @ T_b_c."""
    return np.asarray(T_a_b, dtype=np.float64) @ np.asarray(T_b_c, dtype=np.float64)


def se3_act(T_a_b: np.ndarray, pts_b: np.ndarray) -> np.ndarray:
    """T_a_b: (..., 4, 4) or (4, 4); pts_b: (..., N, 3) metres -> (..., N, 3) points in a."""
    T_a_b = np.asarray(T_a_b, dtype=np.float64)
    R = T_a_b[..., :3, :3]
    t = T_a_b[..., :3, 3]
    return pts_b @ np.swapaxes(R, -1, -2) + t[..., None, :]


def se3_adjoint(T: np.ndarray) -> np.ndarray:
    """T: (..., 4, 4) -> (..., 6, 6) adjoint for [v, w] twists: T exp(xi) T^-1 = exp(Ad xi)."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    Ad = np.zeros(T.shape[:-2] + (6, 6))
    Ad[..., :3, :3] = R
    Ad[..., 3:, 3:] = R
    Ad[..., :3, 3:] = _skew(t) @ R
    return Ad


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """R: (..., 3, 3), t: (..., 3) metres -> (..., 4, 4) pose."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros(np.broadcast_shapes(R.shape[:-2], t.shape[:-1]) + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def rot6d_to_matrix(r6: np.ndarray) -> np.ndarray:
    """r6: (..., 6) = [a, b] -> (..., 3, 3) R = [x, y, z] with x = a/|a|, z = x*b/|.|, y = z*x."""
    r6 = np.asarray(r6, dtype=np.float64)
    a, b = r6[..., :3], r6[..., 3:]
    x = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-8)  # clamps as the torch twin does
    z = _cross3(x, b)
    z = z / np.maximum(np.linalg.norm(z, axis=-1, keepdims=True), 1e-8)
    y = _cross3(z, x)
    return np.stack([x, y, z], -1)


def _cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis (np.cross costs ~10x more at these sizes)."""
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1], a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], -1)


def matrix_to_rot6d(R: np.ndarray) -> np.ndarray:
    """R: (..., 3, 3) -> (..., 6) first two columns [R[:, 0], R[:, 1]]."""
    R = np.asarray(R, dtype=np.float64)
    return np.concatenate([R[..., :, 0], R[..., :, 1]], -1)


def apply_pose_update(
    T_cam_obj: np.ndarray, dR: np.ndarray, dt: np.ndarray, f: float = POSE_UPDATE_F
) -> np.ndarray:
    """The refiner's pose update (module docstring).

    T_cam_obj: (..., 4, 4) previous pose P_{k-1}; dR: (..., 3, 3) rotation update;
    dt: (..., 3) = (dx, dy, dz), dimensionless; f: translation normaliser.
    Returns (..., 4, 4) P_k.
    """
    T_cam_obj = np.asarray(T_cam_obj, dtype=np.float64)
    dt = np.asarray(dt, dtype=np.float64)
    t = T_cam_obj[..., :3, 3]
    z = t[..., 2] / np.exp(dt[..., 2])
    xy = z[..., None] * (dt[..., :2] / f + t[..., :2] / t[..., 2:3])
    return make_pose(dR @ T_cam_obj[..., :3, :3], np.concatenate([xy, z[..., None]], -1))


def pose_update_target(
    T_cam_obj_prev: np.ndarray, T_cam_obj_target: np.ndarray, f: float = POSE_UPDATE_F
) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of `apply_pose_update`: the (dR, dt) that maps P_{k-1} exactly to a target.

    T_cam_obj_prev, T_cam_obj_target: (..., 4, 4) with positive translation z.
    Returns dR: (..., 3, 3), dt: (..., 3).
    """
    P, Q = np.asarray(T_cam_obj_prev, np.float64), np.asarray(T_cam_obj_target, np.float64)
    dR = Q[..., :3, :3] @ np.swapaxes(P[..., :3, :3], -1, -2)
    tp, tq = P[..., :3, 3], Q[..., :3, 3]
    dz = np.log(tp[..., 2] / tq[..., 2])
    dxy = f * (tq[..., :2] / tq[..., 2:3] - tp[..., :2] / tp[..., 2:3])
    return dR, np.concatenate([dxy, dz[..., None]], -1)


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """R: (..., 3, 3) -> (...) rotation angle in degrees."""
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def random_rotation(rng: np.random.Generator, size: int | None = None) -> np.ndarray:
    """rng -> (3, 3) or (size, 3, 3) rotations uniform on SO(3) (via unit quaternions)."""
    q = rng.normal(size=(1 if size is None else size, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q.T
    R = np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )
    return R[0] if size is None else R


def perturb_pose(
    T_cam_obj: np.ndarray, angle_deg: float, shift_m: float, rng: np.random.Generator
) -> np.ndarray:
    """Rotate by exactly angle_deg about a uniform random axis (object origin as pivot, in
    the camera frame) and shift by exactly shift_m in a uniform random direction.

    T_cam_obj: (4, 4). Returns (4, 4). This is the noise-level protocol of EVALUATION.md.
    """
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    dR = so3_exp(axis * np.radians(angle_deg))
    R = dR @ T_cam_obj[:3, :3]
    return make_pose(R, T_cam_obj[:3, 3] + shift_m * direction)


def nearest_rotation(R: np.ndarray) -> np.ndarray:
    """R: (..., 3, 3) nearly orthonormal -> (..., 3, 3) the closest rotation (SVD projection).

    For rotations read from text files with limited precision (BOP CSVs)."""
    U, _, Vt = np.linalg.svd(np.asarray(R, np.float64))
    D = np.ones(U.shape[:-1])
    D[..., -1] = np.sign(np.linalg.det(U @ Vt))
    return (U * D[..., None, :]) @ Vt
