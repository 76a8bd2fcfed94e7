"""PNG plots of a run directory: flight paths (2D and 3D), separation and a mode timeline.

``render_all(run_dir, scenario)`` reads summary.json, events.jsonl and telemetry.csv
(through ``launcher.rundir.read_run``) and writes four files next to them:

- ``paths_2d.png``  flight paths over x/y with targets, homes and static obstacles;
- ``paths_3d.png``  the same in 3D, z up (shows a cut-off UAV climbing to the safe altitude);
- ``separation.png`` horizontal distance of every same-layer airborne pair over time;
- ``timeline.png``  one row per UAV: mode spans and protocol/fault event markers.

The scenario is optional: without it no targets or obstacles are drawn and homes are
taken from the first telemetry sample of each UAV. Rendering uses the Agg backend only.
"""
from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch

from launcher.rundir import TelemetryRow, read_run

if TYPE_CHECKING:
    from launcher.scenario import Scenario

DPI = 150
AIRBORNE_M = 10.0  # same threshold as launcher.summary: both UAVs at least this high
SEPARATION_HEADROOM = 1.25  # the separation plot's y-axis: this much above the closest pair's largest distance
MAX_GRID = 6000  # separation: at most this many time samples

MODE_COLORS = {
    "GROUND": "#d9d9d9",
    "UNASSIGNED": "#a6a6a6",
    "TRANSIT": "#9ecae1",
    "ON_TARGET": "#a1d99b",
    "CONTENDING": "#fdae6b",
    "SAFE_HOLD": "#de2d26",
    "RTL": "#9e9ac8",
}
_EXTRA_MODE_COLORS = ["#fee391", "#c994c7", "#bcbddc", "#fdd0a2", "#c7e9c0"]

HIGH_COLOR = "#d62728"
LOW_COLOR = "#1f77b4"
REPLACEMENT_COLOR = "#000000"
# UAV colours: tab10 / tab20 without their reds, which are the high-priority target's colour
_UAV_PALETTE_10 = [c for i, c in enumerate(plt.get_cmap("tab10").colors) if i != 3]  # type: ignore[attr-defined]
_UAV_PALETTE_20 = [c for i, c in enumerate(plt.get_cmap("tab20").colors) if i not in (6, 7)]  # type: ignore[attr-defined]


@dataclass
class _Track:
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    mode: np.ndarray  # str objects
    target: np.ndarray


@dataclass
class _Run:
    summary: dict[str, Any]
    events: list[dict]
    tracks: dict[int, _Track]

    @property
    def uavs(self) -> list[int]:
        ids = set(self.tracks)
        ids.update(int(u) for u in self.summary.get("uavs", []) or [])
        return sorted(ids)

    def param(self, key: str, default: float) -> float:
        v = (self.summary.get("params") or {}).get(key)
        return float(v) if v is not None else default

    def title(self, what: str) -> str:
        name = self.summary.get("scenario", "run")
        mode = self.summary.get("mode")
        return f"{name} ({mode}): {what}" if mode else f"{name}: {what}"

    def t_range(self) -> tuple[float, float]:
        ts = [tr.t for tr in self.tracks.values() if len(tr.t)]
        t0 = min((float(a[0]) for a in ts), default=0.0)
        t1 = max((float(a[-1]) for a in ts), default=0.0)
        t1 = max([t1, float(self.summary.get("duration_s") or 0.0)] + [float(e.get("t", 0.0)) for e in self.events])
        return t0, max(t1, t0 + 1.0)


def _load(run_dir: Path) -> _Run:
    summary, events, telemetry = read_run(run_dir)
    rows: dict[int, list[TelemetryRow]] = defaultdict(list)
    for r in telemetry:
        rows[r.uav].append(r)
    tracks = {}
    for uav, rs in rows.items():
        rs.sort(key=lambda r: r.t)
        num = np.array([(r.t, r.x, r.y, r.z, r.target) for r in rs], dtype=float)
        tracks[uav] = _Track(num[:, 0], num[:, 1], num[:, 2], num[:, 3], np.array([r.mode for r in rs], dtype=object), num[:, 4].astype(int))
    return _Run(summary, events, tracks)


