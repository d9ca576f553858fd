"""Mesh zoo: procedural families, determinism, split by mesh, exclusion, registry importer.

Hermetic: nothing is downloaded; the importer runs on fake packages built in tmp_path.
"""

from __future__ import annotations

import io
import json
import sys
import tarfile
import zipfile
from pathlib import Path

import numpy as np
import pytest
import trimesh

try:
    from scflow2_training.data import meshes, registry, zoo
except ImportError:  # not installed: import the source folder
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from training.data import meshes, registry, zoo

FAMILIES = list(meshes.MeshFamily)
SEEDS = (0, 1, 2, 3)


# ---------------------------------------------------------------- procedural meshes


@pytest.mark.parametrize("family", FAMILIES, ids=lambda f: f.value)
def test_every_family_gives_valid_meshes(family: meshes.MeshFamily) -> None:
    for seed in SEEDS:
        target = meshes._draw_diameter(np.random.default_rng(seed))
        mesh = meshes.generate_mesh(family, np.random.default_rng(seed))
        where = f"{family.value} seed {seed}"
        assert np.isfinite(mesh.vertices).all(), where
        assert meshes.MIN_FACES <= len(mesh.faces) <= meshes.MAX_FACES, where
        diameter = meshes.mesh_diameter(mesh.vertices)
        assert meshes.MIN_DIAMETER_M <= diameter <= meshes.MAX_DIAMETER_M, where
        assert diameter == pytest.approx(target, rel=1e-9), where
        np.testing.assert_allclose(mesh.bounds.mean(axis=0), 0.0, atol=1e-12, err_msg=where)
        assert mesh.is_watertight and mesh.is_winding_consistent, where
        assert mesh.volume > 0, f"{where}: inward normals"


def test_generation_is_deterministic_by_seed() -> None:
    for family in FAMILIES:
        a = meshes.generate_mesh(family, np.random.default_rng(7))
        b = meshes.generate_mesh(family, np.random.default_rng(7))
        c = meshes.generate_mesh(family, np.random.default_rng(8))
        np.testing.assert_array_equal(a.vertices, b.vertices)
        np.testing.assert_array_equal(a.faces, b.faces)
        assert a.vertices.shape != c.vertices.shape or not np.allclose(a.vertices, c.vertices)


def test_procedural_zoo_is_deterministic_and_lazy() -> None:
    zoo = meshes.procedural_zoo(16, seed=3)
    assert zoo == meshes.procedural_zoo(16, seed=3)
    assert [e.seed for e in zoo] != [e.seed for e in meshes.procedural_zoo(16, seed=4)]
    assert len({e.name for e in zoo}) == 16
    assert zoo[9].name == f"proc_{FAMILIES[1].value}_00009" and zoo[9].family is FAMILIES[1]
    for entry in zoo[:: len(FAMILIES) + 1]:  # a few, across families
        mesh = meshes.build_mesh(entry)
        assert meshes.mesh_diameter(mesh.vertices) == pytest.approx(entry.diameter_m, rel=1e-9)
        np.testing.assert_array_equal(mesh.vertices, meshes.build_mesh(entry).vertices)


def test_procedural_diameters_cover_the_range() -> None:
    diameters = np.array([e.diameter_m for e in meshes.procedural_zoo(800, seed=0)])
    counts, _ = np.histogram(diameters, bins=5, range=(meshes.MIN_DIAMETER_M, meshes.MAX_DIAMETER_M))
    assert diameters.min() >= meshes.MIN_DIAMETER_M and diameters.max() <= meshes.MAX_DIAMETER_M
    assert (counts > 0.15 * len(diameters)).all(), counts


def test_zoo_error_paths() -> None:
    with pytest.raises(ValueError, match="n >= 0"):
        meshes.procedural_zoo(-1, seed=0)
    with pytest.raises(ValueError, match="at least one family"):
        meshes.procedural_zoo(3, seed=0, families=())
    with pytest.raises(ValueError, match="orphan"):
        meshes.build_mesh(meshes.ZooEntry("orphan", "nowhere", "none", 0.1))


