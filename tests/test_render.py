"""Embree renderer: analytic depths, silhouettes, crops, appearance, scenes, errors."""

import numpy as np
import pytest
import trimesh

from scflow2 import InputError, PreparedMesh
from scflow2.render import render, render_scene
from scflow2.geometry import make_pose, pixel_rays, se3_act, so3_exp
from scflow2.render import Appearance, Light
from scflow2.refine.crop import CropBox


def test_box_front_face_depth_exact(box_mesh, K_vga):
    T = make_pose(so3_exp([0, 0, 0.3]), [0.01, -0.02, 0.7])  # rotation about Z keeps the face parallel
    r = render(box_mesh, K_vga, T, (480, 640))
    inner = r.mask & (np.abs(r.normals_cam[..., 2] + 1) < 1e-6)
    assert inner.sum() > 3000
    np.testing.assert_allclose(r.depth[inner], 0.7 - 0.02, rtol=1e-5)


def test_tilted_box_face_depth_matches_plane(box_mesh, K_vga):
    T = make_pose(so3_exp([0.4, -0.3, 0.2]), [0.0, 0.0, 0.6])
    r = render(box_mesh, K_vga, T, (480, 640))
    rays = pixel_rays(K_vga, 480, 640)
    checked = 0
    for axis in range(3):
        for sign in (-1, 1):
            n_obj = np.zeros(3)
            n_obj[axis] = sign
            n_cam = T[:3, :3] @ n_obj
            p_cam = T[:3, :3] @ (n_obj * np.array([0.05, 0.03, 0.02])) + T[:3, 3]
            face = r.mask & (np.abs(r.normals_cam @ n_cam - 1) < 1e-5)
            face &= np.abs(np.abs(r.xyz_obj[..., axis]) - [0.05, 0.03, 0.02][axis]) < 1e-7
            # interior: erode by 2 px to stay off edges
            from scipy.ndimage import binary_erosion
            face = binary_erosion(face, iterations=2)
            if face.sum() == 0:
                continue
            z_plane = (n_cam @ p_cam) / (rays[face] @ n_cam)
            np.testing.assert_allclose(r.depth[face], z_plane, rtol=1e-5)
            checked += 1
    assert checked >= 2


def test_sphere_silhouette_area(sphere_mesh):
    f, z, rad = 1000.0, 1.0, 0.05
    K = np.array([[f, 0, 119.5], [0, f, 119.5], [0, 0, 1]])
    r = render(sphere_mesh, K, make_pose(np.eye(3), [0, 0, z]), (240, 240))
    expected = np.pi * rad**2 * f**2 / z**2
    assert abs(r.mask.sum() - expected) / expected < 0.01


def test_xyz_obj_reprojects_to_depth(bumpy_mesh, K_vga, rng):
    T = make_pose(so3_exp(rng.normal(size=3)), [0.02, 0.01, 0.5])
    r = render(bumpy_mesh, K_vga, T, (480, 640))
    pts_cam = se3_act(T, r.xyz_obj[r.mask])
    np.testing.assert_allclose(pts_cam[:, 2], r.depth[r.mask], rtol=1e-6)
    assert np.all(r.face_id[~r.mask] == -1) and np.all(r.face_id[r.mask] >= 0)
    assert r.rgb.dtype == np.float32 and r.depth.dtype == np.float32


def test_render_at_crop_K_equals_cropping_full_render(bumpy_mesh, K_vga):
    T = make_pose(so3_exp([0.3, 0.5, -0.2]), [0.01, 0.0, 0.5])
    full = render(bumpy_mesh, K_vga, T, (480, 640))
    # side / S = 1 (integer shift) and 2 (every other pixel): crop pixels land on pixel centres.
    for x_lo, y_lo, side in [(200.5, 150.5, 128.0), (180.0, 120.0, 256.0)]:
        box = CropBox(x_lo, y_lo, side, 128)
        crop = render(bumpy_mesh, box.K_crop(K_vga), T, (128, 128))
        step = side / 128
        cols = (x_lo + (np.arange(128) + 0.5) * step).round().astype(int)
        rows = (y_lo + (np.arange(128) + 0.5) * step).round().astype(int)
        ref = full.depth[np.ix_(rows, cols)]
        np.testing.assert_allclose(crop.depth, ref, atol=1e-6)
        np.testing.assert_array_equal(crop.face_id, full.face_id[np.ix_(rows, cols)])


