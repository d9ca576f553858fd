"""Noise-level benchmark of pose refiners on full 640x480 synthetic RGB-D frames of novel meshes,
and a before/after evaluation of a BOP results file.

    python -m scflow2_training.bench_noise --out benchmarks/noise_sweep [--n 40] [--seed 0]
    python -m scflow2_training.bench_noise --quick --out /tmp/ns          (CI size, < 60 s)
    python -m scflow2_training.bench_noise --iteration-sweep --out benchmarks/noise_sweep
    python -m scflow2_training.bench_noise bop --dataset DIR --results IN.csv [--out DIR]

Protocol (EVALUATION.md): for each level L the initial pose is the GT pose rotated by exactly
L degrees about a uniform random axis (pivot: object origin) and shifted by exactly L mm in a
uniform random direction (`perturb_pose`), seeded per (base seed, level, instance). Each level's
initial poses are written once as a BOP results CSV (`init_LXX.csv`) and read back, so every
method starts from identical inputs. The same synthetic frame (mesh, GT pose, clutter, sensor
noise) is used for instance i at every level, so the levels are paired.

Metrics (sdk/scflow2/metrics.py): VSD (renders at the estimate and GT with our ray caster
through integer pixel centres, full image size; test depth = the frame's noisy sensor depth;
delta 15 mm; tau 0.05..0.5 d), MSSD, MSPD (identity symmetry only: procedural / registry / user
meshes carry no symmetry annotation), ADD(-S) < 0.1 d, rotation / translation error and the
wall time of each method call. BOP AR = (AR_VSD + AR_MSSD + AR_MSPD) / 3, pooled per level.

Methods are pluggable: a dict name -> callable(frame, T_init) returning a (4, 4) pose, or a
(pose, seconds) pair when the callable reports its own time (used by chained methods that
reuse a cached first stage). Open3D is imported lazily; the ICP rows are skipped with a
warning when it is not installed.

Conventions: metres, T_cam_obj (4, 4) with x_cam = R x_obj + t, OpenCV K, pixel centres at
integer coordinates; CSVs follow the BOP results format (mm).
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import shlex
import sys
import time
import warnings
from collections import defaultdict
from dataclasses import dataclass, field, replace
from datetime import datetime
from functools import cached_property
from pathlib import Path
from typing import Callable, Sequence, Union

import cv2
import numpy as np

from scflow2.bop import BopDataset, BopEstimate, read_results_csv, write_results_csv
from scflow2.geometry.se3 import make_pose, nearest_rotation, perturb_pose, se3_act
from scflow2.metrics import (
    MSPD_REF_WIDTH_PX, MSPD_THETAS_PX, MSSD_THETAS, VSD_DELTA_M, VSD_TAUS, VSD_THETAS, add, adds,
    average_recall, match_greedy, model_symmetries, mspd, mssd, rotation_error_deg,
    sample_model_points, sphere_projections_overlap, translation_error_m, vsd,
)
from scflow2.render import Appearance, PreparedMesh, render, render_scene

from .appearance import background_image, random_appearance, random_light
from .sample import SampleConfig, random_camera_and_pose
from .scene import (
    _PLANE, SceneConfig, Observation, _add_clutter, _align_z, _plane_albedo, augment_rgb, sensor_depth,
)

LEVELS = (3, 5, 10, 20, 30, 40, 50)
QUICK_LEVELS = (5, 30)
QUICK_N = 4
DEFAULT_N = 50
DEFAULT_METHODS = ("initial", "scflow2", "icp", "gicp", "scflow2+icp")
QUICK_METHODS = ("initial", "scflow2")
ICP_METHODS = ("icp", "gicp", "scflow2+icp")
SWEEP_ITERATIONS = (1, 2, 4, 6, 8)
SWEEP_LEVEL = 30
FULL_SIZE = (480, 640)  # (H, W)
N_MODEL_POINTS = 2000
ADD_THRESHOLD = 0.1  # x diameter
DEGRADED_MARGIN = 0.05  # x diameter: "degraded" = MSSD grew by more than this
MIN_VISIB_FRACT = 0.1  # BOP19 targets: visible fraction >= 0.1
FRAME_SEED_TAG = 999_983  # frame rng = default_rng([seed, FRAME_SEED_TAG, i]); init rng = [seed, L, i]
N_BOOTSTRAP = 1000
GICP_EPSILON = 1e-3
# The paper's "Impact of pose initialization" table (BOP AR x 100, YCB-V).
PAPER_INIT_AR = {3: 92.7, 5: 83.8, 10: 64.5, 20: 35.0, 30: 17.6, 40: 7.8, 50: 3.5}
PAPER_REFINED_AR = {3: 91.6, 5: 91.5, 10: 91.5, 20: 90.8, 30: 88.6, 40: 83.2, 50: 70.7}
# EVALUATION.md: the same protocol on YCB-V-like synthetic objects gives this initial AR.
PROTOCOL_CHECK_AR = {3: 93.4, 5: 83.6, 10: 64.0, 20: 32.6, 30: 15.0, 40: 5.6, 50: 1.4}
LMO_NAMES = {1: "ape", 5: "can", 6: "cat", 8: "driller", 9: "duck", 10: "eggbox", 11: "glue", 12: "holepuncher"}
LMO_SYMMETRIC = {10: "eggbox", 11: "glue"}  # symmetric in BOP's LM-O models_info (not in this file's)

PoseOut = Union[np.ndarray, tuple]
Method = Callable[["Frame", np.ndarray], PoseOut]


# ---------------------------------------------------------------- meshes


@dataclass
class MeshSource:
    """A mesh to draw frames from: built lazily (procedural meshes are regenerated from a seed).

    name: unique name; obj_id: id written to the CSVs; build: -> PreparedMesh (metres)."""

    name: str
    obj_id: int
    build: Callable[[], PreparedMesh]
    _mesh: PreparedMesh | None = field(default=None, repr=False)
    _points: np.ndarray | None = field(default=None, repr=False)

    @property
    def mesh(self) -> PreparedMesh:
        if self._mesh is None:
            self._mesh = self.build()
        return self._mesh

    @property
    def points(self) -> np.ndarray:
        """(N_MODEL_POINTS, 3) points uniform on the surface, seed 0 (metres)."""
        if self._points is None:
            self._points = sample_model_points(self.mesh.trimesh, N_MODEL_POINTS, seed=0)
        return self._points


def zoo_sources(n_procedural: int = 2000, zoo_seed: int = 0, registry_cache: Path | None = Path("cache/meshes")) -> list[MeshSource]:
    """The validation split of the training zoo (`train.build_zoo`): meshes the model has never
    seen, including a held-out family; registry meshes join when the cache exists."""
    from .meshes import build_mesh
    from .train import build_zoo  # imports torch (only for the split definition)

    cache = registry_cache if registry_cache is not None and Path(registry_cache).exists() else None
    _, val = build_zoo(n_procedural, zoo_seed, cache)
    return [MeshSource(e.name, k + 1, (lambda e=e: PreparedMesh(build_mesh(e), name=e.name, diameter=e.diameter_m)))
            for k, e in enumerate(val)]


def file_sources(paths: Sequence[str | Path], units: str = "m") -> list[MeshSource]:
    """User mesh files (metres, or millimetres with units='mm')."""
    return [MeshSource(Path(p).stem, k + 1, (lambda p=p: PreparedMesh(Path(p), units=units, name=Path(p).stem)))
            for k, p in enumerate(paths)]


# ---------------------------------------------------------------- full-frame scenes


def _object_pixels_full(obj: PreparedMesh, T: np.ndarray, K: np.ndarray, size: tuple[int, int]) -> int:
    """Image pixels the object covers unoccluded (grid estimate at 1/4 resolution)."""
    A = np.diag([0.25, 0.25, 1.0])
    A[:2, 2] = 0.125 - 0.5
    h, w = size
    return int(render(obj, A @ K, T, (h // 4, w // 4)).mask.sum() * 16)


def sensor_depth_full(rng: np.random.Generator, depth: np.ndarray, instance: np.ndarray, cfg: SceneConfig,
                      centre_uv: np.ndarray, object_px: float) -> np.ndarray:
    """depth: (H, W) metres of any aspect -> sensor depth as `scene.sensor_depth` (noise,
    quantisation, edge dropout), with its holes placed as in a training crop: 1-3 discs of
    radius 2 .. object_px / 10 centred in the object_px square around centre_uv, plus salt
    dropout. (`scene.sensor_depth` draws holes on a square image of side depth.shape[0].)"""
    d = sensor_depth(rng, depth, instance, replace(cfg, p_holes=0.0))
    valid = d > 0
    if rng.uniform() < cfg.p_holes:
        h, w = d.shape
        side = max(int(object_px), 8)
        yy, xx = np.ogrid[:h, :w]
        for _ in range(rng.integers(1, 4)):
            cx, cy = centre_uv + rng.uniform(-side / 2, side / 2, 2)
            r = rng.integers(2, max(3, side // 10))
            valid &= (yy - cy) ** 2 + (xx - cx) ** 2 > r * r
        valid &= rng.uniform(size=d.shape) > rng.uniform(0, 0.05)
    return np.where(valid, d, 0.0).astype(np.float32)


def render_full_observation(
    rng: np.random.Generator,
    obj: PreparedMesh,
    obj_appearance: Appearance,
    T_cam_obj: np.ndarray,
    K: np.ndarray,
    size: tuple[int, int] = FULL_SIZE,
    cfg: SceneConfig = SceneConfig(),
    distractors: Sequence[tuple[PreparedMesh, Appearance]] = (),
) -> Observation:
    """`scene.render_observation` at a full (H, W) frame: object at T_cam_obj, support plane,
    occluders, distractors, light, background, RGB augmentation and sensor depth noise. The
    scene generator's own function assumes a square crop (background, coverage estimate and
    holes); this version reuses its pieces at any image size. Returns an `Observation` of
    (H, W) arrays."""
    h, w = size
    diameter = obj.diameter
    items = [(obj, T_cam_obj, obj_appearance)]
    if rng.uniform() < cfg.p_plane:  # as scene.render_observation: a plane behind the object
        view = T_cam_obj[:3, 3] / np.linalg.norm(T_cam_obj[:3, 3])
        n = view + rng.normal(size=3) * 0.35
        n /= np.linalg.norm(n)
        if n @ view < 0.3:
            n = view
        c = T_cam_obj[:3, 3] + n * (diameter / 2 + diameter * rng.uniform(0.05, 1.5))
        items.append((_PLANE, make_pose(_align_z(n), c), Appearance(albedo_fn=_plane_albedo(rng))))
    light = random_light(rng)
    alone = _object_pixels_full(obj, T_cam_obj, K, size)
    n_occ = rng.integers(1, cfg.max_occluders + 1) if rng.uniform() < cfg.p_occluder else 0
    base = list(items)
    for attempt in range(4):
        items = list(base)
        _add_clutter(rng, items, T_cam_obj, diameter, n_occ, distractors if attempt < 3 else (), cfg)
        r = render_scene(items, K, (h, w), light=light, background=0.0)
        visible = r.instance == 0
        occlusion = float(np.clip(1.0 - visible.sum() / max(alone, 1), 0.0, 1.0))
        if occlusion <= cfg.max_occlusion:
            break
        n_occ = max(n_occ - 1, 0)
    bg = background_image(rng, max(h, w))[:h, :w]
    rgb = np.where(r.mask[..., None], r.rgb, bg)
    depth = np.where(r.mask, r.depth, 0.0).astype(np.float32)
    t = T_cam_obj[:3, 3]
    centre_uv = (K @ t)[:2] / t[2]
    object_px = K[0, 0] * diameter / t[2]
    return Observation(augment_rgb(rng, rgb), sensor_depth_full(rng, depth, r.instance, cfg, centre_uv, object_px),
                       visible, depth, float(occlusion))


@dataclass(eq=False)
class Frame:
    """One synthetic RGB-D frame with one annotated object.

    rgb: (H, W, 3) uint8; depth: (H, W) float32 sensor Z metres (0 = none); K: (3, 3);
    T_gt: (4, 4) metres; points: (N, 3) uniform surface samples (object frame, metres);
    symmetries: (M, 4, 4) (identity only here); visib_fract: visible / unoccluded pixels."""

    index: int
    name: str
    obj_id: int
    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    mesh: PreparedMesh
    T_gt: np.ndarray
    points: np.ndarray
    symmetries: np.ndarray
    occlusion: float
    visib_fract: float

    @property
    def size(self) -> tuple[int, int]:
        return self.depth.shape[:2]

    @property
    def diameter(self) -> float:
        return float(self.mesh.diameter)

    def render_depth(self, T: np.ndarray) -> np.ndarray:
        """(H, W) float32 Z metres of the model alone at pose T."""
        return render(self.mesh, self.K, T, self.size).depth

    @cached_property
    def gt_depth(self) -> np.ndarray:
        return self.render_depth(self.T_gt)


def make_frame(rng: np.random.Generator, sources: Sequence[MeshSource], index: int,
               cfg: SampleConfig = SampleConfig(), size: tuple[int, int] = FULL_SIZE) -> Frame:
    """A full frame of a mesh drawn from `sources` at a random camera (f 500-650 px) and GT pose
    (z 0.35-1.1 m), with a distractor (another source, 40 %). Redrawn (up to 8 times) while
    less than 10 % of the object is visible or it covers fewer than 100 pixels."""
    src = sources[int(rng.integers(len(sources)))]
    j = int(rng.integers(len(sources)))
    mesh = src.mesh
    for _ in range(8):
        K, T_gt = random_camera_and_pose(rng, cfg)
        app = random_appearance(rng, len(mesh.vertices), own=mesh.appearance)
        distractors = []
        if sources[j] is not src:
            other = sources[j].mesh
            distractors = [(other, random_appearance(rng, len(other.vertices)))]
        obs = render_full_observation(rng, mesh, app, T_gt, K, size, cfg.scene, distractors)
        alone = max(_object_pixels_full(mesh, T_gt, K, size), 1)
        visib = float(min(obs.visible.sum() / alone, 1.0))
        if visib >= MIN_VISIB_FRACT and obs.visible.sum() >= 100:
            break
    return Frame(index, src.name, src.obj_id, obs.rgb, obs.depth, K, mesh, T_gt, src.points, np.eye(4)[None],
                 obs.occlusion, visib)


def make_frames(sources: Sequence[MeshSource], n: int, seed: int, progress: bool = True) -> list[Frame]:
    """n frames; frame i from np.random.default_rng([seed, FRAME_SEED_TAG, i])."""
    from tqdm import tqdm

    return [make_frame(np.random.default_rng([seed, FRAME_SEED_TAG, i]), sources, i)
            for i in tqdm(range(n), desc="frames", disable=not progress, file=sys.stderr)]


# ---------------------------------------------------------------- initial poses


def initial_poses(frames: Sequence[Frame], level: float, seed: int) -> list[np.ndarray]:
    """perturb_pose(T_gt, L deg, L mm) with rng np.random.default_rng([seed, L, i]) per instance."""
    return [perturb_pose(f.T_gt, float(level), level / 1000.0, np.random.default_rng([seed, int(level), f.index]))
            for f in frames]


def _estimates(frames: Sequence[Frame], poses: Sequence[np.ndarray], times: Sequence[float] | None = None) -> list[BopEstimate]:
    times = times if times is not None else [-1.0] * len(frames)
    return [BopEstimate(0, f.index, f.obj_id, 1.0, np.asarray(T, np.float64), float(t)) for f, T, t in zip(frames, poses, times)]


def write_initial_csv(path: Path, frames: Sequence[Frame], level: float, seed: int) -> list[np.ndarray]:
    """Write the level's initial poses as a BOP results CSV (scene 0, im_id = instance, obj_id =
    mesh id), read it back and return the poses read (identical floats: bop.py round-trips)."""
    write_results_csv(path, _estimates(frames, initial_poses(frames, level, seed)))
    rows = read_results_csv(path)
    by_im = {r.im_id: r.T_cam_obj for r in rows}
    return [np.array(by_im[f.index]) for f in frames]


# ---------------------------------------------------------------- methods


def initial_method(frame: Frame, T0: np.ndarray) -> PoseOut:
    """The 'initial' row: the initial pose itself, zero time."""
    return np.asarray(T0, np.float64), 0.0


class Scflow2Method:
    """scflow2 PoseRefiner (bundled default model or model_dir), refine() on the full frame.
    The last few results are cached by (frame, T0) so that a chained method ('scflow2+icp')
    reuses them and reports their time."""

    def __init__(self, model_dir: str | Path | None = None, iterations: int | None = None, threads: int | None = None,
                 refiner=None):
        from scflow2 import PoseRefiner, default_model_dir

        self.model_dir = Path(model_dir) if model_dir is not None else default_model_dir()
        self.refiner = refiner if refiner is not None else PoseRefiner.from_onnx(self.model_dir, threads=threads)
        self.iterations = iterations
        self._memo: dict = {}

    def __call__(self, frame: Frame, T0: np.ndarray) -> PoseOut:
        key = (id(frame), np.asarray(T0, np.float64).tobytes(), self.iterations)
        if key not in self._memo:
            t0 = time.perf_counter()
            res = self.refiner.refine(frame.rgb, frame.depth, frame.K, frame.mesh, T0, iterations=self.iterations)
            dt = time.perf_counter() - t0
            if len(self._memo) > 32:
                self._memo.clear()
            self._memo[key] = (res.pose, dt)
        return self._memo[key]


def sensor_sigma_m(z_m: float, cfg: SceneConfig = SceneConfig()) -> float:
    """Nominal sensor depth noise sigma at depth z (the scene generator's model)."""
    return math.sqrt((cfg.depth_noise_rel * z_m) ** 2 + cfg.depth_noise_abs_m ** 2 + cfg.depth_quant_m ** 2 / 12)


class IcpMethod:
    """The strong Open3D ICP recipe of EVALUATION.md.

    Model points: visible at the initial pose (render at T0, back-project, rendered normals).
    Scene points: observed depth inside the render mask dilated by `dilate_frac` x the projected
    diameter, gated by |z - z_init| < diameter, normals estimated (KNN) and oriented to the
    camera. Source = model, target = scene; kind 'point_to_plane' (robust Tukey kernel,
    k = tukey_sigmas x sensor sigma at the object's depth, or tukey_k_m) or 'gicp' (Open3D's
    generalized ICP, same kernel). Coarse to fine max correspondence distances `distances_m`,
    `iterations` each. Returns T_icp @ T0."""

    def __init__(self, kind: str = "point_to_plane", distances_m: Sequence[float] = (0.02, 0.01, 0.005),
                 iterations: int = 30, tukey_sigmas: float = 2.5, tukey_k_m: float | None = None,
                 dilate_frac: float = 0.25, max_model_points: int = 3000, max_scene_points: int = 8000,
                 gicp_kernel_scale: float = 1.0):
        import open3d as o3d  # lazy: optional dependency (needs libusb-1.0-0)

        if kind not in ("point_to_plane", "gicp"):
            raise ValueError(f"kind must be 'point_to_plane' or 'gicp', got {kind!r}")
        self.o3d, self.kind = o3d, kind
        self.distances_m, self.iterations = tuple(distances_m), int(iterations)
        self.tukey_sigmas, self.tukey_k_m = tukey_sigmas, tukey_k_m
        self.dilate_frac, self.max_model_points, self.max_scene_points = dilate_frac, max_model_points, max_scene_points
        self.gicp_kernel_scale = gicp_kernel_scale

    @staticmethod
    def _subsample(n: int, cap: int) -> np.ndarray:
        return np.arange(n) if n <= cap else np.linspace(0, n - 1, cap).round().astype(int)

    def __call__(self, frame: Frame, T0: np.ndarray) -> PoseOut:
        o3d, reg = self.o3d, self.o3d.pipelines.registration
        T0 = np.asarray(T0, np.float64)
        K, (h, w), diam = frame.K, frame.size, frame.diameter
        r = render(frame.mesh, K, T0, (h, w))
        if r.mask.sum() < 10:
            return T0
        model = se3_act(T0, r.xyz_obj[r.mask])
        model_n = r.normals_cam[r.mask].astype(np.float64)
        keep = self._subsample(len(model), self.max_model_points)
        model, model_n = model[keep], model_n[keep]
        proj_px = K[0, 0] * diam / max(T0[2, 3], 1e-3)
        k = max(3, int(round(self.dilate_frac * proj_px)))
        region = cv2.dilate(r.mask.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1))) > 0
        z = frame.depth
        sel = region & (z > 0) & (np.abs(z - T0[2, 3]) < diam)
        v, u = np.nonzero(sel)
        if len(u) < 10:
            return T0
        keep = self._subsample(len(u), self.max_scene_points)
        u, v = u[keep], v[keep]
        zz = z[v, u].astype(np.float64)
        scene = (np.stack([u, v, np.ones_like(u)], 1).astype(np.float64) @ np.linalg.inv(K).T) * zz[:, None]
        src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model))
        src.normals = o3d.utility.Vector3dVector(model_n)
        tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scene))
        tgt.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(20))
        tgt.orient_normals_towards_camera_location(np.zeros(3))
        k_tukey = self.tukey_k_m if self.tukey_k_m is not None else self.tukey_sigmas * sensor_sigma_m(T0[2, 3])
        loss = reg.TukeyLoss(k=k_tukey)
        if self.kind == "gicp":
            # no precomputed covariances: Open3D builds plane-like ones from the normals,
            # eigenvalues (1, 1, eps): a normal offset d has Mahalanobis length d / sqrt(2 eps)
            loss = reg.TukeyLoss(k=k_tukey * self.gicp_kernel_scale / math.sqrt(2 * GICP_EPSILON))
            est = reg.TransformationEstimationForGeneralizedICP(GICP_EPSILON, loss)
        else:
            est = reg.TransformationEstimationPointToPlane(loss)
        T = np.eye(4)
        for dist in self.distances_m:
            crit = reg.ICPConvergenceCriteria(max_iteration=self.iterations)
            if self.kind == "gicp":
                res = reg.registration_generalized_icp(src, tgt, dist, T, est, crit)
            else:
                res = reg.registration_icp(src, tgt, dist, T, est, crit)
            T = np.asarray(res.transformation)
        return T @ T0