def test_mesh_diameter_and_normalise() -> None:
    box = trimesh.creation.box(extents=(1.0, 2.0, 2.0))
    assert meshes.mesh_diameter(box.vertices) == pytest.approx(3.0)
    square = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=float)  # flat: no 3D hull
    assert meshes.mesh_diameter(square) == pytest.approx(np.sqrt(2.0))
    box.apply_translation((5.0, -1.0, 2.0))
    out, scale, centre = meshes.normalise_mesh(box, 0.12)
    np.testing.assert_allclose(centre, (5.0, -1.0, 2.0))
    assert scale == pytest.approx(0.04) and meshes.mesh_diameter(out.vertices) == pytest.approx(0.12)
    np.testing.assert_allclose(out.vertices, (box.vertices - centre) * scale)
    np.testing.assert_allclose(box.bounds.mean(axis=0), (5.0, -1.0, 2.0))  # input untouched


# ---------------------------------------------------------------- split by mesh


def test_split_is_deterministic_with_about_ten_percent_val() -> None:
    names = [f"mesh_{i}" for i in range(5000)]
    splits = [meshes.split_of(n) for n in names]
    assert splits == [meshes.split_of(n) for n in names]
    assert set(splits) == {"train", "val"}
    assert 0.08 < splits.count("val") / len(names) < 0.12
    assert all(meshes.split_of(n, val_fraction=0.0) == "train" for n in names[:200])


def test_family_hold_out() -> None:
    zoo = meshes.procedural_zoo(400, seed=1)
    held = {meshes.MeshFamily.HANDLE, meshes.MeshFamily.SUPERQUADRIC}
    train, val = meshes.split_zoo(zoo, val_families=held)
    assert len(train) + len(val) == len(zoo)
    assert not any(e.family in held for e in train)
    assert sum(e.family in held for e in val) == sum(e.family in held for e in zoo)
    assert any(e.family not in held for e in val)  # plus the hashed share of the others
    plain_train, plain_val = meshes.split_zoo(zoo)
    assert {e.name for e in plain_val} <= {e.name for e in val}


# ---------------------------------------------------------------- exclusion


@pytest.mark.parametrize(
    ("name", "source"),
    [
        ("002_master_chef_can", ""), ("035_power_drill", "models"), ("ycbv_obj_000001", ""),
        ("YCB-Video", ""), ("ape", "../shared/data/lmo_real_frame/models/obj_000001.ply"),
        ("linemod_ape", ""), ("LM-O", ""), ("lm", ""), ("lm_o_duck", ""), ("t-less_30", ""),
        ("TLESS", ""), ("tudl_dragon", ""), ("tud_l", ""), ("icbin_coffee", ""), ("IC-BIN", ""),
        ("itodd_part", ""), ("hb_kinect", ""), ("hope", ""), ("HOPE_video_ketchup", ""),
        ("part", "/data/bop_datasets/x.ply"), ("obj_000005", ""), ("cup", "data/hope/meshes/cup.obj"),
    ],
)  # fmt: skip
def test_check_allowed_refuses_evaluation_objects(name: str, source: str) -> None:
    with pytest.raises(ValueError, match="excluded from training") as err:
        registry.check_allowed(name, source)
    assert repr(name) in str(err.value)


@pytest.mark.parametrize(
    ("name", "source"),
    [
        ("telescope", ""), ("hopeful_vase", ""), ("palm_tree", ""), ("film_reel", ""), ("helmet", ""),
        ("bopper", ""), ("pybullet_021", "pybullet_data/random_urdfs/021/021.obj"), ("cgal_homer", ""),
        ("mug", "pybullet_data/objects/mug.obj"), ("bowl", ""), ("proc_boolean_00005", "procedural"),
        ("shoebox", ""), ("cgal_mushroom", "data/meshes/mushroom.off"), ("obj_12", ""), ("thb", ""),
    ],
)  # fmt: skip
def test_check_allowed_accepts_training_meshes(name: str, source: str) -> None:
    registry.check_allowed(name, source)


