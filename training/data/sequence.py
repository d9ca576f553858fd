"""Synthetic RGB-D sequences for tracking: a novel mesh moving smoothly in front of a static
support plane, seen by a still or moving camera, with an occluder crossing or a stretch where
the object is fully hidden; rendered frame by frame by the training scene engine (the SDK's
ray caster, scene.py's sensor depth noise and holes, RGB augmentation).

    python -m scflow2_training.data.sequence --out DIR --profile fast-object [--frames 300] [--seed 0]

Conventions: metres, seconds, degrees for the profiles' rates; poses (4, 4) float64, T_a_b maps
points of b into a (T_cam_obj, T_world_cam, T_world_obj); OpenCV camera (x right, y down, z
forward). Trajectories are sums of sinusoids in position and (for the object) in angular
velocity, scaled so that their peak speed is the profile's; the object's bounding sphere stays
inside the image at 0.4-1.0 m. Random streams: default_rng([seed, stream, ...]) with stream the
CRC-32 of the profile's name; each frame's sensor noise comes from default_rng([seed, stream,
FRAME_TAG, i]), so any frame renders alone, identically. The scene's colours, light and
background are drawn once per sequence (the RGB jitter too: no flicker).

BOP-style folder (`write_sequence`): DIR/rgb/000000.png, DIR/depth/000000.png (uint16,
depth_scale 0.1 mm per unit), DIR/scene_camera.json ({cam_K, depth_scale} per frame),
DIR/scene_gt.json ([{cam_R_m2c, cam_t_m2c (mm), obj_id 1}] per frame), DIR/mesh.ply (metres),
DIR/sequence.json (profile, fps, seed, hidden frames, visible fractions).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import cv2
import numpy as np
import trimesh

from scflow2.bop import MM_PER_M, pose_to_bop
from scflow2.geometry.se3 import make_pose, random_rotation, rotation_angle_deg, se3_act, se3_inverse, so3_exp
from scflow2.render import Appearance, PreparedMesh, render_scene

from .appearance import background_image, random_appearance, random_light
from .bop_writer import DEPTH_SCALE_MM, write_frame
from .sample import SampleConfig, random_camera_and_pose
from .scene import PLANE, SceneConfig, align_z, plane_albedo, augment_rgb, object_hole_box, object_pixels, sensor_depth

FRAME_TAG = 314_159  # frame rng = default_rng([seed, stream, FRAME_TAG, i])
RGB_TAG = 161_803  # the sequence's one RGB jitter: default_rng([seed, stream, RGB_TAG])
MESH_TAG = 577_215  # which validation mesh each profile gets: default_rng([seed, MESH_TAG])
Z_RANGE_M = (0.4, 1.0)  # the object's bounding-sphere centre stays at this depth
SUBSTEPS = 4  # trajectory samples per frame (peak speeds are measured on them)
SLIDE_FRAMES = 8  # the hiding plate slides in (and out) over this many frames
CROSS_FRAMES = 40  # an occluder crossing lasts this many frames
OCCLUDER_DEPTH_FRAC = 0.55  # occluders sit at this fraction of the object's distance
PLATE_COVER = 1.6  # hiding plate half side / the object's projected radius (at the plate)
PLANE_STRIDE = 2  # the support plane is rendered at every 2nd pixel


@dataclass(frozen=True)
class MotionProfile:
    """Peak speeds of the object and the camera (m/s, deg/s; 0 = still) and the events."""

    name: str
    object_speed_m_s: float = 0.0
    object_rate_deg_s: float = 0.0
    camera_speed_m_s: float = 0.0
    camera_rate_deg_s: float = 0.0
    crossings: int = 0  # occluders crossing in front of the object (partial occlusion)
    hidden_frames: int = 0  # consecutive frames with the object fully behind a plate


SLOW, MEDIUM, FAST = (0.05, 20.0), (0.15, 60.0), (0.5, 180.0)
PROFILES = {p.name: p for p in (
    MotionProfile("slow-object", *SLOW), MotionProfile("medium-object", *MEDIUM), MotionProfile("fast-object", *FAST),
    MotionProfile("slow-camera", 0, 0, *SLOW), MotionProfile("medium-camera", 0, 0, *MEDIUM),
    MotionProfile("fast-camera", 0, 0, *FAST),
    MotionProfile("occluder", *MEDIUM, crossings=2), MotionProfile("hidden", *SLOW, hidden_frames=10),
)}


@dataclass(frozen=True, eq=False)
class SequenceFrame:
    """One frame. rgb: (H, W, 3) uint8; depth: (H, W) float32 sensor Z metres (0 = none);
    clean_depth: (H, W) float32 noise-free depth; visible: (H, W) bool, the object's visible
    pixels; T_cam_obj: (4, 4) ground truth; visib_fract: visible / unoccluded pixels;
    hidden: inside the sequence's fully hidden stretch."""

    index: int
    rgb: np.ndarray
    depth: np.ndarray
    clean_depth: np.ndarray
    visible: np.ndarray
    T_cam_obj: np.ndarray
    visib_fract: float
    hidden: bool


