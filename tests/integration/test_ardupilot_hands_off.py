"""A pilot's mode switch on real ArduCopter: uav-launch --autopilot arducopter, from $UAV_ARDUCOPTER.

configs/rc-loiter-ardupilot-3uav.toml: three vehicles; at 20 s the launcher's link on UAV 2's
SERIAL0 (the tap) sets LOITER on the priority-1 holder with an unsigned DO_SET_MODE, standing
in for the pilot's RC mode switch: the agent on SERIAL1 sees only the firmware's HEARTBEAT
with a mode it did not command. It must keep its hands off (no GUIDED fallback, and the
firmware itself reports LOITER until the operator's switch), exactly one other UAV must take
T0, and the firmware's own positions must stay >= 30 m apart. At 45 s GUIDED is set the same
way, by the operator's hand: the agent takes the vehicle back and recovers to the target left
free. One run for the module (~45 s to arm, a 75 s story, ~15 s home and down).

Not part of the default run (the ``ardupilot_extra`` marker is deselected in pytest's addopts,
the suite already flies real ArduCopter once in test_ardupilot.py): .ci/run runs it as a step
of its own after the tests when UAV_ARDUCOPTER is set, and fails when it fails:

    UAV_ARDUCOPTER=/path/to/arducopter .venv/bin/pytest -p no:randomly -n 0 -m ardupilot_extra \\
        tests/integration/test_ardupilot_hands_off.py
"""
from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import pytest
from pymavlink import mavutil

from mavkit.modes import CopterMode
from tests.integration.swarmkit import launch_on_arducopter, run_events

pytestmark = [
    pytest.mark.integration,
    pytest.mark.ardupilot,
    pytest.mark.ardupilot_extra,
    pytest.mark.slow(170),
    pytest.mark.allow_skip("needs real ArduCopter SITL: set UAV_ARDUCOPTER to its binary"),
]
ROOT = Path(__file__).resolve().parents[2]
SCENARIO = ROOT / "configs" / "rc-loiter-ardupilot-3uav.toml"
HOLDER, TARGET, FREED = 2, 0, 2  # UAV 2 holds the priority-1 T0; its replacer leaves T2 free
SWITCH, BACK, END = 20.0, 45.0, 75.0  # LOITER, GUIDED by hand, the end
SEPARATION_M = 30.0


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return launch_on_arducopter(tmp_path_factory, SCENARIO, "ardupilot-rc")


def _agent_log(run_dir: Path, uav: int) -> list[dict]:
    """The agent's structured log (JSON lines; anything else in it is skipped)."""
    out = []
    for line in (run_dir / f"agent-{uav}.log").read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def _modes(run_dir: Path, sysid: int) -> list[tuple[float, int]]:
    """(wall s, custom mode) of every HEARTBEAT the firmware sent on SERIAL0, from the tap's tlog."""
    log = mavutil.mavlink_connection(str(run_dir / "tlogs" / f"vehicle-{sysid}.tlog"), dialect="ardupilotmega")
    out = []
    while (m := log.recv_match(type="HEARTBEAT")) is not None:
        if m.get_srcSystem() == sysid and m.get_srcComponent() == 1:
            out.append((m._timestamp, m.custom_mode))
    return out


def test_the_agent_keeps_its_hands_off_and_the_firmware_stays_in_loiter(run_dir: Path) -> None:
    ev = run_events(run_dir)
    (switch,) = [e for e in ev if e["kind"] == "fault" and e["action"] == "rc-mode" and e["mode"] == "LOITER"]
    assert [(e["uav"], e["mode"], e["target"]) for e in ev if e["kind"] == "hands_off"] == [(HOLDER, "LOITER", TARGET)]
    (off,) = [e for e in ev if e["kind"] == "hands_off"]
    assert switch["t"] <= off["t"] < switch["t"] + 2.0, (switch, off)  # the next HEARTBEAT, not a timeout
    log = _agent_log(run_dir, HOLDER)
    assert [e["mode"] for e in log if e.get("event") == "vehicle_hands_off"] == ["LOITER"]
    for uav in (1, 2, 3):  # mode_fallbacks stays 0: nobody's agent set GUIDED against the pilot
        assert not [e for e in _agent_log(run_dir, uav) if e.get("event") == "vehicle_mode_fallback"], uav
    # the firmware's own word: LOITER from the switch until the operator's GUIDED, ~25 s later
    modes = _modes(run_dir, HOLDER)
    first_loiter = next(i for i, (_, m) in enumerate(modes) if m == CopterMode.LOITER)
    back = next(i for i in range(first_loiter, len(modes)) if modes[i][1] != CopterMode.LOITER)
    assert modes[back][1] == CopterMode.GUIDED
    held = modes[back][0] - modes[first_loiter][0]
    assert BACK - SWITCH - 1.5 <= held <= BACK - SWITCH + 1.5, held
    assert back - first_loiter > 20  # ~1 Hz HEARTBEATs all through, every one LOITER


def test_exactly_one_replacement_of_the_vacated_target(run_dir: Path) -> None:
    ev = run_events(run_dir)
    taken = [e for e in ev if e["kind"] == "target_taken" and e["target"] == TARGET and e["t"] > SWITCH]
    assert len(taken) == 1 and taken[0]["uav"] != HOLDER, taken
    assert taken[0]["t"] < BACK  # while the pilot still has it
    replacer = taken[0]["uav"]
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["mode"] == "real" and s["violations"] == [], s["violations"]
    assert s["final_assignment"][str(TARGET)] == replacer


def test_guided_by_hand_gives_it_back_and_it_recovers_to_the_freed_target(run_dir: Path) -> None:
    ev = run_events(run_dir)
    assert [(e["uav"], e["by"]) for e in ev if e["kind"] == "hands_on"] == [(HOLDER, "guided")]
    (on,) = [e for e in ev if e["kind"] == "hands_on"]
    assert BACK <= on["t"] < BACK + 2.0
    recovered = [e for e in ev if e["kind"] == "target_taken" and e["uav"] == HOLDER and e["t"] > BACK]
    assert [e["target"] for e in recovered] == [FREED]
    assert recovered[0]["t"] < END


def test_the_firmwares_positions_stay_30_m_apart_and_everyone_lands_at_home(run_dir: Path) -> None:
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["min_separation_m"] is not None and s["min_separation_m"] >= SEPARATION_M, s["min_separation_m"]
    assert s["separation_samples"] > 500  # the firmware's position stream at ~10 Hz, not a 1 Hz poll
    assert s["returned_home"] is True
    homes = {u["id"]: u["home"] for u in tomllib.loads(SCENARIO.read_text())["uavs"]}
    rows = (run_dir / "telemetry.csv").read_text().splitlines()
    header = rows[0].split(",")
    last = {}
    for row in rows[1:]:
        r = dict(zip(header, row.split(","), strict=True))
        last[int(r["uav"])] = r
    for uav, r in last.items():
        assert math.hypot(float(r["x"]) - homes[uav][0], float(r["y"]) - homes[uav][1]) <= 2.0 and float(r["z"]) < 0.5, (uav, r)