# ---------------------------------------------------------------- registry importer on fake packages


def _obj(mesh: trimesh.Trimesh) -> bytes:
    return trimesh.exchange.obj.export_obj(mesh, include_texture=False).encode()


def _fake_wheel(path: Path) -> None:
    box = trimesh.creation.box(extents=(3.0, 2.0, 1.0))
    box.apply_translation((10.0, 0.0, 0.0))
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("fakepkg_data/objs/box/box.obj", _obj(box))
        zf.writestr("fakepkg_data/objs/ball/ball.obj", _obj(trimesh.creation.icosphere(2, radius=40.0)))
        zf.writestr("fakepkg_data/objs/can/002_master_chef_can.obj", _obj(trimesh.creation.cylinder(1, 2)))
        zf.writestr("fakepkg_data/objs/sheet/sheet.obj", _obj(trimesh.creation.box(extents=(1, 1, 1e-4))))
        zf.writestr("fakepkg_data/other/skipped.obj", _obj(box))


FAKE_WHEEL = registry.RegistrySource(
    "fake", "fakepkg", "1.0", registry.ArchiveKind.WHEEL, "zlib", ("fakepkg_data/objs/*/*.obj",)
)


def test_importer_on_fake_wheel(tmp_path: Path) -> None:
    (tmp_path / "downloads").mkdir()
    _fake_wheel(tmp_path / "downloads" / "fakepkg-1.0-py3-none-any.whl")
    entries = registry.prepare_registry_meshes(tmp_path, [FAKE_WHEEL], allow_download=False)
    assert sorted(e.name for e in entries) == ["fake_ball", "fake_box"]
    manifest = json.loads((tmp_path / registry.MANIFEST_NAME).read_text())
    rejected = {r["path_in_package"]: r["reason"] for r in manifest["sources"]["fake"]["rejected"]}
    assert "excluded from training" in rejected["fakepkg_data/objs/can/002_master_chef_can.obj"]
    assert rejected["fakepkg_data/objs/sheet/sheet.obj"].startswith("flat")
    box = next(m for m in manifest["meshes"] if m["name"] == "fake_box")
    assert box["path_in_package"] == "fakepkg_data/objs/box/box.obj" and box["licence"] == "zlib"
    assert (box["package"], box["version"], box["faces"], box["watertight"]) == ("fakepkg", "1.0", 12, True)
    np.testing.assert_allclose(box["centre_raw"], (10.0, 0.0, 0.0), atol=1e-9)
    assert box["scale"] * np.sqrt(14.0) == pytest.approx(box["diameter_m"])  # raw diameter sqrt(9+4+1)
    for entry in entries:
        mesh = meshes.build_mesh(entry)
        assert meshes.MIN_DIAMETER_M <= entry.diameter_m <= meshes.MAX_DIAMETER_M
        assert meshes.mesh_diameter(mesh.vertices) == pytest.approx(entry.diameter_m, rel=1e-6)
        np.testing.assert_allclose(mesh.bounds.mean(axis=0), 0.0, atol=1e-6)
        assert entry.source.startswith("fakepkg==1.0:fakepkg_data/objs/")


