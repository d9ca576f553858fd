"""Tracking: follow objects through an RGB-D stream, each frame refined from a predicted pose.

    tracker = PoseTracker(refiner, mesh, K, T_cam_obj)   # T_cam_obj: an estimate for the first frame
    for rgb, depth in stream:
        res = tracker.update(rgb, depth)                 # res.status: tracking / predicted / lost

Per object and frame k (TRACKING.md, items 1 and 3):
    predicted_k = exp(damping * xi) T_{k-1}          the motion prior (constant velocity, damped)
    xi          = log(T_{k-1} T_{k-2}^-1)            the last step, a twist in the camera frame
    predicted_k = M_k T_{k-1}                        instead where frame k-1 was TRACKING with directions
                                                     its depth could not observe (`flow`): the motion
                                                     M_k the image flow measured, where it determines one
    refined_k   = refine(frame_k, predicted_k)       the tracker's own cheap RefinerConfig: the network only
                                                     where the polished prediction scores below network_below
                                                     (below min_score after a frame where it ran and lost)
    T_k         = refined_k     if its score >= min_score   (TRACKING)
                = predicted_k   otherwise                   (PREDICTED, then LOST after lost_after frames)
While not tracking the prior keeps predicting from its own poses, so the velocity decays by
`damping` each frame; the step into a re-locked frame is not a velocity (it starts at zero).

Conventions: poses (4, 4) float64 T_cam_obj in metres (x_cam = R x_obj + t); K (3, 3) pixels;
rgb (H, W, 3) uint8 RGB; depth (H, W) float32 metres, 0 = invalid (NaN / inf count as invalid).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import Hashable, Mapping

import cv2
import numpy as np

from .errors import InputError
from .flow import object_motion
from .geometry.se3 import se3_exp, se3_inverse, se3_log
from .refine.config import MAX_ITERATIONS, RefinerConfig, setting_range, validate_settings
from .refine.refiner import PoseRefiner, RefineResult
from .render import PreparedMesh
from .validate import MIN_DEPTH_M, check_depth, check_in_front, check_K, check_pose, check_rgb

RESCUE_STAGES_OFF = {"register_below": 0.0, "multistart_below": 0.0, "turn_below": 0.0, "relocate_below": 0.0}


class TrackStatus(str, Enum):
    """What a TrackResult's pose is. Only TRACKING is a confident pose."""

    TRACKING = "tracking"  # refined this frame, and the depth supports it (score >= min_score)
    PREDICTED = "predicted"  # the depth did not support the refinement: the predicted pose, not confident
    LOST = "lost"  # lost_after such frames in a row: the prior's pose, until a refinement scores again (or reset)


