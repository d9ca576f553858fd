"""The package builds into a wheel without deprecation warnings, with its licence declared."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import zipfile

from conftest import REPO

SOURCES = ("pyproject.toml", "README.md", "LICENSE", "sdk", "training", "export")


def test_wheel_builds_without_deprecation_warnings(tmp_path):
    """Built from a copy (the checkout stays clean), verbosely, so setuptools' warnings show."""
    src = tmp_path / "src"
    src.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info", "build", "checkpoints", "runs")
    for name in SOURCES:
        path = REPO / name
        (shutil.copytree(path, src / name, ignore=ignore) if path.is_dir() else shutil.copy2(path, src / name))
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", "-v", "--no-deps", "--no-build-isolation",
                           "-w", str(tmp_path / "dist"), str(src)], capture_output=True, text=True, timeout=300)
    output = proc.stdout + proc.stderr
    assert proc.returncode == 0, output[-3000:]
    warnings = [line for line in output.splitlines() if re.search(r"deprecat", line, re.IGNORECASE)]
    assert not warnings, "\n".join(warnings)
    (wheel,) = (tmp_path / "dist").glob("scflow2-*.whl")
    with zipfile.ZipFile(wheel) as zf:
        names = zf.namelist()
        metadata = zf.read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    assert "License-Expression: Apache-2.0" in metadata
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)
    assert "scflow2/__main__.py" in names and "scflow2/models/default/manifest.json" in names
