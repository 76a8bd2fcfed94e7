"""launcher.plots: render_all writes four valid PNGs for a real (virtual-mode) run, and they show what matters."""
from __future__ import annotations

import shutil
import struct
from pathlib import Path

import numpy as np
import pytest
from matplotlib.colors import to_hex

from launcher import plots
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


# -- what the plots show ------------------------------------------------------------------

def loaded(run_dir: Path, extra_events: list[dict] | None = None) -> plots._Run:
    run = plots._load(run_dir)
    run.events = run.events + (extra_events or [])
    return run


def overlaps(a, b) -> bool:
    return a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1


@pytest.mark.parametrize("n", [4, 9, 10, 20])
def test_no_uav_is_drawn_in_the_high_priority_targets_red(n: int) -> None:
    colors = {to_hex(c) for c in plots._uav_colors(list(range(n))).values()}
    assert to_hex(plots.HIGH_COLOR) not in colors
    assert len(colors) == min(n, 18)


def test_paths_2d_marks_where_each_replacement_was_decided(run_dir: Path) -> None:
    run = loaded(run_dir)
    replacements = plots._replacements(run)
    assert replacements, "the scenario has a replacement"
    fig = plots.paths_2d_figure(run, load_scenario(CONFIG))
    ax = fig.axes[0]
    texts = [t.get_text() for t in ax.texts]
    for uav, _, t, target in replacements:
        assert f"UAV {uav} takes T{target} {t:.0f} s" in texts
        tr = run.tracks[uav]
        k = plots._at(tr, t)
        assert any(c.get_offsets().tolist() == [[tr.x[k], tr.y[k]]] for c in ax.collections)  # the marker, where it was
    assert "replacement decided" in [h.get_label() for h in ax.get_legend().legend_handles]


def track(x: float) -> plots._Track:
    t = np.arange(0.0, 100.0)
    return plots._Track(t, np.full_like(t, x), np.zeros_like(t), np.full_like(t, 60.0), np.array(["ON_TARGET"] * len(t), dtype=object),
                        np.zeros(len(t), dtype=int))


@pytest.mark.parametrize("apart_m", [40.0, 800.0])
def test_the_separation_axis_follows_the_closest_pair(apart_m: float) -> None:
    """It was fixed at 0-300 m: wide swarms vanished off the top, small ones lay flat."""
    run = plots._Run({"scenario": "s", "duration_s": 100.0}, [], {1: track(0.0), 2: track(apart_m), 3: track(3 * apart_m)})
    fig = plots.separation_figure(run)
    top = fig.axes[0].get_ylim()[1]
    assert apart_m < top <= 1.5 * max(apart_m, 30.0)


def test_swarm_wide_fault_labels_overlap_neither_each_other_nor_the_title(run_dir: Path) -> None:
    close = [{"t": 100.0 + k, "kind": "fault", "action": a} for k, a in enumerate(["latency", "partition", "heal", "loss"])]
    fig = plots.timeline_figure(loaded(run_dir, close), load_scenario(CONFIG))
    fig.canvas.draw()
    ax = fig.axes[0]
    r = fig.canvas.get_renderer()
    labels = [t for t in ax.texts if t.get_text() in ("latency", "partition", "heal", "loss")]
    assert len(labels) == 4
    boxes = [t.get_window_extent(r) for t in labels]
    for i, a in enumerate(boxes):
        assert not overlaps(a, ax.title.get_window_extent(r)), labels[i].get_text()
        assert not overlaps(a, ax.xaxis.label.get_window_extent(r))
        assert a.y0 >= ax.get_window_extent(r).y1 - 1  # above the rows, not over them
        for b in boxes[i + 1:]:
            assert not overlaps(a, b)


def test_observer_counts_are_clear_of_the_self_cut_off_star(run_dir: Path) -> None:
    run = loaded(run_dir)
    cut_offs = [e for e in run.events if e.get("kind") == "self_cut_off"]
    assert cut_offs, "the scenario has a self cut-off"
    fig = plots.timeline_figure(run, load_scenario(CONFIG))
    fig.canvas.draw()
    ax = fig.axes[0]
    r = fig.canvas.get_renderer()
    stars = [c for c in ax.collections if np.isclose(c.get_sizes(), 110).all()]
    assert stars
    half = np.sqrt(110) / 2 * fig.dpi / 72  # the star's half width in pixels
    counts = [t for t in ax.texts if t.get_text().startswith("x") and t.get_text()[1:].isdigit()]
    assert counts
    for star in stars:
        for cx, cy in ax.transData.transform(star.get_offsets()):
            for text in counts:
                box = text.get_window_extent(r)
                assert not (box.x0 < cx + half and cx - half < box.x1 and box.y0 < cy + half and cy - half < box.y1), text.get_text()
