"""VehicleDriver over real sockets, a pty and sitl's own server, in one event loop.

The message handling is tested in virtual time in tests/unit/test_vehicle.py; these are
the parts that need the operating system: the TCP, UDP and serial links, the codec on
byte streams and datagrams, link closure and the driver's timer. The simulator runs at
ten times real time, and the tests wait on the driver's callbacks, never on a sleep.
"""
from __future__ import annotations

import asyncio
import contextlib
import os
import socket
from collections.abc import AsyncIterator, Callable
from typing import Any

import pytest

from agent.protocol.core import Setpoint
from agent.vehicle.connection import parse_connection
from agent.vehicle.driver import VehicleDriver
from agent.vehicle.links import TcpLink, UdpLink
from agent.vehicle.state import DriverPhase, VehicleReport
from mavkit.geo import Origin
from sitl.server import ServerConfig, Swarm
from sitl.vehicle import VehicleConfig
from tests.conftest import free_udp_port

pytestmark = pytest.mark.integration

ORIGIN = Origin(1.2966, 103.7764, 10.0)
FAST: dict[str, float] = {"WPNAV_SPEED_UP": 1000, "WPNAV_SPEED": 1500, "WPNAV_ACCEL": 800}
WAIT_S = 15.0


class RecordingLog:
    def __init__(self) -> None:
        self.records: list[tuple[str, dict[str, Any]]] = []

    def info(self, event: str, **kw: Any) -> None:
        self.records.append((event, kw))

    warning = error = info

    def events(self, name: str) -> list[dict[str, Any]]:
        return [kw for e, kw in self.records if e == name]


class Watched:
    """A driver whose callbacks record what they get and wake the test."""

    def __init__(self, conn: str, **kw: Any) -> None:
        self.samples: list[VehicleReport] = []
        self.links: list[bool] = []
        self.times: list[float] = []
        self.log = RecordingLog()
        self._changed = asyncio.Event()
        self.driver = VehicleDriver(
            parse_connection(conn), ORIGIN, takeoff_altitude_m=kw.pop("takeoff_altitude_m", 10.0),
            on_sample=self._sample, on_link=self._link, on_time=lambda gps, mono: self.times.append(gps),
            log=self.log, command_timeout_s=kw.pop("command_timeout_s", 0.5), max_backoff_s=0.5, **kw,
        )

    def _sample(self, s: VehicleReport) -> None:
        self.samples.append(s)
        self._changed.set()

    def _link(self, up: bool) -> None:
        self.links.append(up)
        self._changed.set()

    async def until(self, pred: Callable[[], bool], what: str = "condition", timeout: float = WAIT_S) -> None:
        """Wait until ``pred()`` holds, checked on every sample and link change."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while not pred():
            self._changed.clear()
            try:
                await asyncio.wait_for(self._changed.wait(), deadline - loop.time())
            except TimeoutError:
                raise AssertionError(f"{what} not met in {timeout} s (phase {self.driver.phase})") from None

    def flying(self) -> bool:
        return self.driver.phase is DriverPhase.FLYING


@contextlib.asynccontextmanager
async def sitl(udp_to: int | None = None, **habits: Any) -> AsyncIterator[Swarm]:
    config = ServerConfig(
        vehicles=[VehicleConfig(1, (5.0, -3.0), ORIGIN, boot_delay_s=0.5, params=FAST, **habits)], origin=ORIGIN,
        base_port=0, out_host="127.0.0.1" if udp_to else None, out_base_port=udp_to or 0, speedup=10.0, control=None,
    )
    swarm = Swarm(config)
    await swarm.start()
    stop = asyncio.Event()
    task = asyncio.create_task(swarm.run(stop))
    try:
        yield swarm
    finally:
        stop.set()
        await task
        await swarm.close()


@contextlib.asynccontextmanager
async def running(w: Watched) -> AsyncIterator[asyncio.Task[None]]:
    task = asyncio.create_task(w.driver.run())
    try:
        yield task
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)


async def test_over_tcp_the_driver_brings_the_vehicle_up_flies_a_setpoint_and_stops_safely() -> None:
    async with sitl() as swarm:
        link = swarm.links[0]
        # at ten times real time FS_GCS_TIMEOUT (5 s) is 0.5 s of ours, less than our 1 Hz
        # HEARTBEAT: the GCS failsafe would land the vehicle, and the agent keeps its hands off
        w = Watched(f"tcp:127.0.0.1:{link.tcp_port}", configure_failsafe=False)
        async with running(w) as task:
            await w.until(w.flying, "flying")
            assert link.vehicle.armed and w.links == [True] and w.times
            status = w.driver.status()
            assert (status["link"], status["phase"], status["mode"], status["connection"]) == (
                "up", "flying", "GUIDED", f"tcp:127.0.0.1:{link.tcp_port}")
            assert list(status)[:3] == ["link", "connection", "phase"]
            w.driver.set_setpoint(Setpoint("goto", x=20.0, y=-3.0, z=12.0))  # type: ignore[arg-type]
            await w.until(lambda: abs(w.samples[-1].x - 20.0) < 0.5, "arrival")
            assert await w.driver.safe_stop("hold", timeout_s=1.0) == "LOITER"
            assert link.vehicle.mode == "LOITER" and not task.done()


def test_the_tcp_link_works_on_uvloop_too() -> None:
    """The agent runs on uvloop, whose transports are not asyncio's classes."""
    uvloop = pytest.importorskip("uvloop")

    async def bring_up() -> None:
        async with sitl() as swarm:
            w = Watched(f"tcp:127.0.0.1:{swarm.links[0].tcp_port}")
            async with running(w):
                await w.until(w.flying, "flying on uvloop")

    uvloop.run(bring_up())


