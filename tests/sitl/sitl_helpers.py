"""Start ``uav-sitl`` as a real subprocess on free ports and fly it with pymavlink."""
from __future__ import annotations

import os
import random
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mavkit.modes import CopterMode

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from sitl.control import request_sync
from tests.integration.swarmkit import port_is_free

REPO = Path(__file__).resolve().parents[2]
mavlink = mavutil.mavlink
# ArduCopter's custom_mode numbers, as the issue lists them.
MODES = {m.name: int(m) for m in (CopterMode.STABILIZE, CopterMode.GUIDED, CopterMode.LOITER, CopterMode.RTL, CopterMode.LAND, CopterMode.BRAKE)}

# Short flights: fast climbs and descents, no RTL loiter, quick boot.
FAST_PARAMS = {
    "WPNAV_SPEED": 1500, "WPNAV_ACCEL": 500, "WPNAV_SPEED_UP": 600, "WPNAV_SPEED_DN": 600,
    "LAND_SPEED": 400, "LAND_SPEED_HIGH": 600, "RTL_LOIT_TIME": 0, "PILOT_ACCEL_Z": 500,
}


def free_base(count: int, rng: random.Random) -> int:
    """A base port whose ``count`` TCP ports, UDP ports and control port (base-7) are all free."""
    for _ in range(200):
        base = rng.randrange(20000, 60000 - 10 * count)
        tcp = [base + 10 * i for i in range(count)] + [base - 7]
        udp = [base + 1 + 10 * i for i in range(count)]
        if all(port_is_free(p, socket.SOCK_STREAM) for p in tcp) and all(port_is_free(p, socket.SOCK_DGRAM) for p in udp):
            return base
    raise RuntimeError("no free port range found")


@dataclass
class Sitl:
    """A running ``python -m sitl`` and the ports it serves."""

    proc: subprocess.Popen
    base: int
    count: int
    ids: list[int]
    tlog_dir: Path | None = None
    log_path: Path | None = None
    clients: list[Any] = field(default_factory=list)

    def tcp_port(self, index: int = 0) -> int:
        return self.base + 10 * index

    def udp_port(self, index: int = 0) -> int:
        return self.base + 1 + 10 * index

    @property
    def control_port(self) -> int:
        return self.base - 7

    def control(self, msg: dict[str, Any]) -> dict[str, Any]:
        return request_sync("127.0.0.1", self.control_port, msg)

    def vehicle_status(self, sysid: int) -> dict[str, Any]:
        return next(v for v in self.control({"op": "status"})["vehicles"] if v["sysid"] == sysid)

    def stop(self) -> int:
        for client in self.clients:
            client.close()
        if self.proc.poll() is None:
            self.proc.send_signal(2)  # SIGINT, as Ctrl-C
            try:
                return self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        return self.proc.wait()

    def output(self) -> str:
        return self.log_path.read_text() if self.log_path else ""


def start_sitl(tmp_path: Path, count: int = 1, ids: list[int] | None = None, params: dict[str, float] | None = None,
               extra: list[str] | None = None, speedup: float = 10.0, boot_delay: float = 0.5) -> Sitl:
    rng = random.Random()
    base = free_base(count, rng)
    ids = ids or list(range(1, count + 1))
    args = [sys.executable, "-m", "sitl", "--count", str(count), "--ids", ",".join(map(str, ids)),
            "--base-port", str(base), "--out-base-port", str(base + 1), "--control", f"127.0.0.1:{base - 7}",
            "--boot-delay", str(boot_delay), "--speedup", str(speedup), "--seed", "7"]
    for name, value in {**FAST_PARAMS, **(params or {})}.items():
        args += ["--param", f"{name}={value}"]
    args += extra or []
    log_path = tmp_path / f"sitl-{base}.log"
    with open(log_path, "w") as log:  # the child writes to its own copy of the descriptor
        proc = subprocess.Popen(args, cwd=REPO, stdout=subprocess.DEVNULL, stderr=log)
    sitl = Sitl(proc, base, count, ids, log_path=log_path)
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"uav-sitl exited {proc.returncode}: {sitl.output()}")
        try:
            if sitl.control({"op": "ping"})["ok"]:
                return sitl
        except OSError:
            time.sleep(0.1)
    sitl.stop()
    raise RuntimeError("uav-sitl did not come up")


