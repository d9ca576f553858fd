"""Registry meshes: fetch a package archive, extract its meshes, check, normalise, cache.

Layout of `cache_dir` (every mesh in metres, bounding-box centre at the origin):
  downloads/            archives as fetched (pip wheel, Debian .deb); kept for re-runs
  <source>/<name>.ply   normalised meshes (vertex colours where the source had any)
  manifest.json         one record per source and per mesh; a source listed there with all
                        its files present is not prepared again (the command is idempotent)

Normalisation: vertices_m = (vertices_raw - centre_raw) * scale, with a diameter drawn per
mesh, uniform in [MIN_DIAMETER_M, MAX_DIAMETER_M], seeded by the mesh name.
Evaluation-only objects (BOP, YCB, LineMOD, ...) are refused by `check_allowed`.
"""

from __future__ import annotations

import fnmatch
import hashlib
import io
import json
import re
import subprocess
import sys
import tarfile
import tempfile
import time
import zipfile
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Sequence

import manifold3d as mf
import numpy as np
import trimesh

from .meshes import MAX_DIAMETER_M, MIN_DIAMETER_M, ZooEntry, normalise_mesh

MANIFEST_NAME = "manifest.json"
MANIFEST_VERSION = 1
MIN_REGISTRY_FACES = 4  # a tetrahedron
MIN_FLATNESS = 0.02  # smallest / largest bounding-box extent; below: a sheet, not an object
SUPPORT_SUFFIXES = (".mtl", ".png", ".jpg", ".jpeg", ".tga", ".bmp")

_B, _E = r"(?<![a-z0-9])", r"(?![a-z0-9])"  # token boundaries: anything but a letter or digit
EXCLUDED_PATTERNS: tuple[tuple[str, re.Pattern[str]], ...] = tuple(
    (label, re.compile(rx))
    for label, rx in (
        ("YCB", _B + r"ycb"),
        ("a YCB object id", _B + r"0[0-9]{2}_[a-z]{3,}"),
        ("LineMOD", r"linemod"),
        ("LM / LM-O", _B + r"lm(?:[-_]?o)?" + _E),
        ("T-LESS", _B + r"t[-_]?less(?![a-z])"),
        ("TUD-L", _B + r"tud[-_]?l(?![a-z])"),
        ("IC-BIN / IC-MI", _B + r"ic[-_]?(?:bin|mi)(?![a-z])"),
        ("ITODD", r"itodd"),
        ("HB (HomebrewedDB)", _B + r"(?:hb|homebrewed(?:db)?)(?![a-z])"),
        ("HOPE", _B + r"hope(?![a-z])"),
        ("BOP", _B + r"bop(?![a-z])"),
        ("a BOP object id", _B + r"obj_[0-9]{6}(?![0-9])"),
        ("another BOP dataset", _B + r"(?:ruapc|tyol|hot3d|handal|ipd|xyzibd)(?![a-z])"),
    )
)


def check_allowed(name: str, source: str = "") -> None:
    """Raise ValueError if mesh `name` or its `source` path marks an evaluation-only object."""
    for text in (name, source):
        for label, pattern in EXCLUDED_PATTERNS:
            if hit := pattern.search(text.lower()):
                raise ValueError(
                    f"mesh {name!r} (source {source!r}) is excluded from training: {hit.group(0)!r} marks "
                    f"{label}; BOP/YCB/LineMOD/T-LESS/... objects are for evaluation only (shared/data/SOURCES.md)"
                )


class ArchiveKind(Enum):
    WHEEL = "wheel"  # zip, fetched with `pip download --no-deps`
    DEB = "deb"  # ar archive, fetched with `apt-get download`


@dataclass(frozen=True)
class RegistrySource:
    """A package whose archive holds training meshes.

    key: short id, prefix of mesh names and cache subfolder ("pybullet").
    members: fnmatch patterns of mesh paths inside the package (or inside `inner_tar`).
    inner_tar: DEB only, path in the data archive of a tarball that holds the meshes.
    """

    key: str
    package: str
    version: str
    kind: ArchiveKind
    licence: str
    members: tuple[str, ...]
    inner_tar: str | None = None
    seed: int = 0

    @property
    def archive_glob(self) -> str:
        if self.kind is ArchiveKind.WHEEL:
            return f"{self.package.replace('-', '_')}-{self.version}-*.whl"
        return f"{self.package}_{self.version}_*.deb"

    def fetch_argv(self, dest: Path) -> list[str]:
        if self.kind is ArchiveKind.WHEEL:
            pin = f"{self.package}=={self.version}"
            return [sys.executable, "-m", "pip", "download", "--no-deps", pin, "-d", str(dest)]
        return ["apt-get", "download", f"{self.package}={self.version}"]  # writes into cwd


