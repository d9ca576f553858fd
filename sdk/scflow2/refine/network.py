"""The network's passes over a batch of crops (ARCHITECTURE section 2, steps 4-6): encode once,
then N x (iteration graph, pose head graph, numpy pose update, pose-induced flow, field reset).

Conventions: poses (4, 4) float64 T_cam_obj of the bounding-box-centred mesh, metres.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..geometry.se3 import rotation_angle_deg
from .context import Crop
from .graphs import Graphs
from .induced_flow import pose_induced_flow, reference_projection
from .pose_update import compose_pose, relative_field

CONVERGED_MOVE = 0.01  # stop iterating once no object point moved more than this x the diameter (DECISIONS.md)


@dataclass
class NetworkRun:
    """One crop's run: trajectory (P0 first, then one pose per iteration of every pass) and the
    network's confidence after each iteration (empty for a model without one)."""

    trajectory: list[np.ndarray]
    confidences: list[float] = field(default_factory=list)
    pruned: bool = False  # stopped by a Prune: not run to the end

    @property
    def ran(self) -> bool:
        return len(self.trajectory) > 1

    @property
    def confidence(self) -> float | None:
        return self.confidences[-1] if self.confidences else None


@dataclass(frozen=True)
class Prune:
    """After `after` iterations of the first pass (when iterations remain), of the rows still
    going only those keep(rows, P, confidence) marks go on; the others end there, `pruned`. rows:
    the caller's index of each crop; P (B, 4, 4) their poses; confidence (B,) or None -> (B,) bool."""

    after: int
    keep: Callable[[list[int], np.ndarray, np.ndarray | None], np.ndarray]


def _stack(xs, dt=np.float32) -> np.ndarray:
    return np.ascontiguousarray(np.stack(xs).astype(dt))


