"""VehicleDriver against a small in-test autopilot speaking real MAVLink bytes over real sockets.

The fake autopilot here exists only to exercise the driver: ArduCopter-like mode numbers,
arming checks (GPS fix + EKF flags), NAV_TAKEOFF only when armed in GUIDED, and switchable
misbehaviour (refuse to arm, never acknowledge, fall back to LOITER, drop the link).
"""
from __future__ import annotations

import asyncio
import contextlib
import math
import os
import socket
import time
from dataclasses import dataclass

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.protocol.core import Setpoint as Sp
from agent.vehicle.driver import VehicleDriver
from agent.vehicle.connection import ConnectionStringError, parse_connection
from agent.vehicle.messages import MASK_POSITION, MASK_VELOCITY
from mavkit.modes import CopterMode
GUIDED, LOITER, RTL = CopterMode.GUIDED, CopterMode.LOITER, CopterMode.RTL
from mavkit.geo import Origin

WAIT_S = 20.0
ORIGIN = Origin(1.2966, 103.7764, 10.0)


def free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def wait_for(pred, timeout: float = WAIT_S, what: str = "condition") -> None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while not pred():
        if loop.time() > deadline:
            raise AssertionError(f"{what} not met in {timeout} s")
        await asyncio.sleep(0.02)


class RecordingLog:
    def __init__(self) -> None:
        self.records: list[tuple[str, str, dict]] = []

    def _rec(self, level):
        return lambda event, **kw: self.records.append((level, event, kw))

    def __getattr__(self, level):
        if level in ("debug", "info", "warning", "error"):
            return self._rec(level)
        raise AttributeError(level)

    def events(self, name: str) -> list[dict]:
        return [kw for _, e, kw in self.records if e == name]


@dataclass
class Behaviour:
    boot_delay_s: float = 0.0
    arm_result: int | None = mavlink.MAV_RESULT_ACCEPTED  # None: never ack
    ack_commands: bool = True
    climb_mps: float = 20.0
    position_every: int = 1  # GLOBAL_POSITION_INT on every k-th 50 ms step of the stream


