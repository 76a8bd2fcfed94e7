"""A real uav-agent process against vehicles that misbehave, and its status socket, SIGUSR1
and shutdown.

The misbehaving vehicles are a small in-test autopilot on a real TCP socket speaking real
MAVLink bytes: ready to fly (3D fix, EKF flags), but it refuses to arm (DENIED, with a
PreArm STATUSTEXT) or never acknowledges the arm command.
"""
from __future__ import annotations

import contextlib
import json
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from conftest import free_udp_port
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavkit.geo import Origin
from tests.integration import swarmkit

pytestmark = pytest.mark.integration

BIN = Path(sys.executable).parent
ORIGIN = Origin(1.2966, 103.7764, 0.0)

MISSION = """
duration_s = 600
[mission]
altitude_m = 20.0
[protocol]
heartbeat_period_s = 0.5
control_period_s = 0.1
[[targets]]
id = 0
priority = 1
points = [[40, 0]]
[[uavs]]
id = 514
home = [0, 0]
target = 0
"""


class StubbornAutopilot:
    """TCP server, one client at a time; ``arm``: "deny" or "silent"."""

    def __init__(self, arm: str) -> None:
        self.arm = arm
        self.arm_requests = 0
        self.confirmations: list[int] = []
        self.srv = socket.socket()
        self.srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.srv.bind(("127.0.0.1", 0))
        self.srv.listen(1)
        self.port = self.srv.getsockname()[1]
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        self.srv.settimeout(0.2)
        while not self.stop.is_set():
            try:
                conn, _ = self.srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            with conn:
                self._session(conn)

    def _session(self, conn: socket.socket) -> None:
        out = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        conn.settimeout(0.05)
        mode = 0
        next_tx = 0.0
        params: dict[str, float] = {"BATT_CAPACITY": 5000.0}  # a vehicle with a battery monitor

        def send(msg) -> None:
            conn.sendall(msg.pack(out))
            out.seq = (out.seq + 1) % 256

        while not self.stop.is_set():
            try:
                data = conn.recv(4096)
                if not data:
                    return
            except TimeoutError:
                data = b""
            except OSError:
                return
            for m in parser.parse_buffer(data) or []:
                if m.get_type() in ("PARAM_REQUEST_READ", "PARAM_SET"):  # the failsafe set-up: a parameter store
                    params[m.param_id] = getattr(m, "param_value", params.get(m.param_id, 0.0))
                    send(out.param_value_encode(m.param_id.encode(), params[m.param_id], 9, 1, 65535))
                if m.get_type() != "COMMAND_LONG":
                    continue
                if m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
                    self.arm_requests += 1
                    self.confirmations.append(m.confirmation)
                    if self.arm == "deny":
                        send(out.statustext_encode(2, b"PreArm: Hardware safety switch"))
                        send(out.command_ack_encode(m.command, mavlink.MAV_RESULT_DENIED, 0, 0, 0, 0))
                    continue  # "silent": no ACK at all
                if m.command == mavlink.MAV_CMD_DO_SET_MODE:
                    mode = int(m.param2)
                send(out.command_ack_encode(m.command, mavlink.MAV_RESULT_ACCEPTED, 0, 0, 0, 0))
            now = time.monotonic()
            if now >= next_tx:
                next_tx = now + 0.2
                lat, lon, _alt = ORIGIN.to_global(0.0, 0.0, 0.0)
                try:
                    send(out.heartbeat_encode(2, 3, 1, mode, 3))
                    send(out.system_time_encode(int(time.time() * 1e6), 0))
                    send(out.global_position_int_encode(0, int(lat * 1e7), int(lon * 1e7), 0, 0, 0, 0, 0, 0))
                    send(out.gps_raw_int_encode(0, 3, int(lat * 1e7), int(lon * 1e7), 0, 0, 0, 0, 0, 10))
                    send(out.ekf_status_report_encode(0x37F & ~mavlink.EKF_CONST_POS_MODE, 0, 0, 0, 0, 0))
                except OSError:
                    return

    def close(self) -> None:
        self.stop.set()
        self.srv.close()
        self.thread.join(5)


def query(port: int, req: dict | bytes) -> dict | None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(1.0)
        try:
            s.sendto(req if isinstance(req, bytes) else json.dumps(req).encode(), ("127.0.0.1", port))
            return json.loads(s.recvfrom(65536)[0])
        except OSError:
            return None


def log_records(path: Path) -> list[dict]:
    out = []
    for line in path.read_text().splitlines():
        with contextlib.suppress(json.JSONDecodeError):
            out.append(json.loads(line))
    return out


def poll(pred, timeout: float, what: str, proc: subprocess.Popen):
    return swarmkit.poll(pred, timeout, what, [proc])


