"""PoseRefiner: the torch-free refine loop (numpy + onnxruntime), ARCHITECTURE section 2.

    refiner = PoseRefiner.from_onnx(scflow2.default_model_dir())
    result = refiner.refine(rgb, depth, K, mesh, T_cam_obj)
"""

from __future__ import annotations

import threading
import time
import weakref
from dataclasses import dataclass, field, replace
from enum import Enum
from pathlib import Path

import numpy as np
import trimesh

from ..errors import InputError
from ..geometry.camera import scale_intrinsics
from ..geometry.se3 import make_pose, rotation_angle_deg, se3_inverse
from ..render import Light, PreparedMesh, RenderResult, render, render_strided, subsample
from ..validate import check_depth, check_in_front, check_K, check_mask, check_pose, check_rgb
from .crop import crop_box_from_pose, warp_depth, warp_rgb
from .graphs import Graphs
from .hypotheses import HypothesisConfig, rotated_starts, shifted_starts, turned_poses
from .induced_flow import pose_induced_flow, reference_projection
from .inputs import crop_inputs, grid_depth_from_crop
from .manifest import load_manifest
from .polish import PolishConfig, PolishStatus, _moved, polish_pose
from .recentre import MASK_STRIDE, mask_coverage, recentre_on_mask
from .register import RegisterConfig, register_pose
from .relocate import relocation_masks
from .pose_update import POSE_UPDATE_MODES, compose_pose, relative_field
from .score import pose_score

MAX_ITERATIONS = 32
SCORE_STRIDE = 2  # pose_score renders every 2nd crop pixel (the polish's default stride too)


def _new_stage() -> dict[str, float]:
    """Per-stage seconds of the network's loop (`PoseRefiner._loop` adds to them)."""
    return {"encoder": 0.0, "iterations": 0.0, "numpy": 0.0}


class Status(str, Enum):
    OK = "ok"  # refined
    OUT_OF_IMAGE = "out_of_image"  # the crop does not overlap the image: initial pose returned
    NOT_VISIBLE = "not_visible"  # the mesh renders to no grid cell at the initial pose
    NO_DEPTH = "no_depth"  # no valid depth inside the crop: refined from RGB only
    DIVERGED = "diverged"  # the network's pose was implausible (guard): the result comes from the
    # initial pose (itself or its depth polish / registration)
    INVALID_POSE = "invalid_pose"  # the initial pose cannot be cropped (part behind the camera, < 4 px)