def test_lambert_shading_and_uniform_colour(box_mesh, K_vga):
    T = make_pose(np.eye(3), [0, 0, 0.7])
    app = Appearance(color=(1.0, 0.5, 0.25))
    pm = PreparedMesh(box_mesh.trimesh, appearance=app)
    r = render(pm, K_vga, T, (480, 640), light=Light(direction=(0, 0, -1), ambient=0.2, diffuse=0.8))
    px = r.rgb[242, 325]
    np.testing.assert_allclose(px, np.array([1.0, 0.5, 0.25]) * 1.0, atol=1e-6)
    np.testing.assert_allclose(r.rgb[0, 0], 0.5)


def test_vertex_and_texture_appearance(K_vga):
    m = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    vc = np.zeros((len(m.vertices), 3)); vc[:, 0] = 1.0
    r = render(PreparedMesh(m, appearance=Appearance(vertex_colors=vc)), K_vga,
               make_pose(np.eye(3), [0, 0, 0.6]), (480, 640), light=Light(ambient=1.0, diffuse=0.0))
    np.testing.assert_allclose(r.rgb[r.mask].mean(0), [1, 0, 0], atol=1e-6)
    tex = np.zeros((4, 4, 3)); tex[..., 1] = 1.0
    uv = np.random.default_rng(0).uniform(size=(len(m.vertices), 2))
    r = render(PreparedMesh(m, appearance=Appearance(uv=uv, texture=tex)), K_vga,
               make_pose(np.eye(3), [0, 0, 0.6]), (480, 640), light=Light(ambient=1.0, diffuse=0.0))
    np.testing.assert_allclose(r.rgb[r.mask].mean(0), [0, 1, 0], atol=1e-6)


def test_scene_nearest_hit_and_instances(box_mesh, sphere_mesh, K_vga):
    T_box = make_pose(np.eye(3), [0, 0, 0.8])
    T_sph = make_pose(np.eye(3), [0.03, 0.0, 0.6])  # in front of part of the box
    r = render_scene([(box_mesh, T_box), (sphere_mesh, T_sph)], K_vga, (480, 640))
    assert r.instance[242, 355] == 1
    assert 0.55 <= r.depth[242, 355] < 0.56
    assert (r.instance == 0).sum() > 0 and (r.instance == 1).sum() > 0
    alone = render(box_mesh, K_vga, T_box, (480, 640))
    assert (r.instance == 0).sum() < alone.mask.sum()


def test_a_pose_beyond_float_range_renders_nothing(box_mesh, K_vga):
    """A finite pose whose projection overflows casts no ray (an empty render, no exception)."""
    with np.errstate(over="ignore", invalid="ignore"):
        r = render(box_mesh, K_vga, make_pose(np.eye(3), [1e306, 0.0, 1.0]), (48, 64))
    assert not r.mask.any() and not r.depth.any()


def test_bvh_is_built_once(bumpy_mesh, K_vga):
    T = make_pose(np.eye(3), [0, 0, 0.5])
    render(bumpy_mesh, K_vga, T, (64, 64))
    scene = bumpy_mesh.embree
    render(bumpy_mesh, K_vga, T, (64, 64))
    assert bumpy_mesh.embree is scene


