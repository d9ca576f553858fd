"""Shared, generated fixtures: meshes, cameras, poses. Hermetic and CPU-only."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from scflow2.geometry.se3 import make_pose, random_rotation
from scflow2.render import PreparedMesh

REPO = Path(__file__).resolve().parents[1]
LMO_DIR = REPO.parent / "shared" / "data" / "lmo_real_frame"


@pytest.fixture(scope="session")
def refiner():
    """The bundled default model with the default RefinerConfig."""
    import scflow2

    return scflow2.PoseRefiner.from_onnx(scflow2.default_model_dir())


@pytest.fixture(scope="session")
def network_refiner():
    """The bundled default model with the network on every call (network_below=0)."""
    import scflow2

    return scflow2.PoseRefiner.from_onnx(scflow2.default_model_dir(), config=scflow2.RefinerConfig(network_below=0.0))


@pytest.fixture(scope="session")
def frame():
    """The bundled demo frame (scflow2.demo.sample_frame(0))."""
    from scflow2.demo import sample_frame

    return sample_frame(0)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def box_mesh() -> PreparedMesh:
    """A 10 x 6 x 4 cm box centred at the origin."""
    return PreparedMesh(trimesh.creation.box(extents=(0.10, 0.06, 0.04)), name="box")


@pytest.fixture(scope="session")
def sphere_mesh() -> PreparedMesh:
    """A 5 cm radius icosphere (20k faces)."""
    return PreparedMesh(trimesh.creation.icosphere(subdivisions=5, radius=0.05), name="sphere")


@pytest.fixture(scope="session")
def bumpy_mesh() -> PreparedMesh:
    """An asymmetric, textured-by-vertex-colour blob (~5k faces), 12 cm across."""
    m = trimesh.creation.icosphere(subdivisions=4, radius=0.05)
    v = m.vertices
    v = v * (1 + 0.25 * np.sin(7 * v[:, :1] / 0.05) * np.cos(5 * v[:, 1:2] / 0.05)) * [1.2, 0.9, 0.7]
    colors = (0.5 + 0.5 * np.sin(v * 60)) * 255
    mesh = trimesh.Trimesh(v, m.faces, vertex_colors=colors.astype(np.uint8), process=False)
    return PreparedMesh(mesh, name="bumpy")


@pytest.fixture(scope="session")
def K_vga() -> np.ndarray:
    """640 x 480 intrinsics (LM-like)."""
    return np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])


def random_pose(rng: np.random.Generator, z: float = 0.6, xy: float = 0.05) -> np.ndarray:
    """A random rotation at about z metres in front of the camera."""
    return make_pose(random_rotation(rng), [rng.uniform(-xy, xy), rng.uniform(-xy, xy), z])


def torch_batch(refiner, rgb, depth, K, mesh: PreparedMesh, T0: np.ndarray) -> tuple[dict, np.ndarray]:
    """The training-model batch (B = 1) holding exactly what the SDK prepares for one object
    (on the bounding-box-centred mesh), and T_obj_centred to map SDK poses into that frame."""
    import torch

    from scflow2.geometry import make_pose
    from scflow2.refine.context import Frame, make_crop

    mesh_c, c = mesh.centred
    C = make_pose(np.eye(3), c)
    T0 = T0 @ C
    m = refiner.manifest
    p = make_crop(Frame(rgb, depth, K), mesh_c, T0, refiner.config.rho, m.crop_size, m.stride)
    t = lambda a: torch.from_numpy(np.asarray(a, np.float32))[None]  # noqa: E731
    return {"real_rgb": t(p.inputs.real_rgb), "real_xyz": t(p.inputs.real_xyz), "ren_rgb": t(p.inputs.ren_rgb),
            "ren_xyz": t(p.inputs.ren_xyz), "grid_xyz_obj": t(p.grid_xyz), "grid_mask": t(p.grid_mask),
            "grid_ren_depth": t(p.grid_ren_depth), "grid_real_depth": t(p.grid_real_depth), "K_grid": t(p.K_grid),
            "T0": t(T0)}, C


def assert_trajectory_matches(sdk_poses: list, torch_poses: list, C: np.ndarray) -> None:
    """SDK poses after each iteration (mapped into the centred frame by C) vs torch:
    translation to 1e-5 m, rotation to 1e-4 rad."""
    assert len(sdk_poses) == len(torch_poses) + 1
    for k, P in enumerate(torch_poses, start=1):
        Pt = P[0].double().numpy()
        Ps = sdk_poses[k] @ C
        assert np.abs(Ps[:3, 3] - Pt[:3, 3]).max() < 1e-5, k
        dR = Ps[:3, :3] @ Pt[:3, :3].T
        assert np.abs((dR - dR.T) / 2).max() < 1e-4, k  # angle to first order (trace is ill-conditioned)


def far_pose(frame, dx=0.25, dz=0.2):
    """The demo frame's ground truth moved dx across the view and dz along z (the demo object is
    0.30 m across: about a diameter off; without help the refiner returns a pose ~0.3 m off)."""
    T = frame.T_gt.copy()
    T[0, 3] += dx
    T[2, 3] += dz
    return T


def _blotches(x, n):
    """Blotches in angle about z and in height (no period a small turn could alias)."""
    a, z = np.arctan2(x[:, 1], x[:, 0]), 100 * x[:, 2]
    f = np.sin(5 * a + 0.7 * z) + np.sin(11 * a - 1.3 * z + 1) + np.sin(3 * a + 2.9 * z + 2)
    return 0.5 + 0.3 * np.sign(f)[:, None] * np.array([1.0, 0.9, 0.7])


@pytest.fixture(scope="session")
def textured_cylinder() -> PreparedMesh:
    """A 10 cm wide, 12 cm tall cylinder about z with blotches on it: its turn about its axis
    leaves the depth unchanged and moves the texture."""
    from scflow2.render import Appearance

    return PreparedMesh(trimesh.creation.cylinder(radius=0.05, height=0.12, sections=96), name="textured cylinder",
                        appearance=Appearance(albedo_fn=_blotches))