class FakeAutopilot:
    """One vehicle: sysid 7, starts on the ground at mission (x, y) = home, AMSL = origin alt."""

    def __init__(self, behaviour: Behaviour | None = None, home=(5.0, -3.0)) -> None:
        self.b = behaviour or Behaviour()
        self.mav = mavlink.MAVLink(self, srcSystem=7, srcComponent=1)
        self.mode = 0  # STABILIZE
        self.armed = False
        self.x, self.y = home
        self.z = 0.0
        self.target_z: float | None = None
        self.t0 = time.monotonic()
        self.commands: list[tuple[int, float, int]] = []  # (command, param1, confirmation)
        self.setpoints: list = []
        self.sent: list[bytes] = []
        self.peer_msgs: list = []
        self._write = None
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self.arm_attempts = 0
        self.positions_at: list[float] = []  # monotonic s each GLOBAL_POSITION_INT went out
        self.beats_at: list[float] = []  # monotonic s each of the driver's HEARTBEATs came in
        self.silent = False  # hung: sends nothing, the connection stays open

    # codec sink
    def write(self, buf: bytes) -> None:
        if self._write is not None:
            self._write(bytes(buf))

    def ready(self) -> bool:
        return time.monotonic() - self.t0 >= self.b.boot_delay_s

    def feed(self, data: bytes) -> None:
        for m in self._parser.parse_buffer(data) or []:
            self.peer_msgs.append(m)
            t = m.get_type()
            if t == "HEARTBEAT":
                self.beats_at.append(time.monotonic())
            elif t == "COMMAND_LONG":
                self._command(m)
            elif t == "SET_POSITION_TARGET_GLOBAL_INT":
                self.setpoints.append(m)
                if self.mode == GUIDED and self.armed and not (m.type_mask & 1):
                    x, y, z = ORIGIN.to_local(m.lat_int / 1e7, m.lon_int / 1e7, m.alt)
                    self.x, self.y, self.target_z = x, y, z

    def _ack(self, cmd: int, result: int) -> None:
        if self.b.ack_commands:
            self.mav.send(self.mav.command_ack_encode(cmd, result, 0, 0, 255, 191))

    def _command(self, m) -> None:
        self.commands.append((m.command, m.param1, m.confirmation))
        c = m.command
        if c == mavlink.MAV_CMD_DO_SET_MODE:
            self.mode = int(m.param2)
            self._ack(c, mavlink.MAV_RESULT_ACCEPTED)
        elif c == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            self.arm_attempts += 1
            if self.b.arm_result is None:
                return
            if not self.ready():
                self.mav.send(self.mav.statustext_encode(3, b"PreArm: EKF not ready"))
                self._ack(c, mavlink.MAV_RESULT_FAILED)
                return
            if self.b.arm_result == mavlink.MAV_RESULT_ACCEPTED:
                self.armed = m.param1 == 1
            else:
                self.mav.send(self.mav.statustext_encode(3, b"PreArm: Throttle below failsafe"))
            self._ack(c, self.b.arm_result)
        elif c == mavlink.MAV_CMD_NAV_TAKEOFF:
            if self.armed and self.mode == GUIDED:
                self.target_z = m.param7
                self._ack(c, mavlink.MAV_RESULT_ACCEPTED)
            else:
                self._ack(c, mavlink.MAV_RESULT_DENIED)
        else:
            self._ack(c, mavlink.MAV_RESULT_ACCEPTED)

    async def stream(self) -> None:
        period = 0.05
        n = 0
        while True:
            if self.silent:
                await asyncio.sleep(period)
                continue
            if self.target_z is not None and self.armed:
                dz = self.target_z - self.z
                self.z += max(-self.b.climb_mps * period, min(self.b.climb_mps * period, dz))
            if self.mode == RTL and self.armed:
                self.z = max(0.0, self.z - 20 * period)
            if n % 4 == 0:
                base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
                self.mav.send(self.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.mode, 4))
                self.mav.send(self.mav.system_time_encode(int((1_700_000_000 + time.monotonic() - self.t0) * 1e6), 0))
            lat, lon, alt = ORIGIN.to_global(self.x, self.y, self.z)
            if n % self.b.position_every == 0:
                self.positions_at.append(time.monotonic())
                self.mav.send(self.mav.global_position_int_encode(0, round(lat * 1e7), round(lon * 1e7), round(alt * 1000), int(self.z * 1000), 0, 0, 0, 0))
            ok = self.ready()
            self.mav.send(self.mav.gps_raw_int_encode(0, 3 if ok else 1, int(lat * 1e7), int(lon * 1e7), 0, 0, 0, 0, 0, 10))
            flags = 0x37F & ~mavlink.EKF_CONST_POS_MODE if ok else mavlink.EKF_ATTITUDE | mavlink.EKF_CONST_POS_MODE
            self.mav.send(self.mav.ekf_status_report_encode(flags, 0, 0, 0, 0, 0))
            n += 1
            await asyncio.sleep(period)


class TcpAutopilot(FakeAutopilot):
    async def start(self) -> int:
        self.server = await asyncio.start_server(self._client, "127.0.0.1", 0)
        self.port = self.server.sockets[0].getsockname()[1]
        self.writer = None
        self.task = asyncio.create_task(self.stream())
        return self.port

    async def _client(self, reader, writer) -> None:
        self.writer = writer
        self._write = writer.write
        try:
            while data := await reader.read(4096):
                self.feed(data)
        except (ConnectionError, asyncio.CancelledError):
            pass

    def drop_client(self) -> None:
        if self.writer is not None:
            self._write = None
            self.writer.transport.abort()
            self.writer = None

    async def stop(self) -> None:
        self.task.cancel()
        self.drop_client()
        self.server.close()


