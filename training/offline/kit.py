"""Train on an offline accelerator machine with a transfer-size limit: a machine with a GPU but no
network, which receives the working tree (the tracked files plus a few named extra paths, 64 MiB
in all) and nothing else. This kit packs what that machine needs to add training steps to the
bundled model into one folder that travels with the tree.

    python -m scflow2_training.burst pack [--cache cache/meshes] [--out burst] [--no-wheels]   (here)
    python -m scflow2_training.burst size [--out burst]     what would travel, against 64 MiB
    python -m scflow2_training.burst unpack [--shard burst/meshes.tar.gz] [--cache cache/meshes]
    sh training/offline/run.sh MINUTES [TRAIN ARGS ...]      (there, with `burst` sent along)

burst/ (git-ignored, sent as an extra path):
  meshes.tar.gz  the data shard: the prepared registry meshes and their manifest (the training
                 zoo's registry part; the procedural meshes are regenerated from their seeds),
                 without the downloaded archives
  wheels/        Python 3.12 manylinux wheels of the packages the machine's image lacks (WHEELS):
                 the data engine's ray caster and mesh tools, and pydantic for the runtime
training/offline/run.sh installs the wheels and this project into /tmp/site, unpacks the shard
into cache/meshes and runs `python -m scflow2_training.train --minutes MINUTES` from the
bundled checkpoint, then copies last.pt, metrics.jsonl and curves.png to $OUT. Continue here
from the returned last.pt with `--init`.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import subprocess
import sys
import tarfile
from pathlib import Path
from typing import Sequence

from ..data.registry import MANIFEST_NAME

SHARD_NAME = "meshes.tar.gz"
TRANSFER_LIMIT_BYTES = 64 * 2**20  # what one transfer to the offline machine may hold (tree + extra paths)
KIT_BYTES = 31 * 2**20  # burst/ as packed: shard 12.1 MiB + wheels 18.8 MiB (a test keeps the tree small enough)
# what an image with PyTorch, numpy, scipy, OpenCV, onnx, onnxruntime, tqdm, matplotlib and
# setuptools lacks of this project's runtime and training dependencies, and typing-extensions
# (the image's may be older than pydantic needs); each pinned to the version installed here,
# where the tests ran (pydantic needs exactly its own pydantic-core)
WHEELS = ("trimesh", "embreex", "manifold3d", "pydantic", "pydantic-core", "annotated-types", "typing-inspection",
          "typing-extensions")
TARGET_PYTHON = "3.12"
PLATFORMS = ("manylinux_2_28_x86_64", "manylinux_2_27_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64")


def pack_shard(cache: Path, out: Path) -> Path:
    """cache: a prepared registry cache (manifest.json + <source>/<name>.ply) -> out/SHARD_NAME
    holding the manifest and every mesh file it lists (not the downloads). Raises
    FileNotFoundError, naming the command to run, when the cache or a listed file is missing."""
    cache, out = Path(cache), Path(out)
    manifest = cache / MANIFEST_NAME
    if not manifest.exists():
        raise FileNotFoundError(f"no {MANIFEST_NAME} in {cache}; run: python -m scflow2_training.data.zoo prepare --cache {cache}")
    files = [m["file"] for m in json.loads(manifest.read_text())["meshes"]]
    missing = [f for f in files if not (cache / f).exists()]
    if missing:
        raise FileNotFoundError(f"{len(missing)} mesh files listed in {manifest} are missing (first: {missing[0]}); "
                                f"run: python -m scflow2_training.data.zoo prepare --cache {cache}")
    out.mkdir(parents=True, exist_ok=True)
    path, tmp = out / SHARD_NAME, out / (SHARD_NAME + ".tmp")
    with tarfile.open(tmp, "w:gz") as tar:
        tar.add(manifest, arcname=MANIFEST_NAME)
        for f in files:
            tar.add(cache / f, arcname=f)
    tmp.replace(path)
    return path


def unpack_shard(shard: Path, cache: Path) -> int:
    """shard (pack_shard's file) -> its meshes and manifest under cache (created); -> mesh count.
    Only plain files at relative paths inside cache are extracted (tarfile's 'data' filter)."""
    cache = Path(cache)
    cache.mkdir(parents=True, exist_ok=True)
    with tarfile.open(shard, "r:gz") as tar:
        tar.extractall(cache, filter="data")
    return len(json.loads((cache / MANIFEST_NAME).read_text())["meshes"])


def pinned(names: Sequence[str]) -> list[str]:
    """names -> "name==version" of the version installed here (the bare name where none is)."""
    out = []
    for n in names:
        try:
            out.append(f"{n}=={importlib.metadata.version(n)}")
        except importlib.metadata.PackageNotFoundError:
            out.append(n)
    return out


def download_wheels(out: Path, names: Sequence[str] = WHEELS) -> list[Path]:
    """The offline machine's wheels (Python TARGET_PYTHON, x86-64 manylinux, binary only, no dependencies:
    WHEELS already lists what the image lacks; the versions installed here, `pinned`) into
    out/wheels (emptied first: two versions of one package would clash there), with pip (needs an
    index)."""
    dest = Path(out) / "wheels"
    dest.mkdir(parents=True, exist_ok=True)
    for old in dest.glob("*.whl"):
        old.unlink()
    cmd = [sys.executable, "-m", "pip", "download", "-q", "--no-deps", "--only-binary=:all:", "--python-version",
           TARGET_PYTHON, "--implementation", "cp", *[a for p in PLATFORMS for a in ("--platform", p)], "-d", str(dest),
           *pinned(names)]
    subprocess.run(cmd, check=True)
    return sorted(dest.glob("*.whl"))


def transfer_bytes(repo: Path, extra_paths: Sequence[Path] = ()) -> tuple[int, int]:
    """-> (bytes of the working tree as it travels: git's tracked and untracked-not-ignored files,
    bytes under the extra paths sent with it)."""
    repo = Path(repo)
    names = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=repo,
                           check=True, capture_output=True).stdout.decode().split("\0")
    tree = sum((repo / n).stat().st_size for n in names if n and (repo / n).is_file())
    extra = 0
    for c in extra_paths:
        c = Path(c)
        extra += c.stat().st_size if c.is_file() else sum(p.stat().st_size for p in c.rglob("*") if p.is_file())
    return tree, extra


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m scflow2_training.burst", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    pk = sub.add_parser("pack", help="write the data shard (and the wheels) into --out")
    pk.add_argument("--cache", type=Path, default=Path("cache/meshes"), help="prepared registry cache")
    pk.add_argument("--no-wheels", action="store_true", help="skip the wheel download (pip needs an index)")
    sz = sub.add_parser("size", help="print what would travel to the offline machine, against the 64 MiB limit")
    up = sub.add_parser("unpack", help="unpack a data shard into a registry cache (on the offline machine)")
    up.add_argument("--shard", type=Path, default=Path("burst") / SHARD_NAME)
    up.add_argument("--cache", type=Path, default=Path("cache/meshes"))
    for s in (pk, sz):
        s.add_argument("--out", type=Path, default=Path("burst"), help="the kit folder (sent with the tree)")
    args = p.parse_args(argv)
    if args.command == "unpack":
        print(f"{unpack_shard(args.shard, args.cache)} registry meshes in {args.cache}")
        return
    if args.command == "pack":
        shard = pack_shard(args.cache, args.out)
        print(f"data shard {shard}: {shard.stat().st_size / 2**20:.1f} MiB")
        if not args.no_wheels:
            wheels = download_wheels(args.out)
            print(f"{len(wheels)} wheels in {args.out / 'wheels'}: {sum(w.stat().st_size for w in wheels) / 2**20:.1f} MiB")
    tree, kit = transfer_bytes(Path.cwd(), [args.out] if args.out.exists() else [])
    total = tree + kit
    print(f"transfer: working tree {tree / 2**20:.1f} MiB + {args.out} {kit / 2**20:.1f} MiB = {total / 2**20:.1f} MiB "
          f"of {TRANSFER_LIMIT_BYTES / 2**20:.0f} MiB")
    if total > TRANSFER_LIMIT_BYTES:
        sys.exit("too large to transfer: ignore or remove large tracked files, or send fewer extra paths")


if __name__ == "__main__":
    main()