def _uav_colors(uavs: list[int]) -> dict[int, Any]:
    """One colour per UAV, none of them the high-priority target's red."""
    palette = _UAV_PALETTE_10 if len(uavs) <= len(_UAV_PALETTE_10) else _UAV_PALETTE_20
    return {u: palette[i % len(palette)] for i, u in enumerate(uavs)}


def _save(fig: Any, path: Path) -> Path:
    """One draw: the layout is fixed per figure (a tight layout or a tight bounding box draws twice)."""
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _target_name(spec) -> str:
    return getattr(spec, "name", None) or f"T{spec.id}"


def _target_names(scenario: Scenario | None) -> dict[int, str]:
    if scenario is None:
        return {}
    return {t.id: _target_name(t) for t in scenario.mission_file.targets}


def _high_priority(scenario: Scenario | None) -> int | None:
    """The priority drawn as 'high': the smallest present, if priorities differ at all."""
    if scenario is None:
        return None
    ps = {t.priority for t in scenario.mission_file.targets}
    return min(ps) if len(ps) > 1 else None


def _homes(run: _Run, scenario: Scenario | None) -> dict[int, tuple[float, float]]:
    if scenario is not None:
        return {u.id: (float(u.home[0]), float(u.home[1])) for u in scenario.mission_file.uavs}
    return {u: (float(tr.x[0]), float(tr.y[0])) for u, tr in run.tracks.items() if len(tr.t)}


def _target_shape(spec) -> tuple[np.ndarray, np.ndarray, bool, np.ndarray]:
    """A target in x/y: outline xs, ys, whether to draw it as a line, and the points to mark
    (hover point, patrol waypoints, orbit centre)."""
    pts = np.asarray(spec.points, dtype=float)
    mode = getattr(spec.mode, "value", spec.mode)
    if mode == "orbit":
        a = np.linspace(0, 2 * np.pi, 73)
        return pts[0, 0] + spec.radius_m * np.cos(a), pts[0, 1] + spec.radius_m * np.sin(a), True, pts[:1]
    return pts[:, 0], pts[:, 1], len(pts) > 1, pts


def _cut_times(run: _Run) -> dict[int, list[float]]:
    out: dict[int, list[float]] = defaultdict(list)
    for e in run.events:
        if e.get("kind") == "fault" and e.get("action") == "cut" and e.get("uav") is not None:
            out[int(e["uav"])].append(float(e["t"]))
    return out


def _at(tr: _Track, t: float) -> int:
    return min(max(int(np.searchsorted(tr.t, t)), 0), len(tr.t) - 1)


# ---------------------------------------------------------------- paths


def _draw_scene_2d(ax, scenario: Scenario | None, handles: list) -> None:
    if scenario is None:
        return
    mf = scenario.mission_file
    for ob in mf.obstacles:
        ax.add_patch(Circle((float(ob.center[0]), float(ob.center[1])), ob.radius_m, facecolor="#7f7f7f", alpha=0.35, edgecolor="#404040", zorder=1))
    if mf.obstacles:
        handles.append(Patch(facecolor="#7f7f7f", alpha=0.35, edgecolor="#404040", label="obstacle"))
    high = _high_priority(scenario)
    seen_high = seen_low = False
    for spec in mf.targets:
        is_high = high is not None and spec.priority == high
        color = HIGH_COLOR if is_high else LOW_COLOR
        marker = "s" if is_high else "^"
        xs, ys, line, marks = _target_shape(spec)
        if line:
            ax.plot(xs, ys, color=color, lw=1.2, ls="--", alpha=0.8, zorder=2)
        ax.scatter(marks[:, 0], marks[:, 1], marker=marker,
                   s=60, facecolor=color if is_high else "white", edgecolor=color, linewidth=1.5, zorder=4)
        ax.annotate(_target_name(spec), (marks[0, 0], marks[0, 1]), xytext=(5, 5), textcoords="offset points", fontsize=8,
                    color=color, fontweight="bold" if is_high else "normal", zorder=6)
        seen_high |= is_high
        seen_low |= not is_high
    if seen_high:
        handles.append(Line2D([], [], marker="s", ls="--", color=HIGH_COLOR, markerfacecolor=HIGH_COLOR, label=f"target, high priority (p={high})"))
    if seen_low:
        lbl = "target, low priority" if high is not None else "target"
        handles.append(Line2D([], [], marker="^", ls="--", color=LOW_COLOR, markerfacecolor="white", label=lbl))