def _moved(P: np.ndarray, Q: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """(B,) bound on how far any point within radius of the object's centre moved from P to Q."""
    angle = np.deg2rad(rotation_angle_deg(np.einsum("bij,bkj->bik", Q[:, :3, :3], P[:, :3, :3])))
    return np.linalg.norm(Q[:, :3, 3] - P[:, :3, 3], axis=1) + angle * radii


def iterate(graphs: Graphs, manifest, crops: list[Crop], n_iter: int, runs: list[NetworkRun], timings: dict,
            diameters: np.ndarray | None = None, prune: Prune | None = None, rows: list[int] | None = None) -> None:
    """One pass for a batch of crops: appends each iteration's pose (and confidence) to runs. With
    diameters ((B,) metres), an object leaves the batch once its update has converged; with prune,
    so do the rows it does not keep (rows: the caller's index of each crop)."""
    t0 = time.perf_counter()
    inputs = [(c.inputs, c.grid_real_depth) for c in crops]  # made on first read: crop preparation, not the encoder
    t1 = time.perf_counter()
    timings["crop_render"] = timings.get("crop_render", 0.0) + t1 - t0
    t0 = t1
    enc = graphs.encode(*(_stack([getattr(i, k) for i, _ in inputs]) for k in ("real_rgb", "real_xyz", "ren_rgb", "ren_xyz")))
    timings["encoder"] = timings.get("encoder", 0.0) + time.perf_counter() - t0
    B, g = len(crops), manifest.grid
    P0 = np.stack([c.P0 for c in crops])
    P = P0.copy()
    fixed = {"ren_depth": _stack([c.grid_ren_depth[None] for c in crops]),
             "real_depth": _stack([d[None] for _, d in inputs]),
             "grid_mask": _stack([c.grid_mask[None] for c in crops]), "K_grid": _stack([c.K_grid for c in crops]),
             "corr0": enc.corr[0], "corr1": enc.corr[1], "corr2": enc.corr[2], "inp": enc.inp}
    fixed = {name: v for name, v in fixed.items() if name in graphs.iteration_inputs}  # (padded levels: none)
    h, ae = enc.h0, np.zeros((B, manifest.ae_dim, g, g), np.float32)
    lookup = np.zeros((B, 2, g, g), np.float32)
    uv0 = [reference_projection(c.grid_xyz, c.K_grid, c.P0) for c in crops]  # constant over iterations
    rows = list(range(B)) if rows is None else list(rows)
    for k in range(n_iter):
        t1 = time.perf_counter()
        # F_{k-1}: pose-induced flow of the P0-visible surface; T_{k-1} = P_{k-1} P0^-1
        induced = _stack([pose_induced_flow(c.grid_xyz, c.grid_mask, c.K_grid, c.P0, P[b], uv0[b]).transpose(2, 0, 1)
                          for b, c in enumerate(crops)])
        if manifest.shape_constraint:
            lookup = induced
        field_R, field_t = relative_field(P0, P)
        t2 = time.perf_counter()
        it = graphs.iterate({**fixed, "h": h, "ae": ae, "lookup_flow": lookup, "induced_flow": induced,
                             "field_R": field_R.astype(np.float32), "field_t": field_t.astype(np.float32)})
        head = graphs.pose_head(it.field if manifest.scene_flow else it.h)
        t3 = time.perf_counter()
        h, ae = it.h, it.ae
        if not manifest.shape_constraint:
            lookup = it.aux_flow
        # P_k = update(exp(dx) T_{k-1} P0, rot6d, dt)  (mode from the manifest)
        P_prev, P = P, compose_pose(manifest.pose_update, P, P0, it.dx_global.astype(np.float64),
                                    head.rot6d.astype(np.float64), head.dt.astype(np.float64))
        for b, run in enumerate(runs):
            run.trajectory.append(P[b].copy())
            if it.confidence is not None:
                run.confidences.append(float(it.confidence[b]))
        timings["iterations"] = timings.get("iterations", 0.0) + t3 - t2
        timings["numpy"] = timings.get("numpy", 0.0) + (t2 - t1) + time.perf_counter() - t3
        going = np.ones(len(runs), bool)
        if diameters is not None:
            going = _moved(P_prev, P, diameters / 2) >= CONVERGED_MOVE * diameters
        if prune is not None and k + 1 == prune.after < n_iter and going.any():
            live = np.flatnonzero(going)
            conf = None if it.confidence is None else it.confidence[live]
            cut = live[~np.asarray(prune.keep([rows[i] for i in live], P[live], conf), bool)]
            going[cut] = False
            for i in cut:
                runs[i].pruned = True
        if not going.any():
            break
        if not going.all():  # the converged (or pruned) objects leave the batch
            keep = np.flatnonzero(going)
            fixed = {name: v[keep] for name, v in fixed.items()}
            h, ae, lookup, P, P0 = h[keep], ae[keep], lookup[keep], P[keep], P0[keep]
            diameters = None if diameters is None else diameters[keep]
            crops, runs, uv0, rows = ([x[i] for i in keep] for x in (crops, runs, uv0, rows))


def run_passes(graphs: Graphs, manifest, crops: list[Crop | None], n_iter: int, passes: int, recrop,
               timings: dict, diameters: list[float] | None = None, prune: Prune | None = None) -> list[NetworkRun]:
    """The network's passes for each crop (pass k > 1 re-crops and re-renders at the previous
    pass's pose, through recrop(index, pose) -> Crop | None). Crops that cannot run (None, or
    a status other than OK / NO_DEPTH) keep a trajectory of their P0 alone. diameters: per crop,
    metres, to end a pass early once it has converged (None: always n_iter iterations); prune:
    applied in the first pass."""
    runs = [NetworkRun([c.P0] if c is not None else []) for c in crops]
    todo = [(i, c) for i, c in enumerate(crops) if c is not None and c.runs_network]
    for k in range(passes if n_iter else 0):
        if k:  # re-crop, re-render at the last pose
            t0 = time.perf_counter()
            last = [(i, runs[i].trajectory[-1]) for i, _ in todo if not runs[i].pruned]
            todo = [(i, recrop(i, T)) for i, T in last if np.all(np.isfinite(T)) and T[2, 3] > 1e-3]
            todo = [(i, c) for i, c in todo if c is not None and c.runs_network]
            timings["recrop"] = timings.get("recrop", 0.0) + time.perf_counter() - t0
        if todo:
            d = None if diameters is None else np.array([diameters[i] for i, _ in todo])
            iterate(graphs, manifest, [c for _, c in todo], n_iter, [runs[i] for i, _ in todo], timings, d,
                    prune if k == 0 else None, [i for i, _ in todo])
    return runs