def test_importer_is_idempotent(tmp_path: Path) -> None:
    archive = tmp_path / "downloads" / "fakepkg-1.0-py3-none-any.whl"
    archive.parent.mkdir()
    _fake_wheel(archive)
    first = registry.prepare_registry_meshes(tmp_path, [FAKE_WHEEL], allow_download=False)
    files = [tmp_path / registry.MANIFEST_NAME, *(Path(e.mesh_path) for e in first)]
    stamps = [f.stat().st_mtime_ns for f in files]
    archive.unlink()  # a second run must not need the archive
    second = registry.prepare_registry_meshes(tmp_path, [FAKE_WHEEL], allow_download=False)
    assert second == first == registry.registry_zoo(tmp_path)
    assert [f.stat().st_mtime_ns for f in files] == stamps
    Path(first[0].mesh_path).unlink()  # a missing mesh file makes the source stale
    with pytest.raises(FileNotFoundError, match="downloads allowed: False"):
        registry.prepare_registry_meshes(tmp_path, [FAKE_WHEEL], allow_download=False)


def _tar_bytes(files: dict[str, bytes], mode: str) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode=mode) as tar:
        for name, data in files.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    return buf.getvalue()


def _ar_bytes(members: dict[str, bytes]) -> bytes:
    out = b"!<arch>\n"
    for name, data in members.items():
        out += f"{name:<16}{0:<12}{0:<6}{0:<6}{100644:<8}{len(data):<10}`\n".encode() + data
        out += b"\n" * (len(data) % 2)
    return out


PRISM_OFF = b"""OFF
# pentagonal prism: two 5-gons and five quads (polygon faces)
10 7 0
""" + b"".join(
    f"{np.cos(a):.6f} {np.sin(a):.6f} {z}\n".encode()
    for z in (0, 2)
    for a in np.linspace(0, 2 * np.pi, 5, endpoint=False)
) + b"5 4 3 2 1 0\n5 5 6 7 8 9\n" + b"".join(
    f"4 {i} {(i + 1) % 5} {(i + 1) % 5 + 5} {i + 5}\n".encode() for i in range(5)
)  # fmt: skip


def test_importer_on_fake_deb(tmp_path: Path) -> None:
    inner = _tar_bytes({"data/meshes/prism.off": PRISM_OFF, "data/meshes/notes.txt": b"x"}, "w:gz")
    data = _tar_bytes({"./usr/share/doc/fake/data.tar.gz": inner}, "w:xz")
    deb = _ar_bytes({"debian-binary": b"2.0\n", "control.tar.xz": _tar_bytes({}, "w:xz"), "data.tar.xz": data})
    (tmp_path / "downloads").mkdir()
    (tmp_path / "downloads" / "fake-demo_2.0-1_all.deb").write_bytes(deb)
    source = registry.RegistrySource(
        "fakedeb", "fake-demo", "2.0-1", registry.ArchiveKind.DEB, "CC0-1.0", ("data/meshes/*.off",),
        inner_tar="usr/share/doc/fake/data.tar.gz",
    )  # fmt: skip
    (entry,) = registry.prepare_registry_meshes(tmp_path, [source], allow_download=False)
    assert entry.name == "fakedeb_prism" and entry.licence == "CC0-1.0"
    mesh = meshes.build_mesh(entry)
    assert len(mesh.faces) == 2 * 3 + 5 * 2 and mesh.is_watertight and mesh.volume > 0


def test_importer_error_paths(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="data.zoo prepare --cache"):
        registry.registry_zoo(tmp_path)
    with pytest.raises(FileNotFoundError, match="fakepkg-1.0-"):
        registry.prepare_registry_meshes(tmp_path, [FAKE_WHEEL], allow_download=False)
    with pytest.raises(ValueError, match="unknown registry sources"):
        registry.prepare_registry_meshes(tmp_path, ["ycb"], allow_download=False)
    with pytest.raises(ValueError, match="not an ar archive"):
        registry._ar_members(b"PK\x03\x04")
    assert registry.PYBULLET.fetch_argv(tmp_path)[-4:] == ["--no-deps", "pybullet==3.2.7", "-d", str(tmp_path)]


def test_cli_bench(capsys: pytest.CaptureFixture[str]) -> None:
    zoo.main(["bench", "--n", "1"])
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == len(FAMILIES) and all("median" in line for line in lines)