def _replacements(run: _Run) -> list[tuple[int, int, float, int | None]]:
    """(replacer, lost UAV, time decided, target) of every replacement in the summary."""
    out = []
    for loss in run.summary.get("losses") or []:
        r = loss.get("replacement")
        if r and r.get("uav") is not None and r.get("decided_at_s") is not None:
            out.append((int(r["uav"]), int(loss["uav"]), float(r["decided_at_s"]), r.get("target")))
    return out


def _mark_replacements(ax: Any, run: _Run, handles: list) -> None:
    """Where each replacer was when it decided to take the lost UAV's target."""
    found = False
    for uav, lost, t, target in _replacements(run):
        tr = run.tracks.get(uav)
        if tr is None or not len(tr.t):
            continue
        i = _at(tr, t)
        ax.scatter([tr.x[i]], [tr.y[i]], marker="D", s=55, facecolor="white", edgecolor=REPLACEMENT_COLOR, linewidth=1.4, zorder=5.5)
        what = f"T{target}" if target is not None else f"UAV {lost}'s target"
        ax.annotate(f"UAV {uav} takes {what} {t:.0f} s", (tr.x[i], tr.y[i]), xytext=(6, -12), textcoords="offset points",
                    fontsize=7, zorder=6)
        found = True
    if found:
        handles.append(Line2D([], [], marker="D", ls="", markersize=7, markerfacecolor="white", color=REPLACEMENT_COLOR,
                              label="replacement decided"))