def make_driver(conn: str, log: RecordingLog, **kw) -> tuple[VehicleDriver, dict]:
    seen = {"samples": [], "links": [], "times": []}
    d = VehicleDriver(
        parse_connection(conn),
        ORIGIN,
        takeoff_altitude_m=30.0,
        setpoint_period_s=kw.pop("setpoint_period_s", 0.05),
        on_sample=seen["samples"].append,
        on_link=seen["links"].append,
        on_time=lambda g, m: seen["times"].append(g),
        log=log,
        command_timeout_s=kw.pop("command_timeout_s", 0.5),
        max_backoff_s=kw.pop("max_backoff_s", 0.5),
        **kw,
    )
    return d, seen


@contextlib.asynccontextmanager
async def tcp_flight(behaviour: "Behaviour | None" = None, **kw):
    """An in-test autopilot on TCP and a running driver against it; both stopped afterwards."""
    ap = TcpAutopilot(behaviour)
    port = await ap.start()
    log = RecordingLog()
    d, seen = make_driver(f"tcp:127.0.0.1:{port}", log, **kw)
    task = asyncio.create_task(d.run())
    try:
        yield ap, d, seen, log, task
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        await ap.stop()


# -- connection strings -------------------------------------------------------------------


def test_parse_connection() -> None:
    assert parse_connection("udpin:127.0.0.1:14550").kind == "udpin"
    assert parse_connection("udp:0.0.0.0:14550").kind == "udpin"
    assert parse_connection("udpout:127.0.0.1:14550").port == 14550
    assert parse_connection("tcp:localhost:5760").host == "127.0.0.1"
    assert parse_connection("tcpin:0.0.0.0:5760").kind == "tcpin"
    s = parse_connection("/dev/ttyUSB0,57600")
    assert (s.kind, s.device, s.baud) == ("serial", "/dev/ttyUSB0", 57600)
    assert parse_connection("/dev/ttyACM0:115200").baud == 115200


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("", "empty"),
        ("tcp:127.0.0.1", "HOST:PORT"),
        ("udpout:127.0.0.1:x", "not a number"),
        ("tcp:127.0.0.1:99999", "out of range"),
        ("/dev/ttyUSB0,12345", "unsupported baud"),
        ("bogus", "not a connection string"),
        ("udpout::14550", "destination"),
    ],
)
def test_parse_connection_errors(text: str, fragment: str) -> None:
    with pytest.raises(ConnectionStringError, match=fragment):
        parse_connection(text)


# -- bring-up and flight ------------------------------------------------------------------


async def test_bring_up_over_tcp_and_fly_setpoints() -> None:
    async with tcp_flight(Behaviour(boot_delay_s=1.0)) as (ap, d, seen, log, task):
        await wait_for(lambda: d.phase == "flying", what="flying")
        assert ap.armed and ap.mode == GUIDED
        assert seen["links"] == [True]
        # the first arm was not tried before the vehicle reported GPS fix and EKF ready
        assert ap.arm_attempts == 1
        # streams were requested with SET_MESSAGE_INTERVAL
        assert any(c == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL for c, _, _ in ap.commands)
        # take-off altitude is relative to the home (origin alt == home alt here)
        assert any(c == mavlink.MAV_CMD_NAV_TAKEOFF for c, _, _ in ap.commands)
        assert seen["samples"][-1].z >= 27.0 and seen["samples"][-1].airborne
        assert seen["times"] and seen["times"][-1] > 1_700_000_000

        d.set_setpoint(Sp("goto", x=40.0, y=-25.0, z=35.0, speed=8.0))
        await wait_for(lambda: ap.setpoints and ap.setpoints[-1].type_mask == MASK_POSITION, what="position target")
        m = ap.setpoints[-1]
        assert m.coordinate_frame == mavlink.MAV_FRAME_GLOBAL_INT
        x, y, z = ORIGIN.to_local(m.lat_int / 1e7, m.lon_int / 1e7, m.alt)
        assert math.isclose(x, 40.0, abs_tol=0.05) and math.isclose(y, -25.0, abs_tol=0.05)
        assert math.isclose(m.alt, ORIGIN.alt + 35.0, abs_tol=0.01)  # AMSL
        await wait_for(lambda: any(c == mavlink.MAV_CMD_DO_CHANGE_SPEED and p == 1 for c, p, _ in ap.commands), what="speed")
        await wait_for(lambda: abs(seen["samples"][-1].x - 40.0) < 0.1, what="sample follows")

        d.set_setpoint(Sp("velocity", vx=1.0, vy=2.0, vz=0.5))
        await wait_for(lambda: ap.setpoints[-1].type_mask == MASK_VELOCITY, what="velocity target")
        m = ap.setpoints[-1]
        assert (m.vx, m.vy, m.vz) == pytest.approx((2.0, 1.0, -0.5))  # NED

        d.set_setpoint(Sp("land"))
        await wait_for(lambda: ap.mode == 9 and d.status()["mode"] == "LAND", what="RTL")
        assert not task.done()


