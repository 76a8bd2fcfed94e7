"""Asyncio MAVLink vehicle driver, on pymavlink's generated codec (no ``mavutil`` in the loop).

The driver brings an ArduCopter-style vehicle from the ground into GUIDED flight and then
flies whatever setpoint the core last gave it. It decides nothing about the mission: it only
knows how to make an autopilot do "go there", "fly this velocity", "hold", "RTL", "land".

Bring-up, with every command waiting for its COMMAND_ACK (timeout, retries):

1. wait for the autopilot's HEARTBEAT (learns its system and component IDs);
2. request the telemetry streams (MAV_CMD_SET_MESSAGE_INTERVAL, REQUEST_DATA_STREAM as a
   fallback for autopilots that do not support it);
3. wait until the vehicle is ready: a 3D GPS fix and EKF_STATUS_REPORT flags for attitude,
   velocity and absolute position (ArduCopter refuses a GUIDED take-off before);
4. set GUIDED and confirm it in the HEARTBEAT's custom_mode;
5. arm and confirm it in the HEARTBEAT's base_mode;
6. NAV_TAKEOFF to the mission altitude and wait for the climb;
7. fly: send SET_POSITION_TARGET_GLOBAL_INT as the core gives setpoints (again after
   ``setpoint_period_s`` if it falls silent), re-set GUIDED if the vehicle falls back to
   another mode (seen in its HEARTBEAT), switch to RTL/LAND when asked.

A refusal (DENIED, TEMPORARILY_REJECTED, FAILED, UNSUPPORTED) or a missing ACK is logged
with the vehicle's latest STATUSTEXT and the step is retried with back-off; it is never
ignored. If no HEARTBEAT arrives for ``link_timeout_s`` (or a TCP/serial link closes), the
link is reported down, the link is reopened and the bring-up starts again from step 1,
skipping arming and take-off when the vehicle is still flying.

Connection strings follow pymavlink: ``udp:HOST:PORT`` / ``udpin:HOST:PORT`` (listen),
``udpout:HOST:PORT`` (send to), ``tcp:HOST:PORT`` (connect), ``tcpin:HOST:PORT`` (listen),
and serial ``DEVICE,BAUD`` (or ``DEVICE:BAUD``, ``serial:DEVICE,BAUD``).

Positions are exchanged in the shared mission frame (ENU metres about the mission origin),
converted with :class:`mavkit.geo.Origin`; altitudes go to the vehicle as AMSL
(MAV_FRAME_GLOBAL_INT), so vehicles with different home points agree.
"""
from __future__ import annotations

import asyncio
import math
import os
import time
from dataclasses import dataclass
from typing import Any, Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavkit.geo import Origin
from mavkit.modes import CopterMode, mode_name
from mavkit.net import connected_to_itself

GUIDED, LOITER, RTL, LAND = CopterMode.GUIDED, CopterMode.LOITER, CopterMode.RTL, CopterMode.LAND

RESULT_NAMES = {
    0: "ACCEPTED",
    1: "TEMPORARILY_REJECTED",
    2: "DENIED",
    3: "UNSUPPORTED",
    4: "FAILED",
    5: "IN_PROGRESS",
    6: "CANCELLED",
}
COMMAND_NAMES = {
    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: "SET_MESSAGE_INTERVAL",
    mavlink.MAV_CMD_DO_SET_MODE: "DO_SET_MODE",
    mavlink.MAV_CMD_COMPONENT_ARM_DISARM: "ARM_DISARM",
    mavlink.MAV_CMD_NAV_TAKEOFF: "NAV_TAKEOFF",
    mavlink.MAV_CMD_DO_CHANGE_SPEED: "DO_CHANGE_SPEED",
}

# EKF_STATUS_REPORT flags ArduCopter needs before a GUIDED take-off
EKF_REQUIRED = (
    mavlink.EKF_ATTITUDE
    | mavlink.EKF_VELOCITY_HORIZ
    | mavlink.EKF_VELOCITY_VERT
    | mavlink.EKF_POS_HORIZ_REL
    | mavlink.EKF_POS_HORIZ_ABS
    | mavlink.EKF_POS_VERT_ABS
)
EKF_BAD = mavlink.EKF_CONST_POS_MODE | mavlink.EKF_UNINITIALIZED | mavlink.EKF_GPS_GLITCHING

# POSITION_TARGET_TYPEMASK
_IGN_POS = 1 | 2 | 4
_IGN_VEL = 8 | 16 | 32
_IGN_ACC = 64 | 128 | 256
_IGN_YAW = 1024 | 2048
MASK_POSITION = _IGN_VEL | _IGN_ACC | _IGN_YAW
MASK_VELOCITY = _IGN_POS | _IGN_ACC | _IGN_YAW

# Telemetry on the agent's link, Hz; None turns a default stream off. Like ArduPilot, the
# rates belong to the link (serial port) the request came in on, so a ground station on
# another link keeps its own. Every message is a wake-up of the agent: it asks only for
# what it reads, the rest at 1 Hz. GLOBAL_POSITION_INT comes at the driver's
# ``position_rate_hz``, the rate the agent uses it at.
STREAMS: dict[int, float | None] = {
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT: 1.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: None,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: None,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: None,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: None,
}

_UNIX_US_PLAUSIBLE = 1_000_000_000 * 1_000_000  # µs: after 2001, so not a time-since-boot
MODE_RETRY_S = 2.0  # a mode change the vehicle refused or did not confirm is tried again after this
# housekeeping's timer fires this many periods after its last run: later than the first
# position report after it is due, which runs it on a wake-up the agent has anyway
HOUSEKEEPING_LATE = 1.5