def paths_2d_figure(run: _Run, scenario: Scenario | None) -> Any:
    """The x/y paths figure (not yet saved)."""
    fig, ax = plt.subplots(figsize=(9, 8))
    fig.subplots_adjust(left=0.08, right=0.72, top=0.95, bottom=0.07)
    colors = _uav_colors(run.uavs)
    handles: list = []
    _draw_scene_2d(ax, scenario, handles)
    for u in run.uavs:
        tr = run.tracks.get(u)
        if tr is None or not len(tr.t):
            continue
        ax.plot(tr.x, tr.y, color=colors[u], lw=1.3, zorder=3, label=f"UAV {u}")
    homes = _homes(run, scenario)
    for u, (hx, hy) in homes.items():
        ax.scatter([hx], [hy], marker="*", s=140, color=colors.get(u, "k"), edgecolor="k", linewidth=0.6, zorder=5)
    if homes:
        handles.append(Line2D([], [], marker="*", ls="", markersize=11, color="#bbbbbb", markeredgecolor="k", label="home"))
    cuts = _cut_times(run)
    any_cut = False
    for u, ts in cuts.items():
        tr = run.tracks.get(u)
        if tr is None or not len(tr.t):
            continue
        for t in ts:
            i = _at(tr, t)
            ax.scatter([tr.x[i]], [tr.y[i]], marker="X", s=45, color="k", edgecolor="white", linewidth=0.6, alpha=0.85, zorder=4.5)
            ax.annotate(f"UAV {u} cut {t:.0f} s", (tr.x[i], tr.y[i]), xytext=(6, -12), textcoords="offset points", fontsize=7, zorder=6)
            any_cut = True
    if any_cut:
        handles.append(Line2D([], [], marker="X", ls="", markersize=9, color="k", label="link cut"))
    _mark_replacements(ax, run, handles)
    uav_handles, _ = ax.get_legend_handles_labels()
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_title(run.title("flight paths (x/y)"))
    ax.grid(True, alpha=0.3)
    ax.legend(handles=uav_handles + handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    return fig


def _paths_2d(run: _Run, scenario: Scenario | None, out: Path) -> Path:
    return _save(paths_2d_figure(run, scenario), out / "paths_2d.png")


def _paths_3d(run: _Run, scenario: Scenario | None, out: Path) -> Path:
    fig = plt.figure(figsize=(10, 8))
    ax = fig.add_subplot(projection="3d")
    fig.subplots_adjust(left=0.0, right=0.72, top=0.93, bottom=0.03)
    colors = _uav_colors(run.uavs)
    handles: list = []
    layer = 0.0
    if scenario is not None:
        mf = scenario.mission_file
        layer = float(mf.mission.altitude_m)
        a = np.linspace(0, 2 * np.pi, 49)
        for ob in mf.obstacles:
            cx, cy = ob.center
            xs, ys = cx + ob.radius_m * np.cos(a), cy + ob.radius_m * np.sin(a)
            for zz in (0.0, layer):
                ax.plot(xs, ys, np.full_like(xs, zz), color="#606060", lw=0.8, alpha=0.7)
            for k in range(0, len(a) - 1, 12):
                ax.plot([xs[k], xs[k]], [ys[k], ys[k]], [0.0, layer], color="#606060", lw=0.6, alpha=0.5)
        if mf.obstacles:
            handles.append(Line2D([], [], color="#606060", label="obstacle"))
        high = _high_priority(scenario)
        for spec in mf.targets:
            is_high = high is not None and spec.priority == high
            color = HIGH_COLOR if is_high else LOW_COLOR
            xs, ys, line, marks = _target_shape(spec)
            if line:
                ax.plot(xs, ys, np.full_like(xs, layer), color=color, ls="--", lw=1.0, alpha=0.8)
            ax.scatter(marks[:1, 0], marks[:1, 1], [layer], marker="s" if is_high else "^", s=40, color=color, depthshade=False)
            ax.text(marks[0, 0], marks[0, 1], layer + 3, _target_name(spec), fontsize=7, color=color)
        if high is not None:
            handles.append(Line2D([], [], marker="s", ls="", color=HIGH_COLOR, label=f"target, high priority (p={high})"))
        handles.append(Line2D([], [], marker="^", ls="", color=LOW_COLOR, label="target" + (", low priority" if high is not None else "")))
    for u in run.uavs:
        tr = run.tracks.get(u)
        if tr is None or not len(tr.t):
            continue
        ax.plot(tr.x, tr.y, tr.z, color=colors[u], lw=1.2, label=f"UAV {u}")
        hold = tr.mode == "SAFE_HOLD"
        if hold.any():
            ax.scatter(tr.x[hold], tr.y[hold], tr.z[hold], color=colors[u], s=8, marker="o", depthshade=False)
            k = int(np.flatnonzero(hold)[np.argmax(tr.z[hold])])
            ax.text(tr.x[k], tr.y[k], tr.z[k] + 4, f"UAV {u} SAFE_HOLD {tr.z[k]:.0f} m", fontsize=7, color="k")
    if any((tr.mode == "SAFE_HOLD").any() for tr in run.tracks.values()):
        handles.append(Line2D([], [], marker="o", ls="", markersize=3, color="k", label="SAFE_HOLD samples"))
    homes = _homes(run, scenario)
    for u, (hx, hy) in homes.items():
        ax.scatter([hx], [hy], [0.0], marker="*", s=90, color=colors.get(u, "k"), edgecolor="k", linewidth=0.5, depthshade=False)
    if homes:
        handles.append(Line2D([], [], marker="*", ls="", markersize=10, color="#bbbbbb", markeredgecolor="k", label="home"))
    safe = run.param("safe_altitude_m", float("nan"))
    uav_handles, _ = ax.get_legend_handles_labels()
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_zlabel("z up (m)")
    zmax = max([float(tr.z.max()) for tr in run.tracks.values() if len(tr.t)] + [layer, safe if safe == safe else 0.0, 1.0])
    ax.set_zlim(0, zmax * 1.1)
    ax.view_init(elev=22, azim=-60)
    ax.set_box_aspect((1.0, 1.0, 0.55))
    sub = f"mission layer {layer:g} m, safe altitude {safe:g} m" if layer and safe == safe else ""
    ax.set_title(run.title("flight paths (3D)") + (f"\n{sub}" if sub else ""))
    ax.legend(handles=uav_handles + handles, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, frameon=False)
    return _save(fig, out / "paths_3d.png")


# ---------------------------------------------------------------- separation


def _grid(run: _Run) -> tuple[np.ndarray, list[int], np.ndarray]:
    """All tracks on one time grid: t (T,), uav ids, positions (T, N, 3) with NaN where a UAV has no data."""
    uavs = [u for u in run.uavs if u in run.tracks and len(run.tracks[u].t)]
    if not uavs:
        return np.zeros(0), [], np.zeros((0, 0, 3))
    allt = np.unique(np.concatenate([run.tracks[u].t for u in uavs]))
    if len(allt) > MAX_GRID:
        allt = np.linspace(allt[0], allt[-1], MAX_GRID)
    pos = np.full((len(allt), len(uavs), 3), np.nan)
    for j, u in enumerate(uavs):
        tr = run.tracks[u]
        inside = (allt >= tr.t[0] - 1e-9) & (allt <= tr.t[-1] + 1e-9)
        for k, a in enumerate((tr.x, tr.y, tr.z)):
            pos[inside, j, k] = np.interp(allt[inside], tr.t, a)
    return allt, uavs, pos


def separation_ymax(env: np.ndarray, safe_m: float) -> float:
    """Top of the separation plot: room above the closest pair's largest distance and above
    the safe distance, so the line that matters fills the plot whatever the scenario's size
    (a fixed 0-300 m hid wide scenarios and flattened small ones)."""
    finite = env[np.isfinite(env)]
    top = float(finite.max()) if len(finite) else 0.0
    return SEPARATION_HEADROOM * max(top, safe_m, 1.0)


def separation_figure(run: _Run) -> Any:
    """The same-layer separation figure (not yet saved)."""
    safety = run.param("safety_radius_m", 15.0)
    layer_sep = run.param("layer_separation_m", 10.0)
    t, uavs, pos = _grid(run)
    fig, ax = plt.subplots(figsize=(13, 5))
    fig.subplots_adjust(left=0.06, right=0.74, top=0.9, bottom=0.11)
    n = len(uavs)
    note = "no same-layer airborne pairs"
    ymax = separation_ymax(np.zeros(0), 2 * safety)
    if n >= 2:
        i, j = np.triu_indices(n, k=1)
        d = np.hypot(pos[:, i, 0] - pos[:, j, 0], pos[:, i, 1] - pos[:, j, 1])  # (T, P)
        dz = np.abs(pos[:, i, 2] - pos[:, j, 2])
        ok = (dz <= layer_sep) & (pos[:, i, 2] >= AIRBORNE_M) & (pos[:, j, 2] >= AIRBORNE_M)
        dinf = np.where(ok, d, np.inf)
        d = np.where(ok, d, np.nan)
        pair_min = dinf.min(axis=0)  # (P,)
        env = dinf.min(axis=1)  # (T,) closest pair at each time
        env = np.where(np.isfinite(env), env, np.nan)
        ymax = separation_ymax(env, 2 * safety)
        shown = np.flatnonzero(pair_min < ymax)
        if len(shown):
            segs = [np.column_stack([t, d[:, p]]) for p in shown]
            ax.add_collection(LineCollection(segs, colors="#4c72b0", linewidths=0.5, alpha=0.35, label="UAV pair"))
            ax.plot(t, env, color="#1a1a1a", lw=1.2, label="closest pair")
            k = int(np.nanargmin(env))
            p = int(np.argmin(dinf[k]))
            a, b = uavs[i[p]], uavs[j[p]]
            ax.scatter([t[k]], [env[k]], color=HIGH_COLOR, zorder=5, s=30)
            ax.annotate(f"min {env[k]:.1f} m (UAV {a}-{b}, t={t[k]:.0f} s)", (t[k], env[k]), xytext=(8, 10),
                        textcoords="offset points", fontsize=8, color=HIGH_COLOR)
            note = f"{len(shown)} of {len(i)} pairs come within {ymax:.0f} m"
    ax.axhline(2 * safety, color=HIGH_COLOR, ls="--", lw=1.2, label=f"safe distance ({2 * safety:g} m = 2 x safety radius)")
    t0, t1 = run.t_range()
    ax.set_xlim(t0, t1)
    ax.set_ylim(0, ymax)
    ax.set_xlabel("scenario time (s)")
    ax.set_ylabel("horizontal separation (m)")
    ax.set_title(run.title(f"same-layer separation (|dz| <= {layer_sep:g} m, both z >= {AIRBORNE_M:g} m)"))
    ax.grid(True, alpha=0.3)
    leg = ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    leg.set_title(note, prop={"size": 7.0})  # type: ignore[arg-type]  # matplotlib takes a dict of font properties
    return fig


def _separation(run: _Run, out: Path) -> Path:
    return _save(separation_figure(run), out / "separation.png")


# ---------------------------------------------------------------- timeline

# kind -> (marker, color, size, legend label, y offset within the row)
# (rows run top to bottom, so a negative offset is the upper part of a row)
UPPER, CENTRE, LOWER = -0.25, 0.0, 0.25
_EVENT_STYLE = {
    "contention_entered": (">", "#7f2704", 26, "contention entered", LOWER),
    "contention_withdrawn": ("x", "#404040", 22, "contention withdrawn", LOWER),
    "contention_won": ("D", "#7f2704", 30, "contention won", LOWER),
    "conflict_wait": ("|", "#54278f", 40, "conflict wait", LOWER),
    "claim_yielded": ("1", "#54278f", 50, "claim yielded", LOWER),
    "target_taken": ("o", "#006d2c", 45, "target taken (name)", CENTRE),
    "self_cut_off": ("*", "#67000d", 110, "self cut-off", LOWER),  # not UPPER: the xN of the UAV's loss is there
    "reconnected": ("P", "#08519c", 50, "reconnected", UPPER),
    "recovery_started": ("<", "#08519c", 30, "recovery started", UPPER),
    "recovery_done": ("d", "#08519c", 40, "recovery done", UPPER),
    "rtl": ("h", "#54278f", 40, "RTL", UPPER),
}


def _mode_spans(tr: _Track, t_end: float) -> dict[str, list[tuple[float, float]]]:
    """Runs of equal mode as (start, width); the last sample lasts one sample period."""
    out: dict[str, list[tuple[float, float]]] = defaultdict(list)
    if not len(tr.t):
        return out
    change = np.flatnonzero(tr.mode[1:] != tr.mode[:-1]) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [len(tr.t)]])
    dt = float(np.median(np.diff(tr.t))) if len(tr.t) > 1 else 1.0
    for s, e in zip(starts, ends, strict=True):
        t0 = float(tr.t[s])
        t1 = float(tr.t[e]) if e < len(tr.t) else min(float(tr.t[-1]) + dt, max(t_end, float(tr.t[-1])))
        out[str(tr.mode[s])].append((t0, max(t1 - t0, 1e-6)))
    return out


