"""flow.py: an object's motion between two RGB-D frames from sparse optical flow, including a
turn that the depth cannot observe (a textured cylinder about its axis)."""

from __future__ import annotations

import cv2
import numpy as np
import trimesh

from scflow2.demo import DEMO_K
from scflow2.flow import MIN_PAIRS, object_motion, pnp_motion
from scflow2.geometry.camera import project
from scflow2.geometry.se3 import make_pose, rotation_angle_deg, so3_exp, so3_log
from scflow2.render import Appearance, Light, PreparedMesh, render_scene

K, SIZE = DEMO_K, (480, 640)


def _frame(mesh, T, seed, light=Light(direction=(0.3, -0.5, -0.8), ambient=0.5, diffuse=0.5)):
    rng = np.random.default_rng(seed)
    table = PreparedMesh(trimesh.creation.box(extents=(2.0, 2.0, 0.01)), appearance=Appearance(color=(0.4, 0.4, 0.4)))
    r = render_scene([(mesh, T), (table, make_pose(np.eye(3), [0, 0, 0.75]))], K, SIZE, light=light)
    rgb = np.clip(r.rgb * 255 + rng.normal(0, 2, r.rgb.shape), 0, 255).astype(np.uint8)
    depth = np.where(r.mask, r.depth + rng.normal(0, 0.001, r.depth.shape), 0).astype(np.float32)
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), depth


T0 = make_pose(so3_exp([1.2, 0.2, 0.1]), [0.0, 0.0, 0.5])


def test_measures_a_turn_about_the_axis_of_a_textured_cylinder(textured_cylinder):
    axis = T0[:3, :3] @ [0, 0, 1.0]  # the cylinder's axis, camera frame
    g0, d0 = _frame(textured_cylinder, T0, 0)
    for deg, shift in ((2.0, [0.0, 0.0, 0.0]), (-3.0, [0.004, -0.002, 0.003]), (5.0, [0.01, 0.0, -0.005])):
        # a turn about the axis, which leaves the depth as it was, then a shift: x_k = M x_{k-1}
        R = so3_exp(axis * np.radians(deg))
        M_true = make_pose(R, T0[:3, 3] - R @ T0[:3, 3] + shift)
        g1, _ = _frame(textured_cylinder, M_true @ T0, 1)
        M = object_motion(textured_cylinder, K, T0, g0, d0, g1)
        assert M is not None
        error = so3_log(M[:3, :3] @ M_true[:3, :3].T)
        assert abs(np.degrees(error @ axis)) < 0.3, deg  # the turn the depth cannot see
        assert rotation_angle_deg(M[:3, :3] @ M_true[:3, :3].T) < 0.5, deg
        c = T0[:3, 3]  # the object's centre moves as it truly does, to a few millimetres
        assert np.linalg.norm(M[:3, :3] @ c + M[:3, 3] - (M_true[:3, :3] @ c + M_true[:3, 3])) < 3e-3, deg


def test_an_object_without_texture_or_shading_gives_no_motion():
    """Sensor noise alone makes no corners (flow.MIN_CORNER): the flow declines, the prior predicts."""
    plain = PreparedMesh(trimesh.creation.cylinder(radius=0.05, height=0.12, sections=96), appearance=Appearance(color=(0.6, 0.6, 0.6)))
    flat = Light(direction=(0.0, 0.0, -1.0), ambient=1.0, diffuse=0.0)
    g0, d0 = _frame(plain, T0, 0, flat)
    g1, _ = _frame(plain, T0, 1, flat)
    assert object_motion(plain, K, T0, g0, d0, g1) is None


def test_an_object_off_its_pose_gives_no_motion(textured_cylinder):
    g0, d0 = _frame(textured_cylinder, T0, 0)
    away = make_pose(T0[:3, :3], T0[:3, 3] + [0.0, 0.0, 0.3])  # the depth nowhere agrees with this pose
    assert object_motion(textured_cylinder, K, away, g0, d0, g0) is None


def test_pnp_motion_fits_through_outliers_and_refuses_too_few():
    rng = np.random.default_rng(3)
    p = rng.uniform([-0.05, -0.05, 0.45], [0.05, 0.05, 0.55], (60, 3))
    M_true = make_pose(so3_exp([0.01, -0.02, 0.015]), [0.003, -0.004, 0.002])
    uv = project(K, p @ M_true[:3, :3].T + M_true[:3, 3])
    uv[:15] += rng.uniform(10, 30, (15, 2))  # a quarter of the flow wrong
    M = pnp_motion(p, uv, K)
    assert M is not None and np.allclose(M, M_true, atol=1e-6)
    assert pnp_motion(p[:MIN_PAIRS - 1], uv[:MIN_PAIRS - 1], K) is None
    wrong = uv + rng.uniform(-40, 40, uv.shape)  # no motion explains most of it
    assert pnp_motion(p, wrong, K) is None


def test_an_object_partly_outside_the_image(textured_cylinder):
    """The window, the mask and the depth lookups clipped at the image's border."""
    uv = np.array([8.0, 240.0])  # the cylinder's centre 8 px from the left edge: about half of it outside
    T = make_pose(T0[:3, :3], np.linalg.inv(K) @ [*uv, 1.0] * 0.5)
    axis = T[:3, :3] @ [0, 0, 1.0]
    R = so3_exp(axis * np.radians(2.0))
    M_true = make_pose(R, T[:3, 3] - R @ T[:3, 3])
    g0, d0 = _frame(textured_cylinder, T, 0)
    g1, _ = _frame(textured_cylinder, M_true @ T, 1)
    M = object_motion(textured_cylinder, K, T, g0, d0, g1)
    assert M is not None and abs(np.degrees(so3_log(M[:3, :3] @ M_true[:3, :3].T) @ axis)) < 0.5
