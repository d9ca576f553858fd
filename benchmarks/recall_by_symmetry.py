"""ADD / ADD(-S) < 0.1 d recall split by whether the instance's mesh has a symmetry (found by
bench/symmetry.py; ADD(-S) is ADD-S for those), from paper-jitter reports (paper_jitter.json of
`bench_noise --paper-jitter`). An instance counts as symmetric where the initial row's ADD-S
differs from its ADD (the reports do not store the flag; the counts match their
"N of M instances are symmetric" line). A second table pools all instances per method, with a
95 % bootstrap interval (10,000 resamples of the instances, seed 0; EVALUATION.md asks for one
when methods are close). A third splits them by novelty: meshes of the procedural family held out of
training whole (data.zoo.VAL_FAMILIES: never seen in any form) against unseen meshes of the families
(and registry sources) that training did see.

    python benchmarks/recall_by_symmetry.py benchmarks/paper_jitter_heldout/seed1 benchmarks/paper_jitter_heldout/seed2
"""
import json
import sys
from pathlib import Path

import numpy as np

from scflow2_training.data.zoo import VAL_FAMILIES

HELD_OUT_PREFIXES = tuple(f"proc_{f.value}_" for f in VAL_FAMILIES)  # procedural mesh names: proc_<family>_<n>

N_BOOT = 10_000


def bootstrap_interval(hits: np.ndarray, n_boot: int = N_BOOT, seed: int = 0) -> tuple[float, float]:
    """hits: (n,) bool -> the 2.5 / 97.5 % percentiles of the recall over resampled instances."""
    rng = np.random.default_rng(seed)
    means = hits[rng.integers(0, len(hits), (n_boot, len(hits)))].mean(1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def _split_table(rows: list[tuple[str, str, bool, bool]]) -> None:
    """rows: (method, kind, ADD hit, ADD(-S) hit) -> a markdown table of recall per (method, kind)."""
    tally: dict[tuple[str, str], list[int]] = {}
    for m, k, a, b in rows:
        t = tally.setdefault((m, k), [0, 0, 0])
        t[0], t[1], t[2] = t[0] + 1, t[1] + a, t[2] + b
    print("| method | meshes | n | ADD < 0.1 d | ADD(-S) < 0.1 d |\n|---|---|---|---|---|")
    for (m, k), (n, a, b) in sorted(tally.items()):
        print(f"| {m} | {k} | {n} | {a} ({100 * a / n:.1f} %) | {b} ({100 * b / n:.1f} %) |")


def main(dirs: list[str]) -> None:
    by_symmetry, by_novelty = [], []
    pooled: dict[str, list[tuple[bool, bool]]] = {}
    for d in dirs:
        inst = json.loads((Path(d) / "paper_jitter.json").read_text())["instances"]
        sym = {r["instance"] for r in inst if r["method"] == "initial" and abs(r["add_s_m"] - r["add_m"]) > 1e-12}
        for r in inst:
            hits = (r["add_m"] < 0.1 * r["diameter"], r["add_s_m"] < 0.1 * r["diameter"])
            by_symmetry.append((r["method"], "symmetric" if r["instance"] in sym else "not symmetric", *hits))
            novel = "family held out of training" if r["mesh"].startswith(HELD_OUT_PREFIXES) else "unseen mesh of a seen family"
            by_novelty.append((r["method"], novel, *hits))
            pooled.setdefault(r["method"], []).append(hits)
    _split_table(by_symmetry)
    print()
    _split_table(by_novelty)
    print("\n| method | n | ADD < 0.1 d [95 % bootstrap] | ADD(-S) < 0.1 d [95 % bootstrap] |\n|---|---|---|---|")
    for m, rows in sorted(pooled.items()):
        cells = []
        for hits in np.array(rows, bool).T:
            lo, hi = bootstrap_interval(hits)
            cells.append(f"{hits.sum()} ({100 * hits.mean():.1f} %) [{100 * lo:.1f}, {100 * hi:.1f}]")
        print(f"| {m} | {len(rows)} | {cells[0]} | {cells[1]} |")


if __name__ == "__main__":
    main(sys.argv[1:] or ["benchmarks/paper_jitter_heldout/seed1", "benchmarks/paper_jitter_heldout/seed2"])
