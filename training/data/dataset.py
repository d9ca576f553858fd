"""Torch Dataset of synthetic training samples (multi-process DataLoader friendly).

Sample i is a pure function of (seed, i): the mesh, the scene and the jitter come from
np.random.default_rng([seed, i]). The curriculum scales the initial-pose noise with the
sample index (index = global sample counter of the run), so resuming at step k with
start index k * batch reproduces the stream exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch
from torch.utils.data import Dataset

from scflow2.render import PreparedMesh

from .appearance import random_appearance
from .meshes import ZooEntry, build_mesh
from .registry import check_allowed
from .sample import SampleConfig, make_sample, no_lap


MESH_CACHE_SIZE = 512  # prepared meshes (with BVH) kept per worker process


@dataclass(frozen=True)
class Curriculum:
    """Initial-pose noise scale: start -> 1 linearly over ramp_samples samples."""

    start: float = 0.35
    ramp_samples: int = 60_000

    def scale(self, index: int) -> float:
        return float(min(1.0, self.start + (1 - self.start) * index / max(self.ramp_samples, 1)))


class SyntheticPoseDataset(Dataset):
    """entries: meshes to draw from (one split only); length: virtual epoch length; size_bias:
    the object of a sample is drawn with probability proportional to diameter ** -size_bias (0:
    uniformly, the stream of every run before it; 1: objects under 80 mm make ~26 % of the
    samples instead of ~12 % with diameters uniform in 50-300 mm). Distractors stay uniform."""

    def __init__(self, entries: list[ZooEntry], cfg: SampleConfig = SampleConfig(), seed: int = 0,
                 length: int = 10_000_000, curriculum: Curriculum | None = Curriculum(), start: int = 0,
                 size_bias: float = 0.0):
        if not entries:
            raise ValueError("SyntheticPoseDataset needs at least one mesh entry.")
        if not (np.isfinite(size_bias) and size_bias >= 0):
            raise ValueError(f"size_bias must be >= 0, got {size_bias}.")
        for e in entries:  # never train on BOP / YCB / LineMOD / T-LESS objects
            check_allowed(e.name, str(e.source))
        self.entries, self.cfg, self.seed = list(entries), cfg, seed
        self.length, self.curriculum, self.start = length, curriculum, start
        self._p = None  # uniform
        if size_bias:
            w = np.array([e.diameter_m for e in self.entries], np.float64) ** -float(size_bias)
            self._p = w / w.sum()
        self._cache: dict[str, tuple[PreparedMesh, np.ndarray]] = {}

    def __len__(self) -> int:
        return self.length - self.start

    def _mesh(self, k: int) -> tuple[PreparedMesh, np.ndarray]:
        e = self.entries[k]
        if e.name not in self._cache and len(self._cache) >= MESH_CACHE_SIZE:
            self._cache.pop(next(iter(self._cache)))  # oldest first: bounded memory per worker
        if e.name not in self._cache:
            pm = PreparedMesh(build_mesh(e), name=e.name, diameter=e.diameter_m)
            pts = np.asarray(pm.trimesh.sample(self.cfg.n_model_points, seed=0)) if _sample_has_seed() else \
                np.asarray(pm.trimesh.sample(self.cfg.n_model_points))
            self._cache[e.name] = (pm, pts)
        return self._cache[e.name]

    def object_index(self, rng: np.random.Generator) -> int:
        """The entry of a sample's object (size_bias; uniform draws exactly as before it)."""
        n = len(self.entries)
        return int(rng.integers(n) if self._p is None else rng.choice(n, p=self._p))

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {k: torch.from_numpy(np.asarray(v)) for k, v in self.sample_arrays(i).items()}

    def sample_arrays(self, i: int, lap=no_lap, parts: dict | None = None) -> dict[str, np.ndarray]:
        """Sample i as numpy arrays (what __getitem__ converts). lap / parts: see
        `sample.make_sample`; parts also receives the mesh, the config and the distractor count."""
        index = self.start + int(i)
        rng = np.random.default_rng([self.seed, index])
        cfg = self.cfg if self.curriculum is None else replace(self.cfg, noise_scale=self.curriculum.scale(index))
        mesh, pts = self._mesh(self.object_index(rng))
        other, _ = self._mesh(int(rng.integers(len(self.entries))))
        distractors = [(other, random_appearance(rng, len(other.vertices)))] if other is not mesh else []
        lap("mesh+distractor")
        if parts is not None:
            parts.update(mesh=mesh, cfg=cfg, n_distractors=len(distractors))
        return make_sample(rng, mesh, pts, cfg, distractors, lap=lap, parts=parts)


def _sample_has_seed() -> bool:
    import inspect

    import trimesh

    return "seed" in inspect.signature(trimesh.Trimesh.sample).parameters
