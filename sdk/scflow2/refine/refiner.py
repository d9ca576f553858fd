"""PoseRefiner: the torch-free refine pipeline (numpy + onnxruntime), ARCHITECTURE section 2.

    refiner = PoseRefiner.from_onnx(scflow2.default_model_dir())
    result = refiner.refine(rgb, depth, K, mesh, T_cam_obj)

One object's refinement: the start (the input, re-centred on a mask when one is given and the
input misses it), its crop (context.py), then the stages of stages.py in order, each proposing
candidates that select.py alone accepts or not. Several objects run the same loop together, the
network's graphs once for all of them.
"""

from __future__ import annotations

import threading
import time
import weakref
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import trimesh

from ..errors import InputError, ModelLoadError
from ..geometry.se3 import make_pose, se3_inverse
from ..render import PreparedMesh
from ..validate import check_depth, check_in_front, check_K, check_mask, check_pose, check_rgb, rotation_deviation
from .candidate import STATUS_MESSAGES, Candidate, Source, Status
from .config import MAX_ITERATIONS, RefinerConfig
from .context import Context, Frame, make_context
from .graphs import Graphs
from .manifest import load_manifest
from .pose_update import POSE_UPDATE_MODES
from .recentre import recentred_start
from .select import Selection, guard_reason, select
from .stages import (
    InputPolishStage, MultiStartStage, Network, NetworkStage, PolishStage, RegisterStage, RelocateStage, Stage, TurnStage,
)

CHOSEN = tuple(s.value for s in Source)  # RefineResult.chosen values


@dataclass
class Trace:
    """Per object: each stage's time (ms) and the stages the budget left out."""

    timings: dict[str, float] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class RefineResult:
    """pose: (4, 4) float64 T_cam_obj, metres, the returned pose; initial_pose: the input (after
    its projection onto SO(3)); poses: the network's trajectory that led to it (poses[0] its
    start, then one per iteration of every pass; for a "relocated" pose, the run from the
    re-located start); status: Status; score: the depth / edge agreement in [0, 1] of the returned
    pose (score.pose_score); chosen: Source, which candidate was returned (INITIAL when the input
    came back unchanged); message: why, when status is not OK; confidence: the network's own after
    its last iteration (None when it did not run or the model has none); timings_ms: per stage,
    and "total"; recentred: the start was re-centred on the given mask; input_rotation_error:
    max |R^T R - I| of the given pose (it was projected onto SO(3) when > 0); budget_skipped: the
    stages that would have run but did not fit the time budget (RefinerConfig.budget_ms);
    weak_dofs: the directions the depth polish could not observe at the returned pose (the
    returned polish's, or that of the polish run from the returned pose in this call; None when
    neither is known, as for a registration or a re-located network pose):
    1 for a turn about the axis of a visible surface of revolution, such as a mug with its
    handle out of view, 3 for a sphere; along them the pose is the network's or the input's."""

    pose: np.ndarray
    initial_pose: np.ndarray
    poses: list[np.ndarray]
    status: Status
    score: float
    chosen: Source = Source.NETWORK
    timings_ms: dict[str, float] = field(default_factory=dict)
    message: str = ""
    confidence: float | None = None
    recentred: bool = False
    input_rotation_error: float = 0.0
    budget_skipped: tuple[str, ...] = ()
    weak_dofs: int | None = None