@dataclass(frozen=True)
class TrackerConfig:
    """The tracker's settings (each field's range is declared beside it).

    network_below: the network runs only for an object whose polished prediction scores below
    this (0: every frame; the polish alone follows a well-predicted small motion at a third of
    the cost), and on the frame after one where it ran but the polished prediction was returned,
    only below min_score (a small or noisy object can score about this with the right pose, and
    the network then costs most of the update for nothing); iterations: network iterations when
    it runs (a pose one frame old needs few);
    polish: the depth polish (of the prediction, and after the network); rescue: keep the
    refiner's rescue stages (registration, multi-start, turn, relocation) for low-scoring frames
    (slow, off: the prior and `reset` handle those frames; they keep their own thresholds, so with
    network_below below them a rescue can run on a frame the network skipped); budget_ms: the
    refiner's time budget per update (None: none); damping: the share of the last step the prior
    predicts (0: start from the last pose, 1: constant velocity); min_score: the refiner's score a
    frame needs to count as tracking; lost_after: frames in a row below min_score before the
    status is LOST; flow: where a frame's depth left directions unobserved (TrackResult.weak_dofs),
    the next start is the motion the image flow measured (flow.py: the texture shows a mug's turn
    that its depth cannot), else the prior's. The evidence for the defaults:
    benchmarks/DECISIONS.md, "Tracker"."""

    network_below: float = field(default=0.85, metadata=setting_range(0.0, 1.0, " (score; 0: every frame)"))
    iterations: int = field(default=2, metadata=setting_range(0, MAX_ITERATIONS, integer=True))
    polish: bool = True
    rescue: bool = False
    budget_ms: float | None = field(default=None, metadata=setting_range(1.0, 1e6, " (milliseconds)", optional=True))
    damping: float = field(default=0.9, metadata=setting_range(0.0, 1.0))
    min_score: float = field(default=0.5, metadata=setting_range(0.0, 1.0, " (score)"))
    lost_after: int = field(default=3, metadata=setting_range(1, 1000, " (frames)", integer=True))
    flow: bool = True

    def __post_init__(self):
        validate_settings(self)
        for name in ("polish", "rescue", "flow"):
            if not isinstance(getattr(self, name), bool):
                raise InputError(f"TrackerConfig.{name} must be True or False, got {getattr(self, name)!r}.")

    def refiner_config(self, base: RefinerConfig) -> RefinerConfig:
        """base (the refiner's settings) with the tracker's iterations, stages and budget."""
        off = {} if self.rescue else RESCUE_STAGES_OFF
        return replace(base, iterations=self.iterations, polish=self.polish, network_below=self.network_below,
                       budget_ms=self.budget_ms, mask_recentre_below=0.0, **off)


@dataclass(frozen=True)
class TrackResult:
    """pose: (4, 4) float64 T_cam_obj, metres (the refined pose when TRACKING, else the
    predicted one); status: TrackStatus; score: the refiner's depth / edge score in [0, 1] this frame
    (when not TRACKING, the best it found from the prediction, below min_score); ms: wall time
    of the update (for a MultiObjectTracker, of all its objects together); message: why the
    status is not TRACKING, or which directions a TRACKING pose did not observe ("" when none);
    frame: frames since the last reset (0 = the first); predicted: (4, 4) the predicted
    pose, the refinement's start; refine: the frame's RefineResult (its timings_ms show whether
    the network ran); weak_dofs: when TRACKING, the directions the depth could not observe this
    frame (RefineResult.weak_dofs, else 0): along them the pose is the prediction's (the image
    flow's where the texture shows the motion) or the network's and can drift, as a mug's turn
    about its axis while its handle is out of view."""

    pose: np.ndarray
    status: TrackStatus
    score: float
    ms: float
    message: str
    frame: int
    predicted: np.ndarray
    refine: RefineResult | None = None
    weak_dofs: int = 0


@dataclass(eq=False)
class _Track:
    """One object's state: its mesh, its last pose and the step that led to it (a twist)."""

    mesh: PreparedMesh
    pose: np.ndarray
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(6))
    tracking: bool = False  # whether the last frame was TRACKING (a measured pose, not a prediction)
    low: int = 0  # frames in a row below min_score
    weak: int = 0  # the last frame's weak directions (TrackResult.weak_dofs)
    frame: int = 0
    network_lost: bool = False  # the last frame ran the network and returned the polished prediction

    def predict(self, damping: float) -> np.ndarray:
        P = se3_exp(damping * self.velocity) @ self.pose if self.velocity.any() else self.pose.copy()
        if P[2, 3] <= MIN_DEPTH_M:  # extrapolated to the camera: stop there
            self.velocity = np.zeros(6)
            return self.pose.copy()
        return P

    def observe(self, predicted: np.ndarray, res: RefineResult, cfg: TrackerConfig, ms: float) -> TrackResult:
        """The frame's refinement -> the new state and the frame's TrackResult."""
        ok = res.score >= cfg.min_score
        pose = res.pose.copy() if ok else predicted
        if ok and not self.tracking:
            self.velocity = np.zeros(6)  # a re-lock: the jump from a prediction is no motion
        else:
            self.velocity = se3_log(pose @ se3_inverse(self.pose))  # the step taken: measured, or the prior's own
        self.low = 0 if ok else self.low + 1
        status = TrackStatus.TRACKING if ok else TrackStatus.LOST if self.low >= cfg.lost_after else TrackStatus.PREDICTED
        weak = (res.weak_dofs or 0) if ok else 0
        if not ok:
            message = (f"score {res.score:.2f} below min_score {cfg.min_score:.2f} for {self.low} frame(s) in a row; the "
                       f"predicted pose returned" + (f" (refiner: {res.message})" if res.message else ""))
        else:
            message = (f"{weak} direction(s) the depth cannot observe (a turn about the axis of a round visible surface, "
                       "a slide along a flat face seen head-on): along them the pose is the prediction's or the "
                       "network's" if weak else "")
        out = TrackResult(pose.copy(), status, float(res.score), ms, message, self.frame, predicted, res, weak)
        self.pose, self.tracking, self.weak, self.frame = pose, ok, weak, self.frame + 1
        self.network_lost = "network" in res.timings_ms and res.chosen.is_input
        return out