class Client:
    """A blocking pymavlink client of one vehicle, the way a test pilot would use it."""

    def __init__(self, url: str, sysid: int, **kwargs: Any) -> None:
        self.conn = mavutil.mavlink_connection(url, source_system=250, source_component=190, **kwargs)
        self.sysid = sysid
        self.texts: list[str] = []
        self._last_heartbeat = 0.0

    def heartbeat(self) -> None:
        """A ground station's 1 Hz HEARTBEAT (every 0.1 s wall = 1 s simulated at speed-up 10)."""
        if time.monotonic() - self._last_heartbeat >= 0.1:
            self._last_heartbeat = time.monotonic()
            self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def close(self) -> None:
        self.conn.close()

    def recv(self, types: str | list[str], timeout: float = 5.0,
             cond: Callable[[Any], bool] = lambda m: True) -> Any | None:
        """The next message of ``types`` from our vehicle satisfying ``cond``, or None at timeout."""
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            self.heartbeat()
            msg = self.conn.recv_match(blocking=True, timeout=min(left, 0.05))
            if msg is None or msg.get_srcSystem() != self.sysid:
                continue
            if msg.get_type() == "STATUSTEXT":
                self.texts.append(msg.text)
            wanted = types if isinstance(types, list) else [types]
            if msg.get_type() in wanted and cond(msg):
                return msg
        return None

    def wait_heartbeat(self, timeout: float = 10.0) -> Any:
        hb = self.recv("HEARTBEAT", timeout)
        assert hb is not None, "no heartbeat"
        self.conn.target_system, self.conn.target_component = self.sysid, 1
        return hb

    def command(self, command: int, *params: float, timeout: float = 3.0) -> int | None:
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(self.sysid, 1, command, 0, *p)
        ack = self.recv("COMMAND_ACK", timeout, lambda m: m.command == command)
        return None if ack is None else ack.result

    def set_mode(self, name: str) -> int | None:
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                            MODES[name])

    def arm(self) -> int | None:
        return self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    def takeoff(self, alt: float) -> int | None:
        return self.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt)

    def goto_global(self, lat: float, lon: float, rel_alt: float) -> None:
        mask = 0b110111111000  # position only
        self.conn.mav.set_position_target_global_int_send(
            0, self.sysid, 1, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mask,
            int(lat * 1e7), int(lon * 1e7), rel_alt, 0, 0, 0, 0, 0, 0, 0, 0)

    def position(self, timeout: float = 5.0) -> Any:
        msg = self.recv("GLOBAL_POSITION_INT", timeout)
        assert msg is not None, "no GLOBAL_POSITION_INT"
        return msg

    def wait_position(self, cond: Callable[[Any], bool], timeout: float) -> Any | None:
        return self.recv("GLOBAL_POSITION_INT", timeout, cond)

    def wait_armed(self, armed: bool, timeout: float) -> Any | None:
        return self.recv("HEARTBEAT", timeout,
                         lambda m: bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED) == armed)

    def param_set(self, name: str, value: float) -> Any | None:
        self.conn.mav.param_set_send(self.sysid, 1, name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32)
        return self.recv("PARAM_VALUE", 3.0, lambda m: m.param_id == name)


def ground_distance_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    import math
    dy = math.radians(lat2 - lat1) * 6_378_137.0
    dx = math.radians(lon2 - lon1) * 6_378_137.0 * math.cos(math.radians(lat1))
    return math.hypot(dx, dy)