class PoseRefiner:
    def __init__(self, folder: Path, graphs: Graphs, manifest, config: RefinerConfig):
        self.folder, self.graphs, self.manifest, self.config = Path(folder), graphs, manifest, config
        if manifest.pose_update not in POSE_UPDATE_MODES:
            raise ModelLoadError(f"manifest pose_update {manifest.pose_update!r} is not one of {POSE_UPDATE_MODES}.")
        if not isinstance(config, RefinerConfig):
            raise InputError(f"config must be a RefinerConfig, got {type(config).__name__}.")
        self._meshes: dict[int, tuple[weakref.ref | None, PreparedMesh]] = {}
        self._lock = threading.Lock()
        g = config.guard  # the guard's confidence threshold in use: the config's, else the model's calibrated one
        self.min_confidence = g.min_confidence if g.min_confidence is not None else manifest.guard_min_confidence
        ms = config.multistart_max_confidence  # likewise the multi-start's confidence gate
        self.multistart_max_confidence = ms if ms is not None else manifest.multistart_max_confidence
        self.guard = g if config.select_by_score else replace(g, override_score=None)  # network only: no depth override
        # a crop's full render only when read: the network may not run
        self.lazy_crops = config.select_by_score and 0 < config.network_below < 1

    @classmethod
    def from_onnx(cls, folder, providers=None, threads: int | None = None, config: RefinerConfig = RefinerConfig()):
        """folder: a model folder (manifest.json + three graphs); threads: None (default) = all
        sessions of the process share one onnxruntime pool of min(2, cores) threads, N = each
        session gets its own N threads; providers: onnxruntime execution providers in order of preference,
        names or (name, options) pairs (None: CPU). Raises ModelLoadError."""
        manifest = load_manifest(Path(folder))
        return cls(folder, Graphs(Path(folder), manifest, providers, threads), manifest, config)

    def prepare_mesh(self, mesh, units: str = "m") -> PreparedMesh:
        """mesh: trimesh.Trimesh | path | PreparedMesh -> PreparedMesh, cached across calls, with
        everything refine needs built (PreparedMesh.warm): call it before the first refine to keep
        that one as fast as the next."""
        if isinstance(mesh, PreparedMesh):
            return mesh.warm()
        if not isinstance(mesh, (trimesh.Trimesh, str, Path)):
            raise InputError(f"mesh must be a trimesh.Trimesh, a path or a PreparedMesh, got {type(mesh).__name__}.")
        key = id(mesh) if isinstance(mesh, trimesh.Trimesh) else hash((str(mesh), units))
        with self._lock:
            hit = self._meshes.get(key)
            if hit is not None and (hit[0] is None or hit[0]() is mesh):
                return hit[1]
        pm = PreparedMesh(mesh, units=units).warm()
        with self._lock:
            if len(self._meshes) > 64:
                self._meshes.clear()
            self._meshes[key] = (weakref.ref(mesh) if isinstance(mesh, trimesh.Trimesh) else None, pm)
        return pm

    # -- the pipeline ---------------------------------------------------------------------
    def stages(self, n_iter: int, timings: dict) -> tuple[Stage, ...]:
        """The ordered stages of one refine call (n_iter network iterations)."""
        cfg, m = self.config, self.manifest
        net = Network(self.graphs, m, cfg, n_iter, timings)
        core = (NetworkStage(net), PolishStage(cfg), RegisterStage(cfg))
        if not cfg.select_by_score:  # the network's pose alone: no score gates it
            return core[:1]
        # network_below: the input's polish decides whether the network runs (a re-located start, scoring low, needs no gate)
        head = (InputPolishStage(cfg), NetworkStage(net, below=cfg.network_below)) + core[1:] if cfg.network_below else core
        turn = (TurnStage(cfg),) if cfg.turn_below else ()
        rescues = ((MultiStartStage(net, self.judge, self.multistart_max_confidence),) if cfg.multistart_below else ()) + turn
        relocate = (RelocateStage(cfg, n_iter, core + turn, self.run_stages, m.crop_size, m.stride),) if cfg.relocate_below else ()
        return head + rescues + relocate

    def run_stages(self, ctxs: list[Context], stages: tuple[Stage, ...], traces: list[Trace] | None = None) -> list[Selection | None]:
        """The loop: per object, the input scored, then each stage that applies (and fits the
        object's time budget) proposes and select() decides. -> a Selection per context (None
        where the crop is unusable)."""
        traces = traces if traces is not None else [Trace() for _ in ctxs]
        sels = [Selection.start(ctx.score(Candidate(ctx.initial, Source.INITIAL))) if ctx.runs else None for ctx in ctxs]
        for stage in stages:
            todo = [i for i, (ctx, sel) in enumerate(zip(ctxs, sels)) if sel is not None and stage.applies(ctx, sel)]
            t0 = time.perf_counter()
            fits = {i: ctxs[i].fits(stage.cost_ms, t0) for i in todo}
            for i in [i for i in todo if not fits[i] and stage.name not in traces[i].skipped]:
                traces[i].skipped.append(stage.name)  # it would not fit the budget
            todo = [i for i in todo if fits[i]]
            if not todo:
                continue
            proposals = stage.run([ctxs[i] for i in todo], [sels[i] for i in todo])
            for i, props in zip(todo, proposals):
                sels[i] = select(ctxs[i], sels[i], props, self.config.selection, self.guard, self.min_confidence, stage.rescue)
            for i in todo:
                traces[i].timings[stage.name] = traces[i].timings.get(stage.name, 0.0) + (time.perf_counter() - t0) * 1e3
        return sels

    def judge(self, ctx: Context, c: Candidate) -> Candidate:
        """c scored and given the guard's verdict (for a stage that chooses which proposal to refine)."""
        c = ctx.score(c)
        return c.but(rejected=guard_reason(self.guard, self.min_confidence, ctx.initial, c, ctx.mesh.diameter))

    # -- the public calls -----------------------------------------------------------------
    def refine(self, rgb, depth, K, mesh, pose, *, iterations: int | None = None, mask=None,
               budget_ms: float | None = None) -> RefineResult:
        """rgb: (H, W, 3) uint8 RGB; depth: (H, W) float32 metres, 0 = invalid; K: (3, 3);
        mesh: trimesh.Trimesh (metres) | path | PreparedMesh; pose: (4, 4) T_cam_obj metres;
        mask: optional (H, W) bool of the object's visible pixels (a detector's or segmenter's),
        used to re-centre an initial pose that misses it (RefinerConfig.mask_recentre_below);
        budget_ms: this call's time budget (None: RefinerConfig.budget_ms)."""
        return self.refine_many(rgb, depth, K, [mesh], [pose], iterations=iterations, masks=[mask], budget_ms=budget_ms)[0]

    def refine_many(self, rgb, depth, K, meshes, poses, *, iterations: int | None = None, masks=None,
                    budget_ms: float | None = None) -> list[RefineResult]:
        """Several objects of one frame, batched through the graphs. meshes, poses: sequences
        of equal length (one mesh and one initial pose per object); masks: None, or one (H, W)
        bool mask (or None) per object (see refine); budget_ms: the call's time budget, for all
        its objects (None: RefinerConfig.budget_ms)."""
        t_start = time.perf_counter()
        budget = budget_ms if budget_ms is not None else self.config.budget_ms
        if budget is not None and not (isinstance(budget, (int, float)) and budget > 0):
            raise InputError(f"budget_ms must be None or a positive number of milliseconds, got {budget!r}.")
        deadline = None if budget is None else t_start + budget / 1e3
        rgb = check_rgb(rgb)
        frame = Frame(rgb, check_depth(depth, rgb.shape[:2]), check_K(K))
        if len(meshes) != len(poses) or not len(poses):
            raise InputError(f"meshes and poses must be non-empty and of equal length, got {len(meshes)} and {len(poses)}.")
        if masks is not None and len(masks) != len(poses):
            raise InputError(f"masks must be None or one mask (or None) per pose, got {len(masks)} for {len(poses)} poses.")
        masks = [None if m is None else check_mask(m, frame.rgb.shape[:2], f"masks[{i}]")
                 for i, m in enumerate(masks or [None] * len(poses))]
        n_iter = self._iterations(iterations)
        errors = [rotation_deviation(np.asarray(p, np.float64)) if np.shape(p) == (4, 4) else 0.0 for p in poses]
        inputs = [check_pose(p, f"poses[{i}]") for i, p in enumerate(poses)]
        for i, P in enumerate(inputs):
            check_in_front(P, f"poses[{i}]")
        # work on bounding-box-centred meshes (as in training); convert back at the end
        centred = [self.prepare_mesh(m).centred for m in meshes]
        to_centred = [make_pose(np.eye(3), c) for _, c in centred]  # T_obj_centred
        traces = [Trace({"mesh_prepare": (time.perf_counter() - t_start) * 1e3}) for _ in poses]
        starts, recentred = [], []
        for i, ((m, _), P, M) in enumerate(zip(centred, inputs, masks)):
            t0 = time.perf_counter()
            Q = recentred_start(m, frame.K, frame.depth, P @ to_centred[i], M, self.config, self.manifest.crop_size)
            starts.append(Q if Q is not None else P @ to_centred[i])
            recentred.append(Q is not None)
            if M is not None:
                traces[i].timings["mask_recentre"] = (time.perf_counter() - t0) * 1e3
        t0 = time.perf_counter()  # crop and render at the start
        ctxs = [make_context(frame, m, P0, self.config.rho, self.manifest.crop_size, self.manifest.stride, M is not None,
                             deadline, self.lazy_crops) for (m, _), P0, M in zip(centred, starts, masks)]
        net_timings: dict[str, float] = {"crop_render": time.perf_counter() - t0}
        sels = self.run_stages(ctxs, self.stages(n_iter, net_timings), traces)
        if not self.config.select_by_score:  # network only: its guarded pose, whatever it scores
            sels = [s if s is None else Selection(s.pool, s.anchor, next(
                (c for c in s.pool if c.source is Source.NETWORK and not c.rejected), s.initial)) for s in sels]
        shared = {k: v * 1e3 for k, v in net_timings.items()}
        results = []
        for i, (ctx, sel) in enumerate(zip(ctxs, sels)):
            back = se3_inverse(to_centred[i])
            res = self._result(ctx, sel, inputs[i], recentred[i], errors[i], back, tuple(traces[i].skipped))
            res.timings_ms.update({**traces[i].timings, **shared, "total": (time.perf_counter() - t_start) * 1e3})
            results.append(res)
        return results

    def _result(self, ctx: Context, sel: Selection | None, initial: np.ndarray, recentred: bool, error: float,
                back: np.ndarray, skipped: tuple[str, ...] = ()) -> RefineResult:
        """The RefineResult of one object (poses converted back from the centred mesh)."""
        if sel is None:  # the crop is unusable: the input returned unchanged
            msg = ctx.message or STATUS_MESSAGES[ctx.status]
            return RefineResult(initial.copy(), initial, [ctx.initial @ back], ctx.status, 0.0, Source.INITIAL, {}, msg,
                                None, recentred, error)
        best, rule = sel.best, self.config.selection
        status = sel.status(rule)
        net = next((c for c in sel.pool if c.source is Source.NETWORK), None)
        traj = best.trajectory if best.source is Source.RELOCATED else (net.trajectory if net is not None else (ctx.initial,))
        msg = "" if status is Status.OK else STATUS_MESSAGES[status].format(score=best.score, why=sel.network_rejected())
        pose = initial.copy() if best.source is Source.INITIAL and not recentred else best.pose @ back
        weak = best.weak_dofs if best.weak_dofs is not None else next(  # else the polish from it, if it ran
            (c.weak_dofs for c in sel.pool if c.base is best and c.weak_dofs is not None), None)
        return RefineResult(pose, initial, [T @ back for T in traj], status, float(best.score), best.source, {}, msg,
                            net.confidence if net is not None else None, recentred, error, skipped, weak)

    def _iterations(self, iterations: int | None) -> int:
        n = iterations if iterations is not None else (
            self.config.iterations if self.config.iterations is not None else self.manifest.default_iterations)
        if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or not 0 <= n <= MAX_ITERATIONS:
            raise InputError(f"iterations must be an integer in [0, {MAX_ITERATIONS}], got {n!r}.")
        return int(n)