async def test_a_closed_tcp_connection_is_reopened_and_the_flight_goes_on_without_rearming() -> None:
    async with sitl() as swarm:
        link = swarm.links[0]
        w = Watched(f"tcp:127.0.0.1:{link.tcp_port}")
        async with running(w):
            await w.until(w.flying, "flying")
            for transport in list(link.tcp_clients):
                transport.abort()
            await w.until(lambda: w.links[-1:] == [False], "link down")
            await w.until(lambda: w.links[-1:] == [True] and w.flying(), "reconnected")
            assert len(w.log.events("vehicle_armed")) == 1 and w.log.events("vehicle_already_flying")
            assert w.driver.counters.reconnects >= 1 and w.log.events("vehicle_link_closed")


async def test_a_silent_link_is_noticed_by_the_drivers_timer_alone() -> None:
    async with sitl() as swarm:
        link = swarm.links[0]
        w = Watched(f"tcp:127.0.0.1:{link.tcp_port}", link_timeout_s=1.0)
        async with running(w):
            await w.until(w.flying, "flying")
            link.set_faults(cut=True)  # the connection stays open, nothing comes: no wake-ups but the timer's
            loop = asyncio.get_running_loop()
            cut_at = loop.time()
            await w.until(lambda: w.links[-1:] == [False], "link down", timeout=5.0)
            assert loop.time() - cut_at < 1.0 + 0.1 + 1.5 * 0.2 + 0.5  # a sim HEARTBEAT period, the timeout, late housekeeping
            assert w.log.events("vehicle_heartbeat_timeout")
            link.set_faults(restore=True)
            await w.until(lambda: w.links[-1:] == [True] and w.flying(), "back")


async def test_malformed_frames_in_the_tcp_stream_are_dropped_and_counted() -> None:
    async with sitl() as swarm:
        link = swarm.links[0]
        w = Watched(f"tcp:127.0.0.1:{link.tcp_port}")
        async with running(w) as task:
            await w.until(lambda: w.driver.link_up, "link up")
            v = link.vehicle
            good = v.msg_heartbeat().pack(v.mav)
            bad_crc = bytearray(good)
            bad_crc[-1] ^= 0xFF
            unknown_id = bytearray(good)
            unknown_id[7:10] = b"\x99\x99\x00"  # msgid 39321: not in the dialect
            for transport in link.tcp_clients:
                transport.write(b"\x00garbage\xfe\x01" + bytes(bad_crc) + bytes(unknown_id) + os.urandom(300))
            await w.until(lambda: w.driver.counters.bad_frames >= 3, "bad frames counted")
            await w.until(w.flying, "flying all the same")
            assert not task.done()


async def test_the_boot_banner_on_the_tcp_port_is_text_not_bad_frames() -> None:
    from sitl.vehicle import BOOT_BANNER

    async with sitl(boot_banner=True, ready_after_s=1.0) as swarm:
        w = Watched(f"tcp:127.0.0.1:{swarm.links[0].tcp_port}")
        async with running(w):
            await w.until(w.flying, "flying")
            c = w.driver.counters
            assert c.bad_frames == 0 and c.boot_text_bytes == len(BOOT_BANNER)
            assert w.driver.status()["failsafe"]["params"]["FS_GCS_ENABLE"] == 5.0