def chain(first: Method, second: Method) -> Method:
    """A method that runs `second` from `first`'s output; time = both (first's own report
    when it gives one, e.g. a cached scflow2 result)."""

    def run(frame: Frame, T0: np.ndarray) -> PoseOut:
        t0 = time.perf_counter()
        out1 = first(frame, T0)
        P1, t1 = out1 if isinstance(out1, tuple) else (out1, time.perf_counter() - t0)
        t2 = time.perf_counter()
        out2 = second(frame, P1)
        P2, dt2 = out2 if isinstance(out2, tuple) else (out2, time.perf_counter() - t2)
        return P2, t1 + dt2

    return run


def build_methods(names: Sequence[str], model_dir: str | Path | None = None, iterations: int | None = None,
                  icp_kwargs: dict | None = None) -> dict[str, Method]:
    """Standard methods by name: initial, scflow2, icp, gicp, scflow2+icp. ICP rows are
    skipped with a warning when open3d cannot be imported."""
    unknown = [n for n in names if n not in DEFAULT_METHODS]
    if unknown:
        raise ValueError(f"unknown methods {unknown}; choose from {list(DEFAULT_METHODS)} (or pass callables)")
    out: dict[str, Method] = {}
    sf = None
    icp_ok = True
    if any(n in ICP_METHODS for n in names):
        try:
            import open3d  # noqa: F401
        except ImportError as exc:
            icp_ok = False
            msg = (f"open3d is not importable ({exc}); skipping rows "
                   f"{[n for n in names if n in ICP_METHODS]}. Install: apt-get install -y libusb-1.0-0; pip install open3d")
            warnings.warn(msg, stacklevel=2)
            print(f"warning: {msg}", file=sys.stderr)
    for n in names:
        if n == "initial":
            out[n] = initial_method
        elif n in ("scflow2", "scflow2+icp"):
            if n == "scflow2+icp" and not icp_ok:
                continue
            sf = sf or Scflow2Method(model_dir, iterations)
            out[n] = sf if n == "scflow2" else chain(sf, IcpMethod("point_to_plane", **(icp_kwargs or {})))
        elif n in ("icp", "gicp") and icp_ok:
            out[n] = IcpMethod("point_to_plane" if n == "icp" else "gicp", **(icp_kwargs or {}))
    return out