def _lost_groups(events: list[dict], gap_s: float) -> list[tuple[int, float, int]]:
    """Detections grouped per subject: (subject, first time, number of distinct observers)."""
    by_subject: dict[int, list[tuple[float, int]]] = defaultdict(list)
    for e in events:
        if e.get("kind") == "lost" and e.get("subject") is not None:
            by_subject[int(e["subject"])].append((float(e["t"]), int(e.get("uav", -1))))
    out = []
    for s, lst in by_subject.items():
        lst.sort()
        start, obs, last = lst[0][0], {lst[0][1]}, lst[0][0]
        for t, o in lst[1:]:
            if t - last > gap_s:
                out.append((s, start, len(obs)))
                start, obs = t, set()
            obs.add(o)
            last = t
        out.append((s, start, len(obs)))
    return out


TIMELINE_WIDTH_IN = 13.0
TIMELINE_AXES = (0.07, 0.76)  # left, right: the legend takes the rest
FAULT_LABEL_PT = 7.0
FAULT_LABEL_LINE_PT = 10.0  # one level of swarm-wide fault labels above the plot


class _Marks:
    """Markers gathered per legend label and drawn with one scatter each (one per event was
    most of the timeline's cost)."""

    def __init__(self) -> None:
        self.styles: dict[str, tuple[str, str, float, float]] = {}
        self.points: dict[str, list[tuple[float, float]]] = defaultdict(list)

    def add(self, label: str, x: float, y: float, marker: str, color: str, size: float, z: float) -> None:
        self.styles.setdefault(label, (marker, color, size, z))
        self.points[label].append((x, y))

    def draw(self, ax: Any) -> dict[str, Line2D]:
        handles = {}
        for label, (marker, color, size, z) in self.styles.items():
            xy = np.asarray(self.points[label])
            ax.scatter(xy[:, 0], xy[:, 1], marker=marker, s=size, color=color, zorder=z, linewidths=1.2)
            handles[label] = Line2D([], [], marker=marker, ls="", color=color, markersize=np.sqrt(size), label=label)
        return handles