async def test_udpin_answers_the_sender_and_drops_a_truncated_datagram() -> None:
    port = free_udp_port()
    async with sitl(udp_to=port):
        w = Watched(f"udpin:127.0.0.1:{port}")
        async with running(w):
            await w.until(w.flying, "flying over udp")
            vehicle = w.driver.mav
            frame = vehicle.heartbeat_encode(2, 3, 0, 0, 4).pack(vehicle)
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                s.sendto(frame[:-4], ("127.0.0.1", port))  # must not poison the next datagram
            await w.until(lambda: w.driver.counters.truncated_datagrams >= 1, "truncation counted")
            before = len(w.samples)
            await w.until(lambda: len(w.samples) > before + 5, "reports after the truncated datagram")


async def test_a_serial_link_over_a_pty() -> None:
    """The pty's other end is bridged to the simulator's TCP port, byte for byte."""
    master, slave = os.openpty()
    os.set_blocking(master, False)
    loop = asyncio.get_running_loop()
    async with sitl() as swarm:
        reader, writer = await asyncio.open_connection("127.0.0.1", swarm.links[0].tcp_port)

        def from_pty() -> None:
            with contextlib.suppress(BlockingIOError, OSError):
                writer.write(os.read(master, 4096))

        async def to_pty() -> None:
            while data := await reader.read(4096):
                with contextlib.suppress(BlockingIOError):
                    os.write(master, data)

        loop.add_reader(master, from_pty)
        pump = asyncio.create_task(to_pty())
        w = Watched(f"{os.ttyname(slave)},115200")
        try:
            async with running(w):
                await w.until(w.flying, "flying over serial")
                assert swarm.links[0].vehicle.armed
        finally:
            pump.cancel()
            loop.remove_reader(master)
            writer.close()
            os.close(master)
            os.close(slave)


async def test_a_tcp_link_that_reaches_itself_is_refused_and_reports_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    """Connecting before the autopilot listens can connect the socket to itself (TCP
    simultaneous open); the agent would then wait for its own HEARTBEATs forever."""
    loop = asyncio.get_running_loop()
    real = loop.create_connection

    async def reaching_itself(factory: Any, host: Any = None, port: Any = None, **kw: Any) -> Any:
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        s.connect(s.getsockname())
        s.setblocking(False)
        return await real(factory, sock=s)

    monkeypatch.setattr(loop, "create_connection", reaching_itself)
    closed: list[str] = []
    link = TcpLink(parse_connection("tcp:127.0.0.1:5760"), lambda data: None, closed.append)
    with pytest.raises(ConnectionRefusedError, match="reached itself"):
        await link.open()
    await asyncio.sleep(0)  # the aborted transport's connection_lost runs on the next loop pass
    assert closed == [] and link.transport is None


async def test_udpbcast_broadcasts_until_the_vehicle_answers_then_sends_to_it() -> None:
    """pymavlink's udpbcast: the autopilot's address is not known, so the first frames go to
    the broadcast address; once the autopilot is heard, they go to it alone."""
    port = free_udp_port()
    got: list[bytes] = []
    link = UdpLink(parse_connection(f"udpbcast:127.255.255.255:{port}"), got.append, lambda reason: None)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as vehicle, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as answering:
        vehicle.bind(("0.0.0.0", port))  # listens on the broadcast port, as an autopilot's UDP input
        vehicle.settimeout(5.0)
        answering.bind(("127.0.0.1", 0))
        answering.settimeout(5.0)
        await link.open()
        try:
            assert link.send(b"hello")
            data, sender = await asyncio.to_thread(vehicle.recvfrom, 100)
            assert data == b"hello"
            answering.sendto(b"reply", sender)  # the vehicle answers from its own address
            loop = asyncio.get_running_loop()
            deadline = loop.time() + 5.0
            while not got and loop.time() < deadline:
                await asyncio.sleep(0.01)
            assert got == [b"reply"]
            assert link.send(b"unicast")
            data, _ = await asyncio.to_thread(answering.recvfrom, 100)
            assert data == b"unicast"
        finally:
            link.close()
