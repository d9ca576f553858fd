"""Symmetries of a benchmark mesh, found by aligning the mesh with itself.

BOP's MSSD / MSPD take the minimum over an object's symmetries (`models_info.json`:
`symmetries_discrete`, `symmetries_continuous`; EVALUATION.md). Procedural, registry and user
meshes carry no such annotation, so without this module a cylinder turned about its axis, or a
cross turned by 90 deg, counts as a wrong pose although no image can tell it from the right one.
This module supplies the annotation, measured instead of declared.

A rotation R about the surface centroid c is a symmetry when it maps the surface onto itself:
every point of a sample of the surface lands within `tol_frac` x diameter of the surface (and so
does R^-1; the surface is stood for by a dense uniform sample, n_dense points). Search:
  1. continuous: a principal axis about which four irregular angles (17, 43, 71, 127 deg) all
     pass -> a continuous symmetry {axis, offset c} (BOP's form, discretised by
     `metrics.symmetry_transforms`);
  2. discrete: rotations by 2 pi k / n (n in ORDERS) about the principal axes and the 24
     rotations of the cube group in the principal frame (which also covers equal principal
     moments, where the principal axes are arbitrary: a cube, a cross), each refined by a few
     rotation-only ICP steps about c and kept when it passes; duplicates (< 3 deg apart) and
     rotations about a continuous axis (already in the continuous set) are dropped.
Reflections are never symmetries here (a pose is a proper rotation). The tolerance decides what
"cannot be told apart" means; 2 % of the diameter (a few mm for these objects) is tighter than
the smallest MSSD threshold (5 %), so a pose equal up to a found symmetry would pass every MSSD
threshold anyway if it were declared.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from scflow2.bop import ContinuousSymmetry
from scflow2.geometry.se3 import rotation_angle_deg, so3_exp

SYM_TOL_FRAC = 0.02
ORDERS = (2, 3, 4, 5, 6, 8)
CONTINUOUS_TEST_DEG = (17.0, 43.0, 71.0, 127.0)
_DUPLICATE_DEG = 10.0  # closer rotations are one; smaller turns are not symmetries (they move no
# point of the object by more than ~0.09 d, and are within the tolerance of a nearby one anyway)
_PREFILTER_FRAC = 0.1  # a start further than this x diameter from fitting is not refined
_ICP_STEPS = 6
_MAX_GROUP = 60


def _normal_axes(mesh: trimesh.Trimesh, k: int = 6, min_sep_deg: float = 20.0) -> list[np.ndarray]:
    """Up to k directions where the area-weighted face normals pile up (the faces of a box, the
    arms of a cross): candidate symmetry axes that equal principal moments leave undetermined."""
    n = np.asarray(mesh.face_normals, np.float64)
    w = np.asarray(mesh.area_faces, np.float64)
    i = np.arange(400) + 0.5  # a Fibonacci sphere of bins
    z = 1 - 2 * i / 400
    ph = math.pi * (1 + 5**0.5) * i
    bins = np.stack([np.sqrt(1 - z * z) * np.cos(ph), np.sqrt(1 - z * z) * np.sin(ph), z], 1)
    mass = np.bincount(np.argmax(n @ bins.T, 1), weights=w, minlength=len(bins))
    out: list[np.ndarray] = []
    for j in np.argsort(-mass):
        if mass[j] <= 0 or len(out) == k:
            break
        d = bins[j]
        if all(abs(float(d @ a)) < math.cos(math.radians(min_sep_deg)) for a in out):
            out.append(d)
    return out


def _kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation R minimising sum ||R a_i - b_i||^2 (both already centred on the fixed point)."""
    U, _, Vt = np.linalg.svd(b.T @ a)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def find_symmetries(mesh: trimesh.Trimesh, diameter: float, tol_frac: float = SYM_TOL_FRAC,
                    n_dense: int = 20000, n_query: int = 1000, seed: int = 0
                    ) -> tuple[list[np.ndarray], list[ContinuousSymmetry]]:
    """mesh in metres; diameter metres -> (discrete: [(4, 4) T_obj_obj, rotation about the
    surface centroid, identity excluded], continuous: [ContinuousSymmetry(axis, offset_m)]),
    the inputs of `scflow2.metrics.symmetry_transforms` (module docstring)."""
    dense, _ = trimesh.sample.sample_surface(mesh, int(n_dense), seed=seed)
    dense = np.asarray(dense, np.float64)
    c = dense.mean(0)
    p = dense - c
    tree = cKDTree(p)
    q = p[np.random.default_rng(seed).choice(len(p), min(n_query, len(p)), replace=False)]
    tol = tol_frac * diameter

    def err(R: np.ndarray) -> float:
        return max(tree.query(q @ R.T)[0].max(), tree.query(q @ R)[0].max())

    _, E = np.linalg.eigh(np.cov(p.T))
    axes = [E[:, i] for i in range(3)]
    cont_axes = [a for a in axes if all(err(so3_exp(a * math.radians(d))) < tol for d in CONTINUOUS_TEST_DEG)]
    cand_axes = axes + [d for d in _normal_axes(mesh) if all(abs(float(d @ a)) < 0.999 for a in axes)]
    found: list[np.ndarray] = []

    def refine(R: np.ndarray, idx: np.ndarray | None = None) -> np.ndarray:
        """_ICP_STEPS rotation-only ICP steps; idx: R's nearest neighbours, when already queried."""
        for _ in range(_ICP_STEPS):
            R = _kabsch(q, p[idx if idx is not None else tree.query(q @ R.T)[1]])
            idx = None
        return R

    def new(R: np.ndarray) -> bool:
        return rotation_angle_deg(R) >= _DUPLICATE_DEG and all(rotation_angle_deg(R @ S.T) >= _DUPLICATE_DEG for S in found)

    def keep(R: np.ndarray, idx: np.ndarray | None = None) -> bool:
        """Refine R and add it when it is a new symmetry (not about a continuous axis)."""
        if not new(R):
            return False
        R = refine(R, idx)
        if not new(R) or any(float(a @ R @ a) > 1 - 1e-3 for a in cont_axes) or err(R) >= tol:
            return False  # (a turn about a continuous axis is in the continuous set already)
        found.append(R)
        return True

    for a in cand_axes:
        for n in ORDERS:
            for k in range(1, n):
                R = so3_exp(a * (2 * math.pi * k / n))
                dist, idx = tree.query(q @ R.T)
                if dist.max() <= _PREFILTER_FRAC * diameter:
                    keep(R, idx)
    grown = True
    while grown and len(found) < _MAX_GROUP:  # products of symmetries are symmetries (checked)
        grown = any([keep(A @ B) for A in list(found) for B in list(found)])
    if cont_axes:  # what is left are flips of the axis: one stands for all (the set composes them)
        found = found[:1]
    discrete = []
    for R in found:
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = c - R @ c  # x -> R (x - c) + c
        discrete.append(T)
    return discrete, [ContinuousSymmetry(a.copy(), c.copy()) for a in cont_axes]