def fault_label_levels(faults: list[tuple[float, str]], t0: float, t1: float, axes_width_in: float) -> list[int]:
    """A level above the plot for each swarm-wide fault label (sorted by time), so that labels
    close in time stack instead of overlapping: a label takes the lowest level whose last
    label ends before it starts (widths estimated from the characters, 0.6 em each)."""
    per_in = (t1 - t0) / max(axes_width_in, 1e-6)  # data units per inch
    ends: list[float] = []
    levels = []
    for t, text in faults:
        width = (len(text) + 2) * 0.6 * FAULT_LABEL_PT / 72.0 * per_in
        level = next((k for k, end in enumerate(ends) if end <= t), len(ends))
        if level == len(ends):
            ends.append(t + width)
        else:
            ends[level] = t + width
        levels.append(level)
    return levels


def timeline_figure(run: _Run, scenario: Scenario | None) -> Any:
    """The modes-and-events timeline figure (not yet saved)."""
    uavs = run.uavs
    row = {u: k for k, u in enumerate(uavs)}
    n = max(len(uavs), 1)
    t0, t1 = run.t_range()
    pad = 0.01 * (t1 - t0)
    names = _target_names(scenario)
    global_faults = sorted((float(e["t"]), str(e.get("action"))) for e in run.events
                           if e.get("kind") == "fault" and _is_swarm_wide(e))
    axes_w = TIMELINE_WIDTH_IN * (TIMELINE_AXES[1] - TIMELINE_AXES[0])
    levels = fault_label_levels(global_faults, t0 - pad, t1 + pad, axes_w)
    strip_pt = (max(levels) + 1) * FAULT_LABEL_LINE_PT if levels else 0.0
    height = max(3.5, 0.55 * n + 2.0) + strip_pt / 72.0
    fig, ax = plt.subplots(figsize=(TIMELINE_WIDTH_IN, height))
    top = 1.0 - (0.45 + strip_pt / 72.0) / height  # room for the title and the fault labels
    fig.subplots_adjust(left=TIMELINE_AXES[0], right=TIMELINE_AXES[1], top=top, bottom=0.75 / height)

    # mode spans
    modes_seen: list[str] = []
    extra = iter(_EXTRA_MODE_COLORS * 4)
    colors = dict(MODE_COLORS)
    for u in uavs:
        tr = run.tracks.get(u)
        if tr is None:
            continue
        for mode, spans in _mode_spans(tr, t1).items():
            if mode not in colors:
                colors[mode] = next(extra, "#eeeeee")
            if mode not in modes_seen:
                modes_seen.append(mode)
            ax.broken_barh(spans, (row[u] - 0.4, 0.8), facecolors=colors[mode], edgecolor="none", zorder=1)
    order = [m for m in MODE_COLORS if m in modes_seen] + [m for m in modes_seen if m not in MODE_COLORS]
    handles: list = [Patch(facecolor=colors[m], label=m) for m in order]

    marks = _Marks()

    def mark(u: int, t: float, marker: str, color: str, size: float, label: str, dy: float = 0.0, z: float = 4) -> None:
        if u in row:
            marks.add(label, t, row[u] + dy, marker, color, size, z)

    for e in run.events:
        if e.get("kind") == "fault" and not _is_swarm_wide(e):
            _mark_fault(e, mark)
    for (t, act), level in zip(global_faults, levels, strict=True):
        ax.axvline(t, color="#8c564b", ls=":", lw=1.0, zorder=2)
        ax.annotate(act, (t, 1.0), xycoords=("data", "axes fraction"), xytext=(1, 2 + level * FAULT_LABEL_LINE_PT),
                    textcoords="offset points", va="bottom", ha="left", fontsize=FAULT_LABEL_PT, color="#8c564b",
                    annotation_clip=False)
    used: dict[str, Line2D] = {}
    if global_faults:
        used["swarm-wide fault"] = Line2D([], [], color="#8c564b", ls=":", label="swarm-wide fault")

    # detections: on the subject's row, with the number of observers
    lost_label = "declared lost (xN = observers)"
    for subj, t, count in _lost_groups(run.events, max(run.param("lost_after_s", 4.0), 1.0)):
        if subj not in row:
            continue
        mark(subj, t, "o", "#6a3d9a", 60, lost_label, UPPER, 5)
        mark(subj, t, "o", "white", 20, "_lost_inner", UPPER, 5.1)
        ax.annotate(f"x{count}", (t, row[subj] + UPPER), xytext=(6, 0), textcoords="offset points", va="center",
                    fontsize=7, color="#6a3d9a", zorder=7)

    # protocol events
    for e in run.events:
        kind = e.get("kind")
        style = _EVENT_STYLE.get(str(kind))
        if style is None or e.get("uav") is None:
            continue
        marker, color, size, label, dy = style
        u, t = int(e["uav"]), float(e["t"])
        mark(u, t, marker, color, size, label, dy)
        if kind == "target_taken" and u in row and e.get("target") is not None:
            tid = int(e["target"])
            ax.annotate(names.get(tid, f"T{tid}"), (t, row[u]), xytext=(6, 0), textcoords="offset points", va="center",
                        fontsize=8, color="#006d2c", fontweight="bold", zorder=7)
    drawn = marks.draw(ax)
    drawn.pop("_lost_inner", None)
    fault_labels = [k for k in drawn if k.endswith("(fault)") or k.startswith(("vehicle link", "agent ", "inserted"))]
    used = {**{k: drawn[k] for k in fault_labels}, **used, **{k: v for k, v in drawn.items() if k not in fault_labels}}

    ax.set_yticks(range(len(uavs)))
    ax.set_yticklabels([f"UAV {u}" for u in uavs])
    ax.set_ylim(n - 0.5, -0.5)
    ax.set_xlim(t0 - pad, t1 + pad)
    ax.set_xlabel("scenario time (s)")
    ax.set_title(run.title("modes and events per UAV"), pad=4 + strip_pt)
    ax.grid(True, axis="x", alpha=0.3)
    handles += list(used.values())
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    return fig