@dataclass(frozen=True, eq=False)
class RgbdSequence:
    """A sequence's trajectory and scene; frames render on demand (`frame(i)`, iteration).

    T_cam_obj, T_world_cam, T_world_obj: (N, 4, 4); hidden: (N,) bool; occluders: per frame
    None or (PreparedMesh, T_cam_occ (4, 4)); peaks: measured peak speeds (m/s, deg/s)."""

    name: str
    profile: MotionProfile
    mesh: PreparedMesh
    K: np.ndarray
    size: tuple[int, int]
    fps: float
    seed: int
    stream: int
    T_cam_obj: np.ndarray
    T_world_cam: np.ndarray
    T_world_obj: np.ndarray
    hidden: np.ndarray
    occluders: tuple
    peaks: dict
    cfg: SceneConfig
    _look: dict = dataclasses.field(repr=False)  # appearances, light, background, plane pose

    def __len__(self) -> int:
        return len(self.T_cam_obj)

    def __iter__(self) -> Iterator[SequenceFrame]:
        return (self.frame(i) for i in range(len(self)))

    def frame(self, i: int) -> SequenceFrame:
        """Render frame i (ground truth, sensor depth, RGB)."""
        look, T = self._look, self.T_cam_obj[i]
        items = [(self.mesh, T, look["object"])]
        if self.occluders[i] is not None:
            items.append((*self.occluders[i], look["occluder"]))
        fg_rgb, fg_depth, fg_instance = self._foreground(items)
        bg_rgb, bg_depth = self._plane(i)
        front = (fg_instance >= 0) & ((bg_depth == 0) | (fg_depth < bg_depth))
        instance = np.where(front, fg_instance, np.where(bg_depth > 0, len(items), -1)).astype(np.int16)
        clean = np.where(front, fg_depth, bg_depth).astype(np.float32)
        rgb = np.where(front[..., None], fg_rgb, np.where((bg_depth > 0)[..., None], bg_rgb, look["background"]))
        rgb = augment_rgb(np.random.default_rng([self.seed, self.stream, RGB_TAG]), rgb)
        rng = np.random.default_rng([self.seed, self.stream, FRAME_TAG, i])
        depth = sensor_depth(rng, clean, instance, self.cfg, hole_box=object_hole_box(self.K, T, self.mesh.diameter))
        visible = instance == 0
        visib = float(min(visible.sum() / max(object_pixels(self.mesh, T, self.K, self.size), 1), 1.0))
        return SequenceFrame(i, rgb, depth, clean, visible, T.copy(), visib, bool(self.hidden[i]))

    def _foreground(self, items: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Render the object and the occluder inside the image box of their bounding spheres
        (a shifted K) -> full-size (rgb (H, W, 3), depth (H, W), instance (H, W), -1 = none)."""
        h, w = self.size
        lo, hi = np.array([w, h], float), np.zeros(2)
        for mesh, T, _ in items:
            c, r = mesh.bounding_sphere
            c = T[:3, :3] @ c + T[:3, 3]
            uv = (self.K @ c)[:2] / c[2]
            half = self.K[0, 0] * r / max(c[2] - r, 1e-3) + 2
            lo, hi = np.minimum(lo, uv - half), np.maximum(hi, uv + half)
        u0, v0 = np.clip(np.floor(lo), 0, [w, h]).astype(int)
        u1, v1 = np.clip(np.ceil(hi) + 1, 0, [w, h]).astype(int)
        rgb, depth, inst = np.zeros((h, w, 3), np.float32), np.zeros((h, w), np.float32), np.full((h, w), -1, np.int16)
        if u1 > u0 and v1 > v0:
            K = self.K.copy()
            K[:2, 2] -= [u0, v0]
            r = render_scene(items, K, (v1 - v0, u1 - u0), light=self._look["light"], background=0.0)
            rgb[v0:v1, u0:u1], depth[v0:v1, u0:u1], inst[v0:v1, u0:u1] = r.rgb, r.depth, r.instance
        return rgb, depth, inst

    def _plane(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """The support plane at frame i -> (rgb (H, W, 3), depth (H, W)): rendered every
        PLANE_STRIDE-th pixel and interpolated (it is smooth), once when the camera is still."""
        key = 0 if self._look["still"] else i
        cache = self._look["plane_cache"]
        if key not in cache:
            h, w = self.size
            T_cam_plane = se3_inverse(self.T_world_cam[i]) @ self._look["T_world_plane"]
            K_s = np.diag([1.0 / PLANE_STRIDE, 1.0 / PLANE_STRIDE, 1.0]) @ self.K  # pixel (j, i) = image pixel (s j, s i)
            size_s = (-(-h // PLANE_STRIDE), -(-w // PLANE_STRIDE))
            r = render_scene([(PLANE, T_cam_plane, self._look["plane"])], K_s, size_s, light=self._look["light"], background=0.0)
            M = np.array([[1.0 / PLANE_STRIDE, 0, 0], [0, 1.0 / PLANE_STRIDE, 0]])  # image pixel -> strided pixel
            up = lambda a, flag: cv2.warpAffine(a, M, (w, h), flags=flag | cv2.WARP_INVERSE_MAP,  # noqa: E731
                                                borderMode=cv2.BORDER_REPLICATE)
            rgb = np.where(r.mask[..., None], r.rgb, 0.0).astype(np.float32)
            weight = up(r.mask.astype(np.float32), cv2.INTER_LINEAR)
            near = up(r.mask.astype(np.uint8), cv2.INTER_NEAREST) > 0
            safe = np.maximum(weight, 1e-6)
            depth = np.where(near, up(r.depth, cv2.INTER_LINEAR) / safe, 0.0).astype(np.float32)
            cache.clear()  # a moving camera never returns to a frame
            cache[key] = (up(rgb, cv2.INTER_LINEAR) / safe[..., None], depth)
        return cache[key]


# ---------------------------------------------------------------- trajectories


def _sinusoids(rng: np.random.Generator, t: np.ndarray, dim: int, freq_hz: tuple[float, float], terms: int = 3,
               constant: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """A random sum of `terms` sinusoids (dim,) at times t (M,) -> (value (M, dim), d/dt (M, dim)),
    scaled so that max |d/dt| = 1 (constant: a constant term joins the derivative)."""
    a = rng.normal(size=(terms, dim))
    f = rng.uniform(*freq_hz, terms)
    ph = rng.uniform(0, 2 * np.pi, terms)
    arg = 2 * np.pi * f[None] * t[:, None] + ph[None]
    val = np.sin(arg) @ a
    der = (np.cos(arg) * 2 * np.pi * f[None]) @ a
    if constant:
        c = rng.normal(size=dim) * np.abs(der).max() * 0.5
        val, der = val + t[:, None] * c, der + c
    s = 1.0 / max(np.linalg.norm(der, axis=1).max(), 1e-12)
    return val * s, der * s


def _integrate_rotation(R0: np.ndarray, omega: np.ndarray, dt: float) -> np.ndarray:
    """R0 (3, 3), omega (M, 3) rad/s in the world frame -> (M, 3, 3) with R_0 = R0."""
    steps = so3_exp(0.5 * (omega[1:] + omega[:-1]) * dt)
    out = [R0]
    for S in steps:
        out.append(S @ out[-1])
    return np.stack(out)


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """eye, target: (M, 3) world -> (M, 3, 3) R_world_cam, z towards target, image y down (-y up)."""
    z = target - eye
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    x = np.cross(z, [0.0, -1.0, 0.0])
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return np.stack([x, np.cross(z, x), z], -1)


def _peak_rate_deg_s(R: np.ndarray, dt: float) -> float:
    return float(rotation_angle_deg(R[1:] @ np.swapaxes(R[:-1], 1, 2)).max() / dt) if len(R) > 1 else 0.0


def _camera_rotation(rng, t, eye, target, rate_deg_s: float, dt: float) -> np.ndarray:
    """Look-at rotations plus a sinusoidal shake (roll strongest), its amplitude found by
    bisection so that the peak angular speed is rate_deg_s (or the look-at's own, if larger)."""
    base = _look_at(eye, target)
    shake, _ = _sinusoids(rng, t, 3, (0.5, 1.5))
    shake *= [0.5, 0.5, 1.0]
    rot = lambda s: base @ so3_exp(s * shake)  # noqa: E731
    lo, hi = 0.0, np.radians(rate_deg_s)
    if _peak_rate_deg_s(rot(0.0), dt) >= rate_deg_s:
        return rot(0.0)
    while _peak_rate_deg_s(rot(hi), dt) < rate_deg_s and hi < 100:
        hi *= 2
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _peak_rate_deg_s(rot(mid), dt) < rate_deg_s else (lo, mid)
    return rot(lo)


def _in_view(K: np.ndarray, size: tuple[int, int], centres_cam: np.ndarray, radius: float) -> bool:
    """Every bounding sphere (centres (M, 3) camera frame) inside the image and the depth range."""
    z = centres_cam[:, 2]
    if z.min() < Z_RANGE_M[0] or z.max() > Z_RANGE_M[1]:
        return False
    uv = centres_cam[:, :2] / z[:, None] * [K[0, 0], K[1, 1]] + K[:2, 2]
    r_px = K[0, 0] * radius / z + 4
    h, w = size
    return bool(np.all((uv[:, 0] - r_px >= 0) & (uv[:, 0] + r_px < w) & (uv[:, 1] - r_px >= 0) & (uv[:, 1] + r_px < h)))


def _trajectory(rng, profile: MotionProfile, mesh: PreparedMesh, K: np.ndarray, size, n: int, fps: float):
    """One draw of (T_world_obj, T_world_cam) (n, 4, 4) at the frames, or None when the object
    would leave the view, and the measured peaks."""
    dt = 1.0 / (fps * SUBSTEPS)
    t = np.arange((n - 1) * SUBSTEPS + 1) * dt
    centre_obj, radius = mesh.bounding_sphere
    h, w = size
    z0 = rng.uniform(0.55, 0.8)
    c0 = np.array([(w / 2 + rng.normal(0, 20) - K[0, 2]) / K[0, 0], (h / 2 + rng.normal(0, 15) - K[1, 2]) / K[1, 1], 1.0]) * z0
    pos, _ = _sinusoids(rng, t, 3, (0.3, 0.9))
    c_world = c0 + profile.object_speed_m_s * (pos - pos[0])
    _, omega = _sinusoids(rng, t, 3, (0.2, 0.8), constant=True)
    R_obj = _integrate_rotation(random_rotation(rng), np.radians(profile.object_rate_deg_s) * omega, dt)
    T_world_obj = make_pose(R_obj, c_world - np.einsum("mij,j->mi", R_obj, centre_obj))
    if profile.camera_speed_m_s > 0 or profile.camera_rate_deg_s > 0:
        eye_osc, _ = _sinusoids(rng, t, 3, (0.3, 0.9))
        eye = profile.camera_speed_m_s * (eye_osc - eye_osc[0])
        wander, _ = _sinusoids(rng, t, 3, (0.2, 0.6))
        target = c_world.mean(0) + 0.2 * profile.camera_speed_m_s * (wander - wander[0])
        T_world_cam = make_pose(_camera_rotation(rng, t, eye, target, profile.camera_rate_deg_s, dt), eye)
        T_first = se3_inverse(T_world_cam[0])  # world = the first camera
        T_world_cam, T_world_obj = T_first @ T_world_cam, T_first @ T_world_obj
    else:
        T_world_cam = np.broadcast_to(np.eye(4), (len(t), 4, 4)).copy()
    T_cam_obj = se3_inverse(T_world_cam) @ T_world_obj
    if not _in_view(K, size, se3_act(T_cam_obj, centre_obj[None])[:, 0], radius):
        return None
    rel = se3_act(T_cam_obj, centre_obj[None])[:, 0]
    peaks = {"object_m_s": _peak_speed(T_world_obj, centre_obj, dt), "object_deg_s": _peak_rate_deg_s(T_world_obj[:, :3, :3], dt),
             "camera_m_s": _peak_speed(T_world_cam, np.zeros(3), dt), "camera_deg_s": _peak_rate_deg_s(T_world_cam[:, :3, :3], dt),
             "relative_m_s": float(np.linalg.norm(np.diff(rel, axis=0), axis=1).max() / dt),
             "relative_deg_s": _peak_rate_deg_s(T_cam_obj[:, :3, :3], dt)}
    return T_world_obj[::SUBSTEPS], T_world_cam[::SUBSTEPS], peaks


def _peak_speed(T: np.ndarray, point: np.ndarray, dt: float) -> float:
    p = se3_act(T, point[None])[:, 0]
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).max() / dt) if len(p) > 1 else 0.0


