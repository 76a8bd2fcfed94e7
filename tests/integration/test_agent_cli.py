"""The installed uav-agent script: exit code 2 and one line for a usage error, --help, and the
imports it keeps out of the agent process. The error messages themselves are checked
in-process by tests/unit/test_agent_options.py.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration

BIN = Path(sys.executable).parent


def test_a_usage_error_is_one_line_and_exit_2(tmp_path: Path) -> None:
    r = subprocess.run([str(BIN / "uav-agent"), "--id", "abc", "--mavlink", "tcp:127.0.0.1:9", "--mission", str(tmp_path / "m.toml")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert r.stderr == "uav-agent: error: --id: 'abc' is not an integer\n"


def test_missing_required_option() -> None:
    r = subprocess.run([str(BIN / "uav-agent"), "--id", "514"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "--mavlink" in r.stderr and "--mission" in r.stderr and "Traceback" not in r.stderr


def test_help() -> None:
    r = subprocess.run([str(BIN / "uav-agent"), "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0
    for opt in ("--id", "--mavlink", "--mission", "--bind", "--peers", "--key-file", "--log-format", "--log-level", "--status"):
        assert opt in r.stdout


def test_agent_process_leaves_rich_and_fastcrc_out() -> None:
    """The console script keeps the launcher's and the simulator's accelerators out of the agent."""
    code = ("import sys; from agent import cli; cli._lean_imports(); import agent.daemon, structlog; "
            "from pymavlink.dialects.v20 import ardupilotmega as m; "
            "print(sys.modules.get('rich') is None, sys.modules.get('fastcrc') is None, m.mcrf4xx is None)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.split() == ["True", "True", "True"]