@dataclass(frozen=True)
class RefinerConfig:
    """rho: crop side scale; iterations: None = the model's default."""

    rho: float = 1.1
    iterations: int | None = None
    # network passes: pass k > 1 re-crops and re-renders at the previous pass's pose and runs
    # `iterations` more. Measured (40 noise-sweep frames, step-8048 model, network only, 8
    # iterations in all): one pass of 8 -> AR 59.0 / 23.6 at L30 / L50, two passes of 4 -> 69.9 /
    # 40.1; full pipeline one vs two passes of 4: L10 99.2 / 98.7, L30 81.6 / 82.7, L50 40.1 /
    # 52.2, at ~1.6x the time. Default 1 (speed).
    passes: int = 1
    # ... where pass k > 1 runs only for an object whose previous pass moved some point of its
    # box further than this x the diameter (a crop made far from where the object ended up);
    # 0: every pass runs for every object. Step-30544 model, paper-jitter frames (64, tuning
    # seeds 0 / 3, `benchmarks/refiner_variants.py ... paper`): passes=2 ADD < 0.1 d 90.6 / 79.7 ->
    # 93.8 / 79.7 %, AR 93.9 / 84.5 -> 96.9 / 84.0, degraded 1.6 / 1.6 -> 3.1 / 6.2 %; with
    # repass_min_move 0.2 the same at 0.88 / 0.65 of passes=2's median time (0.3: 92.2 % on seed 0)
    repass_min_move: float = 0.0
    polish: PolishConfig = PolishConfig()  # depth polish after the network (polish.py)
    register: RegisterConfig = RegisterConfig()  # NN-ICP rescue of poorly scoring results (register.py)
    hypotheses: HypothesisConfig = HypothesisConfig()  # multi-start rescue of poorly scoring results (hypotheses.py)
    select_by_score: bool = True  # return the best-scoring of initial / network / polished / registered
    # a candidate replaces the initial pose only if it scores this much higher. 0.03 measured
    # (noise-sweep frames, 40 per level, `benchmarks/refiner_variants.py`): degraded share L30
    # 5.0 -> 2.5 %, L50 10.0 -> 7.5 %, AR unchanged at L10-L50 (-0.1), L5 99.5 -> 98.9
    select_margin: float = 0.03
    # nor if it scores below this (the depth supports none of the candidates). 0.3 measured (noise-
    # sweep frames, 40 per level, L3-L50): degraded L40 2 -> 1, L50 2 -> 1 of 40, successes unchanged
    # (0.2-0.4 alike; 0.5 loses successes at L20-L50). Step-37500 model, tuning seeds 0 / 3 (64 per
    # level): 0.45 / 0.55 lost 3-5 AR at L50 (seed 0 67.9 -> 63.8 / 64.8, seed 3 69.9 -> 66.8 / 64.8)
    # for 1-2 frames fewer made worse at L40-L50
    min_score: float = 0.3
    # a refined candidate's (network, hypothesis) depth polish replaces it even when it scores up
    # to this much lower: the polish is the finer of the two, and score differences this small are
    # noise. Set after the real LM-O frame's holepuncher, so that frame no longer tests it blind:
    # 0.01 first (network pose 0.564 at 8.9 mm ADD, its polish 0.558 at 5.0 mm, depth floor 5.2 mm);
    # 0.02 since the score's edge term counts every ring pixel (score.py): the network pose then
    # scored 0.567, its polish 0.556 when the frame's 9 objects are refined together (refine_many's
    # batched network pose differs by ~1e-5 from refine's, and the polish by 0.0025 in score), so
    # 0.01 lost it again (LM-O AR 68.0; 0.015 / 0.02 / 0.03: 69.5). On synthetic frames
    # (`benchmarks/refiner_variants.py`, 64 per level) 0 / 0.01 / 0.02 / 0.03 were alike: seed 0
    # AR L3 / L10 / L30 / L50 99.7 / 98.2 / 91.3 / 55.0 for 0.01-0.03 and equal degraded shares
    # (earlier: seed 0 L30 89.6 / 89.8 / - / 89.8 for 0 / 0.01 / 0.03; held-out seed 1 within 0.2)
    polish_tolerance: float = 0.02
    # also polish the initial pose when another candidate scored best, and hold the others to
    # the margin against the better of the two, so that a small input error is not traded for a
    # pose that merely scores alike (a depth-ambiguous turn, say; test_refiner_api). On since the
    # step-30544 model, with the cheaper settings of initial_polish below. Measured on the noise
    # sweep's seed-0 frames (64 per level, `benchmarks/refiner_variants.py`), off -> on: AR L3 /
    # L5 / L10 / L20 / L30 99.8 / 98.7 / 98.6 / 96.6 / 93.4 -> 99.8 / 99.7 / 99.3 / 96.9 / 93.0,
    # degraded L5 1.6 -> 0 %, the rest unchanged (L50 64.6 either way); the full polish settings
    # for the initial pose: the same AR within 0.1. Paper-jitter frames (seeds 0 / 3, 64 each):
    # identical (ADD < 0.1 d 90.6 / 79.7 %); limiting it to moves <= 0.25 / 0.5 d changed nothing
    # beyond one frame. Step-26500 model, seed 0: L3 / L5 / L10 99.3 / 98.4 / 96.5 -> 99.6 / 98.7 /
    # 98.0, degraded L3 1.6 -> 0 %, L10 3.1 -> 1.6 % (held-out seeds 1 and 2 then: AR within 1.2).
    polish_initial: bool = True
    # the settings of that polish of the initial pose (the best candidate's polish uses `polish`):
    # one render (the initial pose's crop render, every 4th pixel), 4 steps. Sample frame, paired,
    # idle: polish stage 5.9 ms without the initial pose's polish, 9.0 ms with these settings,
    # 10.0 ms at stride 2, 11.9 ms with the full polish settings
    initial_polish: PolishConfig = PolishConfig(steps=4, max_renders=1, render_stride=4)
    # when the initial pose scores best but below this, polish the best refined candidate (the
    # network's pose, or a rescue's) as well (0: never): a refined pose a centimetre off can score
    # as low as a far worse input (0 where the tolerance is 10 mm and the object is 0.18 d off) and
    # reach the truth only through its polish (session 12: paper-jitter seed 4 frame 36, network
    # 0.18 d / score 0.00, its polish 0.01 d / 0.64; before, only the initial pose was polished
    # there). Tuning seeds, paper jitter ADD < 0.1 d: seed 4 87.5 -> 89.1 %, seed 0 96.9 either
    # way; polishing it whatever the input scored cost seed 0's noise L3 0.3 AR (99.8 -> 99.5)
    polish_refined_below: float = 0.6
    # ... only when the best candidate moved some point of the object's box further than this x
    # the diameter from the initial pose (closer, its own polish stands for both)
    polish_initial_min_move: float = 0.05
    # with a mask (refine(..., mask=)): re-centre the initial pose on it (recentre.py) when its
    # silhouette covers less than this fraction of the mask (0: never); the pipeline then starts
    # from the re-centred pose (session 13: tuning seeds, ground-truth masks, benchmarks/hypotheses.md)
    mask_recentre_below: float = 0.5
    # without a mask: an object whose returned pose still scores below relocate_below (0: never)
    # is looked for on the depth image's edges (relocate.py: its silhouette's contour slid and
    # scaled about the initial pose, within guard_far_shift_diameters); the whole pipeline runs
    # again from each of the relocate_starts best placements (re-centred as on a mask), and the
    # best result replaces the pose if it scores >= relocate_accept_min and beats it by
    # select_margin, its centre inside the guard's ellipsoid about the initial pose. Session 14
    # (benchmarks/hypotheses.md): paper jitter ADD < 0.1 d, tuning seeds 3 / 4 87.5 / 89.1 -> 92.2 /
    # 90.6 %, seed 0 unchanged; held-out seeds 1 / 2 87.5 / 85.9 -> 90.6 / 89.1 %, none lost; below
    # 0.3 gained less on seed 4, 0.6 / 0.7 the same as 0.5
    relocate_below: float = 0.5
    relocate_starts: int = 3
    relocate_accept_min: float = 0.6
    # the pipeline from the placements runs the multi-start rescue too (True): the same recall on the
    # tuning seeds 3 / 4 (paper jitter ADD < 0.1 d 92.2 / 90.6 % either way) at ~6x the cost of a
    # re-location (LM-O's lost estimates: 2.6-3.1 s against 0.4 s each on a busy machine)
    relocate_rescue: bool = False
    guard: bool = True  # keep the initial pose when the refined one is implausible
    # The guard's reach: a pose whose centre moved outside an ellipsoid about the initial centre
    # is rejected; its semi-axes are guard_far_shift_diameters x the diameter across the viewing
    # ray, and along it the larger of that and guard_max_depth_shift x the initial distance (an
    # estimator's depth error grows with distance, not with the object's size). A pose that moved
    # beyond the sphere of guard_max_shift_diameters x the diameter but inside the ellipsoid is
    # returned, itself or its polish, only if it scores >= guard_depth_shift_min_score (a far move
    # the depth merely half supports is as often a wrong surface as the object). Session 10: the
    # sphere alone; session 11: the ellipsoid along the ray (0.2 x the distance, floor 0.6);
    # session 12: 1.5 d across as well (benchmarks/hypotheses.md: paper-jitter tuning seeds 3 / 4 AR
    # 91.5 / 89.7 -> 92.7 / 91.2, ADD < 0.1 d 85.9 / 83.6 -> 85.9 / 85.2 %, seed 0 and the noise
    # sweep unchanged, LM-O poses identical; 2 d the same; a floor of 0.75: +1 / -1 frames)
    guard_max_shift_diameters: float = 1.0
    guard_max_depth_shift: float = 0.2  # (0 and guard_far_shift_diameters 1: the sphere alone)
    guard_depth_shift_min_score: float = 0.6
    guard_far_shift_diameters: float = 1.5  # (values below guard_max_shift_diameters act as it)
    guard_max_rotation_deg: float = 90.0
    # network confidence (mean GN weight, last iteration) below this: diverged. None = the model's
    # own calibrated value (manifest "calibration": {"guard_min_confidence": ...}, written by
    # `python benchmarks/confidence_study.py MODEL N --write T` from 240 noise-sweep cases, L5-L50,
    # network only); no confidence check for a model without one. For the bundled model: 0.010
    # (step 30544, symmetry-aware frames: AUC 0.88 for "made the pose worse"; fires on 6.2 %, of
    # which 9 of 15 made the pose worse and 1 refined to ADD < 0.1 d).
    guard_min_confidence: float | None = None
    # a network pose the guard rejected for low confidence or a large rotation goes on as a
    # candidate after all (status OK; selection, polish and rescue as usual) when the observed
    # depth supports it: its pose_score >= this (None: never). Not for a move further than
    # guard_max_shift_diameters: allowing that too gained 2 more paper-jitter frames of 192, but
    # moved LM-O's wrong ape detection 1.25 d onto another surface. The guard fires on ~11 % of
    # paper-jitter poses, mostly rightly. 0.4 chosen on seeds 0 and 3 (`benchmarks/
    # refiner_variants.py ... paper 64 ... SEED`; 0.5 / 0.6 gained less), checked on held-out
    # seeds 1 (64 frames) and 2 (128): paper-jitter AR 79.7 -> 80.6 and 83.7 -> 85.0, ADD < 0.1 d
    # 75.0 -> 75.0 and 80.5 -> 81.2 %; seed 3 noise L30 AR 82.2 -> 84.2 (L10, L50 unchanged);
    # degraded unchanged everywhere.
    guard_override_score: float | None = 0.4

    def __post_init__(self):
        if not (0.5 <= self.rho <= 4.0):
            raise InputError(f"RefinerConfig.rho must be in [0.5, 4] (crop side / object extent), got {self.rho}.")
        if not (isinstance(self.passes, int) and 1 <= self.passes <= 4):
            raise InputError(f"RefinerConfig.passes must be an int in [1, 4], got {self.passes!r}.")
        if self.iterations is not None and not (isinstance(self.iterations, int) and 0 <= self.iterations <= MAX_ITERATIONS):
            raise InputError(f"RefinerConfig.iterations must be None or an int in [0, {MAX_ITERATIONS}], got {self.iterations!r}.")
        if self.guard_max_shift_diameters <= 0 or self.guard_max_rotation_deg <= 0:
            raise InputError("RefinerConfig guard thresholds must be positive.")
        if not 0.0 <= self.guard_depth_shift_min_score <= 1.0:
            raise InputError(f"RefinerConfig.guard_depth_shift_min_score must be a score in [0, 1], got {self.guard_depth_shift_min_score}.")
        if not 0.0 < self.guard_far_shift_diameters <= 10.0:
            raise InputError(f"RefinerConfig.guard_far_shift_diameters must be in (0, 10] (diameters), got {self.guard_far_shift_diameters}.")
        if not 0.0 <= self.guard_max_depth_shift <= 1.0:
            raise InputError(f"RefinerConfig.guard_max_depth_shift must be in [0, 1] (x the initial distance), got {self.guard_max_depth_shift}.")
        if not 0.0 <= self.mask_recentre_below <= 1.0:
            raise InputError(f"RefinerConfig.mask_recentre_below must be a fraction in [0, 1] (of the mask's pixels), got {self.mask_recentre_below}.")
        if not 0.0 <= self.relocate_below <= 1.0:
            raise InputError(f"RefinerConfig.relocate_below must be a score in [0, 1] (0: never), got {self.relocate_below}.")
        if not (isinstance(self.relocate_starts, int) and 1 <= self.relocate_starts <= 8):
            raise InputError(f"RefinerConfig.relocate_starts must be an int in [1, 8], got {self.relocate_starts!r}.")
        if not 0.0 <= self.relocate_accept_min <= 1.0:
            raise InputError(f"RefinerConfig.relocate_accept_min must be a score in [0, 1], got {self.relocate_accept_min}.")
        if not 0.0 <= self.polish_refined_below <= 1.0:
            raise InputError(f"RefinerConfig.polish_refined_below must be a score in [0, 1], got {self.polish_refined_below}.")
        if not 0.0 <= self.polish_tolerance <= 1.0:
            raise InputError(f"RefinerConfig.polish_tolerance must be in [0, 1] (score units), got {self.polish_tolerance}.")
        if not self.repass_min_move >= 0.0:
            raise InputError(f"RefinerConfig.repass_min_move must be >= 0 (diameters), got {self.repass_min_move}.")
        if not self.polish_initial_min_move >= 0.0:
            raise InputError(f"RefinerConfig.polish_initial_min_move must be >= 0 (diameters), got {self.polish_initial_min_move}.")
        if not 0.0 <= self.select_margin < 1.0:
            raise InputError(f"RefinerConfig.select_margin must be in [0, 1), got {self.select_margin}.")
        if not 0.0 <= self.min_score <= 1.0:
            raise InputError(f"RefinerConfig.min_score must be a score in [0, 1], got {self.min_score}.")
        if self.guard_override_score is not None and not 0.0 < self.guard_override_score <= 1.0:
            raise InputError(f"RefinerConfig.guard_override_score must be None or in (0, 1], got {self.guard_override_score}.")
        if self.guard_min_confidence is not None and not 0.0 <= self.guard_min_confidence < 1.0:
            raise InputError(f"RefinerConfig.guard_min_confidence must be in [0, 1), got {self.guard_min_confidence}.")