class ConnectionError_(ValueError):
    """A malformed MAVLink connection string."""


@dataclass(frozen=True)
class ConnectionSpec:
    kind: str  # udpin | udpout | tcp | tcpin | serial
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 57600

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"{self.device},{self.baud}"
        return f"{self.kind}:{self.host}:{self.port}"


_BAUDS = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 921600, 1000000, 1500000)


def parse_connection(text: str) -> ConnectionSpec:
    """Parse a pymavlink-style connection string; the error names the problem."""
    s = text.strip()
    if not s:
        raise ConnectionError_("empty connection string")
    prefix, sep, rest = s.partition(":")
    if sep and prefix in ("udp", "udpin", "udpout", "tcp", "tcpin"):
        host, sep2, port_s = rest.rpartition(":")
        if not sep2 or not port_s:
            raise ConnectionError_(f"{s!r}: expected {prefix}:HOST:PORT")
        try:
            port = int(port_s)
        except ValueError:
            raise ConnectionError_(f"{s!r}: port {port_s!r} is not a number") from None
        if not 0 <= port <= 65535:
            raise ConnectionError_(f"{s!r}: port {port} out of range 0..65535")
        host = host or "0.0.0.0"
        if host == "localhost":
            host = "127.0.0.1"
        kind = "udpin" if prefix == "udp" else prefix
        if kind in ("udpout", "tcp") and (host == "0.0.0.0" or port == 0):
            raise ConnectionError_(f"{s!r}: {kind} needs a destination HOST:PORT")
        return ConnectionSpec(kind, host=host, port=port)
    if prefix == "serial" and sep:
        s = rest
    for delim in (",", ":"):
        dev, sep3, baud_s = s.rpartition(delim)
        if sep3 and dev.startswith("/"):
            try:
                baud = int(baud_s)
            except ValueError:
                raise ConnectionError_(f"{text!r}: baud rate {baud_s!r} is not a number") from None
            if baud not in _BAUDS:
                raise ConnectionError_(f"{text!r}: unsupported baud rate {baud} (one of {', '.join(map(str, _BAUDS))})")
            return ConnectionSpec("serial", device=dev, baud=baud)
    if s.startswith("/"):
        return ConnectionSpec("serial", device=s, baud=57600)
    raise ConnectionError_(
        f"{text!r}: not a connection string (udp:HOST:PORT, udpin:, udpout:, tcp:, tcpin:, or DEVICE,BAUD)"
    )


# -- links: bytes in and out ------------------------------------------------------------


class _Link:
    datagram = False

    def __init__(self, on_bytes: Callable[[bytes], None], on_closed: Callable[[str], None]) -> None:
        self.on_bytes = on_bytes
        self.on_closed = on_closed

    async def open(self) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def send(self, data: bytes) -> bool:  # pragma: no cover - interface
        raise NotImplementedError

    def close(self) -> None:  # pragma: no cover - interface
        raise NotImplementedError


class _UdpProto(asyncio.DatagramProtocol):
    def __init__(self, link: "_UdpLink") -> None:
        self.link = link

    def datagram_received(self, data: bytes, addr) -> None:  # type: ignore[override]
        self.link._received(data, addr)

    def error_received(self, exc: Exception) -> None:
        pass  # ICMP port unreachable while the vehicle is down: the heartbeat watchdog handles it


class _UdpLink(_Link):
    """udpin: listen and answer the last sender; udpout: send to a fixed address."""

    datagram = True

    def __init__(self, spec: ConnectionSpec, on_bytes, on_closed) -> None:
        super().__init__(on_bytes, on_closed)
        self.spec = spec
        self.remote: tuple[str, int] | None = (spec.host, spec.port) if spec.kind == "udpout" else None
        self.transport: asyncio.DatagramTransport | None = None

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        if self.spec.kind == "udpin":
            self.transport, _ = await loop.create_datagram_endpoint(
                lambda: _UdpProto(self), local_addr=(self.spec.host, self.spec.port), reuse_port=True
            )
        else:
            self.transport, _ = await loop.create_datagram_endpoint(lambda: _UdpProto(self), local_addr=("0.0.0.0", 0))

    def _received(self, data: bytes, addr) -> None:
        if self.spec.kind == "udpin":
            self.remote = (addr[0], addr[1])
        self.on_bytes(data)

    def send(self, data: bytes) -> bool:
        if self.transport is None or self.remote is None:
            return False
        try:
            self.transport.sendto(data, self.remote)
        except OSError:
            return False
        return True

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()
            self.transport = None


class _StreamProto(asyncio.Protocol):
    def __init__(self, link: "_TcpLink") -> None:
        self.link = link
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport) -> None:  # type: ignore[override]
        self.transport = transport
        self.link._connected(transport)

    def data_received(self, data: bytes) -> None:
        self.link.on_bytes(data)

    def connection_lost(self, exc: Exception | None) -> None:
        self.link._lost(self, "connection closed" if exc is None else str(exc))


