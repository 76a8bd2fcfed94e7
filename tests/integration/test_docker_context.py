"""The Docker build context: the files the Dockerfile copies are enough to build the package.

An integration test: pip builds the wheel in an isolated environment, so it fetches the
build backend from the package index.
"""
from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.integration


@pytest.mark.allow_skip("pip fetches the build backend from the package index, which may be unreachable")
def test_docker_build_context_installs(tmp_path: Path) -> None:
    """The files the Dockerfile copies (minus .dockerignore) are enough to build the package."""
    copies = [line.split()[1:-1] for line in (ROOT / "Dockerfile").read_text().splitlines() if line.startswith("COPY ")]
    ctx = tmp_path / "ctx"
    ctx.mkdir()
    for names in copies:
        for name in names:
            src = ROOT / name
            if src.is_dir():
                shutil.copytree(src, ctx / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
            else:
                shutil.copy(src, ctx / name)
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path / "dist"), str(ctx)],
                       capture_output=True, text=True, timeout=300)
    if r.returncode != 0 and ("NewConnectionError" in r.stderr or "No matching distribution" in r.stderr):
        pytest.skip("no package index for the build backend")
    assert r.returncode == 0, r.stderr[-2000:]
    (wheel,) = (tmp_path / "dist").glob("uav_swarm-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        entry = next(n for n in names if n.endswith("entry_points.txt"))
        scripts = z.read(entry).decode()
    assert {"agent/cli.py", "sitl/cli.py", "launcher/medium.py", "launcher/real.py"} <= names
    for script in ("uav-agent", "uav-sitl", "uav-launch", "uav-fault"):
        assert script in scripts
