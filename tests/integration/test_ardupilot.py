"""The swarm on real ArduCopter firmware: uav-launch --autopilot arducopter, from $UAV_ARDUCOPTER.

configs/ardupilot-3uav.toml is the six-UAV experiment's story on three vehicles: UAV 2 on the
high-priority T0 is cut at 20 s, exactly one of the others takes T0, 2 is restored at 30 s
and recovers onto the freed T2, and everyone lands at home after the end at 75 s. One run is
flown for the module (the firmware needs ~40 s to become ready); every test reads its run
directory. Positions are the firmware's own (its GLOBAL_POSITION_INT stream), and the firmware's
GPS clock lags the wall clock by about a second, so the detection checks hold only if the
launcher converts each agent's event times with that agent's measured clock offset.

With $UAV_ARDUCOPTER unset the module is skipped, loudly (allow_skip lists it under CI);
set, a missing or failing binary fails it. .ci/run sets it when ../shared/ardupilot/arducopter exists.
"""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest

from tests.integration.swarmkit import launch_on_arducopter, run_events

pytestmark = [
    pytest.mark.integration,
    pytest.mark.ardupilot,
    pytest.mark.slow(185),  # ~45 s to ready and arm, a 75 s story, ~15 s home and down
    pytest.mark.allow_skip("needs real ArduCopter SITL: set UAV_ARDUCOPTER to its binary"),
]
ROOT = Path(__file__).resolve().parents[2]
SCENARIO = ROOT / "configs" / "ardupilot-3uav.toml"
CUT, RESTORE, CUT_UAV, TARGET = 20.0, 30.0, 2, 0
LANDED_WITHIN_M = 2.0


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return launch_on_arducopter(tmp_path_factory, SCENARIO, "ardupilot")


def _summary(run_dir: Path) -> dict:
    return json.loads((run_dir / "summary.json").read_text())


def test_the_story_holds_on_real_firmware(run_dir: Path) -> None:
    s = _summary(run_dir)
    assert s["mode"] == "real" and s["violations"] == []
    (loss,) = s["losses"]
    assert loss["uav"] == CUT_UAV and loss["target"] == TARGET and loss["restored_at_s"] == RESTORE
    assert loss["replacement"] is not None and loss["replacement"]["target"] == TARGET
    assert CUT < loss["replacement"]["decided_at_s"] <= loss["replacement"]["arrived_at_s"] < RESTORE
    taken = [e for e in run_events(run_dir) if e["kind"] == "target_taken" and e["target"] == TARGET and e["t"] > CUT]
    assert [e["uav"] for e in taken] == [loss["replacement"]["uav"]]  # one replacer, and only one
    assert loss["recovery"] is not None
    assert s["final_assignment"][str(TARGET)] == loss["replacement"]["uav"]


def test_detection_within_delta_plus_t_and_never_early(run_dir: Path) -> None:
    """Δ − T ≤ delay ≤ Δ + T: the last heartbeat before the cut is at most T old (a little more
    for the medium's 20 ± 10 ms latency). An early figure is what a clock taken for the wall
    clock gives: the firmware's GPS time lags it by about a second."""
    s = _summary(run_dir)
    p = s["params"]
    delta, period = p["lost_after_s"], p["heartbeat_period_s"]
    (loss,) = s["losses"]
    assert set(loss["detected_at_s"]) == {"1", "3"}
    for obs, t in loss["detected_at_s"].items():
        assert delta - period - 0.1 <= t - CUT <= delta + period, (obs, t - CUT)
    lost = [e for e in run_events(run_dir) if e["kind"] == "lost"]
    # nobody but the cut-off UAV (which loses everyone it no longer hears) declares a live UAV lost
    assert all(e["subject"] == CUT_UAV or (e["uav"] == CUT_UAV and CUT < e["t"] < RESTORE + delta) for e in lost), lost


def test_every_vehicle_landed_within_2_m_of_home_and_stayed_30_m_apart(run_dir: Path) -> None:
    s = _summary(run_dir)
    assert s["returned_home"] is True
    assert s["min_separation_m"] is not None and s["min_separation_m"] >= 30.0
    assert s["separation_samples"] > 500  # the firmware's position stream at ~10 Hz, not a 1 Hz poll
    import tomllib

    homes = {u["id"]: u["home"] for u in tomllib.loads(SCENARIO.read_text())["uavs"]}
    last: dict[int, dict] = {}
    with (run_dir / "telemetry.csv").open() as f:
        for row in csv.DictReader(f):
            last[int(row["uav"])] = row
    assert set(last) == set(homes)
    for uav, row in last.items():
        off = math.hypot(float(row["x"]) - homes[uav][0], float(row["y"]) - homes[uav][1])
        assert off <= LANDED_WITHIN_M and float(row["z"]) < 0.5, (uav, off, row)


def test_each_agents_clock_offset_is_measured_and_matches_its_firmwares(run_dir: Path) -> None:
    info = json.loads((run_dir / "run.json").read_text())
    assert info["autopilot"] == "arducopter"
    agents, firmware = info["agent_clock_minus_wall_s"], info["arducopter_clock_minus_wall_s"]
    assert set(agents) == {"1", "2", "3"} and set(firmware) == {"1", "2", "3"}
    for uav, off in agents.items():
        assert abs(off - firmware[uav]["median"]) < 0.15, (uav, off, firmware[uav])


def test_the_firmwares_own_logs_are_in_the_run_directory(run_dir: Path) -> None:
    for sysid in (1, 2, 3):
        wd = run_dir / "ardupilot" / f"vehicle-{sysid}"
        assert list((wd / "logs").glob("*.BIN")), f"no dataflash log in {wd}"
        assert (run_dir / "tlogs" / f"vehicle-{sysid}.tlog").stat().st_size > 10_000
