"""The §6 experiment in real mode: uav-launch configs/experiment-6uav.toml --out RUN.

Six uav-agent processes, one uav-sitl, the radio medium, real UDP and MAVLink. 515 (T1)
is cut at 45 s and restored at 75 s; all RTL at 100 s (the run lasts 155 s). The summary must show 515 lost by
all five others within Δ + T, 521 taking T1 and arriving there, 515 recovering to T4,
everyone home at the end, no violations, the plots written, and the same final
assignment as the virtual-time run of the same file. About 2.7 minutes of wall time.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from launcher.rundir import read_run

pytestmark = [pytest.mark.integration, pytest.mark.slow(165)]  # a 155 s scenario in real time
BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parents[2]
SCENARIO = ROOT / "configs" / "experiment-6uav.toml"
OTHERS = {"514", "516", "517", "520", "521"}


@pytest.fixture(scope="module")
def real_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("experiment") / "run"
    r = subprocess.run([str(BIN / "uav-launch"), str(SCENARIO), "--out", str(out)], capture_output=True, text=True, timeout=420)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return out


@pytest.fixture(scope="module")
def virtual_summary(tmp_path_factory) -> dict:
    from launcher.cli import run_virtual

    return run_virtual(SCENARIO, tmp_path_factory.mktemp("virtual"), None, plots=False)


def test_loss_detected_by_all_within_delta_plus_t(real_run: Path) -> None:
    summary = json.loads((real_run / "summary.json").read_text())
    assert summary["mode"] == "real" and summary["violations"] == []
    (loss,) = summary["losses"]
    assert loss["uav"] == 515 and loss["target"] == 1 and loss["cut_at_s"] == 45
    bound = summary["params"]["lost_after_s"] + summary["params"]["heartbeat_period_s"]
    assert set(loss["detected_at_s"]) == OTHERS
    for obs, t in loss["detected_at_s"].items():
        assert 0 <= t - 45 <= bound, (obs, t)


def test_replacement_and_recovery(real_run: Path) -> None:
    summary = json.loads((real_run / "summary.json").read_text())
    (loss,) = summary["losses"]
    rep = loss["replacement"]
    assert rep is not None and rep["uav"] == 521 and rep["target"] == 1
    assert 45 < rep["decided_at_s"] <= rep["arrived_at_s"] < 75
    assert loss["recovery"] is not None and loss["recovery"]["target"] == 4
    # before the end at 100 s; measured 86.7-99.9 s (virtual 92.6 s): 515's transit stalls near the
    # obstacle for a varying time before the cut, so it is restored farther from T4 than in virtual time
    assert 75 < loss["recovery"]["arrived_at_s"] <= 100.5


def test_same_assignment_as_virtual(real_run: Path, virtual_summary: dict) -> None:
    summary = json.loads((real_run / "summary.json").read_text())
    assert summary["final_assignment"] == virtual_summary["final_assignment"]
    assert summary["final_assignment"] == {"0": 514, "1": 521, "2": 517, "3": 516, "4": 515, "5": 520}


def test_everyone_home_and_landed(real_run: Path) -> None:
    from launcher.scenario import load_scenario

    _, _, telemetry = read_run(real_run)
    homes = {u.id: u.home for u in load_scenario(SCENARIO).mission_file.uavs}
    last = {}
    for row in telemetry:
        last[row[1]] = row
    assert set(last) == set(homes)
    for uav, row in last.items():
        assert row[4] < 0.5, row
        assert math.hypot(row[2] - homes[uav][0], row[3] - homes[uav][1]) < 5.0, row


def test_run_directory(real_run: Path) -> None:
    for name in ("summary.json", "events.jsonl", "telemetry.csv", "scenario.toml", "control.json", "sitl.log",
                 "paths_2d.png", "paths_3d.png", "separation.png", "timeline.png"):
        assert (real_run / name).stat().st_size > 0, name
    for u in (514, 515, 516, 517, 520, 521):
        assert (real_run / f"agent-{u}.log").stat().st_size > 0
    assert len(list((real_run / "tlogs").glob("vehicle-*.tlog"))) == 6
    _, events, _ = read_run(real_run)
    faults = [e for e in events if e["kind"] == "fault"]
    assert [(e["action"], e.get("uav")) for e in faults] == [("cut", 515), ("restore", 515), ("end", None)]
    assert abs(faults[0]["t"] - 45) < 0.5
