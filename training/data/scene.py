"""Synthetic RGB-D 'real' observations: object at its ground-truth pose, background plane,
occluders and distractors, sensor depth noise and RGB augmentation.

Training renders the scene directly at the crop intrinsics K' (the crop made from the
*initial* pose), which equals rendering the full frame and warping it with K' K^-1, without
the cost; the benchmark renders the same scenes at full (H, W) frames. Background and
occluders have depth, as a real sensor sees them.

Image sizes: `size` is an int S for a square S x S crop or an (H, W) tuple. Depth holes are
drawn in a square "hole box" (u0, v0, side) in pixels, sized like the object: by default the
top-left min(H, W) square, i.e. the whole training crop (whose side is rho x the object's
projected extent); full frames pass `object_hole_box` (the object's projected diameter
around its centre), so holes are the same size relative to the object in both.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import trimesh

from scflow2.geometry.se3 import make_pose, random_rotation
from scflow2.render import Appearance, PreparedMesh, render, render_scene

from .appearance import Texture, background_image, procedural_texture, random_appearance, random_light

PLANE = PreparedMesh(trimesh.creation.box(extents=(4.0, 4.0, 0.001)), name="plane")  # the support plane (scenes, sequences)
_OCCLUDER_SHAPES = [
    trimesh.creation.box(extents=(1.0, 1.0, 1.0)),
    trimesh.creation.icosphere(subdivisions=2, radius=0.5),
    trimesh.creation.cylinder(radius=0.5, height=1.0, sections=24),
    trimesh.creation.capsule(radius=0.3, height=0.6, count=(12, 12)),
]
_OCCLUDER_SIZES_M = (0.02, 0.04, 0.08, 0.16)  # prepared once per size: BVHs are reused
_OCCLUDERS = [PreparedMesh(trimesh.Trimesh(m.vertices * s, m.faces, process=False), name="occluder")
              for m in _OCCLUDER_SHAPES for s in _OCCLUDER_SIZES_M]


@dataclass(frozen=True)
class SceneConfig:
    """Ranges of the scene generator (metres, probabilities)."""

    p_occluder: float = 0.5
    max_occluders: int = 2
    p_distractor: float = 0.4
    p_plane: float = 0.8
    depth_noise_rel: float = 0.003  # multiplicative sigma
    depth_noise_abs_m: float = 0.001
    depth_quant_m: float = 0.001
    p_holes: float = 0.5
    edge_dropout: float = 0.5
    max_occlusion: float = 0.6


@dataclass(frozen=True)
class Observation:
    """A synthetic image (crop or full frame) as a sensor would give it. rgb: (H, W, 3) uint8;
    depth: (H, W) float32 metres (0 = invalid); visible: (H, W) bool GT visible mask of the
    object; clean_depth: (H, W) float32 noise-free depth of the scene; occlusion: fraction of
    the object's pixels hidden by occluders."""

    rgb: np.ndarray
    depth: np.ndarray
    visible: np.ndarray
    clean_depth: np.ndarray
    occlusion: float


def _occluder_pose(rng, T_cam_obj: np.ndarray, diameter: float) -> tuple[np.ndarray, float]:
    """A pose between the camera and the object, offset sideways so that it hides part of it."""
    t_obj = T_cam_obj[:3, 3]
    frac = rng.uniform(0.5, 0.85)
    side = rng.normal(size=2)
    side = side / np.linalg.norm(side) * diameter * rng.uniform(0.4, 1.0) * frac
    t = t_obj * frac + np.array([side[0], side[1], 0.0])
    scale = diameter * rng.uniform(0.3, 0.8) * frac
    return make_pose(random_rotation(rng), t), scale


HoleBox = tuple[float, float, int]  # (u0, v0, side) pixels: the square where depth holes are drawn


def _image_size(size: int | tuple[int, int]) -> tuple[int, int]:
    """size: S (square crop) or (H, W) -> (H, W)."""
    return (int(size), int(size)) if np.ndim(size) == 0 else (int(size[0]), int(size[1]))