def _is_swarm_wide(e: dict) -> bool:
    """A fault on the whole swarm (a partition, a heal, latency or loss of every link): a line, not a row's marker."""
    act, fu = e.get("action"), e.get("uav")
    per_uav = ("cut", "restore", "vehicle-link", "insert", "freeze", "thaw", "crash", "restart", "latency", "loss",
               "rc-mode", "battery", "gps-degrade")
    return not (fu is not None and act in per_uav)


def _mark_fault(e: dict, mark: Any) -> None:
    """One UAV's fault as a marker on its row."""
    act, t, u = e.get("action"), float(e["t"]), int(e["uav"])
    if act == "cut":
        mark(u, t, "v", "k", 70, "link cut (fault)", 0.0, 6)
    elif act == "restore":
        mark(u, t, "^", "#2ca02c", 70, "link restored (fault)", 0.0, 6)
    elif act == "vehicle-link":
        mark(u, t, "s", "#8c564b", 40, f"vehicle link {e.get('state', '')}".strip() if e.get("state") else "vehicle link fault", 0.0, 6)
    elif act == "insert":
        mark(u, t, "$+$", "k", 80, "inserted (fault)", 0.0, 6)
    elif act in ("freeze", "thaw", "crash", "restart"):
        marker, color = {"freeze": ("$F$", "#1f77b4"), "thaw": ("$T$", "#1f77b4"), "crash": ("X", "#d62728"), "restart": ("P", "#2ca02c")}[act]
        mark(u, t, marker, color, 70, f"agent {act} (companion fault)", 0.0, 6)
    elif act in ("rc-mode", "battery", "gps-degrade"):
        mark(u, t, "$V$", "#9467bd", 80, "vehicle event (pilot, battery, GPS)", 0.0, 6)
    else:
        mark(u, t, "$\\sim$", "#8c564b", 80, f"{act} change (fault)", 0.0, 6)


def _timeline(run: _Run, scenario: Scenario | None, out: Path) -> Path:
    return _save(timeline_figure(run, scenario), out / "timeline.png")


# ---------------------------------------------------------------- entry point


def render_all(run_dir: Path, scenario: Scenario | None = None) -> list[Path]:
    """Write paths_2d.png, paths_3d.png, separation.png and timeline.png into run_dir."""
    run_dir = Path(run_dir)
    run = _load(run_dir)
    with plt.rc_context({"font.size": 9, "axes.titlesize": 10}):
        return [
            _paths_2d(run, scenario, run_dir),
            _paths_3d(run, scenario, run_dir),
            _separation(run, run_dir),
            _timeline(run, scenario, run_dir),
        ]
