"""The training zoo: procedural meshes plus the cached registry meshes, split by mesh into train
and validation (one procedural family held out whole). Training, validation and the benchmarks
all take their meshes from `build_zoo`, so they agree on which shapes are novel.

    python -m scflow2_training.data.zoo prepare --cache DIR   (registry meshes, cached)
    python -m scflow2_training.data.zoo bench --n 20          (generation time per family)
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Sequence

from .meshes import MeshFamily, ZooEntry, benchmark, procedural_zoo, split_zoo
from .registry import MANIFEST_NAME, prepare_registry_meshes, registry_zoo

VAL_FAMILIES = (MeshFamily.HANDLE,)  # whole family held out: validation shapes are novel


def build_zoo(n_procedural: int, seed: int, registry_cache: Path | None) -> tuple[list[ZooEntry], list[ZooEntry]]:
    """Train/val split by mesh (plus a held-out family). Registry meshes join when cached."""
    entries = procedural_zoo(n_procedural, seed)
    if registry_cache is not None and (registry_cache / MANIFEST_NAME).exists():
        entries += registry_zoo(registry_cache)
    return split_zoo(entries, val_families=VAL_FAMILIES)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m scflow2_training.data.zoo", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    prep = sub.add_parser("prepare", help="download, check, normalise registry meshes into a cache (idempotent)")
    prep.add_argument("--cache", type=Path, required=True, help="cache folder, e.g. cache/meshes")
    prep.add_argument("--sources", nargs="+", default=["pybullet", "cgal"], help="registry sources")
    bench = sub.add_parser("bench", help="time procedural generation per family")
    bench.add_argument("--n", type=int, default=20, help="meshes per family")
    args = parser.parse_args(argv)
    if args.command == "prepare":
        t0 = time.perf_counter()
        entries = prepare_registry_meshes(args.cache, tuple(args.sources))
        counts = {s: sum(e.name.startswith(f"{s}_") for e in entries) for s in args.sources}
        print(f"{len(entries)} meshes in {args.cache} {counts} ({time.perf_counter() - t0:.1f} s)")
    else:
        for family, (ms, lo, hi) in benchmark(args.n).items():
            print(f"{family.value:18s} median {ms:6.1f} ms  faces {lo}-{hi}")


if __name__ == "__main__":
    main()
