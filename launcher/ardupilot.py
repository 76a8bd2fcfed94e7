"""Real ArduCopter SITL as the swarm's autopilot: one firmware process per UAV.

``uav-launch SCENARIO --autopilot arducopter`` flies the scenario on ArduPilot's own
ArduCopter SITL binary instead of ``uav-sitl``. This module starts the vehicles and reads
what they report; :mod:`launcher.real` runs the agents, medium, faults and summary exactly
as with ``uav-sitl``.

Per UAV, in ``RUN/ardupilot/vehicle-<SYSID>/`` (its eeprom, ``logs/*.BIN``, terrain cache):

    arducopter --model + --speedup 1 --defaults copter.parm,RUN/ardupilot/swarm.parm --wipe
               --base-port B --rc-in-port R --sysid SYSID --home LAT,LON,ALT,0

``--base-port B`` puts SERIAL0 on TCP B and SERIAL1 on B + 2. The launcher's tap connects to
SERIAL0 at once: the firmware waits for a client there before it boots, so every vehicle
boots the moment it is tapped, all within one second (their GPS clocks start at the start
time truncated to the second). The agent connects to SERIAL1. The tap asks for the position
at 10 Hz on its own channel, stamps every report with the wall clock on arrival and writes
the stream it hears to ``RUN/tlogs/vehicle-<SYSID>.tlog``; it never sends a HEARTBEAT, so
the GCS failsafe keeps watching the agent alone. A scenario's ``rc-mode`` is a DO_SET_MODE
from the tap (``VehicleTap.set_mode``), and each vehicle's RC input carries a pilot's
transmitter (``Transmitters``): throttle down to arm, centred before a switch to a hold mode.

``status()`` answers in the shape of ``uav-sitl``'s control ``status``, with
``time_unix_us`` the wall clock of the reply: the launcher's telemetry and separation read
it the same way for both autopilots, and no firmware clock is assumed to be the wall clock.
"""
from __future__ import annotations

import contextlib
import math
import os
import random
import socket
import statistics
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from launcher.procs import Child, Supervisor, free_port, port_free
from mavkit.geo import Origin
from mavkit.modes import CopterMode

ENV_BINARY = "UAV_ARDUCOPTER"
DEFAULTS_NAME = "copter.parm"
SERIAL1_OFFSET = 2  # SITL: SERIAL0 on the base port, SERIAL1 on base + 2, SERIAL2 on base + 3
SERIAL_OFFSETS = (0, 2, 3)  # every TCP port an instance binds, from its base port
PORT_STEP = 10  # base ports of successive vehicles, as ArduPilot's -I instances
TAP_SYSTEM, TAP_COMPONENT = 253, mavlink.MAV_COMP_ID_LOG  # who the tap is on the link (it never beats)
POSITION_HZ = 10.0
# Parameters for every vehicle of the swarm, on top of the defaults file: the final descent as
# uav-sitl is given it (launcher.real.SITL_PARAMS), the last 10 m at 1.5 m/s instead of 0.5 m/s.
# ArduCopter 4.8 calls it LAND_SPD_MS (m/s), older firmware LAND_SPEED (cm/s); each ignores the other.
SWARM_PARAMS: dict[str, float] = {"LAND_SPD_MS": 1.5, "LAND_SPEED": 150}
UNIX_US_PLAUSIBLE = 1_500_000_000 * 10**6  # a GPS time after 2017: the fix is in
# The pilots' transmitters on the firmware's RC input (UDP, 8 channels of PWM), on from boot:
# roll, pitch and yaw centred, the throttle down (ArduCopter 4.8 arms only with the throttle
# stick at its bottom: "Arm: Throttle (RC3) is not neutral"), channels 5-8 low where the firmware
# starts them (another channel 5 would move the flight-mode switch). Before a mode switch the
# pilot centres the throttle (THROTTLE_MID_PWM): LOITER, POSHOLD and ALT_HOLD then hold the
# height. With the throttle left down a switch to LOITER lands the vehicle (11 m to the ground in
# ~5 s, disarmed 10 s later), what ArduCopter does with a pilot's stick at the bottom.
STICKS_PWM = (1500, 1500, 1000, 1500, 1000, 1000, 1000, 1000)
THROTTLE_CHANNEL, THROTTLE_MID_PWM = 2, 1500  # RC3, 0-based
STICKS_HZ = 10.0
MODE_TRIES, MODE_WAIT_S = 3, 1.0  # a mode change from the tap: DO_SET_MODE sent up to 3 times, 1 s for each answer


