"""uav-launch --autopilot arducopter: its inputs are checked before any process starts.

A missing or unusable binary or defaults file is named with what is wrong (uav-launch exits
2); a scenario that needs uav-sitl's control (vehicle-link, battery, gps-degrade) is refused by name (exits 1);
an ``rc-mode`` is not: it is sent as the firmware's own DO_SET_MODE (tests/integration/test_arducopter_tap.py).
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from launcher.ardupilot import ArduPilotError, ArduPilotSetup
from launcher.cli import main as launch
from launcher.fault import fault_request
from launcher.fault import main as fault_main
from launcher.real import LaunchError, RealRun
from launcher.scenario import RcModeEvent, load_scenario

ROOT = Path(__file__).resolve().parents[2]


def test_the_arducopter_binary_and_defaults_are_checked_before_anything_starts(tmp_path: Path) -> None:
    for binary, env, fragment in ((None, {}, "$UAV_ARDUCOPTER"),
                                  (None, {"UAV_ARDUCOPTER": str(tmp_path / "nope")}, "nope: no such file")):
        try:
            ArduPilotSetup.resolve(binary, None, env)
        except ArduPilotError as err:
            assert fragment in str(err)
        else:
            raise AssertionError("no error")
    exe = tmp_path / "arducopter"
    exe.write_text("#!/bin/sh\n")
    try:
        ArduPilotSetup.resolve(exe, None, {})
    except ArduPilotError as err:
        assert "not executable" in str(err)
    exe.chmod(0o755)
    try:
        ArduPilotSetup.resolve(exe, None, {})
    except ArduPilotError as err:
        assert str(tmp_path / "copter.parm") in str(err) and "--arducopter-defaults" in str(err)
    (tmp_path / "copter.parm").write_text("FS_THR_ENABLE 1\n")
    setup = ArduPilotSetup.resolve(None, None, {"UAV_ARDUCOPTER": str(exe)})
    assert setup.binary == exe and setup.defaults == tmp_path / "copter.parm"


@pytest.mark.parametrize("event, action", [
    ('action = "vehicle-link"\nuav = 1\nstate = "cut"', "vehicle-link"),
    ('action = "battery"\nuav = 1\nremaining_pct = 14', "battery"),  # before: failed mid-run, "sitl" unreachable
    ('action = "gps-degrade"\nuav = 1\neph_m = 8.0', "gps-degrade"),
])
def test_a_uav_sitl_control_event_is_refused_by_name_with_arducopter(tmp_path: Path, event: str, action: str) -> None:
    text = (ROOT / "configs" / "ardupilot-3uav.toml").read_text()
    path = tmp_path / "s.toml"
    path.write_text(text + f'\n[[events]]\nat_s = 25\n{event}\n')
    exe = tmp_path / "arducopter"
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    (tmp_path / "copter.parm").write_text("")
    with pytest.raises(LaunchError, match=rf"{action}.*25.*uav-sitl"):
        RealRun(load_scenario(path), tmp_path / "run", 1, arducopter=ArduPilotSetup.resolve(exe, None, {}))


def test_uav_launch_exits_2_naming_a_missing_binary(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = launch([str(ROOT / "configs" / "ardupilot-3uav.toml"), "--autopilot", "arducopter",
                 "--arducopter", str(tmp_path / "arducopter"), "--out", str(tmp_path / "run")])
    assert rc == 2 and f"{tmp_path / 'arducopter'}: no such file" in capsys.readouterr().err
    assert launch([str(ROOT / "configs" / "ardupilot-3uav.toml"), "--autopilot", "arducopter", "--virtual"]) == 2


def test_every_serial_port_of_an_instance_is_free_not_only_its_base(monkeypatch: pytest.MonkeyPatch) -> None:
    """The firmware binds SERIAL0, SERIAL1 (+2) and SERIAL2 (+3) and exits if one is taken."""
    import socket

    from launcher import ardupilot

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        held = probe.getsockname()[1]
    holder = socket.socket()
    holder.bind(("127.0.0.1", held))
    holder.listen()
    try:
        blocked = held - 10 - 3  # the second instance's SERIAL2 is the held port
        picks = iter([blocked] + [blocked + 200 + 40 * k for k in range(50)])  # then blocks clear of it
        monkeypatch.setattr(ardupilot.random, "randrange", lambda a, b: next(picks))
        taken: set[int] = set()
        base = ardupilot._free_serial_block(2, taken)
        assert base != blocked and held not in taken
        assert {base, base + 2, base + 3, base + 10, base + 12, base + 13} <= taken
    finally:
        holder.close()


def _arducopter_run(tmp_path: Path) -> Path:
    run = tmp_path / "run"
    run.mkdir()
    (run / "control.json").write_text(json.dumps({"arducopter": {"binary": "arducopter"}, "uavs": [1, 2, 3]}))
    return run


@pytest.mark.parametrize("argv", [["battery", "14", "2"], ["vehicle-link", "cut", "2"], ["gps-degrade", "2", "--eph", "8"]])
def test_uav_fault_refuses_a_sitl_control_on_an_arducopter_run(tmp_path: Path, argv: list[str],
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    """Before: sent to uav-sitl's default control address, another swarm's if one listened there."""
    run = _arducopter_run(tmp_path)
    assert fault_main(["--run", str(run), *argv]) == 2
    err = capsys.readouterr().err
    assert f"{argv[0]}: a control of uav-sitl" in err and "ArduCopter SITL" in err


def test_uav_fault_sends_a_pilots_switch_on_an_arducopter_run_to_the_launcher() -> None:
    e = RcModeEvent(at_s=0, action="rc-mode", uav=2, mode="LOITER")
    assert fault_request(e, {2: 2}, arducopter=True) == ("launcher", {"op": "rc_mode", "uav": 2, "mode": "LOITER"})
    assert fault_request(e, {2: 2}, arducopter=False) == ("sitl", {"op": "rc_mode", "uav": 2, "mode": "LOITER"})


def test_the_launchers_rc_mode_names_a_bad_uav_mode_or_vehicle(tmp_path: Path) -> None:
    exe = tmp_path / "arducopter"
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    (tmp_path / "copter.parm").write_text("")
    run = RealRun(load_scenario(ROOT / "configs" / "rc-loiter-ardupilot-3uav.toml"), tmp_path / "run", 1,
                  arducopter=ArduPilotSetup.resolve(exe, None, {}))
    for req, fragment in (({"uav": 9, "mode": "LOITER"}, "unknown UAV 9"),
                          ({"uav": 2, "mode": "ACRO"}, "mode 'ACRO' (expected one of GUIDED, LOITER"),
                          ({"uav": 2, "mode": "LOITER"}, "no vehicle with system ID 2")):  # not started: no tap
        with pytest.raises(ValueError, match=re.escape(fragment)):
            run._control_request({"op": "rc_mode", **req})
