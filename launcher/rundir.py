"""The run directory both modes write: summary.json, events.jsonl, telemetry.csv (+ plots)."""
from __future__ import annotations

import csv
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

if TYPE_CHECKING:
    from launcher.scenario import Scenario

PLOTS_MISSING = "plots skipped: matplotlib is not installed (pip install 'uav-swarm[plots]')"


class TelemetryRow(NamedTuple):
    """One UAV's state at one telemetry instant: a line of telemetry.csv, in scenario seconds."""

    t: float
    uav: int
    x: float
    y: float
    z: float
    vx: float
    vy: float
    vz: float
    mode: str  # the heartbeat Mode's name
    target: int  # -1: none


TELEMETRY_COLUMNS = TelemetryRow._fields


def write_run(out: Path, summary: dict[str, Any], events: list[dict], telemetry: list[TelemetryRow]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    with (out / "events.jsonl").open("w") as f:
        for e in sorted(events, key=lambda e: e["t"]):
            f.write(json.dumps(e, separators=(",", ":")) + "\n")
    with (out / "telemetry.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(TELEMETRY_COLUMNS)
        w.writerows(telemetry)


def read_run(run: Path) -> tuple[dict[str, Any], list[dict], list[TelemetryRow]]:
    summary = json.loads((run / "summary.json").read_text())
    events = [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines() if line]
    telemetry = []
    with (run / "telemetry.csv").open() as f:
        r = csv.reader(f)
        next(r)
        for row in r:
            t, uav, x, y, z, vx, vy, vz, mode, target = row
            telemetry.append(TelemetryRow(float(t), int(uav), float(x), float(y), float(z), float(vx), float(vy), float(vz),
                                          mode, int(target)))
    return summary, events, telemetry


def copy_scenario(scenario_path: Path, out: Path) -> None:
    """The scenario as run, into the run directory: scenario.toml (the agents' --mission and
    what uav-report re-renders from) and the QGroundControl plan it names, at the same place
    relative to it, so the copy reads exactly as the original."""
    import shutil
    import tomllib

    from agent.planfile import PlanSpec, plan_path

    out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(scenario_path, out / "scenario.toml")
    plan = tomllib.loads(scenario_path.read_text(encoding="utf-8")).get("plan")
    if isinstance(plan, dict) and not Path(str(plan.get("file", ""))).is_absolute():
        spec = PlanSpec.model_validate(plan)  # load_scenario has validated it already
        target = plan_path(spec, out, str(scenario_path))
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(plan_path(spec, scenario_path.parent, str(scenario_path)), target)


def render_plots(run_dir: Path, scenario: Scenario | None) -> bool:
    """The run's PNGs, where the ``plots`` extra is installed. Without matplotlib (the image, a
    companion computer) the run directory is complete but for them, and one line says why:
    a missing plotting library must not fail a run that has flown."""
    try:
        from launcher.plots import render_all
    except ModuleNotFoundError as exc:
        if exc.name is None or exc.name.split(".")[0] != "matplotlib":
            raise
        print(PLOTS_MISSING, file=sys.stderr)
        return False
    render_all(run_dir, scenario)
    return True