# ---------------------------------------------------------------- metrics


def evaluate_pose(frame: Frame, T_est: np.ndarray) -> dict:
    """Per-instance errors of T_est against frame.T_gt: vsd (10,) per tau, mssd_m (raw, no
    diameter shortcut), mspd_px, add_m, adds_m, add_s_m (ADD-S if the object has symmetries,
    else ADD), rot_err_deg, trans_err_m."""
    T_est = np.asarray(T_est, np.float64)
    diam, syms, pts = frame.diameter, frame.symmetries, frame.points
    if sphere_projections_overlap(T_est, frame.T_gt, 0.5 * diam) and T_est[2, 3] > 0:
        e_vsd = vsd(frame.render_depth(T_est), frame.gt_depth, frame.depth, frame.K, diam)
    else:
        e_vsd = np.ones(len(VSD_TAUS))
    sym = len(syms) > 1
    a = add(pts, T_est, frame.T_gt)
    a_s = adds(pts, T_est, frame.T_gt)
    return {
        "vsd": [float(x) for x in e_vsd],
        "mssd_m": mssd(pts, T_est, frame.T_gt, syms),
        "mspd_px": mspd(pts, frame.K, T_est, frame.T_gt, syms),
        "add_m": a, "adds_m": a_s, "add_s_m": a_s if sym else a,
        "rot_err_deg": rotation_error_deg(T_est, frame.T_gt),
        "trans_err_m": translation_error_m(T_est, frame.T_gt),
    }