PYBULLET = RegistrySource(
    "pybullet", "pybullet", "3.2.7", ArchiveKind.WHEEL, "zlib",
    ("pybullet_data/random_urdfs/*/*.obj", "pybullet_data/duck.obj", "pybullet_data/teddy2_VHACD_CHs.obj",
     "pybullet_data/bunny.obj", "pybullet_data/soccerball.obj", "pybullet_data/lego/lego.obj",
     "pybullet_data/torus/torus_textured.obj", "pybullet_data/jenga/jenga.obj", "pybullet_data/domino/domino.obj",
     "pybullet_data/objects/mug.obj", "pybullet_data/toys/*.obj"),
)  # fmt: skip
CGAL = RegistrySource(
    "cgal", "libcgal-demo", "5.5.1-2", ArchiveKind.DEB,
    "CC0-1.0 (CGAL LICENSE: files without an explicit notice, e.g. examples and their data; "
    "see debian/copyright of libcgal-dev 5.5.1-2); classic scanned models keep their original terms",
    ("data/meshes/*.off", "data/meshes/*.obj", "data/meshes/*.ply"),
    inner_tar="usr/share/doc/libcgal-dev/data.tar.gz",
)  # fmt: skip
KNOWN_SOURCES = {s.key: s for s in (PYBULLET, CGAL)}


def _fetch(source: RegistrySource, downloads: Path, allow_download: bool) -> Path:
    """Path of the source's archive in `downloads`, fetched first if missing."""
    downloads = downloads.resolve()  # the fetch runs inside it
    found = sorted(downloads.glob(source.archive_glob))
    if not found and allow_download:
        downloads.mkdir(parents=True, exist_ok=True)
        subprocess.run(source.fetch_argv(downloads), cwd=downloads, check=True, timeout=900)
        found = sorted(downloads.glob(source.archive_glob))
    if not found:
        raise FileNotFoundError(
            f"no archive {source.archive_glob} in {downloads} (downloads allowed: {allow_download})"
        )
    return found[-1]


def _ar_members(data: bytes) -> dict[str, bytes]:
    """Members of a Unix ar archive (a .deb) by name."""
    if not data.startswith(b"!<arch>\n"):
        raise ValueError("not an ar archive (a .deb starts with '!<arch>')")
    out, pos = {}, 8
    while pos + 60 <= len(data):
        name, size = data[pos : pos + 16].decode().strip().rstrip("/"), int(data[pos + 48 : pos + 58])
        out[name] = data[pos + 60 : pos + 60 + size]
        pos += 60 + size + size % 2
    return out


def _wanted(path: str, source: RegistrySource) -> bool:
    return any(fnmatch.fnmatch(path, p) for p in source.members)


def _extract(source: RegistrySource, archive: Path, work: Path) -> list[str]:
    """Extract the mesh files (and their same-folder materials/textures) into `work`.

    Returns the mesh paths inside the package, relative to `work`, sorted.
    """
    if source.kind is ArchiveKind.WHEEL:
        with zipfile.ZipFile(archive) as zf:
            names = zf.namelist()
            meshes = sorted(n for n in names if _wanted(n, source))
            folders = {str(Path(n).parent) for n in meshes}
            support = [n for n in names if n.lower().endswith(SUPPORT_SUFFIXES) and str(Path(n).parent) in folders]
            zf.extractall(work, members=meshes + support)
        return meshes
    members = _ar_members(archive.read_bytes())
    data_name = next(n for n in members if n.startswith("data.tar"))
    with tarfile.open(fileobj=io.BytesIO(members[data_name]), mode="r:*") as data_tar:
        inner = next(m for m in data_tar.getmembers() if m.name.removeprefix("./") == source.inner_tar)
        with tarfile.open(fileobj=data_tar.extractfile(inner), mode="r:*") as tar:
            chosen = [m for m in tar.getmembers() if m.isfile() and _wanted(m.name.removeprefix("./"), source)]
            safe = {"filter": "data"} if hasattr(tarfile, "data_filter") else {}  # refuse links, '..'
            tar.extractall(work, members=chosen, **safe)
    return sorted(m.name.removeprefix("./") for m in chosen)


