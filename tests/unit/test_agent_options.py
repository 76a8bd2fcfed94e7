"""uav-agent command-line and mission-file errors: one clear line each, exit code 2.

In-process, through ``agent.cli.main``, the console script's body: no process is started,
and nothing is opened but the files named on the command line.
tests/integration/test_agent_cli.py runs the installed script itself.
"""
from __future__ import annotations

from pathlib import Path

import pytest

from agent.cli import main

GOOD = """
duration_s = 60
[mission]
altitude_m = 20.0
[[targets]]
id = 0
priority = 1
points = [[40, 0]]
[[uavs]]
id = 514
home = [0, 0]
target = 0
"""



def run(tmp_path: Path, capsys: pytest.CaptureFixture[str], *args: str, mission: str | None = GOOD) -> tuple[int, str]:
    """main()'s exit code (argparse's own errors exit) and what it wrote to stderr."""
    base = ["--id", "514", "--mavlink", "tcp:127.0.0.1:9", "--mission", str(tmp_path / "m.toml")]
    if mission is not None:
        (tmp_path / "m.toml").write_text(mission)
    try:
        code = main([*base, *args])  # later options override the defaults above
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    return code, capsys.readouterr().err


@pytest.mark.parametrize(
    "args, expected",
    [
        (["--id", "abc"], "--id: 'abc' is not an integer"),
        (["--id", "70000"], "--id: 70000 out of range"),
        (["--id", "99"], "field 'uavs': no entry with id 99"),
        (["--mavlink", "serial"], "--mavlink: 'serial': not a connection string"),
        (["--mavlink", "tcp:127.0.0.1"], "--mavlink: 'tcp:127.0.0.1': expected tcp:HOST:PORT"),
        (["--mavlink", "/dev/ttyUSB0,1234"], "unsupported baud rate 1234"),
        (["--peers", "127.255.255.255"], "--peers: peer '127.255.255.255': expected HOST:PORT"),
        (["--peers", "not_an_ip:47000"], "is not an IPv4 address or a host name"),
        (["--peers", "127.0.0.1:47100,127.0.0.1:47101"], "--bind: unicast peers need HOST:PORT"),
        (["--bind", "127.0.0.1:x"], "port 'x' is not a number"),
        (["--status", "127.0.0.1"], "status address '127.0.0.1': expected HOST:PORT"),
        (["--key-file", "/nonexistent/key"], "--key-file /nonexistent/key: cannot read"),
        (["--clock-wait", "-1"], "--clock-wait: must not be negative"),
        (["--accept-from", "300.1.2.3/8"], "--accept-from"),
        (["--log-format", "xml"], "invalid choice: 'xml'"),
        (["--log-level", "loud"], "invalid choice: 'loud'"),
        (["--log-file", "/nonexistent/dir/agent.log"], "--log-file /nonexistent/dir/agent.log: cannot open"),
    ],
)
def test_cli_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], expected: str) -> None:
    code, err = run(tmp_path, capsys, *args)
    assert code == 2, err
    assert expected in err


def test_missing_required_option(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--id", "514"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--mavlink" in err and "--mission" in err


@pytest.mark.parametrize(
    "mission, expected",
    [
        (None, "file not found"),
        ("this is = = not toml", "not valid TOML"),
        (GOOD.replace("altitude_m = 20.0", "altitude_m = -5"), "field 'mission.altitude_m'"),
        (GOOD.replace("priority = 1", 'priority = "high"'), "field 'targets.0.priority'"),
        (GOOD + "\n[protocol]\nheartbeat_period_s = 0\n", "field 'protocol.heartbeat_period_s'"),
        (GOOD + "\n[protocol]\nheartbeat_perod_s = 1\n", "field 'protocol.heartbeat_perod_s'"),
        (GOOD.replace("target = 0", "target = 7"), "unknown target 7"),
    ],
)
def test_mission_file_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str], mission: str | None, expected: str) -> None:
    code, err = run(tmp_path, capsys, mission=mission)
    assert code == 2, err
    assert str(tmp_path / "m.toml") in err  # the file is named
    assert expected in err
