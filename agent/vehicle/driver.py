"""The asyncio vehicle driver: a link, pymavlink's codec, and the sans-IO vehicle state.

The driver brings an ArduCopter-style vehicle from the ground into GUIDED flight and then
flies whatever setpoint the core last gave it. What to send and when is decided by
:class:`agent.vehicle.state.VehicleState` (the bring-up is described there); the driver
only moves bytes: it opens the link (:mod:`agent.vehicle.links`), decodes what arrives
with pymavlink's generated codec (no ``mavutil`` in the loop), feeds the messages to the
state with the monotonic clock's ``now``, packs and writes what the state asks to send,
calls the agent back with samples, link changes and GPS times, and keeps one timer at
the state's next deadline.
"""
from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import Any

from agent.vehicle.connection import ConnectionSpec
from agent.vehicle.links import Link, make_link
from agent.vehicle.messages import mavlink
from agent.vehicle.state import (
    ControlChanged,
    DriverPhase,
    DriverSettings,
    GpsTime,
    LinkChanged,
    Log,
    NullLog,
    Reconnect,
    Send,
    SetpointLike,
    VehicleCounters,
    VehicleReport,
    VehicleState,
)
from mavkit.geo import Origin

REOPEN_DELAY_S = 0.2  # after a lost link, before opening it again
OPEN_BACKOFF_S = (0.5, 5.0)  # first and longest wait after a link that failed to open


