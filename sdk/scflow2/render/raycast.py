"""Embree ray-cast renderer: RGB, depth, mask, object coordinates, normals, face ids.

Convention: rays go from the camera centre through integer pixel centres (see
`geometry.camera`), directions K^-1 [u, v, 1] (unnormalised, so the ray parameter is the
camera Z). Each mesh is intersected in its own object frame, so its BVH is built once and
reused for every pose; a scene of several meshes keeps, per pixel, the nearest hit.
Depth is Embree's float32 ray parameter (relative error ~1e-7, i.e. < 0.1 um at 1 m);
xyz_obj = origin + t * direction is formed in float64 from it.
Shading: albedo * (ambient + diffuse * max(0, n.l)) + specular * max(0, r.v)^shininess, with
the light direction l given in the camera frame (pointing from the surface to the light).
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from ..geometry.camera import project
from ..geometry.se3 import se3_act
from ..validate import check_image_size, check_K, check_pose
from .mesh import Appearance, PreparedMesh, as_prepared


@dataclass(frozen=True)
class Light:
    """Directional light, camera frame. direction: unit vector surface -> light."""

    direction: tuple[float, float, float] = (0.0, 0.0, -1.0)
    ambient: float = 0.4
    diffuse: float = 0.6
    specular: float = 0.0
    shininess: float = 16.0


@dataclass(frozen=True)
class RenderResult:
    """Per-pixel outputs of one render, all (H, W[, C]).

    rgb: float32 in [0, 1] (None when rendered with shade=False); depth: float32 camera Z metres, 0 = background; mask: bool;
    xyz_obj: float64 object-frame hit point of the mesh that was hit (0 on background);
    normals_cam: float32 unit normals facing the camera (0 on background);
    face_id: int32 face index (-1 on background); instance: int16 index of the mesh in the
    scene (-1 on background).
    """

    rgb: np.ndarray | None
    depth: np.ndarray
    mask: np.ndarray
    xyz_obj: np.ndarray
    normals_cam: np.ndarray
    face_id: np.ndarray
    instance: np.ndarray = field(repr=False)


def _sphere_window(K: np.ndarray, c, r: float):
    """Pixel box (u0, u1, v0, v1) (float) bounding the projection of a sphere (centre c,
    camera frame, radius r; needs c_z > r): per axis, the two tangent planes through the camera
    centre, x = (X Z +- r sqrt(X^2 + Z^2 - r^2)) / (Z^2 - r^2). K has no skew (check_K)."""
    X, Y, Z = c
    d = Z * Z - r * r
    ax = math.sqrt(max(X * X + Z * Z - r * r, 0.0))
    ay = math.sqrt(max(Y * Y + Z * Z - r * r, 0.0))
    fx, cx, fy, cy = K[0, 0], K[0, 2], K[1, 1], K[1, 2]
    return (fx * ((X * Z - r * ax) / d) + cx, fx * ((X * Z + r * ax) / d) + cx,
            fy * ((Y * Z - r * ay) / d) + cy, fy * ((Y * Z + r * ay) / d) + cy)


def _ray_window(mesh: PreparedMesh, K: np.ndarray, T_cam_obj: np.ndarray, h: int, w: int):
    """Pixel rectangle (u0, u1, v0, v1) that can contain the mesh: the projected bounding box
    corners, intersected with the projected bounding sphere (tighter for round or rotated
    shapes); the whole image when the box straddles the camera plane."""
    corners = se3_act(T_cam_obj, mesh.bbox_corners)
    if np.any(corners[:, 2] <= 1e-6):
        return 0, w, 0, h
    uv = project(K, corners)
    (lo_u, lo_v), (hi_u, hi_v) = uv.min(0).tolist(), uv.max(0).tolist()
    centre, radius = mesh.bounding_sphere
    c = (T_cam_obj[:3, :3] @ centre + T_cam_obj[:3, 3]).tolist()
    if c[2] > radius * 1.001:
        su0, su1, sv0, sv1 = _sphere_window(K, c, radius)
        lo_u, hi_u, lo_v, hi_v = max(lo_u, su0), min(hi_u, su1), max(lo_v, sv0), min(hi_v, sv1)
    if not all(map(math.isfinite, (lo_u, hi_u, lo_v, hi_v))):  # an overflowing pose: nothing to cast
        return 0, 0, 0, 0
    u0, v0 = math.floor(lo_u - 1), math.floor(lo_v - 1)
    u1, v1 = math.ceil(hi_u + 2), math.ceil(hi_v + 2)
    return max(u0, 0), min(u1, w), max(v0, 0), min(v1, h)


_POOL: ThreadPoolExecutor | None = None
_THREADS = 1
_MIN_RAYS_PER_THREAD = 2048


def set_render_threads(n: int) -> None:
    """Cast rays on n threads (embreex releases the GIL; ~1.7x on 2 cores). Default 1, so
    that data-loader worker processes do not oversubscribe the CPU."""
    global _POOL, _THREADS
    old = _POOL
    _POOL = ThreadPoolExecutor(max(1, int(n))) if int(n) > 1 else None
    _THREADS = max(1, int(n))
    if old is not None:
        old.shutdown(wait=True)


def _cast(scene, origins: np.ndarray, dirs: np.ndarray) -> dict[str, np.ndarray]:
    """Embree first-hit query, split over the render threads when there are enough rays."""
    n, pool = len(dirs), _POOL  # read the global once
    chunks = min(_THREADS, n // _MIN_RAYS_PER_THREAD)
    if pool is None or chunks < 2:
        return scene.run(origins, dirs, output=1)
    bounds = np.linspace(0, n, chunks + 1).astype(int)
    parts = [pool.submit(scene.run, origins[a:b], dirs[a:b], output=1) for a, b in zip(bounds[:-1], bounds[1:])]
    results = [p.result() for p in parts]
    return {k: np.concatenate([r[k] for r in results]) for k in ("primID", "tfar", "u", "v", "Ng")}


def _intersect(mesh: PreparedMesh, T_cam_obj: np.ndarray, rays_cam: np.ndarray, need_uv: bool = True):
    """rays_cam: (N, 3) directions -> (hit index (M,), t (M,), face (M,), uv (M, 2) float32
    barycentrics of the hit face's second and third vertex (None unless need_uv), x_obj (M, 3),
    d_obj (M, 3), unit normal_obj (M, 3)). t is the ray parameter (camera Z, metres)."""
    R, t = T_cam_obj[:3, :3], T_cam_obj[:3, 3]
    origin = -R.T @ t
    dirs = rays_cam @ R  # R^T d for row vectors
    wrap = mesh.embree
    o_scaled = ((origin - wrap.origin) * wrap.scale).astype(np.float32)
    origins = np.empty((len(dirs), 3), np.float32)
    origins[:] = o_scaled
    out = _cast(wrap.scene, origins, dirs.astype(np.float32))
    hit = np.flatnonzero(out["primID"] >= 0)
    tt = out["tfar"].take(hit).astype(np.float64) / wrap.scale
    d = dirs.take(hit, 0)
    ng = out["Ng"].take(hit, 0).astype(np.float64)  # geometric normal (scaling is uniform: direction kept)
    ng /= np.sqrt(np.maximum(np.einsum("ij,ij->i", ng, ng), 1e-300))[:, None]
    uv = np.stack([out["u"].take(hit), out["v"].take(hit)], 1) if need_uv else None
    return hit, tt, out["primID"].take(hit).astype(np.int64), uv, origin + tt[:, None] * d, d, ng


def _reads_bary(app: Appearance) -> bool:
    """Whether _albedo interpolates over the hit face (a texture or vertex colours)."""
    return app.albedo_fn is None and not (app.texture is None and app.vertex_colors is None)


def _albedo(app: Appearance, mesh: PreparedMesh, face, bary, x_obj, n_obj) -> np.ndarray:
    """-> (M, 3) float in [0, 1] surface colour at the hits."""
    if app.albedo_fn is not None:
        return np.clip(app.albedo_fn(x_obj, n_obj), 0, 1)
    if app.texture is None and app.vertex_colors is None:
        return np.broadcast_to(np.asarray(app.color, np.float64), (len(face), 3))
    bary = bary.astype(np.float64)
    w = np.stack([1 - bary[:, 0] - bary[:, 1], bary[:, 0], bary[:, 1]], 1)[..., None]
    tri = mesh.faces[face]
    if app.texture is not None and app.uv is not None:
        uv = (app.uv[tri] * w).sum(1)
        th, tw = app.texture.shape[:2]
        col = np.clip(np.round(uv[:, 0] % 1.0 * (tw - 1)), 0, tw - 1).astype(int)
        row = np.clip(np.round((1 - uv[:, 1] % 1.0) * (th - 1)), 0, th - 1).astype(int)
        return app.texture[row, col, :3]
    return (app.vertex_colors[tri] * w).sum(1)


def _window_rays(K: np.ndarray, u0: int, u1: int, v0: int, v1: int) -> np.ndarray:
    """(N, 3) directions K^-1 [u, v, 1] of the pixels of a window, row-major (K: no skew)."""
    nu, nv = u1 - u0, v1 - v0
    out = np.empty((nv, nu, 3))
    out[..., 0] = ((np.arange(u0, u1, dtype=np.float64) - K[0, 2]) / K[0, 0])[None]
    out[..., 1] = ((np.arange(v0, v1, dtype=np.float64) - K[1, 2]) / K[1, 1])[:, None]
    out[..., 2] = 1.0
    return out.reshape(-1, 3)


def _shade(light: Light, app: Appearance, mesh: PreparedMesh, face, bary, x_obj, n_obj, n_cam, view_dirs) -> np.ndarray:
    """-> (M, 3) float32 shaded colours in [0, 1] (module docstring); view_dirs: camera-frame
    ray directions of the hits."""
    l_cam = np.asarray(light.direction, np.float64)
    l_cam = l_cam / np.linalg.norm(l_cam)
    albedo = _albedo(app, mesh, face, bary, x_obj, n_obj)
    ndotl = np.clip(n_cam @ l_cam, 0, None)
    out = albedo * (light.ambient + light.diffuse * ndotl)[:, None]
    if light.specular > 0:
        view = -view_dirs / np.linalg.norm(view_dirs, axis=1, keepdims=True)
        refl = 2 * ndotl[:, None] * n_cam - l_cam
        spec = np.clip(np.einsum("ij,ij->i", refl, view), 0, None) ** light.shininess
        out = out + light.specular * spec[:, None]
    return np.clip(out, 0, 1)


def render_scene(
    items: Sequence[tuple[PreparedMesh, np.ndarray] | tuple[PreparedMesh, np.ndarray, Appearance]],
    K: np.ndarray,
    size: tuple[int, int],
    light: Light = Light(),
    background: float | tuple[float, float, float] = 0.5,
    shade: bool = True,
) -> RenderResult:
    """Render several meshes together (nearest hit wins).

    items: sequence of (PreparedMesh, T_cam_obj (4, 4) float64 metres[, Appearance]); the
    optional Appearance overrides the mesh's own (same BVH, other colours); K: (3, 3);
    size: (H, W) pixels; background: grey level or RGB in [0, 1]; shade: False skips the
    colours (rgb is None) when only geometry is needed (depth polish, scoring, flow grids).
    Rays are cast only inside the projected bounding box of each mesh.
    Raises InputError on a bad K, pose or size (checks cost microseconds).
    """
    K = check_K(K)
    h, w = check_image_size(size)
    items = [(as_prepared(it[0]), check_pose(it[1], f"items[{i}] pose"), it[2] if len(it) > 2 else None)
             for i, it in enumerate(items)]
    depth = np.zeros((h, w), np.float32)
    face_id = np.full((h, w), -1, np.int32)
    instance = np.full((h, w), -1, np.int16)
    xyz_obj = np.zeros((h, w, 3))
    normals = np.zeros((h, w, 3), np.float32)
    rgb = None
    if shade:
        rgb = np.empty((h, w, 3), np.float32)
        rgb[:] = background
    for k, (mesh, T_cam_obj, appearance) in enumerate(items):
        u0, u1, v0, v1 = _ray_window(mesh, K, T_cam_obj, h, w)
        if u1 <= u0 or v1 <= v0:
            continue
        sub = _window_rays(K, u0, u1, v0, v1)
        app = appearance or mesh.appearance
        hit, t, face, bary, x_obj, d_obj, n_obj = _intersect(mesh, T_cam_obj, sub, shade and _reads_bary(app))
        rows, cols = np.divmod(hit, u1 - u0)
        flat = (rows + v0) * w + cols + u0
        if k > 0:  # several meshes: keep the nearest hit per pixel
            z = depth.ravel()[flat]
            nearer = (z == 0) | (t < z)
            flat, t, face, bary, x_obj, d_obj, n_obj = (None if a is None else a[nearer]
                                                        for a in (flat, t, face, bary, x_obj, d_obj, n_obj))
        n_obj[np.einsum("ij,ij->i", n_obj, d_obj) > 0] *= -1.0  # facing the camera
        n_cam = n_obj @ T_cam_obj[:3, :3].T
        depth.ravel()[flat] = t
        face_id.ravel()[flat] = face
        instance.ravel()[flat] = k
        xyz_obj.reshape(-1, 3)[flat] = x_obj
        normals.reshape(-1, 3)[flat] = n_cam
        if shade:
            rgb.reshape(-1, 3)[flat] = _shade(light, app, mesh, face, bary, x_obj, n_obj, n_cam,
                                     d_obj @ T_cam_obj[:3, :3].T if light.specular > 0 else None)
    mask = instance >= 0
    return RenderResult(rgb, depth, mask, xyz_obj, normals, face_id, instance)


def render(
    mesh: PreparedMesh,
    K: np.ndarray,
    T_cam_obj: np.ndarray,
    size: tuple[int, int],
    light: Light = Light(),
    background: float | tuple[float, float, float] = 0.5,
    shade: bool = True,
) -> RenderResult:
    """Render one mesh. mesh: PreparedMesh; K: (3, 3); T_cam_obj: (4, 4) metres; size: (H, W);
    shade: False = geometry only (rgb None)."""
    return render_scene([(mesh, T_cam_obj)], K, size, light, background, shade)


def render_strided(mesh: PreparedMesh, K: np.ndarray, T_cam_obj: np.ndarray, size: tuple[int, int],
                   stride: int, shade: bool = False) -> RenderResult:
    """Render every `stride`-th pixel of an (H, W) image exactly: pixel (j, i) of the result is
    image pixel (stride j, stride i) (K_s = diag(1/s, 1/s, 1) K), so it equals
    `subsample(render(mesh, K, T, size), stride)`. -> (ceil(H/s), ceil(W/s)) RenderResult."""
    s = int(stride)
    h, w = size
    K_s = np.diag([1.0 / s, 1.0 / s, 1.0]) @ np.asarray(K, np.float64) if s > 1 else K
    return render(mesh, K_s, T_cam_obj, ((h + s - 1) // s, (w + s - 1) // s), shade=shade)


def subsample(ren: RenderResult, stride: int) -> RenderResult:
    """Every `stride`-th pixel of a render (see render_strided)."""
    s = int(stride)
    if s == 1:
        return ren
    return RenderResult(*(None if a is None else a[::s, ::s] for a in (
        ren.rgb, ren.depth, ren.mask, ren.xyz_obj, ren.normals_cam, ren.face_id, ren.instance)))