class _TcpLink(_Link):
    """tcp: connect out; tcpin: listen and take the newest connection."""

    def __init__(self, spec: ConnectionSpec, on_bytes, on_closed) -> None:
        super().__init__(on_bytes, on_closed)
        self.spec = spec
        self.transport: asyncio.Transport | None = None
        self.server: asyncio.AbstractServer | None = None

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        if self.spec.kind == "tcp":
            transport, _ = await loop.create_connection(lambda: _StreamProto(self), self.spec.host, self.spec.port)
            if connected_to_itself(transport.get_extra_info("socket")):
                self.transport = None
                transport.abort()
                raise ConnectionRefusedError(f"{self.spec.host}:{self.spec.port}: nothing listens there (the connection reached itself)")
        else:
            if self.server is None:
                self.server = await loop.create_server(
                    lambda: _StreamProto(self), self.spec.host, self.spec.port, reuse_address=True
                )

    def _connected(self, transport) -> None:
        if self.transport is not None and self.transport is not transport:
            self.transport.close()  # tcpin: the newest client replaces the old one
        self.transport = transport
        sock = transport.get_extra_info("socket")
        if sock is not None:
            try:
                import socket as _s

                sock.setsockopt(_s.IPPROTO_TCP, _s.TCP_NODELAY, 1)
            except OSError:
                pass

    def _lost(self, proto: _StreamProto, reason: str) -> None:
        if proto.transport is not self.transport:
            return  # a connection already replaced (tcpin) or refused: the link is not its
        self.transport = None
        self.on_closed(reason)

    def send(self, data: bytes) -> bool:
        if self.transport is None or self.transport.is_closing():
            return False
        self.transport.write(data)
        return True

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()
            self.transport = None
        if self.server is not None:
            self.server.close()
            self.server = None