class VehicleDriver:
    """Drives one vehicle over one MAVLink connection.

    Callbacks (all called from the event loop):
    ``on_sample(VehicleReport)`` for each position report, ``on_link(up: bool)`` when the
    vehicle link goes up or down, ``on_time(gps_unix_s, monotonic_s)`` for each GPS time,
    ``on_control(mode, by)`` when the vehicle is taken out of the agent's hands (``mode`` the
    mode it is in) or handed back (``mode`` None).
    """

    def __init__(
        self,
        conn: ConnectionSpec,
        origin: Origin,
        *,
        takeoff_altitude_m: float,
        setpoint_period_s: float = 0.2,
        position_rate_hz: float = 10.0,
        on_sample: Callable[[VehicleReport], None] | None = None,
        on_link: Callable[[bool], None] | None = None,
        on_time: Callable[[float, float], None] | None = None,
        on_control: Callable[[str | None, str], None] | None = None,
        log: Log | None = None,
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
        configure_failsafe: bool = True,
        failsafe_params: tuple[tuple[str, float], ...] = (),
    ) -> None:
        self.conn = conn
        self.on_sample = on_sample or (lambda s: None)
        self.on_link = on_link or (lambda up: None)
        self.on_time = on_time or (lambda gps, mono: None)
        self.on_control = on_control or (lambda mode, by: None)
        self.log: Log = log if log is not None else NullLog()
        self.max_backoff_s = max_backoff_s
        # with neither ID given, the agent speaks as the system it found
        self._adopt_system = source_system is None and target_system is None
        settings = DriverSettings(
            takeoff_altitude_m=takeoff_altitude_m, setpoint_period_s=setpoint_period_s,
            position_rate_hz=position_rate_hz, target_system=target_system, command_timeout_s=command_timeout_s,
            command_retries=command_retries, link_timeout_s=link_timeout_s, ready_timeout_s=ready_timeout_s,
            takeoff_timeout_s=takeoff_timeout_s, max_backoff_s=max_backoff_s,
            # our HEARTBEAT's system ID, which the vehicle's GCS failsafe is pointed at
            source_system=None if self._adopt_system else (source_system or 1),
            configure_failsafe=configure_failsafe, failsafe_params=failsafe_params,
        )
        self.state = VehicleState(origin, settings, log=self.log, now=time.monotonic())
        self.mav = mavlink.MAVLink(self, srcSystem=source_system or 1, srcComponent=source_component)
        self.mav.robust_parsing = True
        if signing_key is not None:  # MAVLink 2 signing: sign every frame, refuse unsigned or badly signed ones
            from mavkit.signing import enable_mavlink_signing
            enable_mavlink_signing(self.mav, signing_key)
        self._link: Link | None = None
        self._link_ended = asyncio.Event()  # closed by the far end, or the state asked to reopen it
        self._stopping = False
        self._running = False
        self._failure: BaseException | None = None  # a bug in the state, raised from run()
        self._timer: asyncio.TimerHandle | None = None
        self._timer_at: float | None = None
        self._pumping = False
        self._pump_again = False
        self._settled = asyncio.Event()  # set after every pump: what safe_stop waits on

    # -- what the agent reads ----------------------------------------------------------

    @property
    def phase(self) -> DriverPhase:
        return self.state.phase

    @property
    def counters(self) -> VehicleCounters:
        return self.state.counters

    @property
    def link_up(self) -> bool:
        return self.state.link_up

    @property
    def target_system(self) -> int | None:
        return self.state.target_system

    def status(self) -> dict[str, Any]:
        fields = self.state.status()
        return {"link": fields.pop("link"), "connection": str(self.conn), **fields}

    # -- what the agent does -----------------------------------------------------------

    def set_setpoint(self, setpoint: SetpointLike | None) -> None:
        """The core's latest setpoint; see ``VehicleState.set_setpoint``."""
        self.state.set_setpoint(setpoint, time.monotonic())
        self._pump()

    def release(self) -> bool:
        """The operator hands a hands-off vehicle back; see ``VehicleState.release``."""
        released = self.state.release(time.monotonic())
        self._pump()
        return released

    async def run(self) -> None:
        """Run until cancelled: connect, bring up, fly; reconnect on link loss."""
        self._running = True
        self.state.start(time.monotonic())
        self._pump()
        backoff = OPEN_BACKOFF_S[0]
        try:
            while not self._stopping:
                self._raise_failure()
                try:
                    await self._open_link()
                except OSError as exc:
                    self.state.record_error("link_open_failed", f"{self.conn}: {exc}")
                    await asyncio.sleep(backoff)
                    backoff = min(backoff * 2, self.max_backoff_s)
                    continue
                backoff = OPEN_BACKOFF_S[0]
                await self._link_ended.wait()
                self._raise_failure()
                self._drop_link()
                if not self._stopping:
                    self.counters.reconnects += 1
                    await asyncio.sleep(REOPEN_DELAY_S)
        finally:
            self._running = False
            self.state.stop()
            self._cancel_timer()
            self._drop_link()

    def _raise_failure(self) -> None:
        if self._failure is not None:
            raise self._failure  # a bug, not a vehicle condition

    async def safe_stop(self, mode: str = "hold", timeout_s: float = 0.6) -> str:
        """Put a flying vehicle in a safe state: 'hold' (LOITER) or 'rtl'. One attempt, bounded time."""
        self._stopping = True
        stop = self.state.safe_stop(mode, timeout_s, time.monotonic())
        self._pump()
        while not stop.done:
            self._settled.clear()
            await self._settled.wait()
        return str(stop.result)

    def close(self) -> None:
        self._stopping = True
        self._drop_link()

    # -- file-like sink for the codec --------------------------------------------------

    def write(self, buf: bytes) -> None:
        if self._link is not None and self._link.send(bytes(buf)):
            self.counters.frames_out += 1
            self.counters.bytes_out += len(buf)

    # -- the link ----------------------------------------------------------------------

    async def _open_link(self) -> None:
        self._link_ended = asyncio.Event()
        self._reset_parser()
        link = make_link(self.conn, self._on_bytes, self._on_link_closed)
        await link.open()
        self._link = link
        self.log.info("vehicle_link_open", connection=str(self.conn))
        self.state.link_opened(time.monotonic())
        self._pump()

    def _drop_link(self) -> None:
        if self._link is not None:
            self._link.close()
            self._link = None
        self.state.link_dropped(time.monotonic())
        self._pump()

    def _on_link_closed(self, reason: str) -> None:
        self.log.warning("vehicle_link_closed", reason=reason)
        self._link_ended.set()

    def _reset_parser(self) -> None:
        self.mav.buf = bytearray()
        self.mav.buf_index = 0

    def _on_bytes(self, data: bytes) -> None:
        self.counters.bytes_in += len(data)
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception:  # the codec must never take the daemon down
            msgs = []
            self.counters.bad_frames += 1
            self._reset_parser()
        if self._link is not None and self._link.datagram and self.mav.buf_len() > 0:
            # a datagram carries whole frames: a partial one left over is truncated garbage
            self.counters.truncated_datagrams += 1
            self._reset_parser()
            self.mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        now = time.monotonic()
        for m in msgs:
            self.state.receive(m, now)
        self._pump()

    # -- between the state and the world -------------------------------------------------

    def _pump(self) -> None:
        """Let the state run what is due, carry out what it asks, and re-arm the timer.

        A callback may feed the state again (the agent's ``on_sample`` sets a setpoint):
        that call only marks another round, so what it asks goes out in order.
        """
        if self._pumping:
            self._pump_again = True
            return
        self._pumping = True
        try:
            self._pump_again = True
            while self._pump_again:
                self._pump_again = False
                self.state.poll(time.monotonic())
                self._carry_out()
        except Exception as exc:  # a bug in the state ends run() with it
            self._failure = exc
            self._link_ended.set()
        finally:
            self._pumping = False
        self._arm_timer()
        self._settled.set()

    def _carry_out(self) -> None:
        outbox = self.state.outbox
        while outbox:
            item = outbox.popleft()
            if isinstance(item, Send):
                self._send(item.message)
            elif isinstance(item, VehicleReport):
                self._deliver_sample(item)
            elif isinstance(item, LinkChanged):
                self.on_link(item.up)
            elif isinstance(item, GpsTime):
                self.on_time(item.unix_s, item.at)
            elif isinstance(item, ControlChanged):
                self.on_control(item.mode, item.by)
            elif isinstance(item, Reconnect):
                self._link_ended.set()

    def _deliver_sample(self, sample: VehicleReport) -> None:
        try:
            self.on_sample(sample)
        except Exception as exc:  # the agent's failure must not stop the link
            self.counters.bad_frames += 1
            self.state.record_error("bad_message", f"GLOBAL_POSITION_INT: {exc}")

    def _send(self, msg: Any) -> None:
        if self._adopt_system and self.state.target_system is not None:
            self.mav.srcSystem = self.state.target_system  # the vehicle's system ID, as a companion computer's
        try:
            self.mav.send(msg)
        except Exception as exc:  # encoding a bad value must not stop the loop
            self.state.record_error("encode_failed", f"{msg.get_type()}: {exc}")

    def _arm_timer(self) -> None:
        at = self.state.next_deadline() if self._running else None
        if at == self._timer_at:
            return
        self._cancel_timer()
        if at is not None:
            self._timer_at = at
            self._timer = asyncio.get_running_loop().call_later(max(0.0, at - time.monotonic()), self._on_timer)

    def _cancel_timer(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
        self._timer = None
        self._timer_at = None

    def _on_timer(self) -> None:
        self._timer = None
        self._timer_at = None
        self._pump()
