"""Crop from the initial pose (K' = A K, warps with exactly A) and the pose-induced flow."""

import numpy as np
import pytest

from scflow2 import InputError
from scflow2.geometry import make_pose, project, scale_intrinsics, se3_act, so3_exp
from scflow2.refine.crop import (
    CropBox, crop_box_from_pose, dilate_mask, scaled_box, warp_depth, warp_mask, warp_rgb,
)
from scflow2.refine.induced_flow import pose_induced_flow
from scflow2.render import render


def test_box_is_square_and_contains_projection(bumpy_mesh, K_vga):
    T = make_pose(so3_exp([0.2, 0.1, 0.3]), [0.03, -0.02, 0.6])
    box = crop_box_from_pose(bumpy_mesh, K_vga, T, rho=1.1, size=128)
    uv = project(K_vga, se3_act(T, bumpy_mesh.sample_points))
    assert np.all(uv >= [box.x_lo, box.y_lo]) and np.all(uv <= [box.x_lo + box.side, box.y_lo + box.side])
    span = (uv.max(0) - uv.min(0)).max()
    assert box.side == pytest.approx(1.1 * span)
    # K' maps the projected points into the crop consistently with A.
    uv_crop = project(box.K_crop(K_vga), se3_act(T, bumpy_mesh.sample_points))
    homo = np.c_[uv, np.ones(len(uv))] @ box.A.T
    np.testing.assert_allclose(uv_crop, homo[:, :2], atol=1e-9)
    assert np.all((uv_crop > -0.5) & (uv_crop < 127.5))


def test_warps_use_exactly_A_and_pad_outside():
    h, w = 60, 80
    yy, xx = np.mgrid[0:h, 0:w]
    rgb = np.stack([xx * 3 % 256, yy * 4 % 256, np.full_like(xx, 7)], -1).astype(np.uint8)
    depth = (0.5 + 0.001 * xx + 0.01 * yy).astype(np.float32)
    box = CropBox(-10.5, 20.5, 32.0, 32)  # one image pixel per crop pixel, partly outside (left)
    d = warp_depth(depth, box)
    # crop pixel (i, j) <- image pixel (x_lo + 0.5 + j, y_lo + 0.5 + i) = (j - 10, i + 21)
    np.testing.assert_allclose(d[:, 10:], depth[21:53, 0:22])
    assert np.all(d[:, :10] == 0)  # padded, not clipped or shifted
    c = warp_rgb(rgb, box)
    np.testing.assert_array_equal(c[:, 10:], rgb[21:53, 0:22])
    assert np.all(c[:, :10] == 0)
    m = warp_mask(depth > 0.55, box)
    np.testing.assert_array_equal(m[:, 10:], (depth > 0.55)[21:53, 0:22])


def test_depth_warp_is_nearest_not_blended():
    depth = np.zeros((100, 100), np.float32)
    depth[:, 50:] = 1.0
    box = CropBox(10.0, 10.0, 80.0, 37)  # non-integer scale
    d = warp_depth(depth, box)
    assert set(np.unique(d)) <= {0.0, 1.0}


def test_crop_errors(bumpy_mesh, K_vga):
    with pytest.raises(InputError, match="behind"):
        crop_box_from_pose(bumpy_mesh, K_vga, make_pose(np.eye(3), [0, 0, -0.5]), 1.1, 128)
    with pytest.raises(InputError, match="too far or too small"):
        crop_box_from_pose(bumpy_mesh, K_vga, make_pose(np.eye(3), [0, 0, 500.0]), 1.1, 128)


def test_dilate_mask():
    m = np.zeros((20, 20), bool)
    m[10, 10] = True
    assert dilate_mask(m, 2).sum() == 25


def _crop_render(mesh, K, T0, stride=1):
    box = crop_box_from_pose(mesh, K, T0, 1.1, 128)
    Kc = box.K_crop(K) if stride == 1 else scale_intrinsics(box.K_crop(K), stride)
    size = 128 // stride
    return render(mesh, Kc, T0, (size, size)), Kc


def test_induced_flow_zero_for_same_pose(bumpy_mesh, K_vga):
    T0 = make_pose(so3_exp([0.4, 0.2, -0.1]), [0.0, 0.02, 0.55])
    r, Kc = _crop_render(bumpy_mesh, K_vga, T0)
    flow = pose_induced_flow(r.xyz_obj, r.mask, Kc, T0, T0)
    assert np.abs(flow).max() < 1e-9


