"""One training sample: GT pose, jittered initial pose, crop from the initial pose, the
synthetic observation, the reference render at the initial pose, and the ground truth
(pose update, flow on the 1/8 grid with validity, model points, diameter).

Deterministic from the Generator. Arrays are numpy float32 (poses too); images channels
first, grid maps (g, g[, C]). Initial poses whose GT object centre falls outside the crop are
redrawn (nothing to see there; mostly off-axis objects with a large z error).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scflow2.geometry.camera import scale_intrinsics
from scflow2.geometry.se3 import make_pose, random_rotation, rotation_angle_deg, se3_act, so3_exp
from scflow2.refine.crop import CropBox, crop_box_from_pose
from scflow2.refine.induced_flow import pose_induced_flow
from scflow2.refine.inputs import crop_inputs, grid_depth_from_crop
from scflow2.render import Appearance, Light, PreparedMesh, render, render_scene

from .appearance import random_appearance
from .scene import SceneConfig, render_observation, visible_at

FLOW_VISIBLE_TOL_M = 0.01


@dataclass(frozen=True)
class SampleConfig:
    """Sampling ranges (metres, degrees, pixels); noise_scale is the curriculum factor."""

    crop_size: int = 128
    stride: int = 8
    rot_sigma_deg: float = 15.0
    trans_sigma_m: tuple[float, float, float] = (0.015, 0.015, 0.05)
    max_rot_deg: float = 45.0
    max_trans_m: float = 0.2
    noise_scale: float = 1.0
    rho_range: tuple[float, float] = (1.0, 1.25)
    z_range_m: tuple[float, float] = (0.35, 1.1)
    focal_range_px: tuple[float, float] = (500.0, 650.0)
    n_model_points: int = 512
    scene: SceneConfig = SceneConfig()


def jitter_pose(rng: np.random.Generator, T_gt: np.ndarray, cfg: SampleConfig) -> np.ndarray:
    """Initial pose as in the paper: rotation N(0, sigma) per axis (applied in the camera
    frame about the object origin), translation N(0, sigma_xyz); rejected above the limits."""
    s = cfg.noise_scale
    for _ in range(100):
        angles = np.radians(rng.normal(0, cfg.rot_sigma_deg * s, 3))
        dR = so3_exp([0, 0, angles[0]]) @ so3_exp([0, angles[1], 0]) @ so3_exp([angles[2], 0, 0])
        dt = rng.normal(0, 1, 3) * np.asarray(cfg.trans_sigma_m) * s
        if rotation_angle_deg(dR) <= cfg.max_rot_deg and np.linalg.norm(dt) <= cfg.max_trans_m:
            T0 = make_pose(dR @ T_gt[:3, :3], T_gt[:3, 3] + dt)
            if T0[2, 3] > 0.1:
                return T0
    return T_gt.copy()


def random_camera_and_pose(rng: np.random.Generator, cfg: SampleConfig) -> tuple[np.ndarray, np.ndarray]:
    """K of a 640 x 480 camera and a GT pose whose origin projects inside the image."""
    f = rng.uniform(*cfg.focal_range_px)
    K = np.array([[f, 0, 320 + rng.normal(0, 5)], [0, f * rng.uniform(0.99, 1.01), 240 + rng.normal(0, 5)], [0, 0, 1]])
    z = rng.uniform(*cfg.z_range_m)
    u, v = rng.uniform(80, 560), rng.uniform(60, 420)
    t = np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0]) * z
    return K, make_pose(random_rotation(rng), t)


def initial_pose_and_crop(rng: np.random.Generator, mesh: PreparedMesh, K: np.ndarray, T_gt: np.ndarray,
                          cfg: SampleConfig) -> tuple[np.ndarray, CropBox, float]:
    """Jittered initial pose and the crop made from it; redrawn (up to 10 times) while the GT
    object centre falls outside the crop. -> (T0, box, rho)."""
    S = cfg.crop_size
    rho = rng.uniform(*cfg.rho_range)
    for _ in range(10):
        T0 = jitter_pose(rng, T_gt, cfg)
        box = crop_box_from_pose(mesh, K, T0, rho, S)
        uvw = box.K_crop(K) @ T_gt[:3, 3]
        if np.all(np.abs(uvw[:2] / uvw[2] - (S - 1) / 2) < S / 2):
            break
    return T0, box, rho


def no_lap(_stage: str) -> None:
    """The default `lap` of make_sample: no stage timing."""


def make_sample(
    rng: np.random.Generator,
    mesh: PreparedMesh,
    model_points: np.ndarray,
    cfg: SampleConfig,
    distractors: list[tuple[PreparedMesh, Appearance]] = (),
    lap=no_lap,
    parts: dict | None = None,
) -> dict[str, np.ndarray]:
    """Build one sample for `mesh` (its own appearance randomised). model_points: (N, 3)
    surface samples, object frame, metres. Returns a dict of numpy arrays (see keys).
    lap(stage): called after each stage (the preview's timings); parts: a dict that receives
    the intermediates (observation, reference render, K_crop, rho) for inspection."""
    S, g = cfg.crop_size, cfg.crop_size // cfg.stride
    K, T_gt = random_camera_and_pose(rng, cfg)
    T0, box, rho = initial_pose_and_crop(rng, mesh, K, T_gt, cfg)
    K_crop = box.K_crop(K)
    K_grid = scale_intrinsics(K_crop, cfg.stride)
    lap("camera+jitter+box")
    app = random_appearance(rng, len(mesh.vertices), own=mesh.appearance)
    lap("appearance")
    obs = render_observation(rng, mesh, app, T_gt, K_crop, S, cfg.scene, distractors)
    lap("render_observation")
    # reference at the initial pose, neutral light, grey background, the sample's colours
    ref = render_scene([(mesh, T0, app)], K_crop, (S, S), light=Light(), background=0.5)
    lap("reference render")
    grid = render(mesh, K_grid, T0, (g, g))
    lap("grid render")
    radius = mesh.diameter / 2
    inp = crop_inputs(obs.rgb, obs.depth, ref.rgb, ref.depth, ref.mask, K_crop, T0[:3, 3], radius)
    lap("crop_inputs")
    if parts is not None:
        parts.update(obs=obs, ref=ref, K_crop=K_crop, rho=rho)
    flow = pose_induced_flow(grid.xyz_obj, grid.mask, K_grid, T0, T_gt)
    # flow target valid where the grid point at the GT pose lands on the visible object
    pts_gt = se3_act(T_gt, grid.xyz_obj.reshape(-1, 3))
    seen = visible_at(pts_gt, K_crop, obs.visible).reshape(g, g)
    clean = np.where(obs.visible, obs.clean_depth, 0.0)
    uv = pts_gt @ K_crop.T
    ij = np.clip(np.round(uv[:, :2] / np.maximum(uv[:, 2:3], 1e-9)).astype(int), 0, S - 1)
    z_ok = (np.abs(clean[ij[:, 1], ij[:, 0]] - pts_gt[:, 2]) < FLOW_VISIBLE_TOL_M).reshape(g, g)
    lap("flow+validity")
    return {
        "real_rgb": inp.real_rgb, "real_xyz": inp.real_xyz,
        "ren_rgb": inp.ren_rgb, "ren_xyz": inp.ren_xyz, "ren_mask": inp.ren_mask,
        "grid_xyz_obj": grid.xyz_obj.astype(np.float32), "grid_mask": grid.mask.astype(np.float32),
        "grid_ren_depth": grid.depth.astype(np.float32),
        "grid_real_depth": grid_depth_from_crop(inp.real_depth_masked, cfg.stride),
        "K_grid": K_grid.astype(np.float32),
        "T0": T0.astype(np.float32), "T_gt": T_gt.astype(np.float32),
        "gt_flow": flow.transpose(2, 0, 1).astype(np.float32),
        "gt_flow_valid": (grid.mask & seen & z_ok).astype(np.float32),
        "model_points": model_points.astype(np.float32), "diameter": np.float32(mesh.diameter),
        "occlusion": np.float32(obs.occlusion),
    }