class ArduPilotError(RuntimeError):
    """ArduCopter SITL cannot be used: which file or option, and what is wrong with it."""


@dataclass(frozen=True)
class ArduPilotSetup:
    """Where the firmware and its defaults are."""

    binary: Path
    defaults: Path

    @classmethod
    def resolve(cls, binary: Path | None, defaults: Path | None, env: dict[str, str] | None = None) -> ArduPilotSetup:
        """``--arducopter PATH`` else $UAV_ARDUCOPTER; ``--arducopter-defaults`` else copter.parm beside it."""
        env = dict(os.environ) if env is None else env
        if binary is None:
            value = env.get(ENV_BINARY, "").strip()
            if not value:
                raise ArduPilotError(f"--autopilot arducopter: give the SITL binary with --arducopter PATH "
                                     f"or ${ENV_BINARY}")
            binary = Path(value)
        binary = binary.expanduser().resolve()
        if not binary.is_file():
            raise ArduPilotError(f"ArduCopter SITL binary {binary}: no such file")
        if not os.access(binary, os.X_OK):
            raise ArduPilotError(f"ArduCopter SITL binary {binary}: not executable")
        defaults = (defaults.expanduser().resolve() if defaults is not None else binary.parent / DEFAULTS_NAME)
        if not defaults.is_file():
            raise ArduPilotError(f"ArduCopter defaults file {defaults}: no such file (give --arducopter-defaults FILE)")
        return cls(binary, defaults)


@dataclass
class VehicleReading:
    """The latest of one vehicle's reports, each stamped with the wall clock on arrival."""

    heard_at: float | None = None  # last HEARTBEAT
    armed: bool = False
    mode: int | None = None
    landed_state: int = mavlink.MAV_LANDED_STATE_UNDEFINED
    local: tuple[float, float, float] | None = None
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    position_at: float | None = None
    positions: int = 0
    positions_without_fix: int = 0
    bad_frames: int = 0
    clock_offsets: list[float] = field(default_factory=list)  # vehicle GPS time minus wall clock, s
    mode_ack: int | None = None  # MAV_RESULT of the last DO_SET_MODE the tap sent