def instance_ar(rec: dict, diameter: float, width: int = FULL_SIZE[1]) -> float:
    """The per-instance contribution to BOP AR: (mean VSD, MSSD, MSPD correctness) / 3."""
    v = np.mean(np.asarray(rec["vsd"])[:, None] < VSD_THETAS[None, :])
    m_err = math.inf if rec["trans_err_m"] >= diameter else rec["mssd_m"]
    m = np.mean(m_err < MSSD_THETAS * diameter)
    p = np.mean(rec["mspd_px"] < MSPD_THETAS_PX * width / MSPD_REF_WIDTH_PX)
    return float((v + m + p) / 3)


def aggregate(records: Sequence[dict], init_records: Sequence[dict] | None = None, width: int = FULL_SIZE[1],
              seed: int = 0) -> dict:
    """records: evaluate_pose dicts + 'diameter', 'time_s' (+ 'failed'); init_records: the same
    instances at the initial pose (improved / degraded rates) -> the aggregate numbers (AR in
    [0, 1], rates in [0, 1], errors in deg / mm, time in ms)."""
    diam = np.array([r["diameter"] for r in records])
    trans = np.array([r["trans_err_m"] for r in records])
    mssd_raw = np.array([r["mssd_m"] for r in records])
    mssd_rec = np.where(trans >= diam, np.inf, mssd_raw)  # the toolkit's shortcut
    ar = average_recall(np.array([r["vsd"] for r in records]), mssd_rec,
                        np.array([r["mspd_px"] for r in records]), diam, width)
    per = np.array([instance_ar(r, d, width) for r, d in zip(records, diam)])
    rng = np.random.default_rng(seed)
    boot = per[rng.integers(len(per), size=(N_BOOTSTRAP, len(per)))].mean(1)
    out = {
        "n": len(records), "ar": ar.ar, "ar_vsd": ar.ar_vsd, "ar_mssd": ar.ar_mssd, "ar_mspd": ar.ar_mspd,
        "ar_ci95": [float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))],
        "add_recall": float(np.mean(np.array([r["add_s_m"] for r in records]) < ADD_THRESHOLD * diam)),
        "median_rot_err_deg": float(np.median([r["rot_err_deg"] for r in records])),
        "median_trans_err_mm": float(np.median(trans) * 1000),
        "median_time_ms": float(np.median([r["time_s"] for r in records]) * 1000),
        "failures": int(sum(bool(r.get("failed")) for r in records)),
    }
    if init_records is not None:
        m0 = np.array([r["mssd_m"] for r in init_records])
        out["improved"] = float(np.mean(mssd_raw < m0))
        out["degraded"] = float(np.mean(mssd_raw > m0 + DEGRADED_MARGIN * diam))
    return out


def _call(method: Method, frame: Frame, T0: np.ndarray, name: str) -> tuple[np.ndarray, float, bool]:
    """Run one method; a method that raises (or returns a non-finite pose) counts as returning
    the initial pose, flagged 'failed'."""
    t0 = time.perf_counter()
    try:
        out = method(frame, np.array(T0))
        P, dt = out if isinstance(out, tuple) else (out, time.perf_counter() - t0)
        P = np.asarray(P, np.float64)
        if P.shape != (4, 4) or not np.all(np.isfinite(P)):
            raise ValueError(f"returned {P.shape} / non-finite pose")
        return P, float(dt), False
    except Exception as exc:  # a benchmark keeps going; the failure is counted and reported
        warnings.warn(f"{name} failed on instance {frame.index}: {type(exc).__name__}: {exc}", stacklevel=2)
        return np.asarray(T0, np.float64), time.perf_counter() - t0, True


# ---------------------------------------------------------------- the sweep


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name.replace("+", "_plus_"))


def run_sweep(frames: Sequence[Frame], methods: dict[str, Method], levels: Sequence[float] = LEVELS, seed: int = 0,
              out: Path | None = None, progress: bool = True) -> dict:
    """Evaluate every method at every level on the same frames and initial poses. Writes
    init_LXX.csv (and estimates/<method>_LXX.csv) into `out` when given. -> {"aggregates":
    {method: {level: {...}}}, "instances": [per-instance records]}."""
    from tqdm import tqdm

    records: list[dict] = []
    agg: dict[str, dict[str, dict]] = {m: {} for m in methods}
    bar = tqdm(total=len(levels) * len(frames), desc="sweep", disable=not progress, file=sys.stderr)
    for L in levels:
        if out is not None:
            T0s = write_initial_csv(Path(out) / f"init_L{int(L):02d}.csv", frames, L, seed)
        else:
            T0s = initial_poses(frames, L, seed)
        per_method: dict[str, list[dict]] = defaultdict(list)
        poses: dict[str, list[np.ndarray]] = defaultdict(list)
        init_recs = []
        for f, T0 in zip(frames, T0s):
            r0 = {**evaluate_pose(f, T0), "diameter": f.diameter, "time_s": 0.0}
            init_recs.append(r0)
            for name, method in methods.items():
                if method is initial_method:
                    P, dt, failed = np.asarray(T0), 0.0, False
                    rec = dict(r0)
                else:
                    P, dt, failed = _call(method, f, T0, name)
                    rec = {**evaluate_pose(f, P), "diameter": f.diameter, "time_s": dt}
                rec.update(method=name, level=L, instance=f.index, mesh=f.name, failed=failed,
                           ar=instance_ar(rec, f.diameter, f.size[1]))
                per_method[name].append(rec)
                poses[name].append((P, dt))
                records.append(rec)
            bar.update(1)
        for name in methods:
            agg[name][str(L)] = aggregate(per_method[name], init_recs, frames[0].size[1] if frames else 640, seed)
            if out is not None:
                write_results_csv(Path(out) / "estimates" / f"{_slug(name)}_L{int(L):02d}.csv",
                                  _estimates(frames, [p for p, _ in poses[name]], [t for _, t in poses[name]]))
    bar.close()
    return {"aggregates": agg, "instances": records}


