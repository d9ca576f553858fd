"""Benchmark frames: mesh sources, full-frame synthetic RGB-D scenes (the training scene
generator at 640 x 480), the initial poses of each noise level and their BOP CSVs.

Conventions: metres, T_cam_obj (4, 4) with x_cam = R x_obj + t, OpenCV K; CSVs in the BOP
results format (mm).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from scflow2.bop import BopEstimate, read_results_csv, write_results_csv
from scflow2.geometry.se3 import perturb_pose
from scflow2.metrics import sample_model_points, symmetry_transforms
from scflow2.render import PreparedMesh, render

from ..data.appearance import random_appearance
from ..data.meshes import build_mesh
from ..data.sample import SampleConfig, jitter_pose, random_camera_and_pose
from ..data.scene import object_hole_box, object_pixels, render_observation
from ..data.zoo import build_zoo
from .protocol import FRAME_SEED_TAG, FULL_SIZE, MIN_VISIB_FRACT, N_MODEL_POINTS, PAPER_JITTER_TAG
from .symmetry import mesh_symmetries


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
    _symmetries: np.ndarray | None = field(default=None, repr=False)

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

    @property
    def symmetries(self) -> np.ndarray:
        """(M, 4, 4) symmetry set for MSSD / MSPD / ADD-S, identity first: found by aligning the
        mesh with itself (`symmetry.find_symmetries`, ~1-3 s a mesh, once; kept in cache/symmetries),
        as BOP's models_info would declare them."""
        if self._symmetries is None:
            discrete, continuous = mesh_symmetries(self.mesh.trimesh, self.mesh.diameter)
            self._symmetries = symmetry_transforms(discrete, continuous)
        return self._symmetries


def zoo_sources(n_procedural: int = 2000, zoo_seed: int = 0, registry_cache: Path | None = Path("cache/meshes")) -> list[MeshSource]:
    """The validation split of the training zoo (`data.zoo.build_zoo`): meshes the model has never
    seen, including a held-out family; registry meshes join when the cache exists."""
    cache = registry_cache if registry_cache is not None and Path(registry_cache).exists() else None
    _, val = build_zoo(n_procedural, zoo_seed, cache)
    return [zoo_entry_source(e, k + 1) for k, e in enumerate(val)]


def zoo_entry_source(entry, obj_id: int) -> MeshSource:
    """A MeshSource for one training-zoo entry (`meshes.ZooEntry`), built on first use."""
    return MeshSource(entry.name, obj_id, lambda: PreparedMesh(build_mesh(entry), name=entry.name, diameter=entry.diameter_m))


def file_sources(paths: Sequence[str | Path], units: str = "m") -> list[MeshSource]:
    """User mesh files (metres, or millimetres with units='mm')."""
    return [MeshSource(Path(p).stem, k + 1, (lambda p=p: PreparedMesh(Path(p), units=units, name=Path(p).stem)))
            for k, p in enumerate(paths)]



# ---------------------------------------------------------------- frames


@dataclass(eq=False)
class Frame:
    """One synthetic RGB-D frame with one annotated object.

    rgb: (H, W, 3) uint8; depth: (H, W) float32 sensor Z metres (0 = none); K: (3, 3);
    T_gt: (4, 4) metres; points: (N, 3) uniform surface samples (object frame, metres);
    symmetries: (M, 4, 4) symmetry set, identity first (make_frame); visib_fract: visible / unoccluded pixels;
    mask: (H, W) bool, the object's visible pixels (an oracle detector's mask)."""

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
    mask: np.ndarray | None = None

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
               cfg: SampleConfig = SampleConfig(), size: tuple[int, int] = FULL_SIZE, symmetries: bool = True) -> Frame:
    """A full frame of a mesh drawn from `sources` at a random camera (f 500-650 px) and GT pose
    (z 0.35-1.1 m), with a distractor (another source, 40 %), rendered by the training scene
    generator at (H, W) `size`, depth holes sized by the object (`scene.object_hole_box`). Redrawn (up to 8 times) while
    less than 10 % of the object is visible or it covers fewer than 100 pixels. symmetries: the
    frame's symmetry set is the mesh's (MeshSource.symmetries: shape only, as the refiner is not
    given the frame's random texture), else the identity alone."""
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
        obs = render_observation(rng, mesh, app, T_gt, K, size, cfg.scene, distractors,
                                 hole_box=object_hole_box(K, T_gt, mesh.diameter))
        alone = max(object_pixels(mesh, T_gt, K, size), 1)
        visib = float(min(obs.visible.sum() / alone, 1.0))
        if visib >= MIN_VISIB_FRACT and obs.visible.sum() >= 100:
            break
    return Frame(index, src.name, src.obj_id, obs.rgb, obs.depth, K, mesh, T_gt, src.points,
                 src.symmetries if symmetries else np.eye(4)[None], obs.occlusion, visib, obs.visible.copy())


def make_frames(sources: Sequence[MeshSource], n: int, seed: int, progress: bool = True,
                symmetries: bool = True) -> list[Frame]:
    """n frames; frame i from np.random.default_rng([seed, FRAME_SEED_TAG, i]) (make_frame)."""
    from tqdm import tqdm

    return [make_frame(np.random.default_rng([seed, FRAME_SEED_TAG, i]), sources, i, symmetries=symmetries)
            for i in tqdm(range(n), desc="frames", disable=not progress, file=sys.stderr)]


# ---------------------------------------------------------------- initial poses


def initial_poses(frames: Sequence[Frame], level: float, seed: int) -> list[np.ndarray]:
    """perturb_pose(T_gt, L deg, L mm) with rng np.random.default_rng([seed, L, i]) per instance."""
    return [perturb_pose(f.T_gt, float(level), level / 1000.0, np.random.default_rng([seed, int(level), f.index]))
            for f in frames]


def paper_jitter_pose(frame: Frame, seed: int) -> np.ndarray:
    """(4, 4) initial pose drawn like the paper's training jitter (sample.jitter_pose, SampleConfig())
    with rng np.random.default_rng([seed, PAPER_JITTER_TAG, frame.index])."""
    return jitter_pose(np.random.default_rng([seed, PAPER_JITTER_TAG, frame.index]), frame.T_gt, SampleConfig())


def frame_estimates(frames: Sequence[Frame], poses: Sequence[np.ndarray],
                    times: Sequence[float] | None = None) -> list[BopEstimate]:
    """One BOP estimate per frame (scene 0, im_id = instance, obj_id = mesh id, score 1) at
    poses (4, 4) metres; times: seconds per pose (default -1, unknown)."""
    times = times if times is not None else [-1.0] * len(frames)
    return [BopEstimate(0, f.index, f.obj_id, 1.0, np.asarray(T, np.float64), float(t)) for f, T, t in zip(frames, poses, times)]


def write_initial_csv(path: Path, frames: Sequence[Frame], level: float, seed: int) -> list[np.ndarray]:
    """Write the level's initial poses as a BOP results CSV (scene 0, im_id = instance, obj_id =
    mesh id), read it back and return the poses read (identical floats: bop.py round-trips)."""
    write_results_csv(path, frame_estimates(frames, initial_poses(frames, level, seed)))
    rows = read_results_csv(path)
    by_im = {r.im_id: r.T_cam_obj for r in rows}
    return [np.array(by_im[f.index]) for f in frames]