class MultiObjectTracker:
    """Several objects of one camera stream, all refined in one `refine_many` call per frame.

    refiner: a PoseRefiner (its graphs are shared; the tracker runs them with its own settings,
    TrackerConfig.refiner_config of the refiner's); K: (3, 3) intrinsics of the stream; objects:
    {key: (mesh, T_cam_obj)}, mesh a trimesh.Trimesh in metres, a path or a PreparedMesh,
    T_cam_obj (4, 4) metres, an estimate for the first frame; config: TrackerConfig (None: the
    defaults)."""

    def __init__(self, refiner: PoseRefiner, K, objects: Mapping[Hashable, tuple] | None = None,
                 config: TrackerConfig | None = None):
        if not isinstance(refiner, PoseRefiner):
            raise InputError(f"refiner must be a PoseRefiner (PoseRefiner.from_onnx), got {type(refiner).__name__}.")
        config = TrackerConfig() if config is None else config
        if not isinstance(config, TrackerConfig):
            raise InputError(f"config must be a TrackerConfig or None, got {type(config).__name__}.")
        self.config, self.K = config, check_K(K)
        self._source = refiner
        cfg = config.refiner_config(refiner.config)
        self._refiner = PoseRefiner(refiner.folder, refiner.graphs, refiner.manifest, cfg)
        after_loss = replace(cfg, network_below=min(cfg.network_below, config.min_score))
        self._after_loss = self._refiner if not cfg.network_below else PoseRefiner(  # (0: the network on every frame)
            refiner.folder, refiner.graphs, refiner.manifest, after_loss)
        self._size: tuple[int, int] | None = None
        self._prev: tuple | None = None  # the last frame's (gray, depth) for the flow
        self._tracks: dict[Hashable, _Track] = {}
        for key, item in (objects or {}).items():
            if not (isinstance(item, tuple) and len(item) == 2):
                raise InputError(f"objects[{key!r}] must be a (mesh, T_cam_obj) pair, got {type(item).__name__}.")
            self.add(key, *item)

    @property
    def keys(self) -> list:
        return list(self._tracks)

    def add(self, key: Hashable, mesh, pose) -> None:
        """Track one more object from the next frame on (pose: its T_cam_obj estimate there)."""
        if key in self._tracks:
            raise InputError(f"object {key!r} is already tracked; reset({key!r}, pose) re-initialises it.")
        self._tracks[key] = _Track(self._source.prepare_mesh(mesh), _checked_pose(pose, f"pose of {key!r}"))

    def remove(self, key: Hashable) -> None:
        self._track(key)
        del self._tracks[key]

    def reset(self, key: Hashable, pose) -> None:
        """Re-initialise one object from a new estimate (T_cam_obj for the next frame): clears
        its motion prior and its lost state."""
        track = self._track(key)
        self._tracks[key] = _Track(track.mesh, _checked_pose(pose, f"pose of {key!r}"))

    def update(self, rgb, depth) -> dict[Hashable, TrackResult]:
        """rgb: (H, W, 3) uint8 RGB; depth: (H, W) float32 metres, 0 = invalid; the same size
        every frame -> {key: TrackResult} for every tracked object."""
        t0 = time.perf_counter()
        rgb = check_rgb(rgb)
        depth = check_depth(depth, rgb.shape[:2])
        if self._size is None:
            self._size = rgb.shape[:2]
        elif rgb.shape[:2] != self._size:
            (h, w), (h0, w0) = rgb.shape[:2], self._size
            raise InputError(f"the frame is {w}x{h} but this tracker's stream is {w0}x{h0}; K belongs to one image size: "
                             "make a new tracker for another camera or resolution.")
        if not self._tracks:
            return {}
        keys = list(self._tracks)
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) if self.config.flow else None
        predicted = {k: self._predict(self._tracks[k], gray) for k in keys}
        results = {}
        for refiner in dict.fromkeys((self._refiner, self._after_loss)):  # a batch each (one when they are the same)
            group = [k for k in keys if self._refiner_for(self._tracks[k]) is refiner]
            if group:
                results.update(zip(group, refiner.refine_many(rgb, depth, self.K, [self._tracks[k].mesh for k in group],
                                                              [predicted[k] for k in group])))
        ms = (time.perf_counter() - t0) * 1e3
        out = {k: self._tracks[k].observe(predicted[k], results[k], self.config, ms) for k in keys}
        self._prev = None if gray is None else (gray, depth)  # the frame the tracks' poses now belong to
        return out

    def _refiner_for(self, track: _Track) -> PoseRefiner:
        """Where the network lost on the track's last frame, the refiner that runs it only below min_score."""
        return self._after_loss if track.network_lost else self._refiner

    def _predict(self, track: _Track, gray) -> np.ndarray:
        """The refinement's start: where the last frame was TRACKING with directions its depth
        could not observe, the motion the flow measured from it (flow.py) where it determines one,
        else the motion prior's."""
        if gray is not None and track.tracking and track.weak and self._prev is not None:
            M = object_motion(track.mesh, self.K, track.pose, *self._prev, gray)
            if M is not None and (M @ track.pose)[2, 3] > MIN_DEPTH_M:
                return M @ track.pose
        return track.predict(self.config.damping)

    def _track(self, key: Hashable) -> _Track:
        if key not in self._tracks:
            raise InputError(f"object {key!r} is not tracked (tracked: {list(self._tracks)[:8]}).")
        return self._tracks[key]


class PoseTracker:
    """One object of one camera stream: MultiObjectTracker's case of one.

    refiner: a PoseRefiner; mesh: trimesh.Trimesh in metres, a path or a PreparedMesh; K: (3, 3);
    pose: (4, 4) T_cam_obj metres, an estimate for the first frame; config: TrackerConfig."""

    def __init__(self, refiner: PoseRefiner, mesh, K, pose, config: TrackerConfig | None = None):
        self._multi = MultiObjectTracker(refiner, K, {0: (mesh, pose)}, config)

    @property
    def config(self) -> TrackerConfig:
        return self._multi.config

    def update(self, rgb, depth) -> TrackResult:
        """rgb: (H, W, 3) uint8 RGB; depth: (H, W) float32 metres, 0 = invalid -> TrackResult."""
        return self._multi.update(rgb, depth)[0]

    def reset(self, pose) -> None:
        """Re-initialise from a new estimate (T_cam_obj for the next frame): clears the motion
        prior and the lost state."""
        self._multi.reset(0, pose)


def _checked_pose(pose, name: str) -> np.ndarray:
    T = check_pose(pose, name)
    check_in_front(T, name)
    return T
