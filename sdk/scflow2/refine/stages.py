"""The refine stages, in the order they run. Each is a condition (`applies`) and a run that
proposes candidates; `select.select` alone decides whether one replaces the incumbent.

    (input polish: with RefinerConfig.network_below, the input's cheaper polish first, and the
    network only where that scores below it)
    network    the network's passes from the start pose (batched over objects)
    polish     depth polish of the best candidate (and of the input, and of the best refined pose)
    register   nearest-neighbour ICP of a best pose that still scores low
    multistart the network again from turned and shifted starts (a rescue)
    turn       the pose turned about the mesh's principal axis, polished (a rescue)
    relocate   without a mask: the stages above again from starts found on the depth edges (a rescue)

A rescue stage's proposals compete with the incumbent rather than the input. Conventions: poses
(4, 4) float64 T_cam_obj of the bounding-box-centred mesh, metres.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Callable, Protocol, Sequence

import numpy as np

from ..errors import InputError
from ..render import render_strided
from .candidate import Candidate, Source, Status
from .config import RefinerConfig
from .context import SCORE_STRIDE, Context, Crop, croppable, make_context, make_crop
from .graphs import Graphs
from .hypotheses import rotated_starts, shifted_starts, turned_poses
from .network import NetworkRun, Prune, run_passes
from .polish import PolishConfig, PolishStatus, box_motion, polish_pose
from .recentre import MASK_STRIDE, recentre_on_mask
from .register import register_pose
from .relocate import relocation_masks
from .select import Selection

POLISH = PolishConfig()  # the best candidate's polish
INITIAL_POLISH = PolishConfig(steps=4, max_renders=1, render_stride=4)  # the input's own, cheaper polish
INITIAL_POLISH_MIN_MOVE = 0.05  # polish the input too when the best moved its box further (diameters)
MULTISTART_ANGLE_DEG = 30.0  # rotated starts: -/+ this about each camera axis
MULTISTART_SHIFT = 0.5  # shifted starts: -/+ this x the diameter along the camera's x and y
MULTISTART_PRUNE_AFTER, MULTISTART_KEEP = 4, 4  # then only each object's 4 best-scoring starts go on (DECISIONS.md)
TURN_DEG = 30.0  # the turn check's angle about the principal axis
RELOCATE_STARTS = 3  # placements on the depth edges the stages run again from

Judge = Callable[[Context, Candidate], Candidate]  # score + guard verdict, without selecting


class Stage(Protocol):
    name: str
    rescue: bool
    cost_ms: float  # its typical time per object on a 2-core CPU: a budget skips it when it would not fit

    def applies(self, ctx: Context, sel: Selection) -> bool: ...

    def run(self, ctxs: Sequence[Context], sels: Sequence[Selection]) -> list[list[Candidate]]: ...


class Network:
    """Runs the graphs over crops; shared by the network and multi-start stages."""

    def __init__(self, graphs: Graphs, manifest, config: RefinerConfig, n_iter: int, timings: dict):
        self.graphs, self.manifest, self.cfg, self.n_iter, self.timings = graphs, manifest, config, n_iter, timings

    def crop(self, ctx: Context, T: np.ndarray) -> Crop | None:
        try:
            return make_crop(ctx.frame, ctx.mesh, T, self.cfg.rho, self.manifest.crop_size, self.manifest.stride)
        except InputError:
            return None

    def run(self, ctxs: Sequence[Context], crops: list[Crop | None], passes: int,
            prune: Prune | None = None) -> list[NetworkRun]:
        d = [c.mesh.diameter for c in ctxs] if self.cfg.early_stop else None
        return run_passes(self.graphs, self.manifest, crops, self.n_iter, passes,
                          lambda i, T: self.crop(ctxs[i], T), self.timings, d, prune)


def _candidate(run: NetworkRun, source: Source, floor: float = 0.0) -> Candidate:
    return Candidate(run.trajectory[-1], source, floor=floor, confidence=run.confidence, trajectory=tuple(run.trajectory))


class NetworkStage:
    """The network's passes from the start's crop; with `below`, only while the incumbent scores
    below it (after a polish of the start: a tracker's well-predicted frame needs no network)."""

    name, rescue, cost_ms = "network", False, 45

    def __init__(self, net: Network, below: float | None = None):
        self.net, self.below = net, below

    def applies(self, ctx, sel):
        return self.net.n_iter > 0 and (self.below is None or sel.best.score < self.below)

    def run(self, ctxs, sels):
        runs = self.net.run(ctxs, [c.crop for c in ctxs], self.net.cfg.passes)
        return [[_candidate(r, Source.NETWORK)] if r.ran else [] for r in runs]


def _polish(ctx: Context, c: Candidate, cfg: PolishConfig, source: Source) -> list[Candidate]:
    """c's depth polish as a candidate based on c ([] when the polish did not succeed)."""
    cr = ctx.crop
    ren = c.render if cfg.render_stride == SCORE_STRIDE else None
    if ren is None and np.array_equal(c.pose, cr.P0):
        ren = cr.strided(cfg.render_stride)  # the crop render made at the start
    pol = polish_pose(ctx.mesh, cr.K_crop, c.pose, cr.depth_crop, cfg, ren=ren)
    return [Candidate(pol.pose, source, base=c, via="polish", weak_dofs=pol.weak_dofs)] if pol.status is PolishStatus.OK else []


class PolishStage:
    """The best candidate's polish (the best not yet polished: after a tracker's polish of its
    start, the network's pose); the input's own polish too when the best moved away from it
    (so that a small input error is not traded for a pose that merely scores alike), unless the
    input was polished already; and when the input scores best but low, the best refined pose's
    polish (a pose a centimetre off can score as low as a far worse input and reach the truth
    only through its polish)."""

    name, rescue, cost_ms = "polish", False, 15

    def __init__(self, config: RefinerConfig):
        self.cfg = config

    def applies(self, ctx, sel):
        return self.cfg.polish and _unpolished(sel) is not None

    def run(self, ctxs, sels):
        return [self.run_one(ctx, sel) for ctx, sel in zip(ctxs, sels)]

    def run_one(self, ctx: Context, sel: Selection) -> list[Candidate]:
        order, init, top = sel.eligible(), sel.initial, _unpolished(sel)
        out = _attempt(ctx, top, POLISH, Source.POLISHED_INITIAL if top is init else Source.POLISHED)
        if top is not init:
            moved = box_motion(ctx.mesh, ctx.crop.K_crop, init.pose, top.pose)[0] > INITIAL_POLISH_MIN_MOVE * ctx.mesh.diameter
            if moved and not _input_polished(sel):
                out += _attempt(ctx, init, INITIAL_POLISH, Source.POLISHED_INITIAL)
        elif init.score < self.cfg.selection.risky_floor:
            refined = next((c for c in order if c is not init and not np.array_equal(c.pose, init.pose)), None)
            if refined is not None:
                out += _attempt(ctx, refined, POLISH, Source.POLISHED)
        return out


class InputPolishStage:
    """The input's own (cheaper) polish, first: its score decides whether a gated network stage
    runs (RefinerConfig.network_below); the polish stage after the network then does not repeat it."""

    name, rescue, cost_ms = "polish", False, 5

    def __init__(self, config: RefinerConfig):
        self.cfg = config

    def applies(self, ctx, sel):
        return self.cfg.polish and not _input_polished(sel)

    def run(self, ctxs, sels):
        return [_attempt(ctx, sel.initial, INITIAL_POLISH, Source.POLISHED_INITIAL) for ctx, sel in zip(ctxs, sels)]


def _attempt(ctx: Context, c: Candidate, cfg: PolishConfig, source: Source) -> list[Candidate]:
    """_polish, or where the polish fails a record that it was tried (score -inf: never selected,
    and not polished again by a later polish stage)."""
    return _polish(ctx, c, cfg, source) or [Candidate(c.pose, source, score=-np.inf, base=c, via="polish")]


def _input_polished(sel: Selection) -> bool:
    """The input's own polish is in the pool already (tried, even where it failed)."""
    return any(c.source is Source.POLISHED_INITIAL for c in sel.pool)


def _unpolished(sel: Selection) -> Candidate | None:
    """The best eligible candidate that is not a polish and has not been polished (None: none)."""
    done = {id(c.base) for c in sel.pool if c.via == "polish"}
    return next((c for c in sel.eligible() if c.via != "polish" and id(c) not in done), None)


class RegisterStage:
    """Nearest-neighbour ICP (register.py) of the best candidate when it still scores below
    register_below: reaches further than the polish (a rotation of 15-30 deg)."""

    name, rescue, cost_ms = "register", False, 10

    def __init__(self, config: RefinerConfig):
        self.cfg = config

    def applies(self, ctx, sel):
        return self.cfg.register_below > 0 and sel.eligible()[0].score < self.cfg.register_below

    def run(self, ctxs, sels):
        return [_register(ctx, sel.eligible()[0], self.cfg.selection.risky_floor) for ctx, sel in zip(ctxs, sels)]


def _register(ctx: Context, c: Candidate, floor: float, source: Source = Source.REGISTERED) -> list[Candidate]:
    cr = ctx.crop
    reg = register_pose(ctx.mesh, cr.K_crop, c.pose, cr.depth_crop, ren=c.render)
    return [Candidate(reg.pose, source, floor=floor, base=c, via="register")] if reg.status is PolishStatus.OK else []


class MultiStartStage:
    """The network again from the incumbent rotated -/+ 30 deg about each camera axis and shifted
    -/+ 0.5 diameters across the view (all starts of all objects batched; after
    MULTISTART_PRUNE_AFTER iterations only each object's MULTISTART_KEEP best-scoring starts still
    moving go on, and those stopped there are not proposed); the best end that passes the guard is
    polished (and registered if it still scores low). Runs when the best
    scores below multistart_below, which a multi-start pose must then reach, and the network's
    confidence is below multistart_max_confidence (the model's calibrated value by default)."""

    name, rescue, cost_ms = "multistart", True, 300

    def __init__(self, net: Network, judge: Judge, max_confidence: float = 1.0):
        self.net, self.judge, self.cfg, self.max_confidence = net, judge, net.cfg, max_confidence

    def applies(self, ctx, sel):
        conf = sel.network_confidence()  # a network this confident has found its basin
        return (self.net.n_iter > 0 and sel.best.score < self.cfg.multistart_below
                and (conf is None or conf < self.max_confidence))

    def run(self, ctxs, sels):
        starts = [(k, H) for k, (ctx, sel) in enumerate(zip(ctxs, sels))
                  for H in rotated_starts(sel.best.pose, MULTISTART_ANGLE_DEG, "xyz")
                  + shifted_starts(sel.best.pose, MULTISTART_SHIFT * ctx.mesh.diameter, "xy")]
        owner = [k for k, _ in starts]
        start_ctxs = [ctxs[k] for k in owner]
        prune = Prune(MULTISTART_PRUNE_AFTER, self._best_starts(owner, ctxs))
        runs = self.net.run(start_ctxs, [self.net.crop(ctxs[k], H) for k, H in starts], passes=1, prune=prune)
        out: list[list[Candidate]] = [[] for _ in ctxs]
        for (k, _), r in zip(starts, runs):
            if r.ran and not r.pruned:
                out[k].append(self.judge(ctxs[k], _candidate(r, Source.MULTISTART, self.cfg.multistart_below)))
        for k, ctx in enumerate(ctxs):
            ok = [c for c in out[k] if not c.rejected]
            if ok:
                top = max(ok, key=lambda c: c.score)
                pol = [self.judge(ctx, c) for c in _polish(ctx, top, POLISH, Source.MULTISTART)]
                out[k] += pol
                best = max([top] + [p for p in pol if not p.rejected], key=lambda c: c.score)
                if self.cfg.register_below and best.score < self.cfg.register_below:
                    out[k] += _register(ctx, best, self.cfg.multistart_below, Source.MULTISTART)
        return out

    def _best_starts(self, owner: list[int], ctxs: Sequence[Context]):
        """The pruning's keep: each object's MULTISTART_KEEP best-scoring starts (those the guard
        passes first) go on; owner: each start's index into ctxs."""
        def keep(rows: list[int], P: np.ndarray, confidence: np.ndarray | None) -> np.ndarray:
            conf = [None] * len(rows) if confidence is None else [float(c) for c in confidence]
            judged = [self.judge(ctxs[owner[i]], Candidate(P[b], Source.MULTISTART, floor=self.cfg.multistart_below,
                                                           confidence=conf[b])) for b, i in enumerate(rows)]
            going = np.zeros(len(rows), bool)
            for k in {owner[i] for i in rows}:
                mine = sorted((b for b, i in enumerate(rows) if owner[i] == k),
                              key=lambda b: (not judged[b].rejected, judged[b].score), reverse=True)
                going[mine[:MULTISTART_KEEP]] = True
            return going
        return keep


class TurnStage:
    """The incumbent turned -/+ 30 deg about the mesh's principal axis and polished: mends the
    turns about a near-symmetry axis that the network and the polish leave. Not after a
    diverged network pose."""

    name, rescue, cost_ms = "turn", True, 25

    def __init__(self, config: RefinerConfig):
        self.cfg = config

    def applies(self, ctx, sel):
        return (self.cfg.polish and sel.best.score < self.cfg.turn_below
                and sel.status(self.cfg.selection) is not Status.DIVERGED)

    def run(self, ctxs, sels):
        out = []
        for ctx, sel in zip(ctxs, sels):
            turned = turned_poses(sel.best.pose, *ctx.mesh.principal_axis, TURN_DEG)
            out.append([c.but(base=None, via="") for T in turned  # proposals of their own, not refinements
                        for c in _polish(ctx, Candidate(T, Source.TURNED), POLISH, Source.TURNED)])
        return out


class RelocateStage:
    """Without a mask, when the best still scores below relocate_below: place the initial
    silhouette on the depth image's edges (relocate.py), re-centre the start on each of the best
    placements, and run the stages before this one (but the multi-start) from there; each
    result the depth supports is proposed."""

    name, rescue, cost_ms = "relocate", True, 400

    def __init__(self, config: RefinerConfig, n_iter: int, sub_stages: tuple, run_stages, crop_size: int, stride: int):
        self.cfg, self.n_iter, self.sub_stages, self.run_stages = config, n_iter, sub_stages, run_stages
        self.size, self.stride = crop_size, stride

    def applies(self, ctx, sel):
        return self.n_iter > 0 and not ctx.has_mask and sel.best.score < self.cfg.relocate_below

    def run(self, ctxs, sels):
        return [self.run_one(ctx) for ctx in ctxs]

    def run_one(self, ctx: Context) -> list[Candidate]:
        m, K, depth, P0 = ctx.mesh, ctx.frame.K, ctx.frame.depth, ctx.initial
        found = relocation_masks(m, K, P0, depth, RELOCATE_STARTS, self.cfg.guard.far_shift_diameters)
        if not found:
            return []
        ren = render_strided(m, K, P0, depth.shape, MASK_STRIDE)  # (one for all starts)
        starts = [Q for Q in (recentre_on_mask(m, K, P0, depth, M, ren=ren) for _, M in found)
                  if croppable(m, K, Q, self.cfg.rho, self.size)]
        subs = [make_context(ctx.frame, m, Q, self.cfg.rho, self.size, self.stride, deadline=ctx.deadline) for Q in starts]
        out = []
        for sub, sel in zip(subs, self.run_stages(subs, self.sub_stages)):
            if sel is not None and sel.status(self.cfg.selection) is Status.OK:
                net = next((c for c in sel.pool if c.source is Source.NETWORK), None)
                out.append(replace(sel.best, source=Source.RELOCATED, floor=self.cfg.selection.risky_floor, base=None,
                                   trajectory=net.trajectory if net is not None else (sub.initial,), render=None))
        return out
