"""The one place where a proposed pose replaces the incumbent: the guard, then the selection rule.

A `Selection` holds every candidate of one object so far (the pool), the candidate a proposal
must beat by the margin (the anchor: the input, or the input's polish when that scores higher;
for a rescue stage, the incumbent) and the incumbent `best`. `select` scores and guards a stage's
proposals, applies the tolerance rule to polishes, and picks again:

    best = argmax { c in pool : c passed the guard, c.score >= c.floor }
    best = anchor   if best.score < anchor.score + margin
    best = initial  if best.score < floor

Conventions: poses (4, 4) float64 T_cam_obj of the bounding-box-centred mesh, metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.se3 import rotation_angle_deg
from .candidate import Candidate, Source, Status
from .config import GuardConfig, SelectionRule
from .context import Context


NO_BETTER = "no better than its start"  # a polish or registration that did not improve on its base


def shift_ratio(cfg: GuardConfig, P0: np.ndarray, P: np.ndarray, diameter: float, sphere: bool = False) -> float:
    """P's move from P0 in units of the guard's reach: 1 on the boundary of the ellipsoid about
    P0's centre (GuardConfig), or with sphere=True of the sphere max_shift_diameters x diameter."""
    c0 = P0[:3, 3]
    ray = c0 / max(np.linalg.norm(c0), 1e-9)
    shift = P[:3, 3] - c0
    along = float(shift @ ray)
    across = float(np.linalg.norm(shift - along * ray))
    if sphere:
        reach = reach_along = cfg.max_shift_diameters * diameter
    else:
        reach = max(cfg.far_shift_diameters, cfg.max_shift_diameters) * diameter
        reach_along = max(reach, cfg.max_depth_shift * float(np.linalg.norm(c0)))
    return float(np.hypot(across / reach, along / reach_along))


def guard_reason(cfg: GuardConfig, min_confidence: float | None, P0: np.ndarray, c: Candidate, diameter: float) -> str:
    """"" when c passes the guard, else why not: "non-finite", "moved", "rotated", "confidence"."""
    if not np.all(np.isfinite(c.pose)):
        return "non-finite"
    if not cfg.enabled:
        return ""
    if shift_ratio(cfg, P0, c.pose, diameter) > 1.0:
        return "moved"
    why = ""
    if rotation_angle_deg(c.pose[:3, :3] @ P0[:3, :3].T) > cfg.max_rotation_deg:
        why = "rotated"
    elif c.confidence is not None and min_confidence is not None and c.confidence < min_confidence:
        why = "confidence"
    if why and cfg.override_score is not None and c.score is not None and c.score >= cfg.override_score:
        return ""  # the depth supports it after all
    return why


@dataclass(frozen=True)
class Selection:
    pool: tuple[Candidate, ...]
    anchor: Candidate
    best: Candidate

    @classmethod
    def start(cls, initial: Candidate) -> Selection:
        return cls((initial,), initial, initial)

    @property
    def initial(self) -> Candidate:
        return self.pool[0]

    def network_rejected(self) -> str:
        """The guard's reason for the network's own pose ("" when it passed or did not run)."""
        return next((c.rejected for c in self.pool if c.source is Source.NETWORK), "")

    def network_confidence(self) -> float | None:
        """The network's confidence in its own pose (None when it did not run or has none)."""
        return next((c.confidence for c in self.pool if c.source is Source.NETWORK), None)

    def status(self, rule: SelectionRule) -> Status:
        if self.network_rejected() and self.best.source in (Source.INITIAL, Source.POLISHED_INITIAL, Source.REGISTERED):
            return Status.DIVERGED
        if self.best.source is Source.INITIAL and self.best.score < rule.floor:
            return Status.UNSUPPORTED
        return Status.OK

    def eligible(self) -> list[Candidate]:
        """The candidates that passed the guard, best score first (ties: the earlier first)."""
        ok = [c for c in self.pool if not c.rejected]
        return sorted(ok, key=lambda c: -c.score)


def _pick(pool: list[Candidate], anchor: Candidate, rule: SelectionRule) -> Candidate:
    ok = [c for c in pool if not c.rejected and c.score >= c.floor]
    best = max(ok, key=lambda c: c.score)  # (the first of equals: the input wins a tie)
    if best is not anchor and best.score < anchor.score + rule.margin:
        best = anchor  # not clearly better than the pose it competes with
    if best.source is not Source.INITIAL and best.score < rule.floor:
        best = pool[0]  # no candidate the depth supports: keep the input
    return best


def select(ctx: Context, sel: Selection, proposals: list[Candidate], rule: SelectionRule, guard: GuardConfig,
           min_confidence: float | None, rescue: bool = False) -> Selection:
    """sel with a stage's proposals added (scored in ctx's crop, guarded against ctx.initial) and
    the incumbent picked again. rescue: the proposals compete with the incumbent, not the input."""
    pool, anchor = list(sel.pool), sel.best if rescue else sel.anchor
    d, pooled = ctx.mesh.diameter, {}  # pooled: a proposal -> its pool entry (a base may be a proposal)
    for c0 in proposals:
        c = ctx.score(c0 if np.all(np.isfinite(c0.pose)) else c0.but(score=-np.inf))
        why = guard_reason(guard, min_confidence, ctx.initial, c, d)
        if why:
            pool.append(c.but(rejected=why))
            continue
        floor = max(c.floor, rule.risky_floor) if shift_ratio(guard, ctx.initial, c.pose, d, sphere=True) > 1.0 else c.floor
        base = pooled.get(id(c.base), c.base)
        if base is not None:  # a polish or a registration of a pool candidate
            tol = rule.tolerance if c.via == "polish" and not base.source.is_input else 0.0
            if c.score <= base.score - tol:
                pool.append(c.but(rejected=NO_BETTER, base=base))  # kept for what it measured (weak_dofs)
                continue
            if tol and c.score <= base.score:
                pool = [p for p in pool if p is not base]  # replaced by its refinement
            floor = max(floor, base.floor)
        c = c.but(floor=floor, base=base)
        pooled[id(c0)] = c
        pool.append(c)
        if c.source is Source.POLISHED_INITIAL and not rescue and c.score > anchor.score:
            anchor = c  # the input's best version
    return Selection(tuple(pool), anchor, _pick(pool, anchor, rule))