def test_induced_flow_equals_projected_displacement(bumpy_mesh, K_vga):
    T0 = make_pose(so3_exp([0.4, 0.2, -0.1]), [0.0, 0.02, 0.55])
    T = make_pose(so3_exp([0.45, 0.15, -0.05]), [0.01, 0.015, 0.57])
    r, Kc = _crop_render(bumpy_mesh, K_vga, T0)
    flow = pose_induced_flow(r.xyz_obj, r.mask, Kc, T0, T)
    v, u = np.nonzero(r.mask)
    target = project(Kc, se3_act(T, r.xyz_obj[r.mask]))
    np.testing.assert_allclose(flow[r.mask], target - np.c_[u, v], atol=1e-6)  # start = pixel centre
    assert np.all(flow[~r.mask] == 0)


def test_grid_flow_is_crop_flow_over_stride(bumpy_mesh, K_vga):
    T0 = make_pose(so3_exp([0.4, 0.2, -0.1]), [0.0, 0.02, 0.55])
    T = make_pose(so3_exp([0.5, 0.1, -0.1]), [0.005, 0.02, 0.56])
    g, Kg = _crop_render(bumpy_mesh, K_vga, T0, stride=8)
    assert g.mask.shape == (16, 16) and g.mask.sum() > 20
    flow_g = pose_induced_flow(g.xyz_obj, g.mask, Kg, T0, T)
    box = crop_box_from_pose(bumpy_mesh, K_vga, T0, 1.1, 128)
    Kc = box.K_crop(K_vga)
    pts = g.xyz_obj[g.mask]
    full = project(Kc, se3_act(T, pts)) - project(Kc, se3_act(T0, pts))
    np.testing.assert_allclose(flow_g[g.mask], full / 8, atol=1e-9)
    assert scaled_box(box, 8).size == 16


def test_a_lazy_crop_has_the_eager_crops_status_and_renders(bumpy_mesh, K_vga, monkeypatch):
    """make_crop(lazy=True) renders the full crop only when read, and gives the status, strided
    renders and network inputs of the eager crop: OK, NO_DEPTH (depth only far from the object),
    OUT_OF_IMAGE, and OK decided on the full render when the strided one shows no depth near it."""
    from scflow2.refine import context
    from scflow2.refine.candidate import Status
    from scflow2.refine.context import Frame, make_crop
    from scflow2.refine.inputs import CropInputs
    from scflow2.render import RenderResult, subsample

    T = make_pose(so3_exp([0.2, 0.1, 0.3]), [0.03, -0.02, 0.6])
    ren = render(bumpy_mesh, K_vga, T, (480, 640))
    rgb = np.full((480, 640, 3), 90, np.uint8)
    seen = np.where(ren.mask, ren.depth, 0).astype(np.float32)
    far = np.zeros((480, 640), np.float32)
    far[:20, :20] = 1.0  # valid depth, but nowhere near the object
    for depth, status in ((seen, Status.OK), (far, Status.NO_DEPTH)):
        eager = make_crop(Frame(rgb, depth, K_vga), bumpy_mesh, T, 1.1, 128, 8)
        lazy = make_crop(Frame(rgb, depth, K_vga), bumpy_mesh, T, 1.1, 128, 8, lazy=True)
        assert eager.status is lazy.status is status
        assert ("_render" in lazy.__dict__) is (status is Status.NO_DEPTH)  # decided on the strided render when it can be
        for s in (2, 4):
            a, b = eager.strided(s), lazy.strided(s)
            for k in ("mask", "depth", "xyz_obj", "normals_cam"):
                np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
        np.testing.assert_array_equal(subsample(lazy.render, 2).depth, lazy.strided(2).depth)
        assert lazy.strided(1) is lazy.render
        for f in CropInputs.__dataclass_fields__:
            np.testing.assert_array_equal(getattr(eager.inputs, f), getattr(lazy.inputs, f))
        np.testing.assert_array_equal(eager.grid_real_depth, lazy.grid_real_depth)
    off = make_pose(np.eye(3), [2.0, 0.0, 0.6])  # in front of the camera, outside the image
    for lazy_flag in (False, True):
        c = make_crop(Frame(rgb, seen, K_vga), bumpy_mesh, off, 1.1, 128, 8, lazy=lazy_flag)
        assert c.status is Status.OUT_OF_IMAGE and ("_render" in c.__dict__) is not lazy_flag and not c._strided
    # the strided render shows no hit near valid depth, the full one does: the full render decides (OK)
    blank = lambda *a, **k: RenderResult(*(np.zeros((64, 64), bool) if i == 2 else np.zeros((64, 64)) for i in range(7)))  # noqa: E731
    monkeypatch.setattr(context, "render_strided", blank)
    c = make_crop(Frame(rgb, seen, K_vga), bumpy_mesh, T, 1.1, 128, 8, lazy=True)
    assert c.status is Status.OK and "_render" in c.__dict__