def test_principal_axis_of_a_turned_cylinder_and_of_surface_samples(bumpy_mesh):
    """A cylinder 12 cm long, turned and moved: its principal axis is the turned z axis through
    the moved centre; for the asymmetric blob, the centre and axis match 200k uniform surface
    samples' mean and covariance eigenvector (the exact per-triangle moments)."""
    R, t = so3_exp([0.3, -0.5, 0.2]), np.array([0.01, 0.02, -0.005])
    cyl = trimesh.creation.cylinder(radius=0.03, height=0.12, sections=64)
    cyl.apply_transform(make_pose(R, t))
    centre, axis = PreparedMesh(cyl).principal_axis
    np.testing.assert_allclose(centre, t, atol=1e-9)
    assert abs(axis @ R[:, 2]) == pytest.approx(1.0, abs=1e-9)
    centre, axis = bumpy_mesh.principal_axis
    pts = trimesh.sample.sample_surface(bumpy_mesh.trimesh, 200_000, seed=0)[0]
    np.testing.assert_allclose(centre, pts.mean(0), atol=3e-4)
    ev, V = np.linalg.eigh(np.cov(pts.T))
    expect = V[:, 2] if (ev[1] - ev[0]) / ev[1] < (ev[2] - ev[1]) / ev[2] else V[:, 0]
    assert abs(axis @ expect) > 0.999 and np.linalg.norm(axis) == pytest.approx(1.0)


@pytest.mark.parametrize(
    "mesh, match",
    [
        (trimesh.Trimesh(np.zeros((3, 3)), np.zeros((0, 3), int)), "no faces"),
        (trimesh.Trimesh(np.array([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]]) * 0.01, [[0, 1, 2]], process=False), "NaN"),
        (trimesh.creation.box(extents=(100, 60, 40)), "millimetres"),
    ],
)
def test_bad_meshes_raise(mesh, match):
    with pytest.raises(InputError, match=match):
        PreparedMesh(mesh)


def test_missing_mesh_file_raises(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        PreparedMesh(tmp_path / "nope.ply")


def test_mesh_path_in_mm(tmp_path):
    p = tmp_path / "box.ply"
    trimesh.creation.box(extents=(100, 60, 40)).export(p)
    pm = PreparedMesh(p, units="mm")
    assert pm.vertices.max() == pytest.approx(0.05)


@pytest.mark.parametrize(
    "K, T, size, match",
    [
        (np.eye(3)[:2], np.eye(4), (10, 10), "intrinsics"),
        (np.diag([-500.0, 500, 1]), np.eye(4), (10, 10), "focal"),
        (np.diag([500.0, 500, 1]), np.diag([1.0, 1, 2, 1]), (10, 10), "not rigid"),
        (np.diag([500.0, 500, 1]), np.full((4, 4), np.nan), (10, 10), "NaN"),
        (np.diag([500.0, 500, 1]), np.eye(3), (10, 10), r"\(4, 4\)"),
        (np.diag([500.0, 500, 1]), np.eye(4), (0, 10), "positive"),
        (np.diag([500.0, 500, 1]), np.diag([1.0, 1, -1, 1]), (10, 10), r"det\(R\) = -1"),
        (np.diag([500.0, 500, 1]), np.diag([1.0, 1, 1, 2]), (10, 10), "last row"),
        (np.diag([500.0, 500, 2]), np.eye(4), (10, 10), "no skew"),
        (np.array([[500.0, 3, 5], [0, 500, 5], [0, 0, 1]]), np.eye(4), (10, 10), "no skew"),
    ],
)
def test_bad_render_arguments_raise(box_mesh, K, T, size, match):
    with pytest.raises(InputError, match=match):
        render(box_mesh, K, T, size)
    assert issubclass(InputError, ValueError)


def test_prepared_mesh_warm_builds_what_refine_uses_and_the_exact_diameter():
    """warm() builds the BVH, the centred copy and its BVH and every other lazy property (a second
    call builds nothing); the diameter is the largest vertex distance of the hull (brute force)."""
    m = trimesh.creation.icosphere(3)
    m.apply_scale([0.05, 0.03, 0.02])
    m.apply_translation([0.1, 0.0, 0.0])
    pm = PreparedMesh(m)
    assert "embree" not in vars(pm)
    assert pm.warm() is pm
    centred = pm.centred[0]
    assert centred is not pm and {"embree", "principal_axis", "sample_points", "diameter"} <= set(vars(centred))
    assert {"embree", "principal_axis", "sample_points", "bbox_corners"} <= set(vars(pm))
    v = np.asarray(m.convex_hull.vertices)
    brute = np.sqrt(((v[:, None] - v[None]) ** 2).sum(-1).max())
    assert pm.diameter == pytest.approx(brute, rel=1e-12) and pm.diameter == pytest.approx(0.1, rel=1e-3)
