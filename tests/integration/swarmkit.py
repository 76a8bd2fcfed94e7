"""Helpers for tests that run real uav-sitl and uav-agent processes on loopback."""
from __future__ import annotations

import contextlib
import json
import random
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import free_udp_port


def port_is_free(port: int, kind: int = socket.SOCK_STREAM) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_port_block(n: int, step: int = 10, kind: int = socket.SOCK_STREAM) -> int:
    """A base port b with b, b+step, ... all free (other test runs share this machine)."""
    for _ in range(200):
        base = random.randrange(20000, 60000 - n * step)
        if all(port_is_free(base + i * step, kind) for i in range(n)):
            return base
    raise RuntimeError("no free port block")


def query(port: int, op: str = "status", timeout: float = 1.0) -> dict | None:
    """One request to an agent's JSON status socket; None if it does not answer."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(timeout)
        try:
            s.sendto(json.dumps({"op": op}).encode(), ("127.0.0.1", port))
            return json.loads(s.recvfrom(65536)[0])
        except (OSError, ValueError):
            return None


def poll(pred, timeout: float, what: str, procs=(), every: float = 0.1):
    """Wait for pred() to be truthy; fail at once if one of ``procs`` died."""
    deadline = time.monotonic() + timeout
    while True:
        for p in procs:
            if p.poll() is not None:
                raise AssertionError(f"{what}: process {p.args[:3]} exited with {p.returncode}")
        value = pred()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not reached in {timeout} s")
        time.sleep(every)


def protocol_events(path: Path) -> list[dict]:
    """The protocol events of an agent's JSON log."""
    out = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if rec.get("src") == "protocol":
            out.append(rec)
    return out


BIN = Path(sys.executable).parent


@contextlib.contextmanager
def run_swarm(tmp_path: Path, mission: Path, ids: list[int], homes: list[tuple[float, float]],
              sitl_args: list[str] = (), agent_args: list[str] = (), agent_stderr=subprocess.DEVNULL):
    """uav-sitl with one vehicle per UAV and one uav-agent each, over loopback broadcast.

    Yields a dict with the processes, each agent's status port and log path, the heartbeat
    port and the sitl's base port; stops everything (SIGCONT first, for stopped agents).
    """
    if shutil.which("uav-sitl", path=str(BIN)) is None:
        pytest.skip("uav-sitl is not installed")
    base = free_port_block(len(ids))
    hb_port = free_udp_port()
    with open(tmp_path / "sitl.log", "w") as sitl_log:  # the child writes to its own copy of the descriptor
        sitl = subprocess.Popen(
            [str(BIN / "uav-sitl"), "--count", str(len(ids)), "--ids", ",".join(str(i + 1) for i in range(len(ids))),
             "--homes", ";".join(f"{x},{y}" for x, y in homes), "--origin", "1.2966,103.7764,0",
             "--boot-delay", "1", "--base-port", str(base), "--no-udp", "--control", "off",
             "--param", "FS_GCS_ENABLE=0", *sitl_args],
            stdout=subprocess.DEVNULL, stderr=sitl_log,
        )
    agents: dict[int, subprocess.Popen] = {}
    status: dict[int, int] = {}
    logs: dict[int, Path] = {}
    try:
        poll(lambda: not port_is_free(base + 10 * (len(ids) - 1), socket.SOCK_STREAM), 30, "sitl listening", [sitl])
        for i, uid in enumerate(ids):
            status[uid] = free_udp_port()
            logs[uid] = tmp_path / f"agent-{uid}.log"
            agents[uid] = subprocess.Popen(
                [str(BIN / "uav-agent"), "--id", str(uid), "--mavlink", f"tcp:127.0.0.1:{base + 10 * i}",
                 "--mission", str(mission), "--peers", f"127.255.255.255:{hb_port}", "--bind", "127.0.0.1",
                 "--status", f"127.0.0.1:{status[uid]}", "--log-format", "json", "--log-file", str(logs[uid]),
                 *agent_args],
                stdout=subprocess.DEVNULL, stderr=agent_stderr,
            )
        yield {"agents": agents, "status": status, "logs": logs, "sitl": sitl, "hb_port": hb_port, "base": base, "tmp": tmp_path}
    finally:
        for p in agents.values():
            if p.poll() is None:
                p.send_signal(signal.SIGCONT)
                p.terminate()
        _reap(agents.values())
        sitl.terminate()
        _reap([sitl])


def _reap(procs) -> None:
    for p in procs:
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def launch_on_arducopter(tmp_path_factory: pytest.TempPathFactory, scenario: Path, name: str) -> Path:
    """One `uav-launch --autopilot arducopter` run of ``scenario`` on the binary in
    $UAV_ARDUCOPTER, for a test module to share: its run directory (skipped, saying why, when
    the variable is not set)."""
    import os

    binary = os.environ.get("UAV_ARDUCOPTER", "").strip()
    if not binary:
        pytest.skip("UAV_ARDUCOPTER is not set: no ArduCopter SITL binary to fly (docs/ardupilot.md)")
    out = tmp_path_factory.mktemp(name) / "run"
    r = subprocess.run([str(BIN / "uav-launch"), str(scenario), "--autopilot", "arducopter", "--arducopter", binary,
                        "--out", str(out), "--no-plots"], capture_output=True, text=True, timeout=420)
    assert r.returncode == 0, f"uav-launch with ArduCopter {binary} exited {r.returncode}:\n" + r.stdout[-3000:] + r.stderr[-3000:]
    return out


def run_events(run_dir: Path) -> list[dict]:
    """A run directory's events.jsonl."""
    return [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]
