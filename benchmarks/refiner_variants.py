"""Compare RefinerConfig variants on the noise sweep's frames (same frames and initial poses as
`scflow2 bench noise-sweep` with the same seed): BOP AR x 100, median time, degraded / improved
rates per level, and how often the divergence guard fired.

    python benchmarks/refiner_variants.py MODEL_DIR LEVELS N VARIANTS_JSON [SEED]
    python benchmarks/refiner_variants.py sdk/scflow2/models/default 10,30,40,50 40 \
        '{"noreg": {"register_below": 0}, "default": {}}'
    python benchmarks/refiner_variants.py sdk/scflow2/models/default paper 64 '{...}'

LEVELS "paper": initial poses drawn like the paper's training jitter (bench_noise --paper-jitter);
then ADD < 0.1 d recall and median ADD are printed too.

VARIANTS_JSON maps a name to RefinerConfig keyword arguments; "guard" and "selection" take the
keyword arguments of GuardConfig / SelectionRule, e.g. '{"m05": {"selection": {"margin": 0.05}}}';
"stages" sets constants of scflow2.refine.stages for that variant's calls alone (a probe of a
value that is no setting), e.g. '{"noprune": {"stages": {"MULTISTART_PRUNE_AFTER": 99}}}'.
"""

import json
import sys
from pathlib import Path

import scflow2.refine.stages as stages
from scflow2 import GuardConfig, RefinerConfig, SelectionRule
from scflow2_training.bench.frames import make_frames, zoo_sources
from scflow2_training.bench.methods import Scflow2Method, initial_method
from scflow2_training.bench.sweep import run_paper_jitter, run_sweep

NESTED = {"guard": GuardConfig, "selection": SelectionRule}


class WithStages:
    """A method whose calls run with some constants of scflow2.refine.stages set (lists as tuples)."""

    def __init__(self, method, constants: dict):
        self.method = method
        self.constants = {k: tuple(v) if isinstance(v, list) else v for k, v in constants.items()}
        unknown = [k for k in self.constants if not hasattr(stages, k)]
        if unknown:
            raise SystemExit(f"scflow2.refine.stages has no {unknown}")

    def __call__(self, frame, T0):
        old = {k: getattr(stages, k) for k in self.constants}
        for k, v in self.constants.items():
            setattr(stages, k, v)
        try:
            return self.method(frame, T0)
        finally:
            for k, v in old.items():
                setattr(stages, k, v)

    def __getattr__(self, name):
        return getattr(self.method, name)


def main(model: str, levels: str, n: str, variants: str, seed: str = "0") -> None:
    frames = make_frames(zoo_sources(registry_cache=Path("cache/meshes")), int(n), seed=int(seed), progress=False)
    methods = {"initial": initial_method}
    for name, kw in json.loads(variants).items():
        constants = kw.pop("stages", {})
        kw = {k: NESTED[k](**v) if k in NESTED else v for k, v in kw.items()}
        method = Scflow2Method(model, config=RefinerConfig(**kw))
        methods[name] = WithStages(method, constants) if constants else method
    if levels == "paper":
        res = run_paper_jitter(frames, methods, seed=int(seed), progress=False)
        for name, a in res["aggregates"].items():
            recs = [r for r in res["instances"] if r["method"] == name]
            recall = sum(r["add_m"] < 0.1 * r["diameter"] for r in recs) / len(recs)
            print(name.ljust(14), f"AR {a['ar'] * 100:5.1f} ADD<0.1d {recall * 100:5.1f} % median ADD {a['median_add_mm']:.1f} mm"
                  f" t median {a['median_time_ms']:.0f} ms mean {1e3 * sum(r['time_s'] for r in recs) / len(recs):.0f} ms"
                  f" deg {a.get('degraded', 0) * 100:4.1f}")
        return
    res = run_sweep(frames, methods, [float(x) for x in levels.split(",")], seed=int(seed), progress=False)
    for name in methods:
        print(name.ljust(14), " ".join(
            f"L{int(float(L))}: AR {a['ar'] * 100:5.1f} t {a['median_time_ms']:.0f} ms deg {a.get('degraded', 0) * 100:4.1f}"
            f" imp {a.get('improved', 0) * 100:4.1f} |" for L, a in res["aggregates"][name].items()))
    for name, m in methods.items():
        if hasattr(m, "outcomes"):
            print(name, "guard fired:", {L: f"{sum(s == 'diverged' for _, s in rows)}/{len(rows)}" for L, rows in m.outcomes.items()})


if __name__ == "__main__":
    main(*sys.argv[1:6])