class _SerialLink(_Link):
    """A tty in raw mode, read with the event loop's reader callback (non-blocking fd)."""

    def __init__(self, spec: ConnectionSpec, on_bytes, on_closed) -> None:
        super().__init__(on_bytes, on_closed)
        self.spec = spec
        self.fd: int | None = None

    async def open(self) -> None:
        import termios
        import tty

        fd = os.open(self.spec.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            if os.isatty(fd):
                tty.setraw(fd)
                attrs = termios.tcgetattr(fd)
                speed = getattr(termios, f"B{self.spec.baud}", None)
                if speed is not None:
                    attrs[4] = attrs[5] = speed
                attrs[2] |= termios.CLOCAL | termios.CREAD
                termios.tcsetattr(fd, termios.TCSANOW, attrs)
        except BaseException:
            os.close(fd)
            raise
        self.fd = fd
        asyncio.get_running_loop().add_reader(fd, self._readable)

    def _readable(self) -> None:
        assert self.fd is not None
        try:
            data = os.read(self.fd, 4096)
        except BlockingIOError:
            return
        except OSError as exc:
            self._fail(str(exc))
            return
        if not data:
            self._fail("device closed")
            return
        self.on_bytes(data)

    def _fail(self, reason: str) -> None:
        self.close()
        self.on_closed(reason)

    def send(self, data: bytes) -> bool:
        if self.fd is None:
            return False
        try:
            os.write(self.fd, data)
        except BlockingIOError:
            return False  # output buffer full: drop, the next setpoint follows shortly
        except OSError as exc:
            self._fail(str(exc))
            return False
        return True

    def close(self) -> None:
        if self.fd is not None:
            try:
                asyncio.get_running_loop().remove_reader(self.fd)
            except RuntimeError:
                pass
            os.close(self.fd)
            self.fd = None


def make_link(spec: ConnectionSpec, on_bytes, on_closed) -> _Link:
    if spec.kind in ("udpin", "udpout"):
        return _UdpLink(spec, on_bytes, on_closed)
    if spec.kind in ("tcp", "tcpin"):
        return _TcpLink(spec, on_bytes, on_closed)
    return _SerialLink(spec, on_bytes, on_closed)


# -- the driver ------------------------------------------------------------------------


class CommandFailed(Exception):
    def __init__(self, name: str, reason: str) -> None:
        super().__init__(f"{name}: {reason}")
        self.name = name
        self.reason = reason


class CommandRefused(CommandFailed):
    def __init__(self, name: str, result: int, text: str = "") -> None:
        reason = RESULT_NAMES.get(result, str(result)) + (f" ({text})" if text else "")
        super().__init__(name, reason)
        self.result = result


class CommandTimeout(CommandFailed):
    pass


class _LinkLost(Exception):
    pass


@dataclass(frozen=True)
class VehicleSample:
    """Own position and velocity in the mission frame (ENU metres, m/s), as the core takes it."""

    x: float
    y: float
    z: float
    vx: float
    vy: float
    vz: float
    airborne: bool


@dataclass
class VehicleCounters:
    frames_in: int = 0
    frames_out: int = 0
    bytes_in: int = 0
    bytes_out: int = 0
    bad_frames: int = 0
    foreign_frames: int = 0
    truncated_datagrams: int = 0
    link_losses: int = 0
    reconnects: int = 0
    commands_sent: int = 0
    commands_refused: int = 0
    command_timeouts: int = 0
    mode_fallbacks: int = 0
    setpoints_sent: int = 0


class _NullLog:
    def __getattr__(self, name: str) -> Callable[..., None]:
        return lambda *a, **k: None


class VehicleDriver:
    """Drives one vehicle over one MAVLink connection.

    Callbacks (all called from the event loop):
    ``on_sample(VehicleSample)`` for each position report, ``on_link(up: bool)`` when the
    vehicle link goes up or down, ``on_time(gps_unix_s, monotonic_s)`` for each GPS time.
    """

    def __init__(
        self,
        conn: ConnectionSpec,
        origin: Origin,
        *,
        takeoff_altitude_m: float,
        setpoint_period_s: float = 0.2,
        position_rate_hz: float = 10.0,
        on_sample: Callable[[VehicleSample], None] | None = None,
        on_link: Callable[[bool], None] | None = None,
        on_time: Callable[[float, float], None] | None = None,
        log: Any = None,
        source_system: int | None = None,
        source_component: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER,
        target_system: int | None = None,
        command_timeout_s: float = 1.5,
        command_retries: int = 3,
        link_timeout_s: float = 3.0,
        ready_timeout_s: float | None = None,
        takeoff_timeout_s: float = 120.0,
        max_backoff_s: float = 5.0,
        signing_key: bytes | None = None,
    ) -> None:
        self.conn = conn
        self.origin = origin
        self.takeoff_altitude_m = takeoff_altitude_m
        self.setpoint_period_s = setpoint_period_s
        # the position stream at the rate it is used: each report is a wake-up of the agent
        self.streams = {mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: position_rate_hz, **STREAMS}
        self.on_sample = on_sample or (lambda s: None)
        self.on_link = on_link or (lambda up: None)
        self.on_time = on_time or (lambda gps, mono: None)
        self.log = log if log is not None else _NullLog()
        self._fixed_source = source_system
        self.command_timeout_s = command_timeout_s
        self.command_retries = command_retries
        self.link_timeout_s = link_timeout_s
        self.ready_timeout_s = ready_timeout_s
        self.takeoff_timeout_s = takeoff_timeout_s
        self.max_backoff_s = max_backoff_s
        self.counters = VehicleCounters()

        self.mav = mavlink.MAVLink(self, srcSystem=source_system or 1, srcComponent=source_component)
        self.mav.robust_parsing = True
        if signing_key is not None:  # MAVLink 2 signing: sign every frame, refuse unsigned or badly signed ones
            from mavkit.signing import enable_mavlink_signing
            enable_mavlink_signing(self.mav, signing_key)
        self._fixed_target = target_system
        self.target_system: int | None = target_system
        self.target_component: int = 1
        self._link: _Link | None = None
        self._link_closed = asyncio.Event()

        self.phase = "starting"
        self.link_up = False
        self.last_error: str | None = None
        self.last_statustext: str | None = None
        self._t0 = time.monotonic()
        self._last_hb_mono: float | None = None
        self._hb_event = asyncio.Event()
        self._telemetry_event = asyncio.Event()
        self.armed = False
        self.custom_mode: int | None = None
        self.system_status: int | None = None
        self.gps_fix = 0
        self.ekf_flags: int | None = None
        self.landed_state: int | None = None
        self.sample: VehicleSample | None = None
        self.relative_alt_m: float | None = None
        self.home_z: float | None = None
        self._acks: dict[int, asyncio.Future] = {}

        self.setpoint: Any = None  # latest from the core (agent.core.Setpoint or None)
        self._hold_point: tuple[float, float, float] | None = None
        self._sent_speed: float | None = None
        self._speed_task: asyncio.Task | None = None
        self._stopping = False
        self._housekeeping_s = max(0.1, min(1.0, link_timeout_s / 3, setpoint_period_s))
        self._housekeeping_timer: asyncio.TimerHandle | None = None  # set while run() runs
        self._housekept_at = -math.inf  # monotonic s
        self._beat_at = -math.inf  # monotonic s of our last HEARTBEAT to the vehicle
        self._fly_wake = asyncio.Event()  # another mode is wanted or reported: the fly loop acts now
        self._setpoint_sent_at = -math.inf  # monotonic s
        self._sent_setpoint: Any = None  # the setpoint last sent, as the core gave it

    # -- public ------------------------------------------------------------------------

    def set_setpoint(self, setpoint: Any) -> None:
        """The core's latest setpoint: sent at once when flying in GUIDED, else it wakes the mode change.

        Sending here rather than from a timer of its own saves the agent a wake-up per
        setpoint. A setpoint equal to the last one sent is not sent again until the
        keep-alive in the housekeeping: a hovering UAV's target does not change for
        minutes.
        """
        if setpoint is not None and getattr(setpoint, "kind", None) == "hold":
            if self.setpoint is None or getattr(self.setpoint, "kind", None) != "hold":
                self._hold_point = None
        self.setpoint = setpoint
        if self.phase != "flying":
            return
        want = self._desired_mode()
        if want == GUIDED and self.custom_mode == GUIDED:
            if setpoint != self._sent_setpoint:
                self._send_setpoint()
        elif want is not None and want != self.custom_mode:
            self._fly_wake.set()

    def status(self) -> dict:
        s = self.sample
        return {
            "link": "up" if self.link_up else "down",
            "connection": str(self.conn),
            "phase": self.phase,
            "target_system": self.target_system,
            "mode": mode_name(self.custom_mode) if self.custom_mode is not None else None,
            "armed": self.armed,
            "gps_fix": self.gps_fix,
            "ekf_ok": self._ekf_ok(),
            "position": None if s is None else [round(s.x, 2), round(s.y, 2), round(s.z, 2)],
            "airborne": None if s is None else s.airborne,
            "last_error": self.last_error,
            "last_statustext": self.last_statustext,
            **{k: v for k, v in self.counters.__dict__.items()},
        }

    async def run(self) -> None:
        """Run until cancelled: connect, bring up, fly; reconnect on link loss."""
        self._housekeep()
        backoff = 0.5
        try:
            while not self._stopping:
                try:
                    await self._open_link()
                except OSError as exc:
                    self._error("link_open_failed", f"{self.conn}: {exc}")
                    await asyncio.sleep(backoff)
                    backoff = min(backoff * 2, self.max_backoff_s)
                    continue
                backoff = 0.5
                session = asyncio.create_task(self._session(), name="vehicle-session")
                closed = asyncio.create_task(self._link_closed.wait())
                try:
                    done, _ = await asyncio.wait({session, closed}, return_when=asyncio.FIRST_COMPLETED)
                finally:
                    for t in (session, closed):
                        if not t.done():
                            t.cancel()
                for t in (session, closed):
                    if not t.done():
                        t.cancel()
                        try:
                            await t
                        except (asyncio.CancelledError, _LinkLost):
                            pass
                if session in done and session.exception() is not None and not isinstance(session.exception(), _LinkLost):
                    raise session.exception()  # a bug, not a vehicle condition
                self._drop_link()
                if not self._stopping:
                    self.counters.reconnects += 1
                    await asyncio.sleep(0.2)
        finally:
            if self._housekeeping_timer is not None:
                self._housekeeping_timer.cancel()
                self._housekeeping_timer = None
            if self._speed_task is not None:
                self._speed_task.cancel()
            self._drop_link()

    async def safe_stop(self, mode: str = "hold", timeout_s: float = 0.6) -> str:
        """Put a flying vehicle in a safe state: 'hold' (LOITER) or 'rtl'. One attempt, bounded time."""
        self._stopping = True
        if not self.link_up or not self.armed:
            return "not flying"
        want = RTL if mode == "rtl" else LOITER
        if self.custom_mode == want:
            return "already"
        try:
            await self.command(
                mavlink.MAV_CMD_DO_SET_MODE,
                mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                want,
                timeout_s=timeout_s,
                retries=1,
            )
            return CopterMode(want).name
        except CommandFailed as exc:
            self._error("safe_state_failed", str(exc))
            return f"failed: {exc}"

    def close(self) -> None:
        self._stopping = True
        self._drop_link()

    # -- file-like sink for the codec --------------------------------------------------

    def write(self, buf: bytes) -> None:
        if self._link is not None and self._link.send(bytes(buf)):
            self.counters.frames_out += 1
            self.counters.bytes_out += len(buf)

    # -- link management ---------------------------------------------------------------

    async def _open_link(self) -> None:
        self._link_closed = asyncio.Event()
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        link = make_link(self.conn, self._on_bytes, self._on_link_closed)
        await link.open()
        self._link = link
        self.log.info("vehicle_link_open", connection=str(self.conn))

    def _drop_link(self) -> None:
        self._sent_setpoint = None
        if self._link is not None:
            self._link.close()
            self._link = None
        self._set_link(False)

    def _on_link_closed(self, reason: str) -> None:
        self.log.warning("vehicle_link_closed", reason=reason)
        self._link_closed.set()

    def _set_link(self, up: bool) -> None:
        if up == self.link_up:
            return
        self.link_up = up
        if not up:
            self.counters.link_losses += 1
            self.log.warning("vehicle_link_down", phase=self.phase)
        else:
            self.log.info("vehicle_link_up", target_system=self.target_system)
        self.on_link(up)

    def _housekeep(self) -> None:
        """Our HEARTBEAT to the vehicle every second, the vehicle's HEARTBEAT timeout, and
        the setpoint keep-alive, every ``_housekeeping_s``.

        It runs on the wake-up of the first position report after it is due, and from a
        timer only when no report comes in time (the link is down or the stream stopped):
        each wake-up of the agent costs more than this work. The timer is pushed back on
        every run, so while reports flow it never fires.
        """
        now = time.monotonic()
        self._housekept_at = now
        if self._housekeeping_timer is not None:
            self._housekeeping_timer.cancel()
        self._housekeeping_timer = asyncio.get_running_loop().call_later(
            HOUSEKEEPING_LATE * self._housekeeping_s, self._housekeep)
        if self._link is not None and now - self._beat_at >= 1.0 - 1e-3:
            self._beat_at = now
            self._send(
                self.mav.heartbeat_encode(
                    mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                    mavlink.MAV_AUTOPILOT_INVALID,
                    0,
                    0,
                    mavlink.MAV_STATE_ACTIVE,
                )
            )
        if self.link_up and self._last_hb_mono is not None:
            if now - self._last_hb_mono > self.link_timeout_s:
                self.log.warning("vehicle_heartbeat_timeout", timeout_s=self.link_timeout_s)
                self._set_link(False)
                self._link_closed.set()  # reopen the link and start the bring-up again
        if self.link_up:
            self._keep_setpoint_alive(now)

    def _send(self, msg) -> None:
        try:
            self.mav.send(msg)
        except Exception as exc:  # noqa: BLE001 - encoding a bad value must not stop the loop
            self._error("encode_failed", f"{msg.get_type()}: {exc}")

    # -- receive -----------------------------------------------------------------------

    def _on_bytes(self, data: bytes) -> None:
        self.counters.bytes_in += len(data)
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - the codec must never take the daemon down
            msgs = []
            self.counters.bad_frames += 1
            self.mav.buf = bytearray()
            self.mav.buf_index = 0
        if self._link is not None and self._link.datagram and self.mav.buf_len() > 0:
            # a datagram carries whole frames: a partial one left over is truncated garbage
            self.counters.truncated_datagrams += 1
            self.mav.buf = bytearray()
            self.mav.buf_index = 0
            self.mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        for m in msgs:
            try:
                self._handle(m)
            except Exception as exc:  # noqa: BLE001
                self.counters.bad_frames += 1
                self._error("bad_message", f"{m.get_type()}: {exc}")

    def _handle(self, m) -> None:
        mtype = m.get_type()
        if mtype == "BAD_DATA":
            self.counters.bad_frames += 1
            return
        src = m.get_srcSystem()
        if self.target_system is None:
            if mtype == "HEARTBEAT" and m.autopilot != mavlink.MAV_AUTOPILOT_INVALID and m.type not in (
                mavlink.MAV_TYPE_GCS,
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
            ):
                self.target_system = src
                self.target_component = m.get_srcComponent()
                if self._fixed_source is None:
                    self.mav.srcSystem = src
                self.log.info("vehicle_found", system=src, component=self.target_component, autopilot=m.autopilot)
            else:
                self.counters.foreign_frames += 1
                return
        if src != self.target_system:
            self.counters.foreign_frames += 1
            return
        self.counters.frames_in += 1
        if mtype == "HEARTBEAT":
            if m.get_srcComponent() != self.target_component:
                return
            self._last_hb_mono = time.monotonic()
            armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            if m.custom_mode != self.custom_mode:
                self._sent_setpoint = None  # a mode change drops the vehicle's target: the next setpoint goes out
            if m.custom_mode != self.custom_mode or armed != self.armed:
                self._fly_wake.set()  # the fly loop checks the mode (a fallback, a disarm)
            self.armed = armed
            self.custom_mode = m.custom_mode
            self.system_status = m.system_status
            self._set_link(True)
            self._hb_event.set()
        elif mtype == "GLOBAL_POSITION_INT":
            x, y, z = self.origin.to_local(m.lat / 1e7, m.lon / 1e7, m.alt / 1000.0)
            self.relative_alt_m = m.relative_alt / 1000.0
            if self.landed_state is not None and self.landed_state != mavlink.MAV_LANDED_STATE_UNDEFINED:
                airborne = self.landed_state in (
                    mavlink.MAV_LANDED_STATE_IN_AIR,
                    mavlink.MAV_LANDED_STATE_TAKEOFF,
                    mavlink.MAV_LANDED_STATE_LANDING,
                )
            else:
                airborne = self.armed and self.relative_alt_m > 0.5
            # NED cm/s to ENU m/s
            self.sample = VehicleSample(x, y, z, m.vy / 100.0, m.vx / 100.0, -m.vz / 100.0, airborne)
            self._telemetry_event.set()
            self.on_sample(self.sample)
            if self._housekeeping_timer is not None and time.monotonic() - self._housekept_at >= self._housekeeping_s:
                self._housekeep()
        elif mtype == "GPS_RAW_INT":
            self.gps_fix = m.fix_type
            if m.fix_type >= 3 and m.time_usec > _UNIX_US_PLAUSIBLE:
                self.on_time(m.time_usec / 1e6, time.monotonic())
            self._telemetry_event.set()
        elif mtype == "SYSTEM_TIME":
            if m.time_unix_usec > _UNIX_US_PLAUSIBLE:
                self.on_time(m.time_unix_usec / 1e6, time.monotonic())
        elif mtype == "EKF_STATUS_REPORT":
            self.ekf_flags = m.flags
            self._telemetry_event.set()
        elif mtype == "EXTENDED_SYS_STATE":
            self.landed_state = m.landed_state
        elif mtype == "STATUSTEXT":
            text = m.text.rstrip("\x00") if isinstance(m.text, str) else str(m.text)
            self.last_statustext = text
            self.log.info("vehicle_statustext", text=text, severity=m.severity)
        elif mtype == "COMMAND_ACK":
            fut = self._acks.get(m.command)
            if fut is not None and not fut.done():
                if m.result == mavlink.MAV_RESULT_IN_PROGRESS:
                    return
                fut.set_result(m.result)

    # -- commands ----------------------------------------------------------------------

    async def command(
        self, cmd: int, *params: float, timeout_s: float | None = None, retries: int | None = None
    ) -> int:
        """COMMAND_LONG, waiting for its COMMAND_ACK; retried on timeout with ``confirmation`` counted up.

        Returns MAV_RESULT_ACCEPTED; raises CommandRefused for any other result and
        CommandTimeout if no ACK came after all tries.
        """
        name = COMMAND_NAMES.get(cmd, str(cmd))
        timeout_s = self.command_timeout_s if timeout_s is None else timeout_s
        tries = self.command_retries if retries is None else retries
        p = list(params) + [0.0] * (7 - len(params))
        loop = asyncio.get_running_loop()
        for attempt in range(tries):
            if self.target_system is None:
                raise CommandTimeout(name, "no vehicle")
            fut = loop.create_future()
            self._acks[cmd] = fut
            self.counters.commands_sent += 1
            self._send(
                self.mav.command_long_encode(
                    self.target_system, self.target_component, cmd, min(attempt, 255), *[float(v) for v in p]
                )
            )
            try:
                result = await asyncio.wait_for(fut, timeout_s)
            except asyncio.TimeoutError:
                self.log.warning("command_no_ack", command=name, attempt=attempt + 1, of=tries, timeout_s=timeout_s)
                continue
            finally:
                if self._acks.get(cmd) is fut:
                    del self._acks[cmd]
            if result == mavlink.MAV_RESULT_ACCEPTED:
                return result
            self.counters.commands_refused += 1
            raise CommandRefused(name, result, self.last_statustext or "")
        self.counters.command_timeouts += 1
        raise CommandTimeout(name, f"not acknowledged after {tries} tries of {timeout_s:g} s")

    async def _wait_until(self, pred: Callable[[], bool], timeout_s: float | None, event: asyncio.Event) -> bool:
        loop = asyncio.get_running_loop()
        deadline = None if timeout_s is None else loop.time() + timeout_s
        while not pred():
            remaining = None if deadline is None else deadline - loop.time()
            if remaining is not None and remaining <= 0:
                return False
            event.clear()
            try:
                await asyncio.wait_for(event.wait(), None if remaining is None else min(remaining, 1.0))
            except asyncio.TimeoutError:
                pass
        return True

    async def _set_mode(self, mode: int) -> None:
        name = str(mode_name(mode))
        try:
            await self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)
        except CommandRefused as exc:
            if exc.result != mavlink.MAV_RESULT_UNSUPPORTED:
                raise
            # older autopilots: the SET_MODE message, confirmed by heartbeat only
            self._send(self.mav.set_mode_encode(self.target_system, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode))
        if not await self._wait_until(lambda: self.custom_mode == mode, 3.0, self._hb_event):
            raise CommandFailed("DO_SET_MODE", f"accepted but heartbeat still shows {mode_name(self.custom_mode)}, not {name}")
        self.log.info("vehicle_mode", mode=name)

    # -- bring-up and flight -----------------------------------------------------------

    def _ekf_ok(self) -> bool:
        if self.ekf_flags is None:
            return False
        return (self.ekf_flags & EKF_REQUIRED) == EKF_REQUIRED and not (self.ekf_flags & EKF_BAD)

    def _ready(self) -> bool:
        return self.gps_fix >= 3 and self._ekf_ok() and self.sample is not None

    def _error(self, what: str, detail: str) -> None:
        self.last_error = f"{what}: {detail}"
        self.log.error(what, detail=detail, phase=self.phase)

    async def _step(self, phase: str, fn: Callable[[], Any]) -> None:
        """Run one bring-up step until it succeeds, logging each failure, with back-off."""
        self.phase = phase
        backoff = 1.0
        while True:
            try:
                await fn()
                return
            except CommandFailed as exc:
                kind = "command_refused" if isinstance(exc, CommandRefused) else "command_failed"
                self._error(kind, f"{phase}: {exc}")
            await asyncio.sleep(backoff)
            backoff = min(backoff * 2, self.max_backoff_s)

    async def _session(self) -> None:
        self.phase = "waiting_heartbeat"
        if self._fixed_target is None:
            self.target_system = None
        await self._wait_until(lambda: self.link_up, None, self._hb_event)
        self.phase = "requesting_streams"
        await self._request_streams()
        flying = self.armed and self.sample is not None and self.sample.airborne
        if not flying:
            self.phase = "waiting_ready"
            await self._wait_until(lambda: self.sample is not None, 10.0, self._telemetry_event)
            if not await self._wait_until(self._ready, self.ready_timeout_s, self._telemetry_event):
                self._error("vehicle_not_ready", f"gps_fix={self.gps_fix} ekf_flags={self.ekf_flags}")
                raise _LinkLost()
            self.log.info("vehicle_ready", gps_fix=self.gps_fix, ekf_flags=self.ekf_flags)
            await self._bring_up()
        else:
            self.log.info("vehicle_already_flying", z=round(self.sample.z, 1))
            await self._step("setting_guided", lambda: self._set_mode(GUIDED))
        self.phase = "flying"
        self.last_error = None
        await self._fly()

    async def _bring_up(self) -> None:
        while True:
            await self._step("setting_guided", lambda: self._set_mode(GUIDED))
            await self._step("arming", self._arm)
            if not self.armed:
                continue
            await self._step("taking_off", self._takeoff)
            if self.armed and self.sample is not None and self.sample.airborne:
                return

    async def _arm(self) -> None:
        if self.armed:
            return
        if self.custom_mode != GUIDED:
            await self._set_mode(GUIDED)
        await self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if not await self._wait_until(lambda: self.armed, 3.0, self._hb_event):
            raise CommandFailed("ARM_DISARM", "accepted but heartbeat does not show armed")
        self.home_z = self.sample.z if self.sample is not None else None
        self.log.info("vehicle_armed")

    async def _takeoff(self) -> None:
        if not self.armed:
            return  # disarmed meanwhile (e.g. auto-disarm): the outer loop arms again
        if self.custom_mode != GUIDED:
            await self._set_mode(GUIDED)
        home_z = self.home_z if self.home_z is not None else (self.sample.z if self.sample else 0.0)
        rel = max(2.0, self.takeoff_altitude_m - home_z)
        await self.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, rel)
        self.log.info("vehicle_takeoff", altitude_m=self.takeoff_altitude_m, relative_m=round(rel, 1))
        goal = home_z + 0.9 * rel
        ok = await self._wait_until(
            lambda: (self.sample is not None and self.sample.z >= goal) or not self.armed,
            self.takeoff_timeout_s,
            self._telemetry_event,
        )
        if not self.armed:
            raise CommandFailed("NAV_TAKEOFF", "vehicle disarmed during take-off")
        if not ok:
            raise CommandFailed("NAV_TAKEOFF", f"climb not reached in {self.takeoff_timeout_s:g} s")

    def _desired_mode(self) -> int | None:
        kind = getattr(self.setpoint, "kind", None)
        if kind in ("goto", "velocity", "hold"):
            return GUIDED
        if kind == "rtl":
            return RTL
        if kind == "land":
            return LAND
        return None

    async def _fly(self) -> None:
        """Keep the vehicle in the mode the setpoint needs.

        Setpoints go out from ``set_setpoint`` as the core makes them, and again from the
        housekeeping when none went out for ``setpoint_period_s``. This loop sleeps
        until something needs a mode: a setpoint of another kind, or a HEARTBEAT with
        another mode or arming state (a fallback). A refused mode change is tried again
        every MODE_RETRY_S.
        """
        loop = asyncio.get_running_loop()
        last_mode_try = -math.inf
        while True:
            self._fly_wake.clear()
            want = self._desired_mode()
            retry_in = None
            if want is not None and self.custom_mode != want:
                retry_in = last_mode_try + MODE_RETRY_S - loop.time()
                if retry_in <= 0:
                    last_mode_try = loop.time()
                    if want == GUIDED:
                        if not self.armed:
                            self.log.warning("vehicle_disarmed_in_flight", mode=mode_name(self.custom_mode))
                            self.phase = "waiting_ready"
                            await self._wait_until(self._ready, self.ready_timeout_s, self._telemetry_event)
                            await self._bring_up()
                            self.phase = "flying"
                            continue
                        self.counters.mode_fallbacks += 1
                        self.log.warning("vehicle_mode_fallback", mode=mode_name(self.custom_mode), want="GUIDED")
                    try:
                        await self._set_mode(want)
                    except CommandFailed as exc:
                        self._error("command_refused" if isinstance(exc, CommandRefused) else "command_failed", f"flying: {exc}")
                    continue
            elif want == GUIDED and self.setpoint != self._sent_setpoint:
                self._send_setpoint()  # GUIDED is (back) on: its target goes out at once
            if retry_in is None:
                await self._fly_wake.wait()
            else:
                try:
                    await asyncio.wait_for(self._fly_wake.wait(), retry_in)
                except asyncio.TimeoutError:
                    pass

    def _keep_setpoint_alive(self, now: float) -> None:
        """Send the last setpoint again if none went out for ``setpoint_period_s`` (monotonic ``now``)."""
        if (self.phase == "flying" and self.custom_mode == GUIDED and self._desired_mode() == GUIDED
                and now - self._setpoint_sent_at >= 0.9 * self.setpoint_period_s):
            self._send_setpoint()

    def _send_setpoint(self) -> None:
        sp = self.setpoint
        kind = getattr(sp, "kind", None)
        tb = int((time.monotonic() - self._t0) * 1000) & 0xFFFFFFFF
        if kind == "velocity":
            msg = self.mav.set_position_target_global_int_encode(
                tb, self.target_system, self.target_component, mavlink.MAV_FRAME_GLOBAL_INT, MASK_VELOCITY,
                0, 0, 0.0, float(sp.vy), float(sp.vx), float(-sp.vz), 0, 0, 0, 0, 0,
            )  # ENU -> NED
        elif kind in ("goto", "hold"):
            if kind == "hold":
                x, y, z = _point(sp)
                if x is None:
                    if self._hold_point is None and self.sample is not None:
                        self._hold_point = (self.sample.x, self.sample.y, self.sample.z)
                    if self._hold_point is None:
                        return
                    x, y, z = self._hold_point
            else:
                x, y, z = float(sp.x), float(sp.y), float(sp.z)
                self._maybe_change_speed(getattr(sp, "speed", None))
            lat, lon, alt = self.origin.to_global(x, y, z)
            msg = self.mav.set_position_target_global_int_encode(
                tb, self.target_system, self.target_component, mavlink.MAV_FRAME_GLOBAL_INT, MASK_POSITION,
                int(round(lat * 1e7)), int(round(lon * 1e7)), float(alt), 0, 0, 0, 0, 0, 0, 0, 0,
            )
        else:
            return
        self.counters.setpoints_sent += 1
        self._setpoint_sent_at = time.monotonic()
        self._sent_setpoint = sp
        self._send(msg)

    def _maybe_change_speed(self, speed: float | None) -> None:
        if speed is None or not speed > 0 or (self._sent_speed is not None and abs(speed - self._sent_speed) < 0.05):
            return
        if self._speed_task is not None and not self._speed_task.done():
            return
        self._sent_speed = speed

        async def change() -> None:
            try:
                await self.command(mavlink.MAV_CMD_DO_CHANGE_SPEED, 1, speed, -1)
            except CommandFailed as exc:
                self._sent_speed = None
                self._error("command_failed", f"speed {speed:g} m/s: {exc}")

        self._speed_task = asyncio.get_running_loop().create_task(change())

    async def _request_streams(self) -> None:
        legacy = False
        for msg_id, hz in self.streams.items():
            try:
                await self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, -1 if hz is None else 1e6 / hz,
                                   timeout_s=1.0, retries=2)
            except CommandRefused as exc:
                # FAILED: the vehicle does not send this message; UNSUPPORTED: it lacks the command
                self.log.warning("stream_request_failed", message=msg_id, detail=str(exc))
                legacy = legacy or exc.result == mavlink.MAV_RESULT_UNSUPPORTED
            except CommandFailed as exc:
                self.log.warning("stream_request_failed", message=msg_id, detail=str(exc))
                legacy = True
        if legacy:
            # older autopilots: REQUEST_DATA_STREAM (no ACK defined), position at the highest rate
            self._send(self.mav.request_data_stream_encode(
                self.target_system, self.target_component, mavlink.MAV_DATA_STREAM_ALL,
                int(max(hz for hz in self.streams.values() if hz is not None)), 1
            ))


def _point(sp: Any) -> tuple[float | None, float | None, float | None]:
    x, y, z = getattr(sp, "x", None), getattr(sp, "y", None), getattr(sp, "z", None)
    if x is None or y is None or z is None:
        return None, None, None
    if isinstance(x, float) and math.isnan(x):
        return None, None, None
    return float(x), float(y), float(z)