async def test_refuses_to_arm_logs_and_retries_then_flies() -> None:
    async with tcp_flight(Behaviour(arm_result=mavlink.MAV_RESULT_DENIED)) as (ap, d, _, log, task):
        await wait_for(lambda: ap.arm_attempts >= 3, what="arm retries")
        refused = log.events("command_refused")
        assert refused and "DENIED" in refused[-1]["detail"] and "ARM_DISARM" in refused[-1]["detail"]
        assert "Throttle below failsafe" in refused[-1]["detail"]  # the vehicle's reason is carried
        assert d.phase == "arming" and not task.done()
        assert d.status()["commands_refused"] >= 3
        assert "ARM_DISARM" in d.status()["last_error"]
        ap.b.arm_result = mavlink.MAV_RESULT_ACCEPTED  # the pilot fixed it
        await wait_for(lambda: d.phase == "flying", what="flying after refusals")


async def test_never_acks_times_out_and_retries_without_crash() -> None:
    async with tcp_flight(Behaviour(arm_result=None), command_timeout_s=0.2) as (ap, d, _, log, task):
        await wait_for(lambda: d.counters.command_timeouts >= 2, what="command timeouts")
        assert not task.done()
        assert d.phase == "arming"
        no_ack = log.events("command_no_ack")
        assert no_ack and no_ack[0]["command"] == "ARM_DISARM"
        # each retry counts the confirmation field up
        confs = [conf for c, _, conf in ap.commands if c == mavlink.MAV_CMD_COMPONENT_ARM_DISARM]
        assert confs[:3] == [0, 1, 2]
        failed = log.events("command_failed")
        assert failed and "not acknowledged" in failed[-1]["detail"]


async def test_mode_fallback_is_corrected() -> None:
    async with tcp_flight() as (ap, d, _, log, task):
        await wait_for(lambda: d.phase == "flying")
        d.set_setpoint(Sp("goto", x=1.0, y=2.0, z=30.0))
        ap.mode = LOITER  # e.g. the pilot or a failsafe switched modes
        await wait_for(lambda: d.counters.mode_fallbacks >= 1 and ap.mode == GUIDED, what="GUIDED restored")
        assert log.events("vehicle_mode_fallback")[0]["mode"] == "LOITER"


async def test_a_setpoint_is_kept_alive_while_the_core_is_silent_and_repeats_are_not_resent() -> None:
    async with tcp_flight(setpoint_period_s=0.5) as (ap, d, _, log, task):
        await wait_for(lambda: d.phase == "flying")
        d.set_setpoint(Sp("goto", x=5.0, y=6.0, z=30.0))
        await wait_for(lambda: ap.setpoints, what="first setpoint")
        first = len(ap.setpoints)
        for _ in range(20):  # the core repeating itself every tick
            d.set_setpoint(Sp("goto", x=5.0, y=6.0, z=30.0))
        await asyncio.sleep(0.2)
        assert len(ap.setpoints) == first
        await asyncio.sleep(1.3)  # silent core: the driver sends it again about every 0.5 s
        again = ap.setpoints[first:]
        assert 2 <= len(again) <= 4
        assert all(m.lat_int == ap.setpoints[0].lat_int and m.lon_int == ap.setpoints[0].lon_int for m in again)