# ---------------------------------------------------------------- events


def event_frames(profile: MotionProfile, n: int) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """-> (hidden (n,) bool, crossings [(first, last + 1)]): the hidden stretch is centred
    (at most n // 3 frames), the crossings evenly spaced (CROSS_FRAMES each, shorter in short
    sequences)."""
    hidden = np.zeros(n, bool)
    if profile.hidden_frames:
        H = min(profile.hidden_frames, max(1, n // 3))
        h0 = (n - H) // 2
        hidden[h0:h0 + H] = True
    c = min(CROSS_FRAMES, n // (profile.crossings + 1))
    centres = [n * (j + 1) // (profile.crossings + 1) for j in range(profile.crossings)]
    return hidden, [(max(k - c // 2, 0), min(k - c // 2 + c, n)) for k in centres]


def _occluders(rng, profile: MotionProfile, mesh: PreparedMesh, T_cam_obj: np.ndarray) -> tuple[np.ndarray, tuple]:
    """Per frame None or (PreparedMesh, T_cam_occ): a bar crossing the line of sight at
    OCCLUDER_DEPTH_FRAC of the object's distance, and a plate that swipes across it, covering
    the object fully on the hidden frames (its edge is on the line of sight the frame before
    and the frame after)."""
    n = len(T_cam_obj)
    hidden, crossings = event_frames(profile, n)
    centre_obj, radius = mesh.bounding_sphere
    los = se3_act(T_cam_obj, centre_obj[None])[:, 0]
    f = OCCLUDER_DEPTH_FRAC
    fr = f * radius * float(np.max(np.linalg.norm(los, axis=1) / np.sqrt(np.maximum((los ** 2).sum(1) - radius ** 2, 1e-9))))
    offsets: list[float | None] = [None] * n
    shapes: list = [None] * n
    tilt = rng.uniform(-0.4, 0.4)
    bar = PreparedMesh(trimesh.creation.box(extents=(fr * rng.uniform(0.5, 0.8), 8 * fr, 0.01)), name="bar")
    for a, b in crossings:
        gap = fr + bar.vertices[:, 0].max() + 0.002  # clear of the object at both ends
        for i in range(a, b):
            offsets[i], shapes[i] = gap * (1 - 2 * (i - a) / max(b - a - 1, 1)), bar
    if hidden.any():
        half = PLATE_COVER * fr
        plate = PreparedMesh(trimesh.creation.box(extents=(2 * half, 2 * half, 0.005)), name="plate")
        h0, h1 = np.flatnonzero(hidden)[[0, -1]]
        s = min(SLIDE_FRAMES, max(1, (n - (h1 + 1 - h0)) // 4))
        steps = np.linspace(1.3 * fr, 0.0, s) if s > 1 else np.zeros(1)
        for k, g in enumerate(steps):
            for i, sign in ((h0 - s + k, 1.0), (h1 + s - k, -1.0)):
                if 0 <= i < n:
                    offsets[i], shapes[i] = sign * (half + g), plate
        for i in range(h0, h1 + 1):
            offsets[i], shapes[i] = 0.0, plate
    out = []
    for i in range(n):
        if shapes[i] is None:
            out.append(None)
            continue
        R = align_z(los[i]) @ so3_exp([0.0, 0.0, tilt if shapes[i] is bar else 0.0])
        out.append((shapes[i], make_pose(R, f * los[i] + offsets[i] * R[:, 0])))
    return hidden, tuple(out)


# ---------------------------------------------------------------- sequences


def make_sequence(mesh: PreparedMesh, profile: MotionProfile | str, frames: int = 300, seed: int = 0, fps: float = 30.0,
                  size: tuple[int, int] = (480, 640), cfg: SceneConfig = SceneConfig(), name: str | None = None) -> RgbdSequence:
    """A sequence of `frames` frames at `fps` of `mesh` (metres) moving as `profile` (a
    MotionProfile or a PROFILES name), at (H, W) `size`, sensor noise as `cfg`; the same seed
    gives the same sequence. The trajectory is redrawn (up to 200 times) until the object
    stays in view. Raises ValueError when frames < 2 or no draw stays in view."""
    profile = PROFILES[profile] if isinstance(profile, str) else profile
    if frames < 2:
        raise ValueError(f"frames must be >= 2, got {frames}.")
    stream = zlib.crc32(profile.name.encode())
    rng = np.random.default_rng([seed, stream, frames])
    K, _ = random_camera_and_pose(rng, SampleConfig())
    K[:2, 2] = [size[1] / 2 + K[0, 2] - 320, size[0] / 2 + K[1, 2] - 240]
    for _ in range(200):
        drawn = _trajectory(rng, profile, mesh, K, size, frames, fps)
        if drawn is not None:
            break
    else:
        raise ValueError(f"no trajectory of profile {profile.name} keeps {mesh.name} in view; lower its speeds.")
    T_world_obj, T_world_cam, peaks = drawn
    T_cam_obj = se3_inverse(T_world_cam) @ T_world_obj
    hidden, occluders = _occluders(rng, profile, mesh, T_cam_obj)
    look = {"object": random_appearance(rng, len(mesh.vertices), own=mesh.appearance), "light": random_light(rng),
            "plane": Appearance(albedo_fn=plane_albedo(rng)), "occluder": random_appearance(rng, 8),  # boxes: 8 vertices
            "background": background_image(rng, max(size))[:size[0], :size[1]],
            "T_world_plane": _plane_pose(rng, T_world_obj, T_world_cam, mesh), "plane_cache": {},
            "still": bool(np.all(T_world_cam == T_world_cam[0]))}
    return RgbdSequence(name or f"{profile.name}-{mesh.name}", profile, mesh, K, tuple(size), float(fps), int(seed),
                        stream, T_cam_obj, T_world_cam, T_world_obj, hidden, occluders, peaks, cfg, look)


def _plane_pose(rng, T_world_obj: np.ndarray, T_world_cam: np.ndarray, mesh: PreparedMesh) -> np.ndarray:
    """T_world_plane: a 4 x 4 m plane behind every position of the object (normal z along the
    mean view direction, tilted at random)."""
    centre_obj, radius = mesh.bounding_sphere
    c = se3_act(T_world_obj, centre_obj[None])[:, 0]
    view = c.mean(0) - T_world_cam[:, :3, 3].mean(0)
    view /= np.linalg.norm(view)
    n = view + rng.normal(size=3) * 0.35
    n /= np.linalg.norm(n)
    if n @ view < 0.3:
        n = view
    depth = ((c - c.mean(0)) @ n).max() + radius + mesh.diameter * rng.uniform(0.05, 1.5)
    return make_pose(align_z(n), c.mean(0) + n * depth)


def profile_sources(names: Sequence[str], seed: int = 0, sources=None) -> list:
    """One distinct mesh of the zoo's validation split (bench.frames.zoo_sources) per PROFILES
    name, the same for a name whatever the others -> [MeshSource]."""
    from ..bench.frames import zoo_sources  # lazy: data must not need bench at import

    sources = sources if sources is not None else zoo_sources(registry_cache=None)
    unknown = [n for n in names if n not in PROFILES]
    if unknown:
        raise ValueError(f"unknown profiles {unknown}; choose from {list(PROFILES)}.")
    picks = np.random.default_rng([seed, MESH_TAG]).choice(len(sources), len(PROFILES), replace=False)
    order = list(PROFILES)
    return [sources[int(picks[order.index(n)])] for n in names]


def write_sequence(seq: RgbdSequence, out: Path, progress: bool = True) -> dict:
    """Write the BOP-style folder of the module docstring -> sequence.json's content (with
    render_ms: median milliseconds to render a frame)."""
    from tqdm import tqdm

    out = Path(out)
    for sub in ("rgb", "depth"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    cameras, gts, visib, times = {}, {}, [], []
    for i in tqdm(range(len(seq)), desc=seq.name, disable=not progress, file=sys.stderr):
        t0 = time.perf_counter()
        fr = seq.frame(i)
        times.append((time.perf_counter() - t0) * 1e3)
        write_frame(out, i, fr)
        cameras[str(i)] = {"cam_K": seq.K.ravel().tolist(), "depth_scale": DEPTH_SCALE_MM}
        gts[str(i)] = [{**pose_to_bop(fr.T_cam_obj), "obj_id": 1}]
        visib.append(round(fr.visib_fract, 4))
    seq.mesh.trimesh.export(out / "mesh.ply")
    hid = np.flatnonzero(seq.hidden)
    info = {"name": seq.name, "profile": dataclasses.asdict(seq.profile), "frames": len(seq), "fps": seq.fps,
            "seed": seq.seed, "size": list(seq.size), "mesh": seq.mesh.name, "mesh_units": "m",
            "diameter_m": seq.mesh.diameter, "depth_scale_mm": DEPTH_SCALE_MM, "mm_per_m": MM_PER_M,
            "hidden_frames": [int(hid[0]), int(hid[-1]) + 1] if len(hid) else None, "peaks": seq.peaks,
            "visib_fract": visib, "render_ms": float(np.median(times))}
    for name, data in (("scene_camera.json", cameras), ("scene_gt.json", gts), ("sequence.json", info)):
        (out / name).write_text(json.dumps(data, indent=1))
    return info


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m scflow2_training.data.sequence", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="folder to write (BOP-style, see the module docstring)")
    p.add_argument("--profile", choices=list(PROFILES), default="medium-object", help="motion and events")
    p.add_argument("--frames", type=int, default=300, help="frames (30 fps)")
    p.add_argument("--seed", type=int, default=0, help="seed of the mesh choice, trajectory, scene and noise")
    args = p.parse_args(argv)
    src = profile_sources([args.profile], args.seed)[0]
    info = write_sequence(make_sequence(src.mesh, args.profile, args.frames, args.seed, name=f"{args.profile}-{src.name}"), args.out)
    print(f"wrote {info['frames']} frames of {info['name']} to {args.out} ({info['render_ms']:.0f} ms a frame)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