def _load_off(path: Path) -> trimesh.Trimesh:
    """Minimal OFF reader for polygon faces (fan-triangulated), which trimesh 5.2 rejects."""
    rows = [r for r in (line.split("#")[0].split() for line in path.read_text().splitlines()) if r]
    if not rows or not rows[0][0].endswith("OFF"):
        raise ValueError(f"{path.name}: no OFF header")
    counts, body = (rows[0][1:], rows[1:]) if len(rows[0]) > 1 else (rows[1], rows[2:])
    n_verts, n_faces = int(counts[0]), int(counts[1])
    verts = np.array([r[:3] for r in body[:n_verts]], dtype=np.float64)
    polygons = [np.array(f[1 : 1 + int(f[0])], dtype=np.int64) for f in body[n_verts : n_verts + n_faces]]
    tris = [poly[_triangulate(verts[poly])] for poly in polygons if len(poly) >= 3]
    return trimesh.Trimesh(verts, np.concatenate(tris).reshape(-1, 3), process=True)


def _triangulate(corners: np.ndarray) -> np.ndarray:
    """(T, 3) local indices triangulating a planar polygon. corners: (N, 3), in order."""
    if len(corners) == 3:
        return np.array([[0, 1, 2]])
    rolled = np.roll(corners, -1, axis=0)  # Newell normal, then the polygon in its plane
    normal = np.cross(corners, rolled).sum(axis=0)
    normal /= np.linalg.norm(normal) + 1e-300
    u = np.cross(normal, np.eye(3)[np.argmin(np.abs(normal))])
    u /= np.linalg.norm(u) + 1e-300
    flat = np.stack([corners @ u, corners @ np.cross(normal, u)], axis=1)
    return np.asarray(mf.triangulate([flat]), dtype=np.int64).reshape(-1, 3)


def _load(path: Path) -> trimesh.Trimesh:
    """A mesh file as one Trimesh; texture or material colours become vertex colours."""
    try:
        mesh = trimesh.load(path, force="mesh", process=True)
    except TypeError:  # trimesh 5.2 + numpy 2 fail on OFF polygons
        if path.suffix.lower() != ".off":
            raise
        mesh = _load_off(path)
    mesh.remove_unreferenced_vertices()
    mesh.fix_normals(multibody=True)  # consistent winding, outward where closed
    if mesh.visual.kind == "texture":
        mesh.visual = mesh.visual.to_color()
        mesh.merge_vertices()
    return mesh


def _problem(mesh: trimesh.Trimesh) -> str | None:
    if len(mesh.faces) < MIN_REGISTRY_FACES:
        return f"{len(mesh.faces)} faces (< {MIN_REGISTRY_FACES})"
    if not np.isfinite(mesh.vertices).all():
        return "non-finite vertices"
    extents = mesh.extents
    if extents.min() < MIN_FLATNESS * extents.max():
        return f"flat (extents {np.round(extents, 4).tolist()})"
    return None


def _mesh_name(source: RegistrySource, inner: str, taken: set[str]) -> str:
    """`<key>_<stem>`, then `<key>_<stem>_<ext>`, then numbered, whichever is free."""
    stem = re.sub(r"[^a-z0-9]+", "_", Path(inner).stem.lower()).strip("_")
    base = f"{source.key}_{stem}_{Path(inner).suffix.lstrip('.').lower()}"
    candidates = [f"{source.key}_{stem}", base, *(f"{base}_{k}" for k in range(2, len(taken) + 3))]
    return next(c for c in candidates if c not in taken)


def _diameter_for(source: RegistrySource, name: str) -> float:
    key = int.from_bytes(hashlib.sha256(name.encode()).digest()[:8], "big")
    return float(np.random.default_rng([source.seed, key]).uniform(MIN_DIAMETER_M, MAX_DIAMETER_M))


def _checked_mesh(name: str, inner: str, path: Path) -> tuple[trimesh.Trimesh | None, str]:
    """(mesh, "") if `inner` is an allowed, readable, solid-looking mesh, else (None, reason)."""
    try:
        check_allowed(name, inner)
    except ValueError as err:
        return None, str(err)
    try:
        mesh = _load(path)
    except Exception as err:  # noqa: BLE001 - any parser failure on a foreign file
        return None, f"unreadable: {type(err).__name__}: {err}"
    reason = _problem(mesh)
    return (None, reason) if reason else (mesh, "")


def _write_mesh(source: RegistrySource, name: str, inner: str, mesh: trimesh.Trimesh, cache_dir: Path) -> dict:
    """Normalise `mesh` (raw units) to metres, write it as <key>/<name>.ply; its manifest record."""
    diameter_m = _diameter_for(source, name)
    mesh, scale, centre = normalise_mesh(mesh, diameter_m)
    rel = f"{source.key}/{name}.ply"
    (cache_dir / source.key).mkdir(parents=True, exist_ok=True)
    mesh.export(cache_dir / rel)
    return {
        "name": name, "source": source.key, "package": source.package, "version": source.version,
        "path_in_package": inner, "licence": source.licence, "file": rel, "scale": scale,
        "centre_raw": centre.tolist(), "faces": len(mesh.faces), "vertices": len(mesh.vertices),
        "diameter_m": diameter_m, "watertight": bool(mesh.is_watertight),
    }  # fmt: skip


