"""uav-launch leaves nothing behind: no child process and no bound port, however the run ends.

Three endings of a short real-mode run (two UAVs): the scenario's normal end, Ctrl-C
(SIGINT) to uav-launch in the middle of the run, and a child that crashes (SIGKILL to one
agent). After each, no process whose command line names the run directory may remain, and
every port in the run's control.json can be bound again.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration
BIN = Path(sys.executable).parent

SCENARIO = """
name = "cleanup"
duration_s = {duration}
seed = 1

[mission]
altitude_m = 10.0

[protocol]
heartbeat_period_s = 0.5
control_period_s = 0.1
safe_altitude_m = 25.0
cruise_speed_mps = 5.0

[[targets]]
id = 0
priority = 1
points = [[0, 40]]

[[targets]]
id = 1
priority = 3
points = [[40, 40]]

[[uavs]]
id = 1
home = [0, 0]
target = 0

[[uavs]]
id = 2
home = [40, 0]
target = 1
"""


def children_of(run: Path) -> list[str]:
    """Command lines of live processes that name the run directory (our children do)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (d / "stat").read_text().split(")")[-1].split()[0]
        except OSError:
            continue
        if str(run) in cmd and state != "Z":
            out.append(f"{d.name}: {cmd}")
    return out


def ports_of(run: Path) -> list[tuple[int, int]]:
    """(port, socket type) of everything the run listened on."""
    info = json.loads((run / "control.json").read_text())
    tcp = [info["sitl"]["control"][1], info["medium"]["control"][1]]
    tcp += [info["sitl"]["base_port"] + 10 * i for i in range(len(info["uavs"]))]
    udp = [info["medium"]["listen"][1]]
    udp += [p for a in info["agents"].values() for p in (a["heartbeat"][1], a["status"][1])]
    return [(p, socket.SOCK_STREAM) for p in tcp] + [(p, socket.SOCK_DGRAM) for p in udp]


def assert_clean(run: Path) -> None:
    deadline = time.monotonic() + 10
    while (left := children_of(run)) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not left, left
    for port, kind in ports_of(run):
        with socket.socket(socket.AF_INET, kind) as s:
            if kind == socket.SOCK_STREAM:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TIME_WAIT is not a bound port
            s.bind(("127.0.0.1", port))


def agent_status(run: Path, uav: int) -> dict | None:
    info = json.loads((run / "control.json").read_text())
    port = info["agents"][str(uav)]["status"][1]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(0.5)
        try:
            s.sendto(b'{"op":"status"}', ("127.0.0.1", port))
            return json.loads(s.recvfrom(65536)[0])
        except OSError:
            return None


def start(tmp_path: Path, duration: float) -> tuple[subprocess.Popen, Path]:
    scn = tmp_path / "cleanup.toml"
    scn.write_text(SCENARIO.format(duration=duration))
    run = tmp_path / "run"
    proc = subprocess.Popen([str(BIN / "uav-launch"), str(scn), "--out", str(run), "--no-plots"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return proc, run


def wait_flying(proc: subprocess.Popen, run: Path, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        if (run / "control.json").exists():
            st = [agent_status(run, u) for u in (1, 2)]
            if all(s and s.get("mode") in ("TRANSIT", "ON_TARGET") for s in st):
                return
        time.sleep(0.3)
    raise AssertionError("agents not flying")


@pytest.mark.slow(20)  # a 12 s scenario
def test_normal_end_leaves_nothing(tmp_path: Path) -> None:
    proc, run = start(tmp_path, 12)
    _out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert "uav-launch: t=" in err  # without a terminal the live view logs lines
    summary = json.loads((run / "summary.json").read_text())
    assert summary["mode"] == "real" and summary["violations"] == []
    assert (run / "agent-1.log").stat().st_size > 0 and (run / "tlogs" / "vehicle-1.tlog").stat().st_size > 0
    assert_clean(run)


@pytest.mark.slow(10)
def test_sigint_mid_run_leaves_nothing(tmp_path: Path) -> None:
    proc, run = start(tmp_path, 300)
    try:
        wait_flying(proc, run)
        assert children_of(run), "children should be running"
        proc.send_signal(signal.SIGINT)
        _out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted" in err
    assert (run / "summary.json").exists()  # the partial run is written
    assert_clean(run)


@pytest.mark.slow(10)
def test_crashed_child_stops_the_run(tmp_path: Path) -> None:
    proc, run = start(tmp_path, 300)
    try:
        wait_flying(proc, run)
        pid = agent_status(run, 2)["daemon"]["pid"]
        os.kill(pid, signal.SIGKILL)
        _out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1
    assert "uav-agent 2" in err and "exited" in err
    assert_clean(run)


def test_live_view_on_a_terminal() -> None:
    import io

    from launcher.live import LiveView

    buf = io.StringIO()
    with LiveView("demo", 60, stream=buf, force_terminal=True) as view:
        st = {"mode": "ON_TARGET", "target": 0, "want": 1, "cost": 1.5, "lost": [2], "vehicle_link": False, "cut_off": False}
        view.update(10, [1, 2, 3], {1: st, 2: None}, {"cut": [2], "partition": None})
        view.log("t=10.0s cut uav=2")
    text = buf.getvalue()
    for word in ("ON_TARGET", "T0", "T1", "1.5", "radio CUT", "vehicle DOWN", "(no reply)", "(not running)", "10/60 s", "cut uav=2"):
        assert word in text, word


@pytest.mark.slow(45)  # a 40 s scenario
def test_insert_starts_the_agent_at_its_time(tmp_path: Path) -> None:
    """A UAV with an ``insert`` event gets its agent process only then, and takes the free target."""
    # inserted at 5 s, the agent holds the free target about 12 s later: 40 s leave a loaded
    # machine (a slow process start) room before the run ends
    text = SCENARIO.format(duration=40).replace("[[uavs]]\nid = 2\nhome = [40, 0]\ntarget = 1\n", "")
    text += '\n[[uavs]]\nid = 2\nhome = [40, 0]\n\n[[events]]\nat_s = 5\naction = "insert"\nuav = 2\n'
    scn = tmp_path / "insert.toml"
    scn.write_text(text)
    run = tmp_path / "run"
    r = subprocess.run([str(BIN / "uav-launch"), str(scn), "--out", str(run), "--no-plots"], capture_output=True, text=True, timeout=150)
    assert r.returncode == 0, r.stderr
    from launcher.rundir import read_run

    summary, events, telemetry = read_run(run)
    ins = [e for e in events if e["kind"] == "fault" and e["action"] == "insert"]
    assert len(ins) == 1 and ins[0]["uav"] == 2 and abs(ins[0]["t"] - 5) < 0.5
    first = min(row[0] for row in telemetry if row[1] == 2)
    assert first >= 4.9  # stamped with the sitl clock, a few ms behind the wall clock
    assert min(e["t"] for e in events if e.get("uav") == 2 and e["kind"] != "fault") > 5
    assert summary["final_assignment"] == {"0": 1, "1": 2}
    assert_clean(run)


@pytest.mark.slow(10)
def test_sigkill_of_the_launcher_leaves_nothing(tmp_path: Path) -> None:
    """Even a launcher killed outright (no finally block runs) takes its children with it."""
    if not sys.platform.startswith("linux"):
        pytest.skip("parent-death signal is Linux only")
    proc, run = start(tmp_path, 300)
    try:
        wait_flying(proc, run)
        proc.kill()
        proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert_clean(run)