def run_iteration_sweep(frames: Sequence[Frame], level: float = SWEEP_LEVEL, iterations: Sequence[int] = SWEEP_ITERATIONS,
                        model_dir: str | Path | None = None, seed: int = 0, out: Path | None = None,
                        progress: bool = True) -> dict:
    """AR and median time of scflow2 vs its iteration count, at one noise level (plus the
    'initial' row as iterations = 0)."""
    from scflow2 import PoseRefiner, default_model_dir

    refiner = PoseRefiner.from_onnx(Path(model_dir) if model_dir is not None else default_model_dir())
    methods: dict[str, Method] = {"initial": initial_method}
    for k in iterations:
        methods[f"scflow2 x{k}"] = Scflow2Method(model_dir, k, refiner=refiner)
    res = run_sweep(frames, methods, (level,), seed, out, progress)
    rows = {0: res["aggregates"]["initial"][str(level)]}
    for k in iterations:
        rows[int(k)] = res["aggregates"][f"scflow2 x{k}"][str(level)]
    return {"level": level, "rows": {str(k): v for k, v in rows.items()}, "instances": res["instances"]}


# ---------------------------------------------------------------- reports


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def _header(meta: dict) -> str:
    return (f"Command: `{meta['command']}`  \n"
            f"Date: {meta['date']}; model: `{meta['model']}` (iterations: {meta['iterations']}); "
            f"n = {meta['n']} per level; seed {meta['seed']}; meshes: {meta['meshes']}; "
            f"wall time {meta['wall_s']:.0f} s; peak memory {meta['peak_rss_mib']:.0f} MiB (ru_maxrss)")


def sanity_lines(agg_initial: dict) -> list[str]:
    """The 'initial' row next to the paper's Initialization row (and EVALUATION.md's check)."""
    levels = [L for L in LEVELS if str(L) in agg_initial]
    lines = ["| | " + " | ".join(f"L{L}" for L in levels) + " |", "|---|" + "---|" * len(levels)]
    lines.append("| initial (this run) | " + " | ".join(_pct(agg_initial[str(L)]["ar"]) for L in levels) + " |")
    lines.append("| paper Initialization (YCB-V) | " + " | ".join(f"{PAPER_INIT_AR[L]:.1f}" for L in levels) + " |")
    lines.append("| difference | " + " | ".join(f"{100 * agg_initial[str(L)]['ar'] - PAPER_INIT_AR[L]:+.1f}" for L in levels) + " |")
    lines.append("| EVALUATION.md check (YCB-V-like synthetic) | " + " | ".join(f"{PROTOCOL_CHECK_AR[L]:.1f}" for L in levels) + " |")
    return lines


def write_sweep_report(out: Path, res: dict, meta: dict) -> None:
    """noise_sweep.md / .json / .png."""
    out = Path(out)
    agg = res["aggregates"]
    levels = meta["levels"]
    lines = ["# Noise-level sweep (BOP AR x 100, synthetic 640x480 RGB-D, novel meshes)", "", _header(meta), ""]
    lines += ["| method | " + " | ".join(f"L{L}" for L in levels) + " |", "|---|" + "---|" * len(levels)]
    for m in agg:
        lines.append(f"| {m} | " + " | ".join(_pct(agg[m][str(L)]["ar"]) for L in levels) + " |")
    lines.append("| *paper refined (real YCB-V)* | " + " | ".join(
        f"*{PAPER_REFINED_AR[L]:.1f}*" if L in PAPER_REFINED_AR else "" for L in levels) + " |")
    if "initial" in agg:
        lines += ["", "Sanity check: the 'initial' row against the paper's Initialization row "
                  "(same protocol; our meshes, sizes and distances differ from YCB-V, and n is small, so a few points "
                  "of difference are expected — see the 95 % bootstrap intervals below):", ""]
        lines += sanity_lines(agg["initial"])
    lines += ["", "All aggregates per (method, level): AR and its components x 100 with a 95 % bootstrap interval "
              "of AR; ADD(-S) < 0.1 d recall (%); median rotation (deg) / translation (mm) error; improved = MSSD "
              "smaller than the initial pose's, degraded = MSSD grew by more than 0.05 d (%); median wall time "
              "per pose (ms); failures = calls that raised (counted as returning the initial pose).", ""]
    lines += ["| method | level | AR | AR 95% CI | AR_VSD | AR_MSSD | AR_MSPD | ADD(-S)<0.1d | med rot (deg) | "
              "med trans (mm) | improved | degraded | time (ms) | failures |", "|---|" + "---|" * 13]
    for m in agg:
        for L in levels:
            a = agg[m][str(L)]
            lo, hi = a["ar_ci95"]
            lines.append(f"| {m} | {L} | {_pct(a['ar'])} | {_pct(lo)}-{_pct(hi)} | {_pct(a['ar_vsd'])} | "
                         f"{_pct(a['ar_mssd'])} | {_pct(a['ar_mspd'])} | {_pct(a['add_recall'])} | "
                         f"{a['median_rot_err_deg']:.2f} | {a['median_trans_err_mm']:.1f} | {_pct(a.get('improved', 0))} | "
                         f"{_pct(a.get('degraded', 0))} | {a['median_time_ms']:.0f} | {a['failures']} |")
    lines += ["", "Notes: L = initial error of exactly L deg and L mm (EVALUATION.md protocol; inputs in "
              "`init_LXX.csv`, outputs in `estimates/`). VSD: renders through integer pixel centres (the BOP "
              "toolkit samples at +0.5 px; ~0.002 difference), test depth = the frame's noisy sensor depth, "
              "delta 15 mm, tau 0.05-0.5 d. MSSD / MSPD / ADD on "
              f"{N_MODEL_POINTS} points uniform on the surface; no symmetries (identity only) for these meshes. "
              "Times are wall-clock on this machine under `nice` with other jobs running."]
    if meta.get("skipped"):
        lines += ["", f"Skipped rows: {meta['skipped']}"]
    (out / "noise_sweep.md").write_text("\n".join(lines) + "\n")
    (out / "noise_sweep.json").write_text(json.dumps({"meta": meta, "paper_init_ar": PAPER_INIT_AR,
                                                       "paper_refined_ar": PAPER_REFINED_AR, **res}, indent=1))
    _plot_sweep(out / "noise_sweep.png", agg, levels, meta)