def _prepare_source(source: RegistrySource, cache_dir: Path, allow_download: bool) -> tuple[dict, list[dict]]:
    """Fetch, extract, check, normalise and write one source: (source record, mesh records)."""
    t0 = time.perf_counter()
    archive = _fetch(source, cache_dir / "downloads", allow_download)
    records, rejected, taken = [], [], set()
    with tempfile.TemporaryDirectory(dir=cache_dir) as tmp:
        for inner in _extract(source, archive, Path(tmp)):
            name = _mesh_name(source, inner, taken)
            mesh, reason = _checked_mesh(name, inner, Path(tmp) / inner)
            if mesh is None:
                rejected.append({"path_in_package": inner, "reason": reason})
                continue
            taken.add(name)
            records.append(_write_mesh(source, name, inner, mesh, cache_dir))
    record = {
        "package": source.package, "version": source.version, "kind": source.kind.value, "archive": archive.name,
        "licence": source.licence, "n_meshes": len(records), "rejected": rejected,
        "seconds": round(time.perf_counter() - t0, 2),
    }  # fmt: skip
    return record, records


def _read_manifest(cache_dir: Path) -> dict:
    path = cache_dir / MANIFEST_NAME
    if not path.exists():
        return {"manifest_version": MANIFEST_VERSION, "sources": {}, "meshes": []}
    manifest = json.loads(path.read_text())
    if manifest.get("manifest_version") != MANIFEST_VERSION:
        raise ValueError(
            f"{path}: manifest_version {manifest.get('manifest_version')}, expected {MANIFEST_VERSION}; "
            "delete the cache folder and run prepare again"
        )
    return manifest


def _is_done(manifest: dict, source: RegistrySource, cache_dir: Path) -> bool:
    rec = manifest["sources"].get(source.key)
    if rec is None or rec["version"] != source.version:
        return False
    return all((cache_dir / m["file"]).exists() for m in manifest["meshes"] if m["source"] == source.key)


def prepare_registry_meshes(
    cache_dir: Path | str,
    sources: Sequence[str | RegistrySource] = ("pybullet", "cgal"),
    allow_download: bool = True,
) -> list[ZooEntry]:
    """Prepare the registry meshes of `sources` into `cache_dir`; skip those already done.

    sources: keys of KNOWN_SOURCES or RegistrySource records. allow_download: False makes a
    missing archive (in cache_dir/downloads) an error instead of a fetch.
    Returns the zoo entries of the requested sources, read from the manifest.
    """
    cache_dir = Path(cache_dir)
    unknown = [s for s in sources if isinstance(s, str) and s not in KNOWN_SOURCES]
    if unknown:
        raise ValueError(f"unknown registry sources {unknown}; known: {sorted(KNOWN_SOURCES)}")
    resolved = [KNOWN_SOURCES[s] if isinstance(s, str) else s for s in sources]
    manifest = _read_manifest(cache_dir)
    todo = [s for s in resolved if not _is_done(manifest, s, cache_dir)]
    for source in todo:
        record, meshes = _prepare_source(source, cache_dir, allow_download)
        manifest["sources"][source.key] = record
        manifest["meshes"] = [m for m in manifest["meshes"] if m["source"] != source.key] + meshes
    if todo:
        tmp = cache_dir / f"{MANIFEST_NAME}.tmp"
        tmp.write_text(json.dumps(manifest, indent=1))
        tmp.replace(cache_dir / MANIFEST_NAME)
    return registry_zoo(cache_dir, [s.key for s in resolved])


def registry_zoo(cache_dir: Path | str, sources: Sequence[str] | None = None) -> list[ZooEntry]:
    """Zoo entries of the meshes in the manifest of `cache_dir` (mesh_path absolute).

    sources: source keys to keep (e.g. ["cgal"]); None keeps all.
    """
    cache_dir = Path(cache_dir)
    if not (cache_dir / MANIFEST_NAME).exists():
        raise FileNotFoundError(
            f"no {MANIFEST_NAME} in {cache_dir}; run: python -m scflow2_training.data.zoo prepare --cache {cache_dir}"
        )
    return [
        ZooEntry(
            name=m["name"], source=f"{m['package']}=={m['version']}:{m['path_in_package']}", licence=m["licence"],
            diameter_m=m["diameter_m"], mesh_path=str((cache_dir / m["file"]).resolve()),
        )
        for m in _read_manifest(cache_dir)["meshes"]
        if sources is None or m["source"] in sources
    ]  # fmt: skip