def render_observation(
    rng: np.random.Generator,
    obj: PreparedMesh,
    obj_appearance: Appearance,
    T_cam_obj: np.ndarray,
    K: np.ndarray,
    size: int | tuple[int, int],
    cfg: SceneConfig = SceneConfig(),
    distractors: list[tuple[PreparedMesh, Appearance]] = (),
    hole_box: HoleBox | None = None,
) -> Observation:
    """Render the object at its GT pose T_cam_obj with clutter, at K (3, 3) for an image of
    size S (square crop) or (H, W). hole_box: where sensor_depth draws holes (None: the
    top-left min(H, W) square, the whole crop). Returns an Observation of (H, W) arrays."""
    h, w = _image_size(size)
    diameter = obj.diameter
    items = [(obj, T_cam_obj, obj_appearance)]
    if rng.uniform() < cfg.p_plane:
        items.append(_support_plane(rng, T_cam_obj, diameter))
    light = random_light(rng)
    alone = object_pixels(obj, T_cam_obj, K, (h, w))
    n_occ = rng.integers(1, cfg.max_occluders + 1) if rng.uniform() < cfg.p_occluder else 0
    base = list(items)
    for attempt in range(4):  # keep occlusion within ~0-60 %: fewer occluders, then no clutter
        items = list(base)
        _add_clutter(rng, items, T_cam_obj, diameter, n_occ, distractors if attempt < 3 else (), cfg)
        r = render_scene(items, K, (h, w), light=light, background=0.0)
        visible = r.instance == 0
        occlusion = float(np.clip(1.0 - visible.sum() / max(alone, 1), 0.0, 1.0))
        if occlusion <= cfg.max_occlusion:
            break
        n_occ = max(n_occ - 1, 0)
    bg = background_image(rng, max(h, w))[:h, :w]  # a square background, cropped to (H, W)
    rgb = np.where(r.mask[..., None], r.rgb, bg)
    depth = np.where(r.mask, r.depth, 0.0).astype(np.float32)
    return Observation(augment_rgb(rng, rgb), sensor_depth(rng, depth, r.instance, cfg, hole_box), visible, depth,
                       float(occlusion))


def _support_plane(rng: np.random.Generator, T_cam_obj: np.ndarray, diameter: float) -> tuple:
    """A background / support plane item (mesh, pose, appearance), always behind the object."""
    view = T_cam_obj[:3, 3] / np.linalg.norm(T_cam_obj[:3, 3])
    n = view + rng.normal(size=3) * 0.35
    n /= np.linalg.norm(n)
    if n @ view < 0.3:
        n = view
    # plane through c with normal n: the object's bounding sphere lies entirely in front
    c = T_cam_obj[:3, 3] + n * (diameter / 2 + diameter * rng.uniform(0.05, 1.5))
    return PLANE, make_pose(align_z(n), c), Appearance(albedo_fn=plane_albedo(rng))


def _add_clutter(rng, items: list, T_cam_obj: np.ndarray, diameter: float, n_occ: int, distractors, cfg) -> None:
    """Append occluders (between camera and object) and distractors (beside it) to items."""
    for _ in range(n_occ):
        T_occ, s = _occluder_pose(rng, T_cam_obj, diameter)
        size_idx = int(np.argmin(np.abs(np.log(np.asarray(_OCCLUDER_SIZES_M) / s))))
        occ = _OCCLUDERS[rng.integers(len(_OCCLUDER_SHAPES)) * len(_OCCLUDER_SIZES_M) + size_idx]
        items.append((occ, T_occ, random_appearance(rng, len(occ.vertices))))
    for mesh, app in distractors:
        if rng.uniform() < cfg.p_distractor:
            t = T_cam_obj[:3, 3] + np.r_[rng.normal(size=2) * diameter * 0.9, rng.uniform(-0.5, 1.5) * diameter]
            items.append((mesh, make_pose(random_rotation(rng), t), app))


