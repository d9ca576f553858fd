"""The refiner's settings, grouped by stage, with every default in one place and one validation
rule (each field's range is declared beside it). The evidence behind each default is in
`benchmarks/DECISIONS.md`; the numbers that are not settings are named constants of the stage's
module.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

from ..errors import InputError

MAX_ITERATIONS = 32


def setting_range(lo: float, hi: float, what: str = "", optional: bool = False, integer: bool = False):
    """A dataclass field's metadata: its allowed range (validate_settings checks it)."""
    return {"range": (lo, hi), "what": what, "optional": optional, "integer": integer}


def validate_settings(obj) -> None:
    """Check every field against its declared range; raise InputError naming it."""
    name = type(obj).__name__
    for f in fields(obj):
        spec, v = f.metadata, getattr(obj, f.name)
        if "range" not in spec or (v is None and spec["optional"]):
            continue
        lo, hi = spec["range"]
        kind = "an int" if spec["integer"] else "a number"
        ok = isinstance(v, int) and not isinstance(v, bool) if spec["integer"] else (
            isinstance(v, (int, float)) and not isinstance(v, bool) and not math.isnan(v))
        if not ok or not lo <= v <= hi:
            none = "None or " if spec["optional"] else ""
            raise InputError(f"{name}.{f.name} must be {none}{kind} in [{lo}, {hi}]{spec['what']}, got {v!r}.")


@dataclass(frozen=True)
class GuardConfig:
    """The guard: a proposed pose is rejected when it is not finite, when its centre moved out of
    an ellipsoid about the initial centre (semi-axes far_shift_diameters x the diameter across the
    viewing ray; along it the larger of that and max_depth_shift x the initial distance), when it
    rotated more than max_rotation_deg, or when the network's confidence is below min_confidence
    (None: the model's calibrated value). A pose rejected for its rotation or confidence is let
    through when the depth supports it (score >= override_score; None: never). A pose that moved
    beyond max_shift_diameters x the diameter (inside the ellipsoid) must reach the selection's
    risky_floor."""

    enabled: bool = True
    max_shift_diameters: float = field(default=1.0, metadata=setting_range(0.01, 10.0, " (diameters)"))
    far_shift_diameters: float = field(default=1.5, metadata=setting_range(0.01, 10.0, " (diameters)"))
    max_depth_shift: float = field(default=0.2, metadata=setting_range(0.0, 1.0, " (x the initial distance)"))
    max_rotation_deg: float = field(default=90.0, metadata=setting_range(0.1, 180.0, " (degrees)"))
    min_confidence: float | None = field(default=None, metadata=setting_range(0.0, 0.999, optional=True))
    override_score: float | None = field(default=0.4, metadata=setting_range(0.001, 1.0, optional=True))

    def __post_init__(self):
        validate_settings(self)


@dataclass(frozen=True)
class SelectionRule:
    """The one rule by which a proposal replaces the incumbent (select.py): it must pass the guard,
    score at least margin above the pose it competes with (the input or the input's polish; for a
    rescue stage, the incumbent), at least floor, and at least its own floor (risky_floor for a
    far move, a registration or a relocation; multistart_below for a multi-start end). A polish of
    a refined pose replaces it even when up to tolerance lower."""

    margin: float = field(default=0.03, metadata=setting_range(0.0, 0.5))
    floor: float = field(default=0.3, metadata=setting_range(0.0, 1.0, " (score)"))
    tolerance: float = field(default=0.02, metadata=setting_range(0.0, 1.0, " (score)"))
    risky_floor: float = field(default=0.6, metadata=setting_range(0.0, 1.0, " (score)"))

    def __post_init__(self):
        validate_settings(self)


@dataclass(frozen=True)
class RefinerConfig:
    """Settings of PoseRefiner, by stage (the stages run in this order; a threshold of 0 turns its
    stage off).

    rho: crop side / projected object extent; iterations: network iterations (None: the model's
    default); passes: network passes (each re-crops at the previous pass's pose); early_stop: end
    a pass once the network's update has converged (network.CONVERGED_MOVE);
    select_by_score: False returns the network's guarded pose alone (no depth stages, no gate:
    the network always runs);
    polish: the depth polish; network_below: polish the input first and run the network only where
    that scores below this (without the polish: where the input scores below it; 0: the
    network for every object, before any polish; the rescues keep their own thresholds, so
    they can run where the network did not); register_below: registration (nearest-neighbour
    ICP) of a best pose scoring below this (0: off); multistart_below: the network again from
    turned and shifted starts when the best scores below this (and a multi-start pose must reach
    it), if the network's confidence is below multistart_max_confidence (None: the model's
    calibrated value);
    turn_below: the turn check about the mesh's principal axis below this score; relocate_below:
    without a mask, look for the object on the depth edges when the best scores below this;
    mask_recentre_below: with a mask, re-centre an initial pose whose silhouette covers less
    than this fraction of it; budget_ms: a time budget per call: a stage that would not fit (its
    typical cost, stages.py) is skipped and named in RefineResult.budget_skipped (None: none)."""

    rho: float = field(default=1.1, metadata=setting_range(0.5, 4.0, " (crop side / object extent)"))
    iterations: int | None = field(default=None, metadata=setting_range(0, MAX_ITERATIONS, optional=True, integer=True))
    passes: int = field(default=1, metadata=setting_range(1, 4, integer=True))
    early_stop: bool = True
    select_by_score: bool = True
    guard: GuardConfig = GuardConfig()
    selection: SelectionRule = SelectionRule()
    polish: bool = True
    network_below: float = field(default=0.85, metadata=setting_range(0.0, 1.0, " (score; 0: the network always)"))
    register_below: float = field(default=0.6, metadata=setting_range(0.0, 1.0, " (score; 0: off)"))
    multistart_below: float = field(default=0.7, metadata=setting_range(0.0, 1.0, " (score; 0: off)"))
    multistart_max_confidence: float | None = field(default=None, metadata=setting_range(0.0, 1.0, optional=True))
    turn_below: float = field(default=0.9, metadata=setting_range(0.0, 1.0, " (score; 0: off)"))
    relocate_below: float = field(default=0.5, metadata=setting_range(0.0, 1.0, " (score; 0: off)"))
    mask_recentre_below: float = field(default=0.5, metadata=setting_range(0.0, 1.0, " (fraction of the mask; 0: never)"))
    budget_ms: float | None = field(default=None, metadata=setting_range(1.0, 1e6, " (milliseconds)", optional=True))

    def __post_init__(self):
        validate_settings(self)
        for name, kind in (("guard", GuardConfig), ("selection", SelectionRule)):
            if not isinstance(getattr(self, name), kind):
                raise InputError(f"RefinerConfig.{name} must be a {kind.__name__}, got {type(getattr(self, name)).__name__}.")


def count_settings(cfg=RefinerConfig()) -> int:
    """Leaf settings reachable from a config (a nested config counts its own fields)."""
    return sum(count_settings(getattr(cfg, f.name)) if hasattr(getattr(cfg, f.name), "__dataclass_fields__") else 1
               for f in fields(cfg))