async def test_housekeeping_rides_on_position_reports_while_they_come() -> None:
    """Our HEARTBEAT to the vehicle goes out on the wake-up of a position report, not on a
    timer's of its own: each one follows a report at once (reports here every 0.3 s, while a
    1 s timer of its own would drift 0.1 s against them each beat)."""
    async with tcp_flight(Behaviour(position_every=6), setpoint_period_s=1.0) as (ap, d, _, log, task):
        await wait_for(lambda: d.link_up, what="link up")
        await asyncio.sleep(1.2)
        ap.beats_at.clear()
        await asyncio.sleep(4.2)
        beats = list(ap.beats_at)
        assert 3 <= len(beats) <= 5
        lags = [t - max(p for p in ap.positions_at if p <= t) for t in beats]
        assert max(lags) < 0.05, lags


async def test_a_silent_vehicle_times_out_on_the_housekeeping_timer() -> None:
    """No reports, so no report wake-ups: the timer alone notices the HEARTBEATs stopped."""
    async with tcp_flight(link_timeout_s=0.6) as (ap, d, seen, log, task):
        await wait_for(lambda: d.phase == "flying")
        ap.silent = True
        went_silent = time.monotonic()
        await wait_for(lambda: seen["links"][-1:] == [False], timeout=5.0, what="link down")
        # the timeout, then at most 1.5 housekeeping periods (0.1 s here) and some slack
        assert time.monotonic() - went_silent < 0.6 + 0.5
        assert log.events("vehicle_heartbeat_timeout")
        ap.silent = False
        await wait_for(lambda: seen["links"][-1:] == [True] and d.phase == "flying", what="back")


async def test_link_loss_reconnects_without_rearming() -> None:
    async with tcp_flight(link_timeout_s=1.0) as (ap, d, seen, log, task):
        await wait_for(lambda: d.phase == "flying")
        arms = ap.arm_attempts
        ap.drop_client()
        await wait_for(lambda: seen["links"][-1:] == [False], what="link down")
        await wait_for(lambda: seen["links"][-1:] == [True] and d.phase == "flying", what="reconnected")
        assert ap.arm_attempts == arms  # still flying: no second arm, no second take-off
        assert d.counters.reconnects >= 1 and d.counters.link_losses >= 1


async def test_malformed_frames_are_dropped_and_counted() -> None:
    async with tcp_flight() as (ap, d, _, log, task):
        await wait_for(lambda: d.link_up, what="link up")
        good = ap.mav.heartbeat_encode(2, 3, 0, 0, 4).pack(ap.mav)
        bad_crc = bytearray(good)
        bad_crc[-1] ^= 0xFF
        unknown_id = bytearray(good)
        unknown_id[7:10] = b"\x99\x99\x00"  # msgid 39321: not in the dialect
        ap._write(b"\x00garbage\xfe\x01" + bytes(bad_crc) + bytes(unknown_id) + os.urandom(300))
        await wait_for(lambda: d.counters.bad_frames >= 3, what="bad frames counted")
        await wait_for(lambda: d.phase == "flying", what="still works")
        assert not task.done()


async def test_udpin_link_and_truncated_datagrams() -> None:
    ap = FakeAutopilot()
    port = free_port(socket.SOCK_DGRAM)
    log = RecordingLog()
    d, _ = make_driver(f"udpin:127.0.0.1:{port}", log)
    task = asyncio.create_task(d.run())
    loop = asyncio.get_running_loop()

    class P(asyncio.DatagramProtocol):
        def datagram_received(self, data, addr):
            ap.feed(data)

    tr, _ = await loop.create_datagram_endpoint(P, remote_addr=("127.0.0.1", port))
    ap._write = tr.sendto
    stream = asyncio.create_task(ap.stream())
    try:
        await wait_for(lambda: d.phase == "flying", what="flying over udp")
        frame = ap.mav.heartbeat_encode(2, 3, 0, 0, 4).pack(ap.mav)
        tr.sendto(frame[:-4])  # a truncated frame must not poison the next datagram
        await wait_for(lambda: d.counters.truncated_datagrams >= 1)
        before = d.counters.frames_in
        await wait_for(lambda: d.counters.frames_in > before + 5, what="frames after truncation")
    finally:
        stream.cancel()
        task.cancel()
        await asyncio.gather(task, stream, return_exceptions=True)
        tr.close()