class VehicleTap:
    """One vehicle's SERIAL0 read in a thread of its own: positions, arming, clock offset.

    It connects as soon as the firmware listens (which starts the firmware's boot), asks for
    its streams once the first HEARTBEAT arrives, and decodes everything with pymavlink; a
    frame that cannot be decoded is counted, never raised.
    """

    def __init__(self, sysid: int, port: int, origin: Origin, tlog: Path | None) -> None:
        self.sysid, self.port, self.origin = sysid, port, origin
        self.reading = VehicleReading()
        self.connected = threading.Event()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._sock: socket.socket | None = None
        self._tlog: IO[bytes] | None = tlog.open("wb") if tlog is not None else None  # a new start, a new log
        self._mav = mavlink.MAVLink(None, srcSystem=TAP_SYSTEM, srcComponent=TAP_COMPONENT)
        self._mav.robust_parsing = True
        self._asked = False
        self._thread = threading.Thread(target=self._run, name=f"arducopter-tap-{sysid}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.shutdown(socket.SHUT_RDWR)
        self._thread.join(2.0)
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None

    def snapshot(self) -> VehicleReading:
        with self._lock:
            r = self.reading
            return VehicleReading(r.heard_at, r.armed, r.mode, r.landed_state, r.local, r.velocity, r.position_at,
                                  r.positions, r.positions_without_fix, r.bad_frames, list(r.clock_offsets), r.mode_ack)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                sock = socket.create_connection(("127.0.0.1", self.port), timeout=1.0)
            except OSError:
                self._stop.wait(0.2)  # not listening yet
                continue
            self._sock = sock
            self.connected.set()
            self._read(sock)
            sock.close()
            self._stop.wait(0.5)

    def _read(self, sock: socket.socket) -> None:
        sock.settimeout(0.5)
        while not self._stop.is_set():
            try:
                data = sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            if not data:
                return
            self._feed(data, time.time())

    def _feed(self, data: bytes, now: float) -> None:
        try:
            msgs = self._mav.parse_buffer(data) or []
        except Exception:  # a damaged frame: counted, the reader goes on
            msgs = []
            self.reading.bad_frames += 1
            self._mav.buf, self._mav.buf_index = bytearray(), 0
        for m in msgs:
            if self._tlog is not None and m.get_type() != "BAD_DATA":
                self._tlog.write(int(now * 1e6).to_bytes(8, "big") + m.get_msgbuf())
            with self._lock:
                self._on_message(m, now)
        if not self._asked and self.reading.heard_at is not None:
            self._asked = True
            self._request_streams()

    def _on_message(self, m: Any, now: float) -> None:
        mtype = m.get_type()
        if mtype == "BAD_DATA" or m.get_srcSystem() != self.sysid or m.get_srcComponent() != 1:
            return
        r = self.reading
        if mtype == "HEARTBEAT":
            r.heard_at, r.mode = now, m.custom_mode
            r.armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        elif mtype == "GLOBAL_POSITION_INT":
            if m.lat == 0 and m.lon == 0:
                r.positions_without_fix += 1  # before the EKF has an origin
                return
            r.local = self.origin.to_local(m.lat / 1e7, m.lon / 1e7, m.alt / 1000.0)
            r.velocity = (m.vy / 100.0, m.vx / 100.0, -m.vz / 100.0)  # NED cm/s to ENU m/s
            r.position_at, r.positions = now, r.positions + 1
        elif mtype == "EXTENDED_SYS_STATE":
            r.landed_state = m.landed_state
        elif mtype == "SYSTEM_TIME" and m.time_unix_usec > UNIX_US_PLAUSIBLE:
            r.clock_offsets.append(round(m.time_unix_usec / 1e6 - now, 4))
        elif (mtype == "COMMAND_ACK" and m.command == mavlink.MAV_CMD_DO_SET_MODE
              and m.target_system in (0, TAP_SYSTEM)):
            r.mode_ack = m.result

    def _request_streams(self) -> None:
        """Our channel's streams: position at POSITION_HZ, the rest at 1-2 Hz."""
        rates = {mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: POSITION_HZ, mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
                 mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0}
        for msg_id, hz in rates.items():
            msg = self._mav.command_long_encode(self.sysid, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                msg_id, 1e6 / hz, 0, 0, 0, 0, 0)
            self._send(msg)

    def _send(self, msg: Any) -> None:
        sock = self._sock
        if sock is None:
            return
        with contextlib.suppress(OSError):
            sock.sendall(msg.pack(self._mav))

    def set_mode(self, mode: CopterMode) -> str | None:
        """Switch the vehicle's flight mode from SERIAL0, standing in for the pilot's RC switch.

        ArduCopter takes a mode change from any link, unsigned as the launcher leaves them,
        exactly as from its RC mode channel: the agent on SERIAL1 sees only the HEARTBEAT with
        the new mode. Done when the firmware has accepted it (COMMAND_ACK) and its HEARTBEAT
        shows the mode; returns None then, else what went wrong.
        """
        msg = self._mav.command_long_encode(self.sysid, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, int(mode), 0, 0, 0, 0, 0)
        result: int | None = None
        for _ in range(MODE_TRIES):
            with self._lock:
                self.reading.mode_ack = None
            self._send(msg)
            deadline = time.monotonic() + MODE_WAIT_S
            while time.monotonic() < deadline:
                r = self.snapshot()
                result = r.mode_ack if r.mode_ack is not None else result
                if result == mavlink.MAV_RESULT_ACCEPTED and r.mode == int(mode):
                    return None
                if result not in (None, mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_IN_PROGRESS):
                    return f"vehicle {self.sysid}: {mode.name} refused (MAV_RESULT {result})"
                time.sleep(0.02)
        last = self.snapshot().mode
        return (f"vehicle {self.sysid}: no {mode.name} within {MODE_TRIES * MODE_WAIT_S:.0f} s "
                f"(ack {result}, mode {last})")

    def landed(self) -> bool:
        """On the ground and disarmed, as ArduCopter reports it."""
        r = self.reading
        return not r.armed and (r.landed_state in (mavlink.MAV_LANDED_STATE_ON_GROUND, mavlink.MAV_LANDED_STATE_UNDEFINED))


class Transmitters:
    """The pilots' RC transmitters, one per vehicle, each sending STICKS_PWM to its RC input port."""

    def __init__(self, ports: list[int]) -> None:
        self.ports = ports
        self.pwm = [list(STICKS_PWM) for _ in ports]
        self.frames = 0
        self._stop = threading.Event()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._thread = threading.Thread(target=self._run, name="arducopter-rc", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(1.0)
        self._sock.close()

    def centre_throttle(self, i: int) -> None:
        """Vehicle ``i``'s pilot puts the throttle stick at mid, as before a switch to a hold mode."""
        self.pwm[i][THROTTLE_CHANNEL] = THROTTLE_MID_PWM
        self._send(i)

    def _send(self, i: int) -> None:
        with contextlib.suppress(OSError):  # not bound yet, or gone: the next frame goes again
            self._sock.sendto(struct.pack(f"<{len(self.pwm[i])}H", *self.pwm[i]), ("127.0.0.1", self.ports[i]))
            self.frames += 1

    def _run(self) -> None:
        while not self._stop.is_set():
            for i in range(len(self.ports)):
                self._send(i)
            self._stop.wait(1.0 / STICKS_HZ)


class ArduCopterFleet:
    """The swarm's ArduCopter SITL processes, their taps, and a ``uav-sitl``-like status."""

    def __init__(self, setup: ArduPilotSetup, sysids: list[int], homes: list[tuple[float, float]], origin: Origin,
                 out: Path, taken: set[int]) -> None:
        self.setup, self.sysids, self.homes, self.origin, self.out = setup, sysids, homes, origin, out
        self.taken = taken
        self.children: list[Child] = []
        self.taps: list[VehicleTap] = []
        self.sticks: Transmitters | None = None
        self.base = 0
        self.rc_in: list[int] = []
        self.move_ports()

    def move_ports(self) -> None:
        """Free ports for every instance: SERIAL0-2 (TCP, on all interfaces as the firmware binds them) and RC in (UDP)."""
        self.base = _free_serial_block(len(self.sysids), self.taken)
        self.rc_in = [free_port(taken=self.taken) for _ in self.sysids]

    def agent_port(self, i: int) -> int:
        """The TCP port of vehicle ``i``'s SERIAL1, where its agent connects."""
        return self.base + PORT_STEP * i + SERIAL1_OFFSET

    def argv(self, i: int, params: Path) -> list[str]:
        lat, lon, alt = self.origin.to_global(*self.homes[i], 0.0)
        return [str(self.setup.binary), "--model", "+", "--speedup", "1", "--wipe",
                "--defaults", f"{self.setup.defaults},{params}", "--base-port", str(self.base + PORT_STEP * i),
                "--rc-in-port", str(self.rc_in[i]), "--sysid", str(self.sysids[i]),
                "--home", f"{lat:.7f},{lon:.7f},{alt:.2f},0"]

    def start(self, sup: Supervisor) -> None:
        """Every vehicle's process, then every tap, all at once: they boot in the same second."""
        root = self.out / "ardupilot"
        root.mkdir(parents=True, exist_ok=True)
        params = root / "swarm.parm"
        params.write_text("".join(f"{k} {v}\n" for k, v in SWARM_PARAMS.items()))
        (self.out / "tlogs").mkdir(exist_ok=True)
        for i, sysid in enumerate(self.sysids):
            wd = root / f"vehicle-{sysid}"
            wd.mkdir(exist_ok=True)
            self.children.append(sup.spawn(f"arducopter {sysid}", self.argv(i, params), wd / "arducopter.log", cwd=wd))
        for i, sysid in enumerate(self.sysids):
            tap = VehicleTap(sysid, self.base + PORT_STEP * i, self.origin, self.out / "tlogs" / f"vehicle-{sysid}.tlog")
            tap.start()
            self.taps.append(tap)
        self.sticks = Transmitters(list(self.rc_in))
        self.sticks.start()

    def abandon(self, sup: Supervisor) -> None:
        """A start that failed (a port taken meanwhile): its processes and taps go, for a start on new ports."""
        self.stop()
        for child in self.children:
            sup.kill(child)
        self.children, self.taps = [], []

    def ready(self) -> bool:
        """Every vehicle tapped and heard (a HEARTBEAT): its agent may connect."""
        return all(t.snapshot().heard_at is not None for t in self.taps) and len(self.taps) == len(self.sysids)

    def stop(self) -> None:
        for tap in self.taps:
            tap.stop()
        if self.sticks is not None:
            self.sticks.stop()
            self.sticks = None

    def status(self) -> dict[str, Any]:
        """All vehicles now, in ``uav-sitl``'s status shape; ``time_unix_us`` is the wall clock."""
        now = time.time()
        vehicles = []
        for tap, port in zip(self.taps, (self.agent_port(i) for i in range(len(self.sysids))), strict=False):
            r = tap.snapshot()
            x, y, z = r.local if r.local is not None else (math.nan, math.nan, math.nan)
            vx, vy, vz = r.velocity
            vehicles.append({"sysid": tap.sysid, "tcp_port": port, "ready": r.heard_at is not None,
                             "armed": r.armed, "landed": tap.landed(), "mode": r.mode,
                             "local": {"x": x, "y": y, "z": z}, "velocity": {"vx": vx, "vy": vy, "vz": vz},
                             "position_age_s": None if r.position_at is None else round(now - r.position_at, 3)})
        return {"ok": True, "time_unix_us": int(now * 1e6), "vehicles": vehicles}

    def set_mode(self, sysid: int, mode: CopterMode) -> str | None:
        """A pilot's mode switch on vehicle ``sysid`` (the scenario's ``rc-mode``): None when done, else why not."""
        i = next((i for i, t in enumerate(self.taps) if t.sysid == sysid), None)
        if i is None:
            return f"no vehicle with system ID {sysid}"
        if self.sticks is not None and mode != CopterMode.GUIDED:
            self.sticks.centre_throttle(i)
            time.sleep(2.0 / STICKS_HZ)  # a frame or two in before the switch
        return self.taps[i].set_mode(mode)

    def tap_report(self) -> dict[str, Any]:
        """What each tap heard, for run.json: position reports, those without a fix (lat = lon = 0), bad frames."""
        out: dict[str, Any] = {}
        for tap in self.taps:
            r = tap.snapshot()
            out[str(tap.sysid)] = {"positions": r.positions, "positions_without_fix": r.positions_without_fix,
                                   "bad_frames": r.bad_frames}
        return out

    def clock_report(self) -> dict[str, Any]:
        """Each vehicle's GPS clock minus the wall clock (SYSTEM_TIME on arrival), for run.json."""
        out: dict[str, Any] = {}
        for tap in self.taps:
            offs = tap.snapshot().clock_offsets
            if offs:
                out[str(tap.sysid)] = {"median": round(statistics.median(offs), 4), "min": min(offs), "max": max(offs),
                                       "samples": len(offs)}
        return out


def _free_serial_block(n: int, taken: set[int]) -> int:
    """A base port b whose instances' serial ports b + 10 i + {0, 2, 3} are all free, on loopback and on all interfaces."""
    for _ in range(500):
        base = random.randrange(20000, 60000 - n * PORT_STEP)
        ports = [base + PORT_STEP * i + k for i in range(n) for k in SERIAL_OFFSETS]
        if not taken.intersection(ports) and all(
                port_free(p, socket.SOCK_STREAM) and port_free(p, socket.SOCK_STREAM, "0.0.0.0") for p in ports):
            taken.update(ports)
            return base
    raise RuntimeError("no free block of ports for ArduCopter SITL")
