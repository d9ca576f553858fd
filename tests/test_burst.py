"""Training on an offline accelerator machine with a transfer-size limit (training/offline/kit.py,
training/offline/run.sh): the data shard round-trips the registry cache, bad caches and unsafe
archives fail clearly, the run script trains from the bundled checkpoint on the CPU, and the
tracked tree leaves room for the kit under the transfer limit."""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import tarfile
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
trimesh = pytest.importorskip("trimesh")

from scflow2_training.offline.kit import KIT_BYTES, SHARD_NAME, TRANSFER_LIMIT_BYTES, main, pack_shard, pinned, transfer_bytes, unpack_shard  # noqa: E402
from scflow2_training.data.registry import registry_zoo  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
RUN_SH = "training/offline/run.sh"


def _tiny_cache(root: Path) -> Path:
    """A prepared registry cache of two meshes (the layout of registry.py) plus a download."""
    cache = root / "cache"
    (cache / "toy").mkdir(parents=True)
    (cache / "downloads").mkdir()
    (cache / "downloads" / "archive.whl").write_bytes(b"x" * 1000)
    meshes = []
    for name, mesh in (("toy_box", trimesh.creation.box((0.05, 0.08, 0.1))), ("toy_ball", trimesh.creation.icosphere(2, 0.04))):
        mesh.export(cache / "toy" / f"{name}.ply")
        meshes.append({"name": name, "source": "toy", "package": "toy", "version": "1", "path_in_package": f"{name}.obj",
                       "licence": "CC0", "file": f"toy/{name}.ply", "diameter_m": float(mesh.extents @ mesh.extents) ** 0.5})
    (cache / "manifest.json").write_text(json.dumps({"manifest_version": 1, "sources": {}, "meshes": meshes}))
    return cache


def test_shard_round_trips_the_registry_cache_without_downloads(tmp_path):
    cache = _tiny_cache(tmp_path)
    shard = pack_shard(cache, tmp_path / "burst")
    assert shard.name == SHARD_NAME
    with tarfile.open(shard) as tar:
        assert sorted(tar.getnames()) == ["manifest.json", "toy/toy_ball.ply", "toy/toy_box.ply"]
    assert unpack_shard(shard, tmp_path / "there") == 2
    a, b = registry_zoo(cache), registry_zoo(tmp_path / "there")
    assert [(e.name, e.diameter_m, e.licence) for e in a] == [(e.name, e.diameter_m, e.licence) for e in b]
    for e, f in zip(a, b):
        assert Path(e.mesh_path).read_bytes() == Path(f.mesh_path).read_bytes()


def test_pack_names_the_prepare_command_when_the_cache_is_incomplete(tmp_path):
    with pytest.raises(FileNotFoundError, match="data.zoo prepare --cache"):
        pack_shard(tmp_path / "none", tmp_path / "burst")
    cache = _tiny_cache(tmp_path)
    (cache / "toy" / "toy_box.ply").unlink()
    with pytest.raises(FileNotFoundError, match="1 mesh files listed .* missing .*toy/toy_box.ply"):
        pack_shard(cache, tmp_path / "burst")


def test_unpack_refuses_paths_outside_the_cache(tmp_path):
    bad = tmp_path / "bad.tar.gz"
    with tarfile.open(bad, "w:gz") as tar:
        info = tarfile.TarInfo("../escaped.txt")
        info.size = 3
        tar.addfile(info, io.BytesIO(b"bad"))
    with pytest.raises(tarfile.FilterError):
        unpack_shard(bad, tmp_path / "cache")
    assert not (tmp_path / "escaped.txt").exists()


def _env(tmp_path: Path, burst: Path, out: Path) -> dict:
    return {**os.environ, "BURST": str(burst), "RUN": str(tmp_path / "run"), "CACHE": str(tmp_path / "there"),
            "OUT": str(out), "SITE": str(tmp_path / "site"), "OMP_NUM_THREADS": "1"}


def test_burst_script_trains_from_the_bundled_checkpoint_on_the_cpu(tmp_path):
    """run.sh without wheels (the packages are installed here): unpack, one training step
    from the bundled model, the run's files copied to $OUT."""
    burst, out = tmp_path / "burst", tmp_path / "out"
    pack_shard(_tiny_cache(tmp_path), burst)
    out.mkdir()
    env = _env(tmp_path, burst, out)
    start = torch.load(REPO / "training/checkpoints/default/model.pt", map_location="cpu", weights_only=False)["step"]
    r = subprocess.run(["sh", RUN_SH, "5", "--steps", str(start + 1), "--zoo", "12", "--batch", "2",
                        "--workers", "0", "--threads", "1", "--val-every", "1000000"],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "2 registry meshes" in r.stdout and f"resumed at step {start}" in r.stdout
    assert {"curves.png", "last.pt"} <= {p.name for p in out.iterdir()}  # (metrics.jsonl: a row every 20 steps)
    assert torch.load(out / "last.pt", map_location="cpu", weights_only=False)["step"] == start + 1


def test_burst_script_fails_loudly_and_still_returns_the_checkpoint(tmp_path):
    """No --steps: the default schedule (30000) ends before the checkpoint's step, so training
    refuses (it would train nothing and exit 0 otherwise); the script passes the exit status on
    and still copies the run's last.pt (here a previous run's) to $OUT."""
    burst, out = tmp_path / "burst", tmp_path / "out"
    pack_shard(_tiny_cache(tmp_path), burst)
    out.mkdir()
    (tmp_path / "run").mkdir()
    shutil.copy(REPO / "training/checkpoints/default/model.pt", tmp_path / "run" / "last.pt")
    r = subprocess.run(["sh", RUN_SH, "5", "--threads", "1"], cwd=REPO, env=_env(tmp_path, burst, out),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 1, r.stderr[-3000:]
    assert "at or past --steps 30000" in r.stderr and "give a larger --steps" in r.stderr
    assert "training exit status 1" in r.stdout
    assert [p.name for p in out.iterdir()] == ["last.pt"]
    assert (tmp_path / "site" / "scflow2_training" / "loop" / "train.py").exists()  # the project itself was installed there


def test_wheels_are_pinned_to_the_versions_tested_here():
    import importlib.metadata

    assert pinned(["pydantic", "pydantic-core", "no-such-package-here"]) == [
        f"pydantic=={importlib.metadata.version('pydantic')}", f"pydantic-core=={importlib.metadata.version('pydantic-core')}",
        "no-such-package-here"]


@pytest.mark.parametrize("script", [RUN_SH, "training/burst_run.sh"])
def test_burst_script_usage_errors(tmp_path, script):
    """Both the script and its entry point at training/burst_run.sh."""
    r = subprocess.run(["sh", script], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 2 and f"usage: sh {RUN_SH} MINUTES" in r.stderr
    r = subprocess.run(["sh", script, "5"], cwd=REPO, env={**os.environ, "BURST": str(tmp_path)},
                       capture_output=True, text=True)
    assert r.returncode == 2 and "burst pack" in r.stderr


def test_tracked_tree_leaves_room_for_the_burst_kit(capsys):
    """One transfer holds the tracked tree plus the kit sent with it, 64 MiB at most."""
    tree, _ = transfer_bytes(REPO)
    assert tree + KIT_BYTES <= TRANSFER_LIMIT_BYTES, (
        f"tracked tree {tree / 2**20:.1f} MiB + burst kit {KIT_BYTES / 2**20:.0f} MiB > 64 MiB: keep large artefacts out of git")
    main(["size", "--out", str(REPO / "no-such-burst-folder")])
    assert "of 64 MiB" in capsys.readouterr().out
