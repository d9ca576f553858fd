"""A mesh prepared once for ray casting and shading, reused across render calls.

Convention: vertices in metres, in the object frame. Appearance is one of: a uniform
colour, per-vertex colours, a UV texture, or a callable albedo(xyz_obj, normal_obj) for
procedural textures (training data).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Callable

import numpy as np
import trimesh
from embreex import rtcore, rtcore_scene
from embreex.mesh_construction import TriangleMesh

from ..errors import InputError

AlbedoFn = Callable[[np.ndarray, np.ndarray], np.ndarray]  # (N,3) xyz, (N,3) n -> (N,3) [0,1]
MAX_MESH_EXTENT_M = 10.0  # larger than this is almost surely millimetres
DEFAULT_GREY = (0.7, 0.7, 0.7)


@dataclass(frozen=True)
class Appearance:
    """How a mesh is coloured. Exactly one source is used, in this order of precedence:
    albedo_fn, texture (+ uv), vertex_colors, color."""

    color: tuple[float, float, float] = DEFAULT_GREY
    vertex_colors: np.ndarray | None = None  # (V, 3) float in [0, 1]
    uv: np.ndarray | None = None  # (V, 2) float, origin bottom-left (trimesh/OBJ convention)
    texture: np.ndarray | None = None  # (Ht, Wt, 3) float in [0, 1]
    albedo_fn: AlbedoFn | None = None


def _check_appearance(app: Appearance | None, n_vertices: int) -> None:
    """Shapes and ranges of a user-given Appearance (colours are floats in [0, 1])."""
    if app is None:
        return
    for name, arr, cols in (("vertex_colors", app.vertex_colors, 3), ("uv", app.uv, 2)):
        if arr is not None and (np.ndim(arr) != 2 or np.shape(arr) != (n_vertices, cols)):
            raise InputError(f"appearance.{name} must be ({n_vertices}, {cols}) (one row per vertex), got {np.shape(arr)}.")
    for name, arr in (("vertex_colors", app.vertex_colors), ("texture", app.texture)):
        if arr is not None and (np.nanmax(arr) > 1.0 or np.nanmin(arr) < 0.0):
            raise InputError(f"appearance.{name} must be floats in [0, 1] (divide uint8 colours by 255).")


def appearance_from_trimesh(mesh: trimesh.Trimesh) -> Appearance:
    """mesh: trimesh with optional visuals -> the Appearance it carries (grey if none)."""
    visual = mesh.visual
    try:
        if visual.kind == "texture" and visual.uv is not None:
            mat = visual.material
            img = getattr(mat, "image", None) or getattr(mat, "baseColorTexture", None)
            if img is not None:
                tex = np.asarray(img.convert("RGB"), dtype=np.float32) / 255.0
                return Appearance(uv=np.asarray(visual.uv, np.float64), texture=tex)
            visual = visual.to_color()
        if visual.kind in ("vertex", "face"):
            vc = np.asarray(visual.vertex_colors, np.float32)[:, :3] / 255.0
            return Appearance(vertex_colors=vc)
    except (AttributeError, ValueError):
        pass
    return Appearance()


_DEVICE = None  # one Embree device for every scene of the process
_DEVICE_LOCK = threading.Lock()


class EmbreeBVH:
    """An embreex scene on the process-wide device. As trimesh's embreex wrapper does, vertices
    are shifted to the box corner and scaled to ~100 units for float32 precision. (trimesh's
    wrapper makes a new Embree device per scene; a process then crashes after ~1000 meshes.)"""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        global _DEVICE
        with _DEVICE_LOCK:
            if _DEVICE is None:
                _DEVICE = rtcore.EmbreeDevice()
        self.origin = vertices.min(axis=0)
        self.scale = 100.0 / max(float(np.ptp(vertices, axis=0).max()), 1e-12)
        self.scene = rtcore_scene.EmbreeScene(_DEVICE)
        TriangleMesh(scene=self.scene, vertices=((vertices - self.origin) * self.scale).astype(np.float32),
                     indices=faces.astype(np.int32))


class PreparedMesh:
    """A validated mesh with its Embree BVH (built lazily, once) and appearance.

    mesh: a `trimesh.Trimesh` in metres, or a path to a mesh file (see `units`).
    units: "m" or "mm"; a path or mesh in millimetres is scaled to metres here.
    diameter: metres, when already known (skips the convex-hull computation).
    """

    def __init__(
        self,
        mesh: trimesh.Trimesh | str | Path,
        appearance: Appearance | None = None,
        units: str = "m",
        name: str | None = None,
        diameter: float | None = None,
    ):
        if isinstance(mesh, (str, Path)):
            path = Path(mesh)
            if not path.exists():
                raise InputError(f"mesh file {path} does not exist; pass an existing .ply/.obj/.stl path.")
            try:
                mesh = trimesh.load(path, force="mesh", process=False)
            except Exception as exc:  # trimesh raises many types on bad files
                raise InputError(f"mesh file {path} could not be read: {exc}") from exc
            name = name or path.stem
        if not isinstance(mesh, trimesh.Trimesh):
            raise InputError(f"mesh must be a trimesh.Trimesh, a path or a PreparedMesh, got {type(mesh).__name__}.")
        if units not in ("m", "mm"):
            raise InputError(f"units must be 'm' or 'mm', got {units!r}.")
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        faces = np.asarray(mesh.faces, dtype=np.int64)
        if faces.ndim != 2 or len(faces) == 0:
            raise InputError("mesh has no faces; pass a triangle mesh (point clouds cannot be rendered).")
        if not np.all(np.isfinite(vertices)):
            raise InputError("mesh has NaN or inf vertices; clean the mesh (e.g. trimesh's remove_infinite_values).")
        if faces.min() < 0 or faces.max() >= len(vertices):
            raise InputError("mesh faces index vertices that do not exist; repair the mesh file.")
        if units == "mm":
            vertices = vertices / 1000.0
        extent = float(np.ptp(vertices, axis=0).max())
        if extent > MAX_MESH_EXTENT_M:
            raise InputError(
                f"mesh is {extent:.1f} m across; it looks like millimetres: pass units='mm' "
                "or scale the vertices by 1/1000."
            )
        if extent <= 0:
            raise InputError("mesh is degenerate (all vertices coincide).")
        self.name = name or "mesh"
        _check_appearance(appearance, len(vertices))
        self.vertices = vertices
        self.faces = faces
        self.appearance = appearance if appearance is not None else appearance_from_trimesh(mesh)
        self._trimesh = trimesh.Trimesh(vertices, faces, process=False)
        if diameter is not None:
            self.__dict__["diameter"] = float(diameter)  # pre-fills the cached_property

    def warm(self) -> "PreparedMesh":
        """Build now what is otherwise built on first use (the BVH, the centred copy and its BVH,
        sample points, principal axis, diameter...), so that the first refine costs what later
        ones do. Returns self."""
        todo = [self]
        while todo:
            m = todo.pop()
            for name, attr in vars(PreparedMesh).items():
                if isinstance(attr, cached_property):
                    getattr(m, name)
            if m.centred[0] is not m:
                todo.append(m.centred[0])
        return self

    @property
    def trimesh(self) -> trimesh.Trimesh:
        """The geometry as a trimesh (metres, no visuals)."""
        return self._trimesh

    @cached_property
    def face_normals(self) -> np.ndarray:
        """(F, 3) float64 unit face normals, object frame (zero for degenerate faces)."""
        v = self.vertices[self.faces]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        return np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)

    @cached_property
    def face_vertices(self) -> np.ndarray:
        """(F, 3, 3) float64 triangle corners, object frame."""
        return self.vertices[self.faces]

    @cached_property
    def embree(self) -> "EmbreeBVH":
        """The Embree BVH (vertices shifted by `.origin`, scaled by `.scale`), built on first use."""
        return EmbreeBVH(self.vertices, self.faces)

    @cached_property
    def centred(self) -> tuple["PreparedMesh", np.ndarray]:
        """(this mesh with its bounding-box centre c moved to the origin, c (3,) metres).

        The network was trained on meshes centred this way (its XYZ maps and pose update pivot
        on the object origin), so the refiner works on the centred copy; a pose of the copy
        converts back with T_cam_obj = T_cam_centred @ translation(-c). No copy if c ~ 0."""
        c = (self.vertices.min(0) + self.vertices.max(0)) / 2
        if np.linalg.norm(c) <= 1e-6 * max(float(np.ptp(self.vertices, axis=0).max()), 1e-9):
            return self, np.zeros(3)
        mesh = trimesh.Trimesh(self.vertices - c, self.faces, process=False)
        return PreparedMesh(mesh, appearance=self.appearance, name=self.name, diameter=self.diameter), c

    @cached_property
    def sample_points(self) -> np.ndarray:
        """(<=1000, 3) vertices drawn once (seed 0), used for crop boxes."""
        rng = np.random.default_rng(0)
        n = len(self.vertices)
        idx = rng.choice(n, size=min(n, 1000), replace=False)
        return self.vertices[idx]

    @cached_property
    def principal_axis(self) -> tuple[np.ndarray, np.ndarray]:
        """(centre (3,), unit axis (3,)), object frame: the surface's area-weighted centroid and
        the eigenvector of its second-moment matrix whose eigenvalue stands apart from the other
        two (eigenvalues l0 <= l1 <= l2: the largest's if (l1 - l0) / l1 < (l2 - l1) / l2, else the
        smallest's; a body of revolution's axis, a box's long or short axis). Exact over the
        triangles: a uniform triangle (a, b, c) has mean m = (a + b + c) / 3 and
        E[x x^T] = (a a^T + b b^T + c c^T + 9 m m^T) / 12."""
        v = self.face_vertices
        area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
        w = area / area.sum() if area.sum() > 0 else np.full(len(v), 1.0 / len(v))
        m = v.mean(1)
        centre = w @ m
        q, mc = v - centre, m - centre
        second = (np.einsum("f,fki,fkj->ij", w, q, q) + 9 * np.einsum("f,fi,fj->ij", w, mc, mc)) / 12
        ev, V = np.linalg.eigh(second)
        axis = V[:, 2] if (ev[1] - ev[0]) * ev[2] < (ev[2] - ev[1]) * ev[1] else V[:, 0]
        return centre, axis / np.linalg.norm(axis)

    @cached_property
    def bbox_corners(self) -> np.ndarray:
        """(8, 3) corners of the axis-aligned box in the object frame."""
        lo, hi = self.vertices.min(0), self.vertices.max(0)
        return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])

    @cached_property
    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        """(centre (3,), radius) metres, object frame: centred on the bounding box, radius
        the farthest vertex (encloses the mesh; not the minimal sphere)."""
        c = (self.vertices.min(0) + self.vertices.max(0)) / 2
        return c, float(np.sqrt(((self.vertices - c) ** 2).sum(1).max()))

    @cached_property
    def diameter(self) -> float:
        """Max distance between two vertices, metres (over the convex hull's vertices)."""
        try:
            pts = np.asarray(self._trimesh.convex_hull.vertices, dtype=np.float64)
        except Exception:  # degenerate (planar) meshes have no 3-D hull
            pts = self.vertices
        if len(pts) > 1500:  # bounded memory/time; the max pair is found to ~0.1 % in practice
            pts = pts[np.random.default_rng(0).choice(len(pts), 1500, replace=False)]
        sq, d2 = (pts * pts).sum(1), 0.0
        for i in range(0, len(pts), 256):  # |a|^2 + |b|^2 - 2 a.b in row blocks that stay in cache
            d2 = max(d2, float((sq[i:i + 256, None] + sq[None, :] - 2 * pts[i:i + 256] @ pts.T).max()))
        return float(np.sqrt(max(d2, 0.0)))


def as_prepared(mesh, name: str = "mesh") -> PreparedMesh:
    """mesh: PreparedMesh | trimesh.Trimesh | path -> PreparedMesh (no copy if prepared)."""
    if isinstance(mesh, PreparedMesh):
        return mesh
    if isinstance(mesh, (trimesh.Trimesh, str, Path)):
        return PreparedMesh(mesh)
    raise InputError(f"{name} must be a trimesh.Trimesh, a mesh file path or a PreparedMesh, got {type(mesh).__name__}.")
