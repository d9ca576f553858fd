"""The benchmark's methods (rows): a method is a callable (frame, T_init) -> (4, 4) pose, or a
(pose, seconds) pair when it reports its own time. Standard ones: the initial pose itself,
scflow2 (PoseRefiner on the full frame), Open3D ICP / GICP (the strong recipe of
EVALUATION.md; open3d is imported lazily and optional) and chains of two methods.

Conventions: metres, T_cam_obj (4, 4), OpenCV K.
"""

from __future__ import annotations

import math
import sys
import time
import warnings
from pathlib import Path
from typing import Callable, Sequence, Union

import cv2
import numpy as np

from scflow2 import RefinerConfig
from scflow2.geometry.se3 import rotation_angle_deg, se3_act
from scflow2.render import render

from ..data.scene import SceneConfig
from .frames import Frame
from .protocol import DEFAULT_METHODS, EXTRA_METHODS, GICP_EPSILON, ICP_METHODS

PoseOut = Union[np.ndarray, tuple]
Method = Callable[[Frame, np.ndarray], PoseOut]


def initial_method(frame: Frame, T0: np.ndarray) -> PoseOut:
    """The 'initial' row: the initial pose itself, zero time."""
    return np.asarray(T0, np.float64), 0.0


class Scflow2Method:
    """scflow2 PoseRefiner (bundled default model or model_dir), refine() on the full frame.
    The last few results are cached by (frame, T0) so that a chained method ('scflow2+icp')
    reuses them and reports their time."""

    def __init__(self, model_dir: str | Path | None = None, iterations: int | None = None, threads: int | None = None,
                 refiner=None, config=None, use_mask: bool = False):
        from scflow2 import PoseRefiner, RefinerConfig, default_model_dir

        self.model_dir = Path(model_dir) if model_dir is not None else default_model_dir()
        self.refiner = refiner if refiner is not None else PoseRefiner.from_onnx(
            self.model_dir, threads=threads, config=config or RefinerConfig())
        self.iterations = iterations
        self.use_mask = use_mask  # pass the frame's ground-truth visible mask (an oracle detector's)
        self._memo: dict = {}
        self.outcomes: dict[int, list[tuple[str, str]]] = {}  # level (deg) -> [(chosen, status)]

    def __call__(self, frame: Frame, T0: np.ndarray) -> PoseOut:
        key = (id(frame), np.asarray(T0, np.float64).tobytes(), self.iterations)
        if key not in self._memo:
            t0 = time.perf_counter()
            res = self.refiner.refine(frame.rgb, frame.depth, frame.K, frame.mesh, T0, iterations=self.iterations,
                                      mask=frame.mask if self.use_mask else None)
            dt = time.perf_counter() - t0
            level = int(round(rotation_angle_deg(T0[:3, :3] @ frame.T_gt[:3, :3].T)))
            self.outcomes.setdefault(level, []).append((res.chosen, res.status.value))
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
        T0 = np.asarray(T0, np.float64)
        clouds = self._clouds(frame, T0)
        if clouds is None:
            return T0
        return self._register(*clouds, T0) @ T0

    def _clouds(self, frame: Frame, T0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """-> (model (N, 3) camera frame at T0, model normals (N, 3), scene (M, 3) camera
        frame), or None when fewer than 10 points of either are found."""
        K, (h, w), diam = frame.K, frame.size, frame.diameter
        r = render(frame.mesh, K, T0, (h, w))
        if r.mask.sum() < 10:
            return None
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
            return None
        keep = self._subsample(len(u), self.max_scene_points)
        u, v = u[keep], v[keep]
        zz = z[v, u].astype(np.float64)
        scene = (np.stack([u, v, np.ones_like(u)], 1).astype(np.float64) @ np.linalg.inv(K).T) * zz[:, None]
        return model, model_n, scene

    def _register(self, model: np.ndarray, model_n: np.ndarray, scene: np.ndarray, T0: np.ndarray) -> np.ndarray:
        """Coarse-to-fine robust ICP of model (source) to scene (target) -> (4, 4) T_icp."""
        o3d, reg = self.o3d, self.o3d.pipelines.registration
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
        return T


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
    """Standard methods by name: initial, network, polish, polish+register, scflow2-no-rescue,
    scflow2, scflow2+mask (given the ground truth's visible mask), scflow2-2pass, icp, gicp,
    scflow2+icp. ICP rows are
    skipped with a warning when open3d cannot be imported."""
    unknown = [n for n in names if n not in DEFAULT_METHODS + EXTRA_METHODS]
    if unknown:
        raise ValueError(f"unknown methods {unknown}; choose from {list(DEFAULT_METHODS + EXTRA_METHODS)} (or pass callables)")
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
        elif n == "network":
            out[n] = Scflow2Method(model_dir, iterations, config=RefinerConfig(select_by_score=False))
        elif n == "polish":  # the full depth polish of the initial pose only (no network, no NN-ICP rescue, no turn check)
            out[n] = Scflow2Method(model_dir, iterations=0, config=RefinerConfig(network_below=0.0, register_below=0.0, turn_below=0.0))
        elif n == "polish+register":  # the refiner's classical stages alone: polish, the NN-ICP rescue, the turn check
            out[n] = Scflow2Method(model_dir, iterations=0, config=RefinerConfig(network_below=0.0))
        elif n == "scflow2-no-rescue":  # the default pipeline without the multi-start rescue and the turn check (hypotheses.py)
            out[n] = Scflow2Method(model_dir, iterations, config=RefinerConfig(multistart_below=0.0))
        elif n == "scflow2+mask":  # the default pipeline given the frame's ground-truth visible mask (refine(mask=))
            out[n] = Scflow2Method(model_dir, iterations, use_mask=True)
        elif n == "scflow2-2pass":  # two network passes (re-crop, re-render), then the depth stages
            out[n] = Scflow2Method(model_dir, iterations, config=RefinerConfig(passes=2))
        elif n in ("scflow2", "scflow2+icp"):
            if n == "scflow2+icp" and not icp_ok:
                continue
            sf = sf or Scflow2Method(model_dir, iterations)
            out[n] = sf if n == "scflow2" else chain(sf, IcpMethod("point_to_plane", **(icp_kwargs or {})))
        elif n in ("icp", "gicp") and icp_ok:
            out[n] = IcpMethod("point_to_plane" if n == "icp" else "gicp", **(icp_kwargs or {}))
    return out