def start_agent(tmp_path: Path, vehicle_port: int, *extra: str):
    mission = tmp_path / "mission.toml"
    mission.write_text(MISSION)
    status = free_udp_port()
    log = tmp_path / "agent.log"
    proc = subprocess.Popen(
        [str(BIN / "uav-agent"), "--id", "514", "--mavlink", f"tcp:127.0.0.1:{vehicle_port}", "--mission", str(mission),
         "--peers", f"127.255.255.255:{free_udp_port()}", "--bind", "127.0.0.1", "--status", f"127.0.0.1:{status}",
         "--log-file", str(log), *extra],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )
    return proc, status, log


@pytest.mark.parametrize("arm", ["deny", "silent"])
def test_vehicle_that_will_not_arm(tmp_path: Path, arm: str) -> None:
    ap = StubbornAutopilot(arm)
    proc, status, log = start_agent(tmp_path, ap.port)
    try:
        poll(lambda: ap.arm_requests >= 4, 60, "arm retried", proc)
        st = query(status, {"op": "status"})
        assert st["ok"] and st["vehicle"]["phase"] == "arming" and st["vehicle"]["link"] == "up"
        recs = log_records(log)
        if arm == "deny":
            refused = [r for r in recs if r["event"] == "command_refused"]
            assert len(refused) >= 2 and refused[0]["level"] == "error"
            assert "ARM_DISARM" in refused[0]["detail"] and "DENIED" in refused[0]["detail"]
            assert "PreArm: Hardware safety switch" in refused[0]["detail"]
            assert st["vehicle"]["commands_refused"] >= 2
        else:
            assert [r for r in recs if r["event"] == "command_no_ack" and r["command"] == "ARM_DISARM"]
            failed = [r for r in recs if r["event"] == "command_failed"]
            assert failed and "not acknowledged" in failed[0]["detail"]
            assert ap.confirmations[:3] == [0, 1, 2]  # retries count the confirmation field up
            poll(lambda: query(status, {"op": "status"})["vehicle"]["command_timeouts"] >= 1, 30, "timeouts", proc)
        assert "ARM_DISARM" in st["vehicle"]["last_error"]
        assert proc.poll() is None  # no crash
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        ap.close()


def test_status_socket_sigusr1_garbage_and_shutdown(tmp_path: Path) -> None:
    ap = StubbornAutopilot("deny")
    proc, status, log = start_agent(tmp_path, ap.port, "--log-format", "json")
    try:
        st = poll(lambda: query(status, {"op": "status"}), 30, "status socket answers", proc)
        assert st["uav"] == 514 and st["daemon"]["loop"] in ("uvloop", "asyncio")
        for key in ("datagrams_in", "datagrams_out", "dropped", "dropped_oversize", "dropped_unknown_sender"):
            assert key in st["transport"]
        assert {"peers", "lost", "target", "vehicle", "clock"} <= st.keys()
        # the mission-file target is provisional until the agent has waited Δ to hear a swarm (StartGate)
        st = poll(lambda: (lambda q: q if q and q["target"] == 0 else None)(query(status, {"op": "status"})), 30,
                  "the mission-file target kept", proc)
        # garbage on the status socket gets an error reply, not a crash
        assert query(status, b"\xff\x00not json")["ok"] is False
        assert query(status, {"op": "nope"})["ok"] is False
        # garbage on the heartbeat port is dropped and counted by the core
        hb_port = int(st["transport"]["peers"].rsplit(":", 1)[1])
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
            for payload in (b"", b"\x00" * 3, b"junk" * 50, b"\xff" * 1400, b"x" * 3000):
                s.sendto(payload, ("127.255.255.255", hb_port))
        st = poll(lambda: (lambda q: q if q["transport"]["datagrams_in"] >= 4 and q["transport"]["dropped_oversize"] >= 1 else None)(
            query(status, {"op": "status"})), 20, "garbage counted", proc)
        assert sum(v for k, v in st["counters"].items() if k.startswith("dropped_")) >= 4
        proc.send_signal(signal.SIGUSR1)
        poll(lambda: any(r["event"] == "status" for r in log_records(log)), 20, "status line on SIGUSR1", proc)
        line = next(r for r in log_records(log) if r["event"] == "status")
        assert {"datagrams_in", "datagrams_out", "dropped", "peers", "lost", "target", "vehicle_link"} <= line.keys()
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(10) == 0
        elapsed = time.monotonic() - t0
        assert elapsed < 5.0, elapsed  # the daemon budgets one second; slack for a loaded machine
        assert any(r["event"] == "agent_stopped" for r in log_records(log))
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        ap.close()
