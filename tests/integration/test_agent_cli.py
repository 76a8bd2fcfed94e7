"""uav-agent command-line and mission-file errors: one clear line each, exit code 2."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration

BIN = Path(sys.executable).parent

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


def run(tmp_path: Path, *args: str, mission: str | None = GOOD) -> subprocess.CompletedProcess:
    base = ["--id", "514", "--mavlink", "tcp:127.0.0.1:9", "--mission", str(tmp_path / "m.toml")]
    if mission is not None:
        (tmp_path / "m.toml").write_text(mission)
    # later options override the defaults above
    return subprocess.run([str(BIN / "uav-agent"), *base, *args], capture_output=True, text=True, timeout=60)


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
        (["--peers", "not-an-ip:47000"], "is not an IPv4 address"),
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
def test_cli_errors(tmp_path: Path, args: list[str], expected: str) -> None:
    r = run(tmp_path, *args)
    assert r.returncode == 2, r.stderr
    assert expected in r.stderr
    assert "Traceback" not in r.stderr


def test_missing_required_option(tmp_path: Path) -> None:
    r = subprocess.run([str(BIN / "uav-agent"), "--id", "514"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "--mavlink" in r.stderr and "--mission" in r.stderr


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
def test_mission_file_errors(tmp_path: Path, mission: str | None, expected: str) -> None:
    r = run(tmp_path, mission=mission)
    assert r.returncode == 2, r.stderr
    assert str(tmp_path / "m.toml") in r.stderr  # the file is named
    assert expected in r.stderr
    assert "Traceback" not in r.stderr


def test_help(tmp_path: Path) -> None:
    r = subprocess.run([str(BIN / "uav-agent"), "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0
    for opt in ("--id", "--mavlink", "--mission", "--bind", "--peers", "--key-file", "--log-format", "--log-level", "--status"):
        assert opt in r.stdout


def test_agent_process_leaves_rich_and_fastcrc_out():
    """The console script keeps the launcher's and the simulator's accelerators out of the agent."""
    code = ("import sys; from agent import cli; cli._lean_imports(); import agent.daemon, structlog; "
            "from pymavlink.dialects.v20 import ardupilotmega as m; "
            "print(sys.modules.get('rich') is None, sys.modules.get('fastcrc') is None, m.mcrf4xx is None)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.split() == ["True", "True", "True"]
