"""A ground station watches a running uav-launch swarm through the advertised GCS port.

pymavlink plays the GCS: it listens where ``--gcs`` points (a free port here; 127.0.0.1:14550
by default, where QGroundControl and MAVProxy listen), as a GCS does. Every vehicle's
HEARTBEAT and position must arrive on that one port, each from its own address, and a
command sent back is obeyed only when it carries the vehicle link's signature (the run's
vehicle.key), as the agents' own commands must.
"""
from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavkit.geo import Origin
from mavkit.keyfile import load_single_key
from mavkit.signing import enable_mavlink_signing
from tests.conftest import free_udp_port

pytestmark = [pytest.mark.integration, pytest.mark.slow(40)]
BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parents[2]
PARAM_INDEX = 3
SYSIDS = (1, 2, 3, 4)  # configs/quick.toml's UAVs 1..4 fly system IDs 1..4


class Gcs:
    """A UDP port a ground station listens on, decoding each sender's frames apart."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.2)
        self.parsers: dict[tuple[str, int], mavlink.MAVLink] = {}
        self.address: dict[int, tuple[str, int]] = {}  # system ID -> where its stream comes from
        self.heartbeats: set[int] = set()
        self.positions: dict[int, tuple[float, float]] = {}  # system ID -> lat, lon (after the fix)

    def read(self, seconds: float) -> list[mavlink.MAVLink_message]:
        got = []
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            try:
                data, addr = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            parser = self.parsers.setdefault(addr, mavlink.MAVLink(None))
            parser.robust_parsing = True
            for m in parser.parse_buffer(data) or []:
                if m.get_type() == "BAD_DATA":
                    continue
                sysid = m.get_srcSystem()
                self.address[sysid] = addr
                if m.get_type() == "HEARTBEAT":
                    self.heartbeats.add(sysid)
                elif m.get_type() == "GLOBAL_POSITION_INT" and m.lat != 0:
                    self.positions[sysid] = (m.lat / 1e7, m.lon / 1e7)
                got.append(m)
        return got

    def param_reply(self, sender: mavlink.MAVLink, sysid: int, seconds: float = 3.0) -> bool:
        """Ask vehicle ``sysid`` for its parameter by index; whether that PARAM_VALUE came back.
        (By index: the agent reads its parameters by name, and every client sees those replies.)"""
        frame = sender.param_request_read_encode(sysid, 1, b"", PARAM_INDEX).pack(sender)
        self.sock.sendto(frame, self.address[sysid])
        return any(m.get_type() == "PARAM_VALUE" and m.get_srcSystem() == sysid and m.param_index == PARAM_INDEX
                   for m in self.read(seconds))


class Launch:
    """A uav-launch run of quick.toml's swarm streaming to a GCS port, its stderr read as it comes."""

    def __init__(self, tmp_path: Path) -> None:
        self.port = free_udp_port()
        self.gcs = Gcs(self.port)
        self.run = tmp_path / "run"
        scenario = tmp_path / "live.toml"  # quick.toml without its events, long enough for a loaded machine
        head = (ROOT / "configs" / "quick.toml").read_text().partition("[[events]]")[0]
        scenario.write_text(re.sub(r"^duration_s\s*=.*$", "duration_s = 400", head, flags=re.M))
        self.proc = subprocess.Popen([str(BIN / "uav-launch"), str(scenario), "--out", str(self.run),
                                      "--no-plots", "--gcs", f"127.0.0.1:{self.port}"],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.lines.append(line)

    def until(self, pred, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not pred():
            assert self.proc.poll() is None, "".join(self.lines)
            assert time.monotonic() < deadline, f"{what}: not within {timeout} s; launcher said: {''.join(self.lines[-20:])}"
            self.gcs.read(0.3)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._reader.join(5)
        self.gcs.sock.close()


@pytest.fixture(scope="module")
def launch(tmp_path_factory) -> Iterator[Launch]:
    run = Launch(tmp_path_factory.mktemp("gcs"))
    try:
        run.until(lambda: (run.run / "control.json").exists(), 60, "control.json")
        yield run
    finally:
        run.stop()


def test_a_gcs_on_the_advertised_port_sees_every_vehicle_and_commands_only_when_signed(launch: Launch) -> None:
    gcs = launch.gcs
    launch.until(lambda: gcs.heartbeats >= set(SYSIDS) and set(gcs.positions) >= set(SYSIDS), 60,
                 "every vehicle's HEARTBEAT and position")
    assert len({gcs.address[s] for s in SYSIDS}) == len(SYSIDS)  # one stream per vehicle, all on one port
    origin = Origin(1.2966, 103.7764, 0.0)  # quick.toml's (the default) origin
    for s in SYSIDS:
        x, y, _ = origin.to_local(*gcs.positions[s], 0.0)
        assert abs(x) < 200 and abs(y) < 200, (s, x, y)  # near the scenario's homes and targets
    info = json.loads((launch.run / "control.json").read_text())
    assert info["gcs"]["udp"] == ["127.0.0.1", launch.port]
    assert any(f"MAVLink for a ground station: UDP 127.0.0.1:{launch.port}, system IDs 1,2,3,4" in line
               for line in launch.lines)

    unsigned = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    assert not gcs.param_reply(unsigned, 1)  # refused: the vehicle link is signed
    signed = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    enable_mavlink_signing(signed, load_single_key(launch.run / "vehicle.key"), link_id=7)
    assert gcs.param_reply(signed, 1)


def test_uav_fault_actions_appear_in_the_launchers_event_lines(launch: Launch) -> None:
    """Only the scenario's own events scrolled; a fault from uav-fault went unseen in the live view."""
    r = subprocess.run([str(BIN / "uav-fault"), "--run", str(launch.run), "latency", "30ms", "--uav", "3"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    launch.until(lambda: any("latency" in line and "uav=3" in line and "(uav-fault)" in line for line in launch.lines),
                 60, "the launcher's event line of the uav-fault latency")  # generous: the machine may be loaded
