"""launcher.plots: render_all writes four valid PNGs for a real (virtual-mode) run."""
from __future__ import annotations

import shutil
import struct
from pathlib import Path

import pytest

from launcher.cli import run_virtual
from launcher.plots import render_all
from launcher.scenario import load_scenario

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "paper-case3.toml"
NAMES = ["paths_2d.png", "paths_3d.png", "separation.png", "timeline.png"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, f"{path.name} is not a PNG"
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run")
    run_virtual(CONFIG, out, None, plots=False)
    return out


def check_pngs(out: Path, paths: list[Path]) -> None:
    assert [p.name for p in paths] == NAMES
    for name in NAMES:
        p = out / name
        assert p.is_file(), name
        assert p.stat().st_size > 20_000, f"{name} is suspiciously small"
        w, h = png_size(p)
        assert w > 500 and h > 300, (name, w, h)


def test_render_all_with_scenario(run_dir: Path) -> None:
    paths = render_all(run_dir, load_scenario(CONFIG))
    check_pngs(run_dir, paths)
    # about 150 dpi: the 2D path figure is 9 x 8 inches
    assert png_size(run_dir / "paths_2d.png") == (1350, 1200)


def test_render_all_without_scenario(run_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "copy"
    shutil.copytree(run_dir, out)
    for name in NAMES:
        (out / name).unlink(missing_ok=True)
    check_pngs(out, render_all(out, None))


def test_render_all_without_faults(run_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "nofault"
    shutil.copytree(run_dir, out)
    events = (out / "events.jsonl").read_text().splitlines()
    kept = [e for e in events if '"fault"' not in e and '"lost"' not in e]
    (out / "events.jsonl").write_text("\n".join(kept) + "\n")
    check_pngs(out, render_all(out, None))