async def test_serial_link_over_pty() -> None:
    master, slave = os.openpty()
    path = os.ttyname(slave)
    os.set_blocking(master, False)
    ap = FakeAutopilot()
    loop = asyncio.get_running_loop()

    def readable():
        try:
            ap.feed(os.read(master, 4096))
        except (BlockingIOError, OSError):
            pass

    loop.add_reader(master, readable)

    def write(b: bytes) -> None:
        try:
            os.write(master, b)
        except BlockingIOError:
            pass

    ap._write = write
    stream = asyncio.create_task(ap.stream())
    log = RecordingLog()
    d, _ = make_driver(f"{path},115200", log)
    task = asyncio.create_task(d.run())
    try:
        await wait_for(lambda: d.phase == "flying", what="flying over serial")
        assert ap.armed
    finally:
        stream.cancel()
        task.cancel()
        await asyncio.gather(task, stream, return_exceptions=True)
        loop.remove_reader(master)
        os.close(master)
        os.close(slave)


async def test_safe_stop_holds_in_loiter() -> None:
    async with tcp_flight() as (ap, d, _, log, task):
        await wait_for(lambda: d.phase == "flying")
        result = await d.safe_stop("hold", timeout_s=1.0)
        assert result == "LOITER" and ap.mode == LOITER


# -- the daemon's GPS clock, fed by the vehicle's time reports -----------------------------


def test_gps_clock_follows_earliest_reports_and_ignores_stale_ones() -> None:
    from agent.daemon import GpsClock

    log = RecordingLog()
    c = GpsClock(log, step_s=1.0, backstep_after_s=5.0)
    assert not c.ready
    c.observe(1000.0, 10.0)  # offset 990
    assert c.ready and c.offset == 990.0
    c.observe(1001.0, 11.2)  # arrived 0.2 s late: slewed in, barely
    assert 989.9 < c.offset <= 990.0
    t0 = c.now()
    # a burst of reports queued for 8 s (a paused process reading its socket backlog)
    for k in range(10):
        c.observe(1002.0 + 0.1 * k, 20.0 + 0.001 * k)
    assert 989.9 < c.offset <= 990.0 and c.stale_reports == 10
    assert c.now() >= t0
    assert log.events("clock_step") == []
    # a clock that really went back 100 s is believed after backstep_after_s of agreeing reports
    for k in range(7):
        c.observe(900.0 + 30.0 + k, 30.0 + k)
    assert c.offset == pytest.approx(900.0) and c.steps == 1
    # a jump forward is stepped at once
    c.observe(5000.0, 40.0)
    assert c.offset == 4960.0 and c.steps == 2


async def test_a_tcp_link_that_reaches_itself_is_refused_and_reports_nothing(monkeypatch) -> None:
    """Connecting before the autopilot listens can connect the socket to itself (TCP
    simultaneous open); the agent would then wait for its own HEARTBEATs forever."""
    import socket

    from agent.vehicle.links import TcpLink as _TcpLink

    loop = asyncio.get_running_loop()
    real = loop.create_connection

    async def reaching_itself(factory, host=None, port=None, **kw):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        s.connect(s.getsockname())
        s.setblocking(False)
        return await real(factory, sock=s)

    monkeypatch.setattr(loop, "create_connection", reaching_itself)
    closed: list[str] = []
    link = _TcpLink(parse_connection("tcp:127.0.0.1:5760"), lambda data: None, closed.append)
    with pytest.raises(ConnectionRefusedError, match="reached itself"):
        await link.open()
    await asyncio.sleep(0.05)
    assert closed == [] and link.transport is None