def _plot_sweep(path: Path, agg: dict, levels: Sequence[float], meta: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for m in agg:
        y = [100 * agg[m][str(L)]["ar"] for L in levels]
        lo = [100 * agg[m][str(L)]["ar_ci95"][0] for L in levels]
        hi = [100 * agg[m][str(L)]["ar_ci95"][1] for L in levels]
        (line,) = ax.plot(levels, y, marker="o", label=m)
        ax.fill_between(levels, lo, hi, color=line.get_color(), alpha=0.12)
    pl = [L for L in levels if L in PAPER_INIT_AR]
    ax.plot(pl, [PAPER_INIT_AR[L] for L in pl], "k--", lw=1, label="paper init (YCB-V)")
    ax.plot(pl, [PAPER_REFINED_AR[L] for L in pl], "k:", lw=1, label="paper refined (YCB-V)")
    ax.set_xlabel("noise level L (deg and mm)")
    ax.set_ylabel("BOP AR (x100)")
    ax.set_ylim(0, 100)
    ax.set_title(f"Noise sweep, n={meta['n']} per level")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_iteration_report(out: Path, res: dict, meta: dict) -> None:
    """iteration_sweep.md / .json / .png."""
    out = Path(out)
    rows = res["rows"]
    lines = [f"# scflow2 iteration sweep at L{res['level']} (BOP AR x 100)", "", _header(meta), "",
             "| iterations | AR | AR 95% CI | AR_VSD | AR_MSSD | AR_MSPD | ADD(-S)<0.1d | med rot (deg) | med trans (mm) | "
             "improved | degraded | median time (ms) |", "|---|" + "---|" * 11]
    for k, a in rows.items():
        lo, hi = a["ar_ci95"]
        lines.append(f"| {'0 (initial)' if k == '0' else k} | {_pct(a['ar'])} | {_pct(lo)}-{_pct(hi)} | {_pct(a['ar_vsd'])} | "
                     f"{_pct(a['ar_mssd'])} | {_pct(a['ar_mspd'])} | {_pct(a['add_recall'])} | {a['median_rot_err_deg']:.2f} | "
                     f"{a['median_trans_err_mm']:.1f} | {_pct(a.get('improved', 0))} | {_pct(a.get('degraded', 0))} | "
                     f"{a['median_time_ms']:.0f} |")
    lines += ["", f"Inputs: the frames and initial poses of the noise sweep with the same --seed and meshes (identical to its "
              f"`init_L{int(res['level']):02d}.csv`). Iterations = 0 is the initial pose. Times are wall-clock per pose "
              "(refine() on the full frame, crop and render included)."]
    (out / "iteration_sweep.md").write_text("\n".join(lines) + "\n")
    (out / "iteration_sweep.json").write_text(json.dumps({"meta": meta, **res}, indent=1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ks = [int(k) for k in rows]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(ks, [100 * rows[str(k)]["ar"] for k in ks], "o-", label="AR")
    ax.set_xlabel("scflow2 iterations (0 = initial pose)")
    ax.set_ylabel("BOP AR (x100)")
    ax2 = ax.twinx()
    ax2.plot(ks, [rows[str(k)]["median_time_ms"] for k in ks], "s--", color="tab:red", label="median time")
    ax2.set_ylabel("median time per pose (ms)", color="tab:red")
    ax.set_title(f"Iteration sweep at L{res['level']}, n={meta['n']}")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "iteration_sweep.png", dpi=120)
    plt.close(fig)


# ---------------------------------------------------------------- CLI


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def parse_args(argv: Sequence[str] | None = None, prog: str | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("benchmarks/noise_sweep"), help="output folder")
    p.add_argument("--n", type=int, default=None, help=f"instances per level (default {DEFAULT_N}; --quick {QUICK_N})")
    p.add_argument("--seed", type=int, default=0, help="base seed of frames and initial poses")
    p.add_argument("--levels", type=float, nargs="+", default=None, help=f"noise levels, deg = mm (default {LEVELS})")
    p.add_argument("--methods", nargs="+", default=None, choices=DEFAULT_METHODS, help="rows (default: all)")
    p.add_argument("--model", type=Path, default=None, help="scflow2 model folder (default: the bundled model)")
    p.add_argument("--iterations", type=int, default=None, help="scflow2 iterations (default: the model's)")
    p.add_argument("--meshes", nargs="+", default=None, help="mesh files to use instead of the validation zoo")
    p.add_argument("--mesh-units", choices=("m", "mm"), default="m", help="units of --meshes")
    p.add_argument("--zoo", type=int, default=2000, help="procedural zoo size of build_zoo (as in training)")
    p.add_argument("--zoo-seed", type=int, default=0, help="zoo seed of build_zoo (as in training)")
    p.add_argument("--registry-cache", type=Path, default=Path("cache/meshes"), help="registry mesh cache (optional)")
    p.add_argument("--icp-tukey-k-mm", type=float, default=None, help="fixed Tukey k (default 2.5 x sensor sigma)")
    p.add_argument("--quick", action="store_true", help=f"CI size: n={QUICK_N}, levels {QUICK_LEVELS}, {QUICK_METHODS}")
    p.add_argument("--iteration-sweep", action="store_true", help="AR / time vs scflow2 iterations at one level")
    p.add_argument("--sweep-iterations", type=int, nargs="+", default=list(SWEEP_ITERATIONS))
    p.add_argument("--sweep-level", type=float, default=SWEEP_LEVEL)
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p.parse_args(argv)


def _command(prog: str, argv: Sequence[str]) -> str:
    """The command line as typed: the program words, then the quoted arguments."""
    return " ".join([prog, shlex.join(list(argv))]).strip()


def _registry_cache(path: Path | None) -> Path | None:
    """--registry-cache as given when it exists, else the repository's cache/meshes, else None."""
    if path is not None and Path(path).exists():
        return Path(path)
    repo_cache = Path(__file__).resolve().parents[1] / "cache" / "meshes"
    return repo_cache if path == Path("cache/meshes") and repo_cache.exists() else None


def _level_list(levels) -> list:
    return [int(L) if float(L).is_integer() else float(L) for L in levels]


def main(argv: Sequence[str] | None = None, prog: str | None = None, extra_methods: dict[str, Method] | None = None) -> dict:
    """Run the noise sweep (or --iteration-sweep); `bop` as the first argument runs main_bop.
    extra_methods: more rows (name -> callable(frame, T_init) -> pose) added to the standard ones."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "bop":
        return main_bop(argv[1:], prog=f"{prog or 'python -m scflow2_training.bench_noise'} bop")
    args = parse_args(argv, prog)
    t_start = time.perf_counter()
    n = args.n if args.n is not None else (QUICK_N if args.quick else DEFAULT_N)
    levels = _level_list(args.levels or (QUICK_LEVELS if args.quick else LEVELS))
    names = args.methods or list(QUICK_METHODS if args.quick else DEFAULT_METHODS)
    progress = not args.no_progress
    args.out.mkdir(parents=True, exist_ok=True)
    if args.meshes:
        sources, mesh_desc = file_sources(args.meshes, args.mesh_units), f"{len(args.meshes)} user files"
    else:
        cache = _registry_cache(args.registry_cache)
        sources = zoo_sources(args.zoo, args.zoo_seed, cache)
        mesh_desc = (f"validation split of build_zoo({args.zoo}, {args.zoo_seed}, {cache}): {len(sources)} novel meshes"
                     + ("" if cache else " (procedural only: no registry cache)"))
    frames = make_frames(sources, n, args.seed, progress)
    from scflow2 import default_model_dir

    model = args.model or default_model_dir()
    meta = {"command": _command(prog or "python -m scflow2_training.bench_noise", argv),
            "date": datetime.now().astimezone().isoformat(timespec="seconds"), "model": str(model),
            "iterations": args.iterations if args.iterations is not None else "model default",
            "n": n, "seed": args.seed, "meshes": mesh_desc, "levels": levels,
            "frames": [{"instance": f.index, "mesh": f.name, "obj_id": f.obj_id, "diameter_m": f.diameter,
                        "K": f.K.tolist(), "T_gt": f.T_gt.tolist(), "occlusion": f.occlusion,
                        "visib_fract": f.visib_fract} for f in frames]}
    write_results_csv(args.out / "gt.csv", _estimates(frames, [f.T_gt for f in frames]))
    if args.iteration_sweep:
        res = run_iteration_sweep(frames, args.sweep_level, args.sweep_iterations, args.model, args.seed, None, progress)
        meta.update(wall_s=time.perf_counter() - t_start, peak_rss_mib=_peak_rss_mib(), iterations="swept")
        write_iteration_report(args.out, res, meta)
        print((args.out / "iteration_sweep.md").read_text())
        return res
    icp_kwargs = {"tukey_k_m": args.icp_tukey_k_mm / 1000} if args.icp_tukey_k_mm else None
    methods = build_methods(names, args.model, args.iterations, icp_kwargs)
    methods.update(extra_methods or {})
    meta["methods"] = list(methods)
    meta["skipped"] = [m for m in names if m not in methods]
    res = run_sweep(frames, methods, levels, args.seed, args.out, progress)
    meta.update(wall_s=time.perf_counter() - t_start, peak_rss_mib=_peak_rss_mib())
    write_sweep_report(args.out, res, meta)
    if "initial" in res["aggregates"]:
        print("sanity check, 'initial' vs the paper's Initialization row (AR x 100):")
        print("\n".join(sanity_lines(res["aggregates"]["initial"])))
    print(f"wrote {args.out / 'noise_sweep.md'} ({meta['wall_s']:.0f} s, peak {meta['peak_rss_mib']:.0f} MiB)")
    return res


# ---------------------------------------------------------------- BOP results file: before / after


def _rigid(T: np.ndarray) -> np.ndarray:
    """A pose read from text (BOP GT / CSV, ~8 digits) with its rotation re-orthonormalised
    (the renderer requires R^T R = I within 1e-6)."""
    T = np.array(T, np.float64)
    T[:3, :3] = nearest_rotation(T[:3, :3])
    return T


@dataclass
class BopModels:
    """Per object id: ModelInfo (metres), PreparedMesh, N_MODEL_POINTS uniform surface points
    and the (M, 4, 4) symmetry set of models_info.json."""

    infos: dict
    meshes: dict
    points: dict
    syms: dict


def bop_models(ds: BopDataset, obj_ids: Sequence[int]) -> BopModels:
    """Load the models of obj_ids from a BopDataset (metres)."""
    infos = {o: ds.model_info(o) for o in obj_ids}
    meshes = {o: PreparedMesh(ds.load_mesh(o), name=f"obj_{o:06d}", diameter=infos[o].diameter_m) for o in obj_ids}
    points = {o: sample_model_points(meshes[o].trimesh, N_MODEL_POINTS, seed=0) for o in obj_ids}
    return BopModels(infos, meshes, points, {o: model_symmetries(infos[o]) for o in obj_ids})


def _bop_obj_ids(ds: BopDataset, estimates: Sequence[BopEstimate]) -> list[int]:
    images = {(e.scene_id, e.im_id) for e in estimates}
    return sorted({e.obj_id for e in estimates} | {g.obj_id for s, i in images for g in ds.gt(s, i)})


def evaluate_bop(ds: BopDataset, estimates: Sequence[BopEstimate], models: BopModels | None = None) -> dict:
    """BOP19 evaluation of estimates on the images they cover: per image and object, the
    highest-scoring estimates (as many as GT targets) are matched greedily (metrics.match_greedy)
    at every threshold; recall = matches / targets (AR in [0, 1]). Also, per object, the errors
    of the top-scoring estimate against its closest GT instance (by MSSD), in mm / px / deg.
    -> {"targets", "ar", "ar_vsd", "ar_mssd", "ar_mspd", "add_recall", "per_object": {...}}."""
    models = models if models is not None else bop_models(ds, _bop_obj_ids(ds, estimates))
    meshes, points, infos, syms = models.meshes, models.points, models.infos, models.syms
    by_img_obj: dict[tuple, list[BopEstimate]] = defaultdict(list)
    for e in estimates:
        by_img_obj[(e.scene_id, e.im_id, e.obj_id)].append(e)
    images = sorted({(e.scene_id, e.im_id) for e in estimates})
    n_targets = 0
    tp_vsd = np.zeros((len(VSD_TAUS), len(VSD_THETAS)))
    tp_mssd = np.zeros(len(MSSD_THETAS))
    tp_mspd = np.zeros(len(MSPD_THETAS_PX))
    tp_add = 0
    per_obj: dict[int, dict] = defaultdict(lambda: {"targets": 0, "estimates": 0, "tp_vsd": 0.0, "tp_mssd": 0.0,
                                                     "tp_mspd": 0.0, "tp_add": 0, "top": []})
    for scene, im in images:
        K, depth = ds.camera(scene, im), ds.depth(scene, im)
        h, w = depth.shape
        gts, info = ds.gt(scene, im), ds.gt_info(scene, im)
        targets = [g for k, g in enumerate(gts) if info is None or info[k].get("visib_fract", 1.0) >= MIN_VISIB_FRACT]
        for obj in sorted({g.obj_id for g in targets}):
            G = [_rigid(g.T_cam_obj) for g in targets if g.obj_id == obj]
            E = by_img_obj.get((scene, im, obj), [])
            n_targets += len(G)
            po = per_obj[obj]
            po["targets"] += len(G)
            po["estimates"] += len(E)
            if not E:
                continue
            diam, pts, S, mesh = infos[obj].diameter_m, points[obj], syms[obj], meshes[obj]
            gt_depth = [render(mesh, K, T, (h, w)).depth for T in G]
            err = defaultdict(lambda: np.zeros((len(E), len(G))))
            err_vsd = np.ones((len(E), len(G), len(VSD_TAUS)))
            for i, e in enumerate(E):
                T = _rigid(e.T_cam_obj)
                for j, Tg in enumerate(G):
                    if T[2, 3] > 0 and sphere_projections_overlap(T, Tg, diam / 2):
                        err_vsd[i, j] = vsd(render(mesh, K, T, (h, w)).depth, gt_depth[j], depth, K, diam)
                    te = translation_error_m(T, Tg)
                    err["mssd"][i, j] = math.inf if te >= diam else mssd(pts, T, Tg, S)
                    err["mssd_raw"][i, j] = mssd(pts, T, Tg, S)
                    err["mspd"][i, j] = mspd(pts, K, T, Tg, S)
                    err["add"][i, j] = add(pts, T, Tg)
                    err["adds"][i, j] = adds(pts, T, Tg)
                    err["rot"][i, j] = rotation_error_deg(T, Tg)
                    err["trans"][i, j] = te
            err["add_s"] = err["adds"] if len(S) > 1 else err["add"]
            scores = np.array([e.score for e in E])
            nv = 0.0
            for a, _ in enumerate(VSD_TAUS):
                for b, th in enumerate(VSD_THETAS):
                    k = len(match_greedy(scores, err_vsd[:, :, a], th))
                    tp_vsd[a, b] += k
                    nv += k
            po["tp_vsd"] += nv / (len(VSD_TAUS) * len(VSD_THETAS))
            for b, th in enumerate(MSSD_THETAS):
                k = len(match_greedy(scores, err["mssd"], th * diam))
                tp_mssd[b] += k
                po["tp_mssd"] += k / len(MSSD_THETAS)
            for b, th in enumerate(MSPD_THETAS_PX):
                k = len(match_greedy(scores, err["mspd"], th * w / MSPD_REF_WIDTH_PX))
                tp_mspd[b] += k
                po["tp_mspd"] += k / len(MSPD_THETAS_PX)
            k = len(match_greedy(scores, err["add_s"], ADD_THRESHOLD * diam))
            tp_add += k
            po["tp_add"] += k
            i = int(np.argsort(-scores, kind="stable")[0])
            j = int(np.argmin(err["mssd_raw"][i]))
            po["top"].append({"scene_id": scene, "im_id": im, "score": float(scores[i]),
                              "add_mm": 1e3 * err["add"][i, j], "adds_mm": 1e3 * err["adds"][i, j],
                              "mssd_mm": 1e3 * err["mssd_raw"][i, j], "mspd_px": err["mspd"][i, j],
                              "vsd_mean": float(err_vsd[i, j].mean()), "vsd_tau20": float(err_vsd[i, j][3]),
                              "rot_err_deg": err["rot"][i, j], "trans_err_mm": 1e3 * err["trans"][i, j],
                              "add_s_ok": bool(err["add_s"][i, j] < ADD_THRESHOLD * diam)})
    nt = max(n_targets, 1)
    ar_vsd, ar_mssd, ar_mspd = tp_vsd.mean() / nt, tp_mssd.mean() / nt, tp_mspd.mean() / nt
    objs = {}
    for obj, po in sorted(per_obj.items()):
        t = max(po["targets"], 1)
        v, m, p = po["tp_vsd"] / t, po["tp_mssd"] / t, po["tp_mspd"] / t
        objs[str(obj)] = {"targets": po["targets"], "estimates": po["estimates"], "ar": (v + m + p) / 3, "ar_vsd": v,
                          "ar_mssd": m, "ar_mspd": p, "add_recall": po["tp_add"] / t, "top": po["top"]}
    return {"targets": n_targets, "ar": float((ar_vsd + ar_mssd + ar_mspd) / 3), "ar_vsd": float(ar_vsd),
            "ar_mssd": float(ar_mssd), "ar_mspd": float(ar_mspd), "add_recall": tp_add / nt, "per_object": objs}


def bench_bop(dataset: str | Path, results_csv: str | Path, out: str | Path | None = None, model_dir: str | Path | None = None,
              iterations: int | None = None, split: str = "test", refiner=None, progress: bool = True,
              command: str | None = None) -> dict:
    """Evaluate a BOP results file before and after scflow2 refinement on a BopDataset.

    dataset: BOP root (split/ and models/); results_csv: BOP results (mm); out: folder for
    bop_eval.md / bop_eval.json / refined.csv (None: nothing written except a temporary CSV);
    model_dir / iterations: scflow2 model (default: bundled) and iterations (default: the
    model's); refiner: a PoseRefiner to use instead. Scores are kept by the refinement, so the
    BOP matching (per image and object, top-scoring estimates matched to GT) is the same
    before and after. Symmetries come from models_info.json only. -> {"before", "after", ...}."""
    import tempfile

    from scflow2 import PoseRefiner, default_model_dir
    from scflow2.refine_bop import refine_bop

    t_start = time.perf_counter()
    dataset, results_csv = Path(dataset), Path(results_csv)
    ds = BopDataset(dataset, split=split)
    before = read_results_csv(results_csv)
    model = Path(model_dir) if model_dir is not None else default_model_dir()
    refiner = refiner if refiner is not None else PoseRefiner.from_onnx(model)
    tmp = None
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        refined_csv = out / "refined.csv"
    else:
        tmp = tempfile.TemporaryDirectory()
        refined_csv = Path(tmp.name) / "refined.csv"
    t_ref = time.perf_counter()
    after = refine_bop(refiner, dataset, results_csv, refined_csv, split=split, iterations=iterations, quiet=not progress)
    refine_s = time.perf_counter() - t_ref
    obj_ids = _bop_obj_ids(ds, before)
    models = bop_models(ds, obj_ids)
    syms = models.syms
    res = {"before": evaluate_bop(ds, before, models), "after": evaluate_bop(ds, after, models)}
    lmo = "lmo" in dataset.name.lower() or "lm-o" in dataset.name.lower()
    res["meta"] = {"command": command, "dataset": str(dataset), "results": str(results_csv), "model": str(model),
                   "iterations": iterations if iterations is not None else "model default",
                   "estimates": len(before), "refine_s": refine_s,
                   "refine_ms_per_estimate": 1e3 * refine_s / max(len(before), 1),
                   "date": datetime.now().astimezone().isoformat(timespec="seconds"),
                   "symmetric_in_models_info": [o for o in obj_ids if len(syms[o]) > 1],
                   "names": {str(o): LMO_NAMES.get(o, "") for o in obj_ids} if lmo else {}}
    res["meta"]["wall_s"] = time.perf_counter() - t_start
    res["meta"]["peak_rss_mib"] = _peak_rss_mib()
    res["markdown"] = bop_markdown(res, lmo)
    if out is not None:
        (out / "bop_eval.md").write_text(res["markdown"])
        (out / "bop_eval.json").write_text(json.dumps(res, indent=1, default=float))
    if tmp is not None:
        tmp.cleanup()
    return res


def bop_markdown(res: dict, lmo: bool = False) -> str:
    """The before / after Markdown tables of bench_bop."""
    b, a, meta = res["before"], res["after"], res["meta"]
    L = ["# BOP results file before / after scflow2 refinement", ""]
    if meta.get("command"):
        L.append(f"Command: `{meta['command']}`  ")
    L += [f"Dataset `{meta['dataset']}`, results `{meta['results']}` ({meta['estimates']} estimates), model "
          f"`{meta['model']}` (iterations: {meta['iterations']}); {meta['date']}; refinement "
          f"{meta['refine_s']:.2f} s ({meta['refine_ms_per_estimate']:.0f} ms per estimate, refine_many per image); "
          f"wall {meta['wall_s']:.1f} s; peak memory {meta['peak_rss_mib']:.0f} MiB", "",
          "| | targets | AR | AR_VSD | AR_MSSD | AR_MSPD | ADD(-S)<0.1d |", "|---|---|---|---|---|---|---|"]
    for name, r in (("before", b), ("after", a)):
        L.append(f"| {name} | {r['targets']} | {_pct(r['ar'])} | {_pct(r['ar_vsd'])} | {_pct(r['ar_mssd'])} | "
                 f"{_pct(r['ar_mspd'])} | {_pct(r['add_recall'])} |")
    L += ["", "Per object (top-scoring estimate of the object in the image vs its closest GT; before -> after; "
          "AR over that object's targets):", "",
          "| obj | est. | ADD (mm) | ADD-S (mm) | MSSD (mm) | MSPD (px) | VSD (mean over tau) | rot (deg) | trans (mm) | "
          "ADD(-S)<0.1d | AR |", "|---|" + "---|" * 10]
    names = meta.get("names", {})
    for obj, ob in b["per_object"].items():
        oa = a["per_object"][obj]
        label = f"{obj} {names.get(obj, '')}".strip() + ("*" if lmo and int(obj) in LMO_SYMMETRIC else "")
        if not ob["top"]:
            L.append(f"| {label} | 0 | - | - | - | - | - | - | - | - | {_pct(ob['ar'])} -> {_pct(oa['ar'])} |")
            continue
        tb, ta = ob["top"][0], oa["top"][0]
        f = lambda k, fmt: f"{format(tb[k], fmt)} -> {format(ta[k], fmt)}"  # noqa: E731
        ok = lambda t: "yes" if t["add_s_ok"] else "no"  # noqa: E731
        L.append(f"| {label} | {ob['estimates']} | {f('add_mm', '.1f')} | {f('adds_mm', '.1f')} | {f('mssd_mm', '.1f')} | "
                 f"{f('mspd_px', '.1f')} | {f('vsd_mean', '.3f')} | {f('rot_err_deg', '.2f')} | {f('trans_err_mm', '.1f')} | "
                 f"{ok(tb)} -> {ok(ta)} | {_pct(ob['ar'])} -> {_pct(oa['ar'])} |")
    L += ["", "Matching: BOP19 rule (per image and object, the highest-scoring estimates, as many as GT targets, "
          "matched greedily at each threshold; `metrics.match_greedy`); targets = all GT instances of the covered "
          "images (visib_fract >= 0.1 when scene_gt_info.json exists). Refined estimates keep their input score. "
          "GT and estimated rotations are re-orthonormalised (SVD) before evaluation (text precision). "
          f"MSSD / MSPD / ADD on {N_MODEL_POINTS} points sampled uniformly on models/ (not models_eval); VSD renders "
          "through integer pixel centres, delta 15 mm, test depth = the dataset depth."]
    sym = meta.get("symmetric_in_models_info", [])
    L.append(f"Symmetries: taken from models_info.json only ({'objects ' + str(sym) if sym else 'none listed'}).")
    if lmo:
        L.append("\\* 10 eggbox and 11 glue are symmetric in BOP's LM-O models_info (and use ADD-S in the LM-O "
                 "literature), but this models_info.json has no symmetry fields: their MSSD / MSPD here use the "
                 "identity only and ADD(-S) is plain ADD (the ADD-S column shows the symmetric error). VSD is "
                 "symmetry-invariant.")
    return "\n".join(L) + "\n"


def main_bop(argv: Sequence[str] | None = None, prog: str | None = None) -> dict:
    """CLI: evaluate a BOP results file before / after scflow2 refinement (bench_bop)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(prog=prog, description=bench_bop.__doc__.split("\n")[0])
    p.add_argument("--dataset", type=Path, required=True, help="BOP dataset root (holding test/ and models/)")
    p.add_argument("--results", type=Path, required=True, help="BOP results CSV to evaluate and refine")
    p.add_argument("--out", type=Path, default=None, help="folder for bop_eval.md / .json and refined.csv")
    p.add_argument("--split", default="test")
    p.add_argument("--model", type=Path, default=None, help="scflow2 model folder (default: the bundled model)")
    p.add_argument("--iterations", type=int, default=None)
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    command = _command(prog or "python -m scflow2_training.bench_noise bop", argv)
    res = bench_bop(args.dataset, args.results, args.out, args.model, args.iterations, args.split,
                    progress=not args.no_progress, command=command)
    print(res["markdown"])
    return res


if __name__ == "__main__":
    main()