SYMMETRY_CACHE = Path(__file__).resolve().parents[2] / "cache" / "symmetries"


def mesh_symmetries(mesh: trimesh.Trimesh, diameter: float, cache_dir: Path | None = SYMMETRY_CACHE
                    ) -> tuple[list[np.ndarray], list[ContinuousSymmetry]]:
    """find_symmetries with its defaults, kept in cache_dir (one .npz per mesh, named by a hash of
    its vertices, faces, diameter and tolerance) when cache_dir's parent exists; None: no cache."""
    if cache_dir is None or not cache_dir.parent.exists():
        return find_symmetries(mesh, diameter)
    h = hashlib.sha1(np.ascontiguousarray(mesh.vertices, np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, np.int64).tobytes())
    h.update(f"{diameter:.9g} {SYM_TOL_FRAC}".encode())
    path = cache_dir / f"{h.hexdigest()[:20]}.npz"
    if path.exists():
        z = np.load(path)
        return list(z["discrete"]), [ContinuousSymmetry(a, o) for a, o in zip(z["axes"], z["offsets"])]
    discrete, continuous = find_symmetries(mesh, diameter)
    cache_dir.mkdir(exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, discrete=np.reshape(discrete, (-1, 4, 4)),
             axes=np.reshape([c.axis for c in continuous], (-1, 3)), offsets=np.reshape([c.offset_m for c in continuous], (-1, 3)))
    tmp.replace(path)  # whole files only (parallel runs)
    return discrete, continuous