def object_pixels(obj: PreparedMesh, T_cam_obj: np.ndarray, K: np.ndarray, size: int | tuple[int, int]) -> int:
    """Number of image pixels (size S or (H, W)) the object would cover unoccluded at
    T_cam_obj (cheap grid estimate at 1/4 resolution)."""
    h, w = _image_size(size)
    A = np.diag([0.25, 0.25, 1.0])
    A[:2, 2] = 0.125 - 0.5
    return int(render(obj, A @ K, T_cam_obj, (h // 4, w // 4)).mask.sum() * 16)


def object_hole_box(K: np.ndarray, T_cam_obj: np.ndarray, diameter: float) -> HoleBox:
    """The hole box of a full frame: the square of side f * diameter / z (at least 8 px)
    centred on the projection of the object origin, as large as the object is in the image."""
    t = T_cam_obj[:3, 3]
    centre_uv = (K @ t)[:2] / t[2]
    side = max(int(K[0, 0] * diameter / t[2]), 8)
    return float(centre_uv[0] - side / 2), float(centre_uv[1] - side / 2), side


def align_z(n: np.ndarray) -> np.ndarray:
    """Rotation whose z axis is n (unit)."""
    z = n / np.linalg.norm(n)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], 1)


def plane_albedo(rng: np.random.Generator):
    """A random procedural texture for the support plane."""
    return procedural_texture(list(Texture)[rng.integers(len(Texture))], rng)


def sensor_depth(rng: np.random.Generator, depth: np.ndarray, instance: np.ndarray, cfg: SceneConfig,
                 hole_box: HoleBox | None = None) -> np.ndarray:
    """depth: (H, W) metres; instance: (H, W) instance ids -> (H, W) float32 noisy sensor
    depth: multiplicative + additive noise, quantisation, dropout at instance/depth edges,
    random holes (in hole_box; None: the top-left min(H, W) square) and salt dropout."""
    d = depth.astype(np.float64)
    valid = d > 0
    d = d * (1 + rng.normal(0, cfg.depth_noise_rel * rng.uniform(0.3, 1.5), d.shape))
    d = d + rng.normal(0, cfg.depth_noise_abs_m * rng.uniform(0.3, 1.5), d.shape)
    d = np.round(d / cfg.depth_quant_m) * cfg.depth_quant_m
    if rng.uniform() < cfg.edge_dropout:
        gy, gx = np.gradient(depth.astype(np.float64))
        inst = instance.astype(np.int32)
        edge = (np.abs(gx) + np.abs(gy) > 0.01) | (cv2.dilate(inst.astype(np.uint8), np.ones((3, 3), np.uint8)) != inst.astype(np.uint8))
        edge &= rng.uniform(size=d.shape) < rng.uniform(0.3, 0.9)
        valid &= ~edge
    if rng.uniform() < cfg.p_holes:
        valid &= _outside_holes(rng, d.shape, hole_box if hole_box is not None else (0, 0, min(d.shape)))
        valid &= rng.uniform(size=d.shape) > rng.uniform(0, 0.05)  # salt dropout
    return np.where(valid & (d > 0), d, 0.0).astype(np.float32)


def _outside_holes(rng: np.random.Generator, shape: tuple[int, int], hole_box: HoleBox) -> np.ndarray:
    """(H, W) bool, False inside 1-3 discs centred at integer offsets in hole_box (u0, v0,
    side), radius 2 .. side / 10 pixels."""
    u0, v0, side = hole_box
    yy, xx = np.ogrid[:shape[0], :shape[1]]
    keep = np.ones(shape, bool)
    for _ in range(rng.integers(1, 4)):
        cy, cx = rng.integers(0, side, 2)
        r = rng.integers(2, max(3, side // 10))
        keep &= (yy - (v0 + cy)) ** 2 + (xx - (u0 + cx)) ** 2 > r * r
    return keep


def augment_rgb(rng: np.random.Generator, rgb: np.ndarray) -> np.ndarray:
    """rgb: (H, W, 3) float in [0, 1] -> uint8 after HSV jitter, Gaussian noise and blur."""
    img = (np.clip(rgb, 0, 1) * 255).astype(np.uint8)
    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV).astype(np.float32)
    hsv[..., 0] = (hsv[..., 0] + rng.uniform(-0.2, 0.2) * 90) % 180
    hsv[..., 1] *= rng.uniform(0.5, 1.5)
    hsv[..., 2] *= rng.uniform(0.5, 1.5)
    img = cv2.cvtColor(np.clip(hsv, 0, 255).astype(np.uint8), cv2.COLOR_HSV2RGB).astype(np.float32)
    img += rng.normal(0, rng.uniform(0, 0.1) * 255 * 0.3, img.shape)
    k = int(rng.choice([0, 0, 3, 5]))
    if k:
        img = cv2.GaussianBlur(img, (k, k), 0)
    return np.clip(img, 0, 255).astype(np.uint8)


def visible_at(points_cam: np.ndarray, K: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """points_cam: (N, 3); visible: (H, W) bool -> (N,) bool whether each projects into a
    visible-mask pixel."""
    uv = points_cam @ K.T
    uv = uv[:, :2] / np.maximum(uv[:, 2:3], 1e-9)
    ij = np.round(uv).astype(int)
    h, w = visible.shape
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < w) & (ij[:, 1] >= 0) & (ij[:, 1] < h) & (points_cam[:, 2] > 0)
    out = np.zeros(len(points_cam), bool)
    out[ok] = visible[ij[ok, 1], ij[ok, 0]]
    return out