# RefineResult.chosen values: which candidate was returned
CHOSEN = ("initial", "polished initial", "network", "polished", "registered", "hypothesis", "turned", "relocated")


@dataclass(frozen=True)
class RefineResult:
    """pose: (4, 4) float64 T_cam_obj, metres; poses: the pose after every iteration
    (poses[0] is the initial pose, then one per network iteration of every pass); score: the
    depth/edge agreement in [0, 1] of the returned pose (score.pose_score); chosen: which
    candidate was returned (CHOSEN: "initial", "polished initial" (the initial pose's depth polish,
    with RefinerConfig.polish_initial), "network", "polished", "registered", "hypothesis":
    the multi-start rescue's pose, "turned": the turn check's, hypotheses.py, or "relocated": the
    pipeline's result from a pose re-located on the depth edges, relocate.py); confidence:
    the network's own confidence after its last iteration (mean Gauss-Newton weight over the
    valid grid cells, in (0, 1);
    None when the network did not run or the model has no confidence output); timings_ms:
    per stage; recentred: the initial pose was re-centred on the given mask before refinement
    (RefinerConfig.mask_recentre_below; poses[0] and the "initial" candidate are then the
    re-centred pose, initial_pose stays the input). For a "relocated" pose, poses are those of
    the pipeline's run from the re-located start (poses[0] is that start)."""

    pose: np.ndarray
    initial_pose: np.ndarray
    poses: list[np.ndarray]
    status: Status
    score: float
    chosen: str = "network"
    timings_ms: dict[str, float] = field(default_factory=dict)
    message: str = ""  # why, when status is not OK
    confidence: float | None = None
    recentred: bool = False


@dataclass
class _Prepared:
    """Everything computed once per object before the loop."""

    P0: np.ndarray
    inputs: object
    grid_xyz: np.ndarray
    grid_mask: np.ndarray
    grid_ren_depth: np.ndarray
    grid_real_depth: np.ndarray
    K_grid: np.ndarray
    K_crop: np.ndarray
    depth_crop: np.ndarray  # observed depth in the crop, unmasked (polish and score mask themselves)
    ren: RenderResult | None  # the crop render at P0 (reused by the score of the initial pose)
    status: Status
    message: str = ""


