"""matplotlib is the ``plots`` extra: without it a run still completes, with its run directory
but for the PNGs, and says once how to get them (the image ships without it)."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

from launcher.cli import run_virtual
from launcher.rundir import PLOTS_MISSING

ROOT = Path(__file__).resolve().parents[2]


def test_a_run_without_matplotlib_writes_everything_but_the_plots(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib now fails, as where it is not installed
    monkeypatch.delitem(sys.modules, "launcher.plots", raising=False)
    summary = run_virtual(ROOT / "configs" / "quick.toml", tmp_path, seed=None)
    assert summary["losses"] and (tmp_path / "summary.json").is_file() and (tmp_path / "events.jsonl").is_file()
    assert list(tmp_path.glob("*.png")) == []
    assert PLOTS_MISSING in capsys.readouterr().err


def test_the_agent_needs_no_plotting_library() -> None:
    """The install without extras (the image's) has no matplotlib among its requirements."""
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert not [r for r in project["dependencies"] if r.startswith("matplotlib")]
    assert any(r.startswith("matplotlib") for r in project["optional-dependencies"]["plots"])
