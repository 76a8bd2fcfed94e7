"""Companion-computer faults with real processes: SIGSTOP/SIGCONT and SIGKILL plus restart.

Each test flies configs/quick.toml's swarm (four uav-agent processes on uav-sitl) under
uav-launch. The freeze goes through ``uav-fault --run RUN freeze 2`` and the launcher's
control socket; the crash is a scenario event. What is checked is the processes' own state
(/proc), the peers' status sockets and the run's events, never a model of them.
"""
from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from launcher.control import LauncherControl
from mavkit.control_auth import SimpleKeys, signed_now
from sitl.control import request_sync

pytestmark = [pytest.mark.integration, pytest.mark.slow(45)]
BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parents[2]


def scenario(tmp_path: Path, duration_s: int, events: str = "") -> Path:
    """quick.toml without its faults, ``duration_s`` long, with ``events`` (TOML) instead."""
    head = (ROOT / "configs" / "quick.toml").read_text().partition("[[events]]")[0]
    head = re.sub(r"^duration_s\s*=.*$", f"duration_s = {duration_s}", head, flags=re.M)
    path = tmp_path / "scenario.toml"
    path.write_text(head + events)
    return path


def agent_status(run: Path, uav: int) -> dict | None:
    info = json.loads((run / "control.json").read_text())
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(0.3)
        try:
            s.sendto(b'{"op":"status"}', ("127.0.0.1", info["agents"][str(uav)]["status"][1]))
            return json.loads(s.recvfrom(65536)[0])
        except OSError:
            return None


def launcher(run: Path) -> dict:
    info = json.loads((run / "control.json").read_text())
    host, port = info["launcher"]["control"]
    return request_sync(host, port, {"op": "status"}, timeout=3.0)


def sitl_vehicle(run: Path, uav: int) -> dict:
    info = json.loads((run / "control.json").read_text())
    host, port = info["sitl"]["control"]
    st = request_sync(host, port, {"op": "status"}, timeout=3.0)
    return next(v for v in st["vehicles"] if v["sysid"] == info["sysids"][str(uav)])


def proc_state(pid: int) -> str:
    """The kernel's run state of a process: 'T' when stopped by a signal."""
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]


def poll(pred, timeout: float, what: str, proc: subprocess.Popen, every: float = 0.2):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"uav-launch exited: {proc.communicate()}"
        value = pred()
        if value:
            return value
        time.sleep(every)
    raise AssertionError(f"{what}: not within {timeout} s")


def launch(path: Path, run: Path) -> subprocess.Popen:
    return subprocess.Popen([str(BIN / "uav-launch"), str(path), "--out", str(run), "--no-plots"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()


def test_uav_fault_freezes_and_thaws_a_real_agent(tmp_path):
    run = tmp_path / "run"
    proc = launch(scenario(tmp_path, 120), run)
    try:
        poll(lambda: (run / "control.json").exists() and all(agent_status(run, u) for u in (1, 2, 3, 4)), 40, "agents up", proc)
        pid = int(launcher(run)["pids"]["2"])
        done = subprocess.run([str(BIN / "uav-fault"), "--run", str(run), "freeze", "2"], capture_output=True, text=True, timeout=20)
        assert done.returncode == 0, done.stderr
        assert proc_state(pid) == "T" and launcher(run)["frozen"] == [2]
        assert agent_status(run, 2) is None  # a stopped process answers nothing
        poll(lambda: all(2 in (agent_status(run, u) or {}).get("lost", []) for u in (1, 3, 4)), 15, "peers lose 2", proc)
        done = subprocess.run([str(BIN / "uav-fault"), "--run", str(run), "thaw", "2"], capture_output=True, text=True, timeout=20)
        assert done.returncode == 0, done.stderr
        assert proc_state(pid) != "T" and launcher(run)["frozen"] == []
        st = poll(lambda: agent_status(run, 2), 10, "2 answers again", proc)
        assert st["uav"] == 2 and int(launcher(run)["pids"]["2"]) == pid  # the same process, its state kept
        poll(lambda: all(2 not in (agent_status(run, u) or {"lost": [2]})["lost"] for u in (1, 3, 4)), 15, "peers hear 2 again", proc)
    finally:
        stop(proc)
    records = [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines()]
    assert [r["action"] for r in records if r.get("source") == "uav-fault"] == ["freeze", "thaw"]


def test_a_crashed_agent_is_killed_and_started_again_on_its_flying_vehicle(tmp_path):
    events = '[[events]]\nat_s = 8\naction = "crash"\nuav = 2\nrestart_after_s = 4\n'
    run = tmp_path / "run"
    proc = launch(scenario(tmp_path, 24, events), run)
    try:
        poll(lambda: (run / "control.json").exists() and agent_status(run, 2), 40, "agent 2 up", proc)
        first = int(launcher(run)["pids"]["2"])
        poll(lambda: launcher(run)["crashed"] == [2], 30, "2 crashed", proc)
        assert not Path(f"/proc/{first}").exists() or proc_state(first) == "Z"
        poll(lambda: launcher(run)["crashed"] == [], 10, "2 restarted", proc)
        second = int(launcher(run)["pids"]["2"])
        assert second != first
        st = poll(lambda: (agent_status(run, 2) or {}).get("vehicle", {}).get("armed") and agent_status(run, 2), 15,
                  "the new agent finds its vehicle armed", proc)
        assert st["uav"] == 2
        assert not sitl_vehicle(run, 2)["landed"]  # still in the air: the new agent flies it on, no new take-off
        proc.communicate(timeout=60)
    finally:
        stop(proc)
    records = [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines()]
    faults = [(r["action"], r.get("uav")) for r in records if r.get("kind") == "fault"]
    assert ("crash", 2) in faults and ("restart", 2) in faults
    crash_t = next(r["t"] for r in records if r.get("action") == "crash")
    restart_t = next(r["t"] for r in records if r.get("action") == "restart")
    assert 3.9 <= restart_t - crash_t <= 5.0
    assert any(r["uav"] == 1 and r.get("kind") == "lost" and r.get("subject") == 2 for r in records)



def test_the_launcher_control_refuses_unsigned_and_replayed_faults() -> None:
    """A freeze without the run's swarm-key tag, or a signed one sent twice, changes nothing;
    reading (ping, status) stays open."""
    key = bytes(range(1, 33))
    control = LauncherControl("127.0.0.1", 0, {1: key})
    control.start()
    served: list[dict] = []
    stop = threading.Event()

    def loop() -> None:  # the launcher's loop, carrying requests out
        while not stop.is_set():
            control.serve(lambda r: served.append(r) or {"ok": True})
            stop.wait(0.02)

    def ask(req: dict) -> dict:
        with socket.create_connection(control.address, timeout=5) as s:
            s.sendall(json.dumps(req).encode() + b"\n")
            return json.loads(s.makefile().readline())

    server_loop = threading.Thread(target=loop, daemon=True)
    server_loop.start()
    try:
        assert ask({"op": "ping"})["ok"]
        unsigned = ask({"op": "freeze", "uav": 2})
        assert not unsigned["ok"] and "refused" in unsigned["error"]
        signed = signed_now(SimpleKeys(1, {1: key}), {"op": "freeze", "uav": 2})
        assert ask(signed)["ok"]
        again = ask(signed)
        assert not again["ok"] and "replay" in again["error"]
        assert [r["op"] for r in served] == ["ping", "freeze"]
        assert control.gate.status() == {"signed": True, "refused_unsigned": 1, "refused_replay": 1}
    finally:
        stop.set()
        server_loop.join(2)
        control.close()