class PoseRefiner:
    def __init__(self, folder: Path, graphs: Graphs, manifest, config: RefinerConfig):
        self.folder, self.graphs, self.manifest, self.config = Path(folder), graphs, manifest, config
        if manifest.pose_update not in POSE_UPDATE_MODES:
            from ..errors import ModelLoadError

            raise ModelLoadError(f"manifest pose_update {manifest.pose_update!r} is not one of {POSE_UPDATE_MODES}.")
        self._meshes: dict[int, tuple[weakref.ref | None, PreparedMesh]] = {}
        self._lock = threading.Lock()
        self.min_confidence = (config.guard_min_confidence if config.guard_min_confidence is not None
                               else manifest.guard_min_confidence)  # the guard's threshold in use

    @classmethod
    def from_onnx(cls, folder, providers=None, threads: int | None = None, config: RefinerConfig = RefinerConfig()):
        """folder: a model folder (manifest.json + three graphs); threads: None (default) = all
        sessions of the process share one onnxruntime pool of min(2, cores) threads (fastest
        measured on 2 cores; see refine/graphs.py), N = each session gets its own N threads;
        providers: onnxruntime providers. Raises ModelLoadError."""
        manifest = load_manifest(Path(folder))
        return cls(folder, Graphs(Path(folder), manifest, providers, threads), manifest, config)

    # -- inputs -------------------------------------------------------------------------
    def prepare_mesh(self, mesh, units: str = "m") -> PreparedMesh:
        """mesh: trimesh.Trimesh | path | PreparedMesh -> PreparedMesh, cached across calls."""
        if isinstance(mesh, PreparedMesh):
            return mesh
        if not isinstance(mesh, (trimesh.Trimesh, str, Path)):
            raise InputError(f"mesh must be a trimesh.Trimesh, a path or a PreparedMesh, got {type(mesh).__name__}.")
        key = id(mesh) if isinstance(mesh, trimesh.Trimesh) else hash((str(mesh), units))
        with self._lock:
            hit = self._meshes.get(key)
            if hit is not None and (hit[0] is None or hit[0]() is mesh):
                return hit[1]
        pm = PreparedMesh(mesh, units=units)
        with self._lock:
            if len(self._meshes) > 64:
                self._meshes.clear()
            self._meshes[key] = (weakref.ref(mesh) if isinstance(mesh, trimesh.Trimesh) else None, pm)
        return pm

    def _prepare(self, rgb, depth, K, mesh: PreparedMesh, P0) -> _Prepared:
        """Crop from the initial pose, render once at P0, network inputs (section 2, steps 1-3)."""
        S, stride = self.manifest.crop_size, self.manifest.stride
        try:
            box = crop_box_from_pose(mesh, K, P0, self.config.rho, S)
        except InputError as exc:  # this object only: the others of refine_many go on
            return _Prepared(P0, None, None, None, None, None, None, None, None, None, Status.INVALID_POSE, str(exc))
        K_crop = box.K_crop(K)
        K_grid = scale_intrinsics(K_crop, stride)
        ren = render(mesh, K_crop, P0, (S, S), light=Light(), background=0.5)
        grid = render(mesh, K_grid, P0, (S // stride, S // stride), shade=False)
        status = Status.OK
        if not box.overlaps(*rgb.shape[:2]):
            status = Status.OUT_OF_IMAGE
        elif grid.mask.sum() == 0:
            status = Status.NOT_VISIBLE
        depth_crop = warp_depth(depth, box)
        inp = crop_inputs(warp_rgb(rgb, box), depth_crop, ren.rgb, ren.depth, ren.mask,
                          K_crop, P0[:3, 3], mesh.diameter / 2)
        if status is Status.OK and not np.any(inp.real_depth_masked > 0):
            status = Status.NO_DEPTH
        return _Prepared(P0, inp, grid.xyz_obj, grid.mask, grid.depth, grid_depth_from_crop(inp.real_depth_masked, stride),
                         K_grid, K_crop, depth_crop, ren, status)

    # -- the loop -----------------------------------------------------------------------
    def refine(self, rgb, depth, K, mesh, pose, *, iterations: int | None = None, mask=None) -> RefineResult:
        """rgb: (H, W, 3) uint8 RGB; depth: (H, W) float32 metres, 0 = invalid; K: (3, 3);
        mesh: trimesh.Trimesh (metres) | path | PreparedMesh; pose: (4, 4) T_cam_obj metres;
        mask: optional (H, W) bool of the object's visible pixels (a detector's or segmenter's),
        used to re-centre an initial pose that misses it (RefinerConfig.mask_recentre_below)."""
        return self.refine_many(rgb, depth, K, [mesh], [pose], iterations=iterations, masks=[mask])[0]

    def refine_many(self, rgb, depth, K, meshes, poses, *, iterations: int | None = None, masks=None) -> list[RefineResult]:
        """Several objects of one frame, batched through the graphs. meshes, poses: sequences
        of equal length (one mesh and one initial pose per object); masks: None, or one (H, W)
        bool mask (or None) per object (see refine)."""
        t = {"start": time.perf_counter()}
        rgb = check_rgb(rgb)
        depth = check_depth(depth, rgb.shape[:2])
        K = check_K(K)
        if len(meshes) != len(poses) or not len(poses):
            raise InputError(f"meshes and poses must be non-empty and of equal length, got {len(meshes)} and {len(poses)}.")
        if masks is not None and len(masks) != len(poses):
            raise InputError(f"masks must be None or one mask (or None) per pose, got {len(masks)} for {len(poses)} poses.")
        masks = [None if m is None else check_mask(m, rgb.shape[:2], f"masks[{i}]") for i, m in enumerate(masks or [None] * len(poses))]
        n_iter = self._iterations(iterations)
        inputs = [check_pose(p, f"poses[{i}]") for i, p in enumerate(poses)]
        for i, P in enumerate(inputs):
            check_in_front(P, f"poses[{i}]")
        # work on bounding-box-centred meshes (as in training); convert back at the end
        centred = [self.prepare_mesh(m).centred for m in meshes]
        prepared_meshes = [m for m, _ in centred]
        to_centred = [make_pose(np.eye(3), c) for _, c in centred]  # T_obj_centred
        P0s = [P @ C for P, C in zip(inputs, to_centred)]
        t["mesh"] = time.perf_counter()
        recentred = self._recentre(prepared_meshes, K, depth, P0s, masks)
        t["mask"] = time.perf_counter()
        preps, picks, trajectories, confidences, stage = self._pipeline(rgb, depth, K, prepared_meshes, P0s, n_iter)
        relocated = self._relocate(rgb, depth, K, prepared_meshes, P0s, picks, masks, n_iter)
        results = []
        for i, p in enumerate(preps):
            status, pose, score, chosen, t_sel = picks[i]
            traj, conf = relocated.get(i, (trajectories[i], confidences[i]))
            timings = {"mesh_prepare": (t["mesh"] - t["start"]) * 1e3,
                       **({"mask_ms": (t["mask"] - t["mesh"]) * 1e3} if any(M is not None for M in masks) else {}),
                       **{k: v * 1e3 for k, v in stage.items()}, **t_sel}
            timings["total"] = (time.perf_counter() - t["start"]) * 1e3
            back = se3_inverse(to_centred[i])
            message = "" if i in relocated else p.message or ("" if status is p.status else self._guard_reason)
            results.append(RefineResult(pose @ back, inputs[i], [T @ back for T in traj], status, score,
                                        chosen, timings, message, conf[-1] if conf else None, recentred[i]))
        return results

    def _pipeline(self, rgb, depth, K, meshes: list[PreparedMesh], P0s: list[np.ndarray], n_iter: int, rescue: bool = True):
        """Section 2 for bounding-box-centred meshes and their initial poses: crop and render,
        the network (batched), then per object the guard and selection, the multi-start rescue
        (if rescue) and the turn check. -> (preps, picks: (status, pose, score, chosen,
        timings_ms) per object, trajectories, confidences, stage timings in seconds)."""
        t0 = time.perf_counter()
        preps = [self._prepare(rgb, depth, K, m, P) for m, P in zip(meshes, P0s)]
        stage = {"crop_render": time.perf_counter() - t0, **_new_stage()}
        trajectories, confidences = self._network(rgb, depth, K, meshes, preps, n_iter, self.config.passes, stage,
                                                  self.config.repass_min_move)
        picks = []
        for i, p in enumerate(preps):  # guard, then score / polish / register (section 2, step 7)
            conf = confidences[i][-1] if confidences[i] else None
            pose, status, why = self._guard(P0s[i], trajectories[i][-1], meshes[i].diameter, p.status, conf)
            if why in ("rotated", "confidence") and self._depth_supports(meshes[i], p, trajectories[i][-1]):
                pose, status = trajectories[i][-1].copy(), p.status
            far = status is Status.OK and self._shift_ratio(P0s[i], pose, meshes[i].diameter, sphere=True) > 1.0
            floor = self.config.guard_depth_shift_min_score if far else 0.0  # (see guard_max_depth_shift)
            picks.append((status, *self._select(meshes[i], p, P0s[i], [("network", pose, floor)], status)))
        if n_iter and rescue:
            self._hypotheses(rgb, depth, K, meshes, preps, P0s, picks, n_iter)
        self._turns(meshes, preps, P0s, picks)
        return preps, picks, trajectories, confidences, stage

    def _relocate(self, rgb, depth, K, meshes: list[PreparedMesh], P0s: list[np.ndarray], picks: list[tuple],
                  masks: list[np.ndarray | None], n_iter: int) -> dict[int, tuple[list[np.ndarray], list[float]]]:
        """Re-location (relocate.py), last: for each object given no mask whose pick (status OK or
        DIVERGED) scores below config.relocate_below, place its initial silhouette on the depth
        edges, re-centre the initial pose on each of the config.relocate_starts best placements
        (recentre_on_mask) and run the pipeline from there (all starts of the object batched);
        the best-scoring result with status OK replaces the pick if it scores >=
        max(relocate_accept_min, pick + select_margin) and its centre lies inside the guard's
        ellipsoid about the initial pose. Updates picks in place. -> {object: (its trajectory,
        confidences)} for the objects whose pose was replaced."""
        cfg, out = self.config, {}
        if not (cfg.relocate_below and cfg.select_by_score and n_iter):
            return out
        for i, (status, pose, score, chosen, t_sel) in enumerate(picks):
            if masks[i] is not None or status not in (Status.OK, Status.DIVERGED) or score >= cfg.relocate_below:
                continue
            t0, m = time.perf_counter(), meshes[i]
            found = relocation_masks(m, K, P0s[i], depth, cfg.relocate_starts, cfg.guard_far_shift_diameters)
            ren = render_strided(m, K, P0s[i], depth.shape, MASK_STRIDE) if found else None  # (one for all starts)
            starts = [Q for Q in (recentre_on_mask(m, K, P0s[i], depth, M, ren=ren) for _, M in found) if self._croppable(m, K, Q)]
            best = None
            if starts:
                _, subs, trajs, confs, _ = self._pipeline(rgb, depth, K, [m] * len(starts), starts, n_iter, cfg.relocate_rescue)
                for k, (st, P, s, _, _) in enumerate(subs):
                    if (st is Status.OK and s >= max(cfg.relocate_accept_min, score + cfg.select_margin)
                            and self._shift_ratio(P0s[i], P, m.diameter) <= 1.0 and (best is None or s > subs[best][2])):
                        best = k
            t_rel = {"relocate_ms": (time.perf_counter() - t0) * 1e3}
            if best is None:
                picks[i] = (status, pose, score, chosen, {**t_sel, **t_rel})
                continue
            picks[i] = (Status.OK, subs[best][1], subs[best][2], "relocated", {**t_sel, **t_rel})
            out[i] = (trajs[best], confs[best])
        return out

    def _recentre(self, meshes: list[PreparedMesh], K: np.ndarray, depth: np.ndarray, P0s: list[np.ndarray],
                  masks: list[np.ndarray | None]) -> list[bool]:
        """Re-centre (recentre.py) each initial pose whose silhouette covers less than
        config.mask_recentre_below of its mask; P0s is updated in place. A re-centred pose that
        cannot be cropped is not used (_croppable). -> recentred per object."""
        out = [False] * len(P0s)
        for i, (m, M) in enumerate(zip(meshes, masks)):
            if M is None:
                continue
            ren = render_strided(m, K, P0s[i], M.shape, MASK_STRIDE)
            if mask_coverage(m, K, P0s[i], M, ren=ren) < self.config.mask_recentre_below:
                Q = recentre_on_mask(m, K, P0s[i], depth, M, ren=ren)
                if self._croppable(m, K, Q):
                    P0s[i], out[i] = Q, True
        return out

    def _croppable(self, mesh: PreparedMesh, K: np.ndarray, T: np.ndarray) -> bool:
        """Whether the refiner's crop can be made at T (not, e.g., for a pose partly behind the
        camera): a moved initial pose that is not is not used."""
        try:
            crop_box_from_pose(mesh, K, T, self.config.rho, self.manifest.crop_size)
            return True
        except InputError:
            return False

    def _select(self, mesh: PreparedMesh, p: _Prepared, P0: np.ndarray, proposals: list[tuple],
                status: Status):
        """Section 2, step 7: score the initial pose and the proposals ((name, pose) or (name,
        pose, floor): the network's pose, or the rescue's results; a proposal, or its polish, is
        returned only if it scores >= its floor) against the observed depth in p's crop, polish
        the best; if the best score is still below config.register.rescue_below, register the
        best pose by nearest-neighbour ICP (register.py; its result, too, is returned only if it
        scores >= its floor, config.register.accept_min); return the best-scoring candidate
        (a refined candidate's polish replaces it when within config.polish_tolerance below it;
        ties keep the earlier one, so the initial pose wins a tie; a candidate that beats the
        initial pose by less than config.select_margin, or scores below config.min_score, does
        not replace it). Renders are
        shared: the initial pose's score reads the crop render made before the loop, the
        polish and the registration start from the render their pose was scored with.
        -> (pose, score, chosen, timings_ms)."""
        t0 = time.perf_counter()
        s, shape = SCORE_STRIDE, p.depth_crop.shape if p.depth_crop is not None else None
        if status not in (Status.OK, Status.DIVERGED) or not self.config.select_by_score:
            P_net = proposals[-1][1]
            scorable = status not in (Status.OUT_OF_IMAGE, Status.INVALID_POSE)
            score = pose_score(mesh, p.K_crop, P_net, p.depth_crop, stride=s).score if scorable else 0.0
            return P_net, score, "network" if status is Status.OK else "initial", {"select_ms": (time.perf_counter() - t0) * 1e3}
        names, cands, renders, floors = ["initial"], [P0], [subsample(p.ren, s)], [0.0]
        if status is not Status.DIVERGED:  # (the guard already reverted to P0)
            for name, T, *floor in proposals:
                names, cands, floors = names + [name], cands + [T], floors + [floor[0] if floor else 0.0]
                renders.append(render_strided(mesh, p.K_crop, T, shape, s))
        scores = [pose_score(mesh, p.K_crop, T, p.depth_crop, stride=s, ren=r).score for T, r in zip(cands, renders)]

        def add(name: str, T: np.ndarray, base: int, tolerance: float = 0.0, floor: float = 0.0) -> None:
            ren = render_strided(mesh, p.K_crop, T, shape, s)
            sc = pose_score(mesh, p.K_crop, T, p.depth_crop, stride=s, ren=ren).score
            if sc > scores[base] - tolerance:
                if sc <= scores[base]:
                    scores[base] = -np.inf  # replaced by its refinement (within the tolerance)
                names.append(name)
                cands.append(T)
                renders.append(ren)
                scores.append(sc)
                floors.append(max(floor, floors[base]))  # returnable only at >= it (and its base's)

        j = int(np.argmax(scores))
        t1 = time.perf_counter()
        cfg = self.config.polish
        starts = [j] + ([0] if j and self._polish_initial_too(mesh, p.K_crop, P0, cands[j]) else [])
        k = 1 + int(np.argmax(scores[1:])) if len(cands) > 1 else 0
        if j == 0 and k and scores[0] < self.config.polish_refined_below and not np.array_equal(cands[k], P0):
            starts.append(k)  # the best refined candidate's polish too (none without the network)
        for b in starts:  # the best candidate's polish, the initial pose's own, the best refined one's
            own = b == 0 and b != starts[0]  # the initial pose's own (cheaper) polish
            c = self.config.initial_polish if own else cfg
            ren = renders[b] if c.render_stride == s else None
            if ren is None and b == 0 and p.ren is not None:  # the initial pose: its crop render, subsampled
                ren = subsample(p.ren, c.render_stride)
            pol = polish_pose(mesh, p.K_crop, cands[b], p.depth_crop, c, ren=ren)
            if pol.status is PolishStatus.OK:
                add("polished initial" if own else "polished", pol.pose, b, self.config.polish_tolerance if b else 0.0)
        t2 = time.perf_counter()
        j, reg_cfg = int(np.argmax(scores)), self.config.register
        if reg_cfg.enabled and scores[j] < reg_cfg.rescue_below:
            reg = register_pose(mesh, p.K_crop, cands[j], p.depth_crop, reg_cfg, ren=renders[j])
            if reg.status is PolishStatus.OK:
                add("registered", reg.pose, j, floor=reg_cfg.accept_min)
        j = int(np.argmax([sc if sc >= fl else -np.inf for sc, fl in zip(scores, floors)]))
        i_in = names.index("polished initial") if "polished initial" in names else 0  # the input's best version
        if j != i_in and scores[j] < scores[i_in] + self.config.select_margin:
            j = i_in  # not clearly better than the input (or its polish): keep that
        if j and scores[j] < self.config.min_score:
            j = 0  # no candidate the depth supports: keep the input
        t3 = time.perf_counter()
        return cands[j].copy(), float(scores[j]), names[j], {
            "score_ms": (t1 - t0) * 1e3, "polish_ms": (t2 - t1) * 1e3, "register_ms": (t3 - t2) * 1e3}

    def _polish_initial_too(self, mesh: PreparedMesh, K_crop: np.ndarray, P0: np.ndarray, T: np.ndarray) -> bool:
        """Whether to polish the initial pose as well when candidate T scored best: when T moved
        some point of the object's box further than config.polish_initial_min_move x the diameter
        from P0 (the box corners bound the move of every point of the object)."""
        cfg = self.config
        return (cfg.polish_initial and cfg.polish.enabled
                and _moved(mesh, K_crop, P0, T)[0] > cfg.polish_initial_min_move * mesh.diameter)

    _guard_reason = "the refined pose was implausible (moved or rotated too far, or low network confidence); initial pose kept"

    def _guard(self, P0: np.ndarray, P: np.ndarray, diameter: float, status: Status,
               confidence: float | None = None) -> tuple[np.ndarray, Status, str]:
        """Divergence guard: a non-finite pose is never returned; with config.guard, neither is
        one that moved further than the object's size (along the viewing ray: or a share of the
        distance, config.guard_max_depth_shift), rotated implausibly far, or that the
        network itself was not confident of (confidence < self.min_confidence: the config's value or
        the model's calibrated one). -> (pose, status, why: "" or "non-finite", "moved",
        "rotated", "confidence")."""
        if not np.all(np.isfinite(P)):
            return P0.copy(), Status.DIVERGED, "non-finite"
        if self.config.guard and status in (Status.OK, Status.NO_DEPTH):
            if self._shift_ratio(P0, P, diameter) > 1.0:
                return P0.copy(), Status.DIVERGED, "moved"
            if rotation_angle_deg(P[:3, :3] @ P0[:3, :3].T) > self.config.guard_max_rotation_deg:
                return P0.copy(), Status.DIVERGED, "rotated"
            if confidence is not None and confidence < self.min_confidence:
                return P0.copy(), Status.DIVERGED, "confidence"
        return P.copy(), status, ""

    def _shift_ratio(self, P0: np.ndarray, P: np.ndarray, diameter: float, sphere: bool = False) -> float:
        """The guard's measure of P's move from P0: 1 on the boundary of the allowed ellipsoid
        about P0's centre (semi-axes guard_far_shift_diameters x diameter across the viewing ray,
        the larger of that and guard_max_depth_shift x the distance along it; sphere: of the
        sphere guard_max_shift_diameters x diameter instead, beyond which a pose needs
        guard_depth_shift_min_score)."""
        cfg, c0 = self.config, P0[:3, 3]
        ray = c0 / max(np.linalg.norm(c0), 1e-9)
        shift = P[:3, 3] - c0
        along = float(shift @ ray)
        across = float(np.linalg.norm(shift - along * ray))
        if sphere:
            reach = reach_along = cfg.guard_max_shift_diameters * diameter
        else:
            reach = max(cfg.guard_far_shift_diameters, cfg.guard_max_shift_diameters) * diameter
            reach_along = max(reach, cfg.guard_max_depth_shift * float(np.linalg.norm(c0)))
        return float(np.hypot(across / reach, along / reach_along))

    def _depth_supports(self, mesh: PreparedMesh, p: _Prepared, P: np.ndarray) -> bool:
        """config.guard_override_score: does the observed depth support a pose the guard rejected
        (the caller passes only those rejected for their confidence or rotation)?"""
        th = self.config.guard_override_score
        if th is None or not self.config.select_by_score or p.status is not Status.OK:
            return False
        return pose_score(mesh, p.K_crop, P, p.depth_crop, stride=SCORE_STRIDE).score >= th

    def _network(self, rgb, depth, K, meshes: list[PreparedMesh], preps: list[_Prepared], n_iter: int, passes: int,
                 stage: dict, repass_min_move: float = 0.0) -> tuple[list[list[np.ndarray]], list[list[float]]]:
        """The network's passes for each prepared object (pass k > 1 re-crops and re-renders at
        the previous pass's pose, for the objects that pass moved further than repass_min_move x
        their diameter) -> (trajectory, confidences) per object (the trajectory starts with its
        P0; objects that cannot run keep only that)."""
        trajectories = [[p.P0] for p in preps]
        confidences: list[list[float]] = [[] for _ in preps]
        run = [i for i, p in enumerate(preps) if p.status in (Status.OK, Status.NO_DEPTH)]
        todo = [(i, preps[i]) for i in run]
        for k in range(passes if n_iter else 0):
            if k:  # re-crop, re-render at the last pose
                run = [i for i, q in todo if repass_min_move <= 0  # (a non-finite pose: NaN > x is False)
                       or _moved(meshes[i], K, q.P0, trajectories[i][-1])[0] > repass_min_move * meshes[i].diameter]
                t1 = time.perf_counter()
                todo = [(i, self._prepare(rgb, depth, K, meshes[i], trajectories[i][-1])) for i in run
                        if np.all(np.isfinite(trajectories[i][-1])) and trajectories[i][-1][2, 3] > 1e-3]
                todo = [(i, q) for i, q in todo if q.status in (Status.OK, Status.NO_DEPTH)]
                stage["crop_render_passes"] = stage.get("crop_render_passes", 0.0) + time.perf_counter() - t1
            if todo:
                self._loop([q for _, q in todo], n_iter, [trajectories[i] for i, _ in todo], stage,
                           [confidences[i] for i, _ in todo])
        return trajectories, confidences

    def _hypotheses(self, rgb, depth, K, meshes: list[PreparedMesh], preps: list[_Prepared], P0s: list[np.ndarray],
                    picks: list[tuple], n_iter: int) -> None:
        """Multi-start rescue (hypotheses.py): for each object whose selected pose scores below
        config.hypotheses.below (with after_guard: also one whose network pose the guard
        rejected), run the network from that pose rotated 2-6 ways and shifted 0-6 ways (batched
        over all such objects), guard each end pose, and select again among the selected pose and
        those ends (in the object's first crop, margin against the initial pose as always).
        Updates picks in place."""
        cfg = self.config.hypotheses
        rescue = [i for i, (status, _, score, _, _) in enumerate(picks) if cfg.enabled and self.config.select_by_score
                  and (status is Status.OK or (status is Status.DIVERGED and cfg.after_guard)) and score < cfg.below]
        if not rescue:
            return
        t0 = time.perf_counter()
        starts = [(i, H) for i in rescue for H in rotated_starts(picks[i][1], cfg.angle_deg, cfg.axes)
                  + (shifted_starts(picks[i][1], cfg.shift_diameters * meshes[i].diameter, cfg.shift_axes)
                     if cfg.shift_diameters else [])]
        h_preps = [self._prepare(rgb, depth, K, meshes[i], H) for i, H in starts]
        ends, confs = self._network(rgb, depth, K, [meshes[i] for i, _ in starts], h_preps,
                                    cfg.iterations if cfg.iterations is not None else n_iter, cfg.passes, _new_stage())
        t1 = time.perf_counter()
        props: dict[int, list[tuple[str, np.ndarray]]] = {i: [(picks[i][3], picks[i][1])] for i in rescue}
        for (i, _), traj, conf in zip(starts, ends, confs):  # guarded end poses of the starts that ran
            if len(traj) > 1:
                end, st, _ = self._guard(P0s[i], traj[-1], meshes[i].diameter, Status.OK, conf[-1] if conf else None)
                if st is Status.OK:
                    props[i].append(("hypothesis", end))
        for i in rescue:
            status, pose, _, chosen, t_sel = picks[i]
            # (after the guard fired, the starts' guarded ends are candidates as for a refined pose)
            new, new_score, new_chosen, t_h = self._select(meshes[i], preps[i], P0s[i], props[i], Status.OK)
            # the rescue's pose (a hypothesis, perhaps polished) must score >= accept_min and beat
            # the first pick by the margin the first pick had to beat the initial pose by
            score = picks[i][2]
            if new_chosen != "initial" and new_score >= max(cfg.accept_min, score + self.config.select_margin):
                pose, score, chosen = new, new_score, "hypothesis" if not np.array_equal(new, pose) else chosen
                status = Status.OK if chosen == "hypothesis" else status
            picks[i] = (status, pose, score, chosen, {**t_sel, "hypotheses_network_ms": (t1 - t0) * 1e3,
                                                      **{f"hypotheses_{k}": v for k, v in t_h.items()}})

    def _turns(self, meshes: list[PreparedMesh], preps: list[_Prepared], P0s: list[np.ndarray], picks: list[tuple]) -> None:
        """Turn check (hypotheses.py), last: for each object whose selected pose has status OK
        and scores below config.hypotheses.turn_below, polish that pose turned -/+ turn_deg about
        the mesh's principal axis; the better polish replaces it when it passes the guard and
        scores at least turn_margin higher and >= config.min_score (in the object's first crop;
        a polish that moved beyond guard_max_shift_diameters also needs
        guard_depth_shift_min_score). Updates picks in place."""
        cfg = self.config.hypotheses
        if not (cfg.enabled and cfg.turn_deg and self.config.select_by_score and self.config.polish.enabled):
            return
        full = self.config.polish
        screen = replace(full, render_stride=cfg.turn_screen_stride, max_renders=1) if cfg.turn_screen_stride else None
        for i, (status, pose, score, chosen, t_sel) in enumerate(picks):
            if status is not Status.OK or score >= cfg.turn_below:
                continue
            t0, (mesh, p) = time.perf_counter(), (meshes[i], preps[i])
            best = self._best_polish(mesh, p, P0s[i], turned_poses(pose, *mesh.principal_axis, cfg.turn_deg), screen or full)
            if screen is not None and best is not None:  # the screened turn's full polish, if it already beats the pose
                best = self._best_polish(mesh, p, P0s[i], [best[0]], full) if best[1] > score else None
            if best is not None and best[1] >= max(score + cfg.turn_margin, self.config.min_score):
                pose, score, chosen = best[0], best[1], "turned"
            picks[i] = (status, pose, score, chosen, {**t_sel, "turns_ms": (time.perf_counter() - t0) * 1e3})

    def _best_polish(self, mesh: PreparedMesh, p: _Prepared, P0: np.ndarray, starts: list[np.ndarray],
                     cfg: PolishConfig) -> tuple[np.ndarray, float] | None:
        """The best-scoring (pose, score) of the polishes (cfg) of starts whose polish is OK and
        passes the guard (beyond guard_max_shift_diameters only at guard_depth_shift_min_score),
        or None."""
        best = None
        for T in starts:
            pol = polish_pose(mesh, p.K_crop, T, p.depth_crop, cfg)
            if pol.status is PolishStatus.OK and self._guard(P0, pol.pose, mesh.diameter, Status.OK)[2] == "":
                sc = pose_score(mesh, p.K_crop, pol.pose, p.depth_crop, stride=SCORE_STRIDE).score
                far = self._shift_ratio(P0, pol.pose, mesh.diameter, sphere=True) > 1.0
                if (best is None or sc > best[1]) and not (far and sc < self.config.guard_depth_shift_min_score):
                    best = (pol.pose, sc)
        return best

    def _loop(self, preps: list[_Prepared], n_iter: int, trajectories: list[list[np.ndarray]], stage: dict,
              confidences: list[list[float]]) -> None:
        """Encode once, then N x (iteration graph, pose head graph, numpy pose update,
        numpy pose-induced flow, field reset). Appends to trajectories and confidences."""
        stack = lambda xs, dt=np.float32: np.ascontiguousarray(np.stack(xs).astype(dt))  # noqa: E731
        t0 = time.perf_counter()
        enc = self.graphs.encode(*(stack([getattr(p.inputs, k) for p in preps]) for k in ("real_rgb", "real_xyz", "ren_rgb", "ren_xyz")))
        stage["encoder"] += time.perf_counter() - t0
        B, g = len(preps), self.manifest.grid
        P0 = np.stack([p.P0 for p in preps])
        P = P0.copy()
        fixed = {"ren_depth": stack([p.grid_ren_depth[None] for p in preps]),
                 "real_depth": stack([p.grid_real_depth[None] for p in preps]),
                 "grid_mask": stack([p.grid_mask[None] for p in preps]), "K_grid": stack([p.K_grid for p in preps]),
                 "corr0": enc.corr[0], "corr1": enc.corr[1], "corr2": enc.corr[2], "inp": enc.inp}
        h, ae = enc.h0, np.zeros((B, self.manifest.ae_dim, g, g), np.float32)
        lookup = np.zeros((B, 2, g, g), np.float32)
        uv0 = [reference_projection(p.grid_xyz, p.K_grid, p.P0) for p in preps]  # constant over iterations
        for _ in range(n_iter):
            t1 = time.perf_counter()
            # F_{k-1}: pose-induced flow of the P0-visible surface; T_{k-1} = P_{k-1} P0^-1
            induced = stack([pose_induced_flow(p.grid_xyz, p.grid_mask, p.K_grid, p.P0, P[b], uv0[b]).transpose(2, 0, 1)
                             for b, p in enumerate(preps)])
            if self.manifest.shape_constraint:
                lookup = induced
            field_R, field_t = relative_field(P0, P)
            t2 = time.perf_counter()
            it = self.graphs.iterate({**fixed, "h": h, "ae": ae, "lookup_flow": lookup, "induced_flow": induced,
                                      "field_R": field_R.astype(np.float32), "field_t": field_t.astype(np.float32)})
            head = self.graphs.pose_head(it.field if self.manifest.scene_flow else it.h)
            t3 = time.perf_counter()
            h, ae = it.h, it.ae
            if not self.manifest.shape_constraint:
                lookup = it.aux_flow
            # P_k = update(exp(dx) T_{k-1} P0, rot6d, dt)  (mode from the manifest)
            P = compose_pose(self.manifest.pose_update, P, P0, it.dx_global.astype(np.float64),
                             head.rot6d.astype(np.float64), head.dt.astype(np.float64))
            for b in range(B):
                trajectories[b].append(P[b].copy())
                if it.confidence is not None:
                    confidences[b].append(float(it.confidence[b]))
            t4 = time.perf_counter()
            stage["numpy"] += (t2 - t1) + (t4 - t3)
            stage["iterations"] += t3 - t2

    def _iterations(self, iterations: int | None) -> int:
        n = iterations if iterations is not None else (
            self.config.iterations if self.config.iterations is not None else self.manifest.default_iterations)
        if not isinstance(n, (int, np.integer)) or not 0 <= n <= MAX_ITERATIONS:
            raise InputError(f"iterations must be an integer in [0, {MAX_ITERATIONS}], got {n!r}.")
        return int(n)

