"""The package as a user installs it: a wheel, built from the files the Dockerfile copies,
installed without ``-e`` into a fresh virtual environment, and ``uav-demo`` run from there.

Offline: the wheel is built with this environment's setuptools (``--no-build-isolation``) and
installed with ``--no-index --no-deps``; the dependencies come from this environment's
site-packages through a ``.pth`` line (its editable-install hook, itself a ``.pth`` file, is
not run from there, so the project can only be imported from the wheel).
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import sysconfig
import time
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.integration


def docker_context(dest: Path) -> Path:
    """The files the Dockerfile copies, minus caches: what an image build (and a wheel) sees."""
    dest.mkdir()
    for line in (ROOT / "Dockerfile").read_text().splitlines():
        if not line.startswith("COPY "):
            continue
        for name in line.split()[1:-1]:
            src = ROOT / name.rstrip("/")
            if src.is_dir():
                shutil.copytree(src, dest / src.name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "*.whl"))
            else:
                shutil.copy(src, dest / name)
    return dest


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("wheel")
    ctx = docker_context(tmp / "ctx")
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q",
                        "-w", str(tmp / "dist"), str(ctx)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    (whl,) = (tmp / "dist").glob("uav_swarm-*.whl")
    return whl


@pytest.fixture(scope="module")
def venv(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh venv holding the wheel, non-editable; the dependencies seen through a .pth line."""
    where = tmp_path_factory.mktemp("venv") / "v"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(where)], check=True, timeout=120)
    python = where / "bin" / "python"
    site = Path(subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                               capture_output=True, text=True, check=True).stdout.strip())
    (site / "suite-deps.pth").write_text(sysconfig.get_path("purelib") + "\n")
    r = subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-index", "--no-deps", "-q", str(wheel)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    return where


def clean_env() -> dict[str, str]:
    """The user's environment: no PYTHONPATH into the checkout, no venv of the suite's activated."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["MPLBACKEND"] = "Agg"
    return env


def test_the_wheel_holds_every_module_and_the_scenarios(wheel: Path) -> None:
    """pyproject.toml lists the packages by hand (configs/ is mapped into launcher.configs), so
    a package directory left off that list would be missing from every install: checked here."""
    names = set(zipfile.ZipFile(wheel).namelist())
    sources = {p.relative_to(ROOT).as_posix() for pkg in ("agent", "sitl", "launcher", "mavkit") for p in (ROOT / pkg).rglob("*.py")}
    assert sources - names == set()
    scenarios = {f"launcher/configs/{p.name}" for p in (ROOT / "configs").glob("*.toml")}
    assert "launcher/configs/quick.toml" in scenarios and scenarios <= names


def test_the_project_is_imported_from_the_wheel(venv: Path, tmp_path: Path) -> None:
    r = subprocess.run([str(venv / "bin" / "python"), "-c", "import launcher, matplotlib; print(launcher.__file__)"],
                       capture_output=True, text=True, cwd=tmp_path, env=clean_env(), timeout=60)
    assert r.returncode == 0, r.stderr
    assert Path(r.stdout.strip()).is_relative_to(venv), r.stdout


@pytest.mark.slow(20)
def test_uav_demo_runs_after_a_plain_install(venv: Path, tmp_path: Path) -> None:
    """The demo's scenario comes from the package: the issue's `.../site-packages/configs/quick.toml:
    file not found` no more. Virtual time, so the whole run (with its plots) is checked."""
    out = tmp_path / "quick"
    r = subprocess.run([str(venv / "bin" / "uav-demo"), "--virtual", "--out", str(out)],
                       capture_output=True, text=True, cwd=tmp_path, env=clean_env(), timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scenario"] == "quick" and summary["violations"] == []
    (loss,) = summary["losses"]
    assert loss["replacement"]["uav"] != loss["uav"] and loss["recovery"] is not None
    assert {p.name for p in out.glob("*.png")} >= {"paths_2d.png", "timeline.png"}


@pytest.mark.slow(40)
def test_uav_demo_real_mode_starts_the_installed_processes(venv: Path, tmp_path: Path) -> None:
    """Real mode from the installed package: uav-sitl, the medium and the agents start from this
    venv and fly (every agent logs its mission start), and Ctrl-C stops the demo with a partial run."""
    out = tmp_path / "real"
    proc = subprocess.Popen([str(venv / "bin" / "uav-demo"), "--out", str(out)], cwd=tmp_path, env=clean_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    logs: list[str] = []
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and proc.poll() is None:
            logs = [p.read_text(errors="replace") for p in out.glob("agent-*.log")]
            if len(logs) == 4 and all("mission_started" in t for t in logs):
                break
            time.sleep(0.5)
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        control = json.loads((out / "control.json").read_text())
        assert len(control["agents"]) == 4
        assert len(logs) == 4 and all("mission_started" in t for t in logs), "no agent started its mission within 90 s"
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err[-2000:]
    assert "partial run written" in err


def test_a_missing_scenario_names_uav_demo_and_the_fix(venv: Path, tmp_path: Path) -> None:
    site = next((venv / "lib").glob("python3*/site-packages"))
    shipped = site / "launcher" / "configs" / "quick.toml"
    moved = tmp_path / "quick.toml"
    shutil.move(shipped, moved)
    try:
        r = subprocess.run([str(venv / "bin" / "uav-demo"), "--virtual", "--out", str(tmp_path / "x")],
                           capture_output=True, text=True, cwd=tmp_path, env=clean_env(), timeout=60)
    finally:
        shutil.move(moved, shipped)
    assert r.returncode == 2
    assert "uav-demo:" in r.stderr and "uav-launch" not in r.stderr
    assert "--scenario" in r.stderr and "pip install" in r.stderr
    r = subprocess.run([str(venv / "bin" / "uav-demo"), "--scenario", str(tmp_path / "nope.toml")],
                       capture_output=True, text=True, cwd=tmp_path, env=clean_env(), timeout=60)
    assert r.returncode == 2 and "--scenario" in r.stderr and "file not found" in r.stderr


def test_uav_launch_points_at_the_shipped_scenario(venv: Path, tmp_path: Path) -> None:
    """`uav-launch configs/paper-case1.toml` outside a checkout: the file is inside the package,
    and the error says where; that path then runs."""
    r = subprocess.run([str(venv / "bin" / "uav-launch"), "configs/paper-case1.toml", "--virtual", "--no-plots"],
                       capture_output=True, text=True, cwd=tmp_path, env=clean_env(), timeout=60)
    assert r.returncode == 2 and "file not found" in r.stderr
    shipped = r.stderr.split("ships with the package: ")[1].rstrip(")\n")
    assert Path(shipped).is_relative_to(venv) and Path(shipped).name == "paper-case1.toml"
    r = subprocess.run([str(venv / "bin" / "uav-launch"), shipped, "--virtual", "--no-plots", "--out", str(tmp_path / "c1")],
                       capture_output=True, text=True, cwd=tmp_path, env=clean_env(), timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads((tmp_path / "c1" / "summary.json").read_text())["scenario"] == "paper-case1"
