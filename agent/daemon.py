"""The asyncio shell around the protocol core: timers, heartbeat transport, vehicle, status.

Every protocol decision is the core's (``agent.core.Agent``). The daemon only

* keeps the clock: GPS time from the vehicle (SYSTEM_TIME / GPS_RAW_INT) carried forward
  on the monotonic clock between reports,
* feeds the core: heartbeat datagrams from the transport (read and handed over in batches
  before the ticks the core names, ``Agent.fusion_due``), vehicle samples and link state,
* ticks the core every ``control_period_s``, locked to the vehicle's position reports
  (which come at that rate), and carries out its Output: datagrams to the transport, the
  setpoint to the vehicle driver (which sends it at once), events to the log (one
  structured line each),
* tells the core when the mission ends (``duration_s`` after the vehicle first reached
  flight) and hands it RTL requests from the status socket (both ``Agent.end_mission``),
* answers the status socket and SIGUSR1, and shuts down on SIGINT/SIGTERM: stop sending,
  put the vehicle in the configured safe state, exit 0 within a second,
* carries out an operator's stop (hold or land where the vehicle is) and release (claims
  resume after a duplicate ID, and a vehicle taken out of the agent's hands is flown by it
  again); every request that changes state must carry a tag made
  with the swarm key inside the replay window (``mavkit.control_auth``) when the agent
  has a key; without one the status socket is loopback only (``agent.cli``).
"""
from __future__ import annotations

import asyncio
import contextlib
import gc
import json
import os
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agent.keys import load_key_file
from agent.log import get_logger, log_event
from agent.protocol.auth import SwarmKeys, Tagger, Verifier
from agent.protocol.config import ProtocolConfig
from agent.protocol.core import Agent, Setpoint, VehicleSample
from agent.protocol.events import SetpointKind
from agent.protocol.failsafe import failsafe_params
from agent.protocol.mission import Mission
from agent.transport.addresses import Address, PeerSpec
from agent.transport.udp import UdpTransport
from agent.vehicle.driver import ConnectionSpec, VehicleDriver, VehicleReport
from mavkit.control_auth import RequestVerifier
from mavkit.signing import mavlink_signing_status

# Read and fused in one batch at most, the next batch read only then: the datagrams and
# their joined copy alive at once stay bounded (≈ 350 KB), whatever queued since the last
# fusion (≈ 320 datagrams at N = 100, T = 0.5 s; thousands in a flood).
MAX_BATCH_DATAGRAMS = 128
# The core hands the vehicle a setpoint every control tick and the driver sends it at once;
# the driver sends the last one again only if the core falls silent this long. Well inside
# ArduCopter's 3 s GUIDED velocity timeout; position targets do not expire.
SETPOINT_KEEPALIVE_S = 1.0
# A tick may come this early (fraction of the control period) when a position report
# arrives, and comes this late at most when none does. The vehicle reports position at the
# control rate, so ticks lock onto the reports: the tick runs on the sample's wake-up,
# with the freshest sample, instead of on a timer of its own.
TICK_EARLY = 0.7
TICK_LATE = 1.25
# Status-socket requests that change state; status and ping only read.
CONTROL_OPS = ("rtl", "stop", "release")
STOP_ACTIONS = ("hold", "land")
# Refused input is logged as the counts that moved, at most this often: an attack shows in
# the log without flooding it. Our own echoes (dropped_own) are normal traffic, not logged.
REFUSAL_LOG_PERIOD_S = 1.0
REFUSAL_PREFIXES = ("dropped_", "refused_", "duplicate_id", "foreign_echoes", "lost_claims_")


@dataclass
class DaemonOptions:
    uav_id: int
    mission_path: Path
    mission: Mission
    protocol: ProtocolConfig
    duration_s: float | None
    connection: ConnectionSpec
    peers: PeerSpec
    bind: Address | None = None
    status: Address | None = None
    safe_state: str = "hold"  # hold | rtl
    clock_wait_s: float = 30.0
    accept_from: list[str] = field(default_factory=list)
    key_file: Path | None = None
    key_source: str = "--key-file"
    loop_name: str = "asyncio"
    swarm_keys: SwarmKeys | None = None  # loaded from key_file when not given
    vehicle_key: bytes | None = None  # MAVLink 2 signing key of the vehicle link


class GpsClock:
    """GPS time (UTC seconds) carried forward on the monotonic clock between vehicle reports.

    A report can only arrive late, never early, so the estimate follows the earliest
    arrivals: a report that puts the clock ahead is taken (stepped if more than ``step_s``,
    e.g. the first GPS time after the system-time fallback), one that puts it slightly
    behind is slewed in slowly, and one more than ``step_s`` behind is a stale, queued
    report (a paused process, a buffered link) and ignored — unless every report says so
    for ``backstep_after_s`` (the vehicle's clock really went back), then the clock steps
    back and logs it. ``now()`` never runs backwards otherwise.
    """

    def __init__(self, log: Any, step_s: float = 1.0, backstep_after_s: float = 5.0) -> None:
        self.log = log
        self.step_s = step_s
        self.backstep_after_s = backstep_after_s
        self.offset: float | None = None
        self.source = "none"
        self.steps = 0
        self.stale_reports = 0
        self._behind_since: float | None = None
        self._last = -float("inf")

    @property
    def ready(self) -> bool:
        return self.offset is not None

    def observe(self, gps_s: float, mono_s: float) -> None:
        off = gps_s - mono_s
        if self.offset is None:
            self.log.info("clock_set", source="gps", gps_time=round(gps_s, 3))
            self.offset = off
        elif off > self.offset + self.step_s or (self.source != "gps" and abs(off - self.offset) > self.step_s):
            self._step(off)
        elif off >= self.offset:
            self.offset = off
            self._behind_since = None
        elif off >= self.offset - self.step_s:
            self.offset += 0.05 * (off - self.offset)
            self._behind_since = None
        else:
            self.stale_reports += 1
            if self._behind_since is None:
                self._behind_since = mono_s
            elif mono_s - self._behind_since >= self.backstep_after_s:
                self._step(off)
        self.source = "gps"

    def _step(self, off: float) -> None:
        assert self.offset is not None
        self.steps += 1
        self.log.warning("clock_step", source="gps", step_s=round(off - self.offset, 6))
        self.offset = off
        self._behind_since = None
        self._last = -float("inf")

    def use_system_time(self) -> None:
        self.offset = time.time() - time.monotonic()
        self.source = "system"
        self.log.warning("clock_fallback", source="system", detail="no GPS time from the vehicle")

    def now(self) -> float:
        assert self.offset is not None
        t = time.monotonic() + self.offset
        if t < self._last:
            t = self._last
        self._last = t
        return t


class _StatusProto(asyncio.DatagramProtocol):
    def __init__(self, daemon: Daemon) -> None:
        self.daemon = daemon
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.DatagramTransport) -> None:  # type: ignore[override]  # a datagram endpoint is given one; typeshed narrows it alike
        self.transport = transport

    def datagram_received(self, data: bytes, addr: tuple[Any, ...]) -> None:
        reply = self.daemon.handle_status_request(data)
        if self.transport is not None:
            with contextlib.suppress(OSError):
                self.transport.sendto((json.dumps(reply, default=str) + "\n").encode(), addr)


class Daemon:
    def __init__(self, opts: DaemonOptions) -> None:
        self.opts = opts
        self.cfg = opts.protocol
        self.log = get_logger(uav=opts.uav_id)
        keys = opts.swarm_keys
        if keys is None and opts.key_file is not None:
            keys = load_key_file(opts.key_file)
        self.verifier = Verifier.for_config(keys, opts.protocol, opts.uav_id) if keys is not None else None
        self.requests = RequestVerifier(keys.accepted) if keys is not None else None
        self.control_counters: dict[str, int] = {}
        self.stopped: str | None = None  # an operator's stop: hold | land
        self._stop_setpoint: Setpoint | None = None
        self._refusals: dict[str, int] = {}
        self._refusals_due = 0.0
        tagger = Tagger(keys) if keys is not None else None
        self.core = Agent(opts.uav_id, opts.mission, opts.protocol, tagger=tagger, verifier=self.verifier)
        self.clock = GpsClock(self.log)
        self.transport = UdpTransport(  # drained before the ticks that fuse: the core decides only in ticks
            opts.peers,
            bind=opts.bind,
            max_datagram_bytes=opts.protocol.datagram_budget_bytes,
            accept_from=opts.accept_from or None,
        )
        self.transport.on_error = lambda what, exc: self.log.warning("transport_error", what=what, detail=str(exc))
        self.vehicle = VehicleDriver(
            opts.connection,
            opts.mission.origin,
            takeoff_altitude_m=opts.mission.altitude_m,
            setpoint_period_s=SETPOINT_KEEPALIVE_S,
            position_rate_hz=1.0 / opts.protocol.control_period_s,
            on_sample=self._on_sample,
            on_link=self._on_vehicle_link,
            on_control=self._on_vehicle_control,
            on_time=self.clock.observe,
            log=self.log.bind(src="vehicle"),
            signing_key=opts.vehicle_key,
            failsafe_params=tuple((p.name, float(p.value)) for p in failsafe_params(opts.mission, opts.protocol, opts.uav_id)),
        )
        self.stopping = asyncio.Event()
        self.started_mono = time.monotonic()
        self.mission_start: float | None = None  # GPS time the vehicle first reached flight
        self.dropped_before_clock = 0
        self.ticks = 0
        self.late_ticks = 0
        self._tick_timer: asyncio.TimerHandle | None = None  # the next tick when no report comes first; None when not ticking
        self._tick_earliest = 0.0  # loop time from which a position report runs the next tick
        self._tick_start: float | None = None  # loop time the last tick ended
        self._tick_failed: asyncio.Future | None = None  # what the tick loop awaits: an error from a tick
        self.last_setpoint: Setpoint | None = None
        self._status_transport: asyncio.DatagramTransport | None = None
        self.status_address: Address | None = None

    # -- inputs to the core ------------------------------------------------------------

    def _flush_datagrams(self, now: float) -> None:
        """Read what the kernel queued and hand it to the core at ``now``, in batches of at
        most MAX_BATCH_DATAGRAMS.

        The core decides only in ticks, so reading and fusing earlier would change nothing
        but the cost: the socket is drained on a tick (no wake-up per datagram) and one
        batch decodes and fuses far cheaper than one call per datagram. The received-at
        time is then the tick's (``Agent.fusion_due`` says which ticks).
        """
        for datas in self.transport.drain_batches(MAX_BATCH_DATAGRAMS):
            self.core.receive(now, datas)

    def _drop_datagrams(self) -> None:
        """Read and drop what the kernel queued before the clock is set: counted, not left to overflow."""
        for datas in self.transport.drain_batches(MAX_BATCH_DATAGRAMS):
            self.dropped_before_clock += len(datas)

    def _on_sample(self, s: VehicleReport) -> None:
        if not self.clock.ready:
            return
        self.core.update_vehicle(self.clock.now(), VehicleSample(s.x, s.y, s.z, s.vx, s.vy, s.vz, s.airborne,
                                                                 s.battery_pct, s.fix_type, s.h_acc_m, s.ekf_ok))
        if self._tick_timer is not None and asyncio.get_running_loop().time() >= self._tick_earliest:
            self._run_tick()

    def _on_vehicle_link(self, up: bool) -> None:
        if self.clock.ready:
            self.core.set_vehicle_link(self.clock.now(), up)

    def _on_vehicle_control(self, mode: str | None, by: str) -> None:
        """The driver saw the vehicle taken out of our hands, or handed back: the core decides what follows."""
        if self.clock.ready:
            self.core.set_hands_off(self.clock.now(), mode, by)

    # -- status ------------------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        """A snapshot for the status socket and SIGUSR1. A query: it reads nothing and feeds
        the core nothing, so polling it never changes when the core hears its peers."""
        core = self.core.status()
        self.transport.refresh_kernel_drops()
        return {
            **core,
            "transport": {
                **self.transport.counters.as_dict(),
                "peers": str(self.opts.peers),
                "mode": self.opts.peers.mode,
                "local": self.transport.local_address,
                "dropped_before_clock": self.dropped_before_clock,
            },
            "vehicle": self.vehicle.status(),
            "security": {
                "authenticated": self.verifier is not None,
                "key_source": self.opts.key_source if self.verifier is not None else None,
                "heartbeats": None if self.verifier is None else self.verifier.status(),
                "control": {"signed": self.requests is not None, **self.control_counters},
                "vehicle_signing": mavlink_signing_status(self.vehicle.mav),
            },
            "clock": {
                "source": self.clock.source,
                "gps_time": round(self.clock.now(), 3) if self.clock.ready else None,
                "steps": self.clock.steps,
                "stale_reports": self.clock.stale_reports,
            },
            "daemon": {
                "pid": os.getpid(),
                "loop": self.opts.loop_name,
                "uptime_s": round(time.monotonic() - self.started_mono, 3),
                "ticks": self.ticks,
                "late_ticks": self.late_ticks,
                "mission_start": self.mission_start,
                "rtl_commanded": self.core.phase.homebound,
                "stopped": self.stopped,
                "setpoint": None if self.last_setpoint is None else self.last_setpoint.kind,
            },
        }

    def handle_status_request(self, data: bytes) -> dict[str, Any]:
        try:
            req = json.loads(data.decode("utf-8"))
            op = req.get("op") if isinstance(req, dict) else None
        except (UnicodeDecodeError, json.JSONDecodeError):
            return {"ok": False, "error": "request is not a JSON object"}
        if op == "status":
            return {"ok": True, **self.status()}
        if op == "ping":
            return {"ok": True}
        if op not in CONTROL_OPS:
            return {"ok": False, "error": f"unknown op {op!r} (expected status, ping, rtl, stop or release)"}
        refused = self._refuse_control(req)
        if refused is not None:
            return {"ok": False, "error": refused}
        if op == "rtl":
            self._command_rtl("status socket")
        elif op == "stop":
            return self._command_stop(req.get("action", "hold"))
        else:
            released = self.clock.ready and self.core.release_claims(self.clock.now())
            self.log.warning("claims_released", src="daemon", released=released)
            handed_back = self.vehicle.release()  # a hands-off vehicle is flown by the agent again
            self.log.warning("vehicle_released", src="daemon", released=handed_back)
        return {"ok": True}

    def _refuse_control(self, req: dict[str, Any]) -> str | None:
        """Why a state-changing request is refused (a bad or missing tag, stale, replayed), or None."""
        if self.requests is None:
            return None  # no key: the socket is loopback only (agent.cli), as the operator chose
        reason = self.requests.check(req, time.time())
        if reason is None:
            return None
        key = f"refused_{reason}"
        self.control_counters[key] = self.control_counters.get(key, 0) + 1
        self.log.warning("control_refused", src="daemon", op=req.get("op"), reason=reason)
        return f"refused: {reason} (state-changing requests need the swarm key's tag, docs/security.md)"

    def _command_stop(self, action: Any) -> dict[str, Any]:
        """Hold, or land, where the vehicle is now, whatever the core asks from then on."""
        if action not in STOP_ACTIONS:
            return {"ok": False, "error": f"stop: action {action!r} (expected hold or land)"}
        s = self.core.sample
        if s is None:
            return {"ok": False, "error": "stop: no vehicle position yet"}
        if self.stopped != "land":  # a land is never turned back into a hold
            self.stopped = action
            kind = SetpointKind.LAND if action == "land" else SetpointKind.GOTO
            self._stop_setpoint = Setpoint(kind, s.x, s.y, 0.0 if action == "land" else s.z)
            self.vehicle.set_setpoint(self._stop_setpoint)
            self.last_setpoint = self._stop_setpoint
        self.log.warning("swarm_stop", src="daemon", action=self.stopped, x=round(s.x, 2), y=round(s.y, 2), z=round(s.z, 2))
        return {"ok": True, "stopped": self.stopped}

    def log_status(self) -> None:
        s = self.status()
        self.log.info(
            "status",
            src="daemon",
            mode=s["mode"],
            target=s["target"],
            peers=s["peers"],
            lost=s["lost"],
            vehicle_link=s["vehicle"]["link"],
            vehicle_phase=s["vehicle"]["phase"],
            datagrams_in=s["transport"]["datagrams_in"],
            datagrams_out=s["transport"]["datagrams_out"],
            dropped=s["transport"]["dropped"],
            core_counters=s["counters"],
            clock=s["clock"]["source"],
        )

    # -- control -----------------------------------------------------------------------

    def _command_rtl(self, why: str) -> None:
        if self.clock.ready and not self.core.phase.homebound:
            self.log.info("rtl_commanded", src="daemon", reason=why)
            self.core.end_mission(self.clock.now())

    async def _wait_for_clock(self) -> None:
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.opts.clock_wait_s
        while not self.clock.ready and not self.stopping.is_set():
            if loop.time() >= deadline:
                self.clock.use_system_time()
                return
            self._drop_datagrams()
            await asyncio.sleep(0.05)

    async def _tick_loop(self) -> None:
        """Wait for the clock, then tick until stopped; raise what a tick raised.

        Ticks are plain callbacks, not a task's turns: a position report runs the tick in
        its own callback (the report's wake-up is the tick's), and a timer runs it when no
        report comes. A task woken by the report would cost the loop a second turn.
        """
        await self._wait_for_clock()
        if self.stopping.is_set():
            return
        loop = asyncio.get_running_loop()
        self._tick_failed = loop.create_future()
        self._run_tick()
        try:
            await self._tick_failed
        finally:
            if self._tick_timer is not None:
                self._tick_timer.cancel()
            self._tick_timer = self._tick_failed = None

    def _run_tick(self) -> None:
        """One tick, then the next one's window: a report from TICK_EARLY on, the timer at TICK_LATE."""
        loop = asyncio.get_running_loop()
        if self._tick_timer is not None:
            self._tick_timer.cancel()
            self._tick_timer = None
        if self.stopping.is_set():
            return
        now = loop.time()
        if self._tick_start is not None and now - self._tick_start > (TICK_LATE + 1.0) * self.cfg.control_period_s:
            self.late_ticks += 1  # paused (SIGSTOP) or overloaded
        try:
            self._tick()
        except Exception as exc:
            if self._tick_failed is not None and not self._tick_failed.done():
                self._tick_failed.set_exception(exc)
            return
        start = self._tick_start = loop.time()
        period = self.cfg.control_period_s
        self._tick_earliest = start + TICK_EARLY * period
        self._tick_timer = loop.call_at(start + TICK_LATE * period, self._run_tick)

    def _tick(self) -> None:
        """One control tick: hand over what arrived (when the core says a fusion is due), tick
        the core, carry out its output."""
        now = self.clock.now()
        if self.core.fusion_due(now):
            self._flush_datagrams(now)
        out = self.core.tick(now)
        self.ticks += 1
        for dg in out.datagrams:
            self.transport.send(dg)
        if self._stop_setpoint is not None:
            self.vehicle.set_setpoint(self._stop_setpoint)  # an operator's stop overrides the core's flight
        elif out.setpoint is not None:
            self.vehicle.set_setpoint(out.setpoint)
            self.last_setpoint = out.setpoint
        for ev in out.events:
            log_event(self.log, ev)
        if now >= self._refusals_due:
            self._log_refusals(now)
        if self.mission_start is None and self.vehicle.phase == "flying":
            self.mission_start = now
            self.log.info("mission_started", src="daemon", gps_time=round(now, 3), duration_s=self.opts.duration_s)
            if self.opts.duration_s is not None:
                self.core.end_mission(now, at=now + self.opts.duration_s)

    def _log_refusals(self, now: float) -> None:
        """Log the refusal counters that moved since the last look (``input_refused``)."""
        self._refusals_due = now + REFUSAL_LOG_PERIOD_S
        counters = {k: int(v) for k, v in self.core.status()["counters"].items()
                    if k.startswith(REFUSAL_PREFIXES) and k != "dropped_own"}
        moved = {k: v - self._refusals.get(k, 0) for k, v in counters.items() if v != self._refusals.get(k, 0)}
        if moved:
            self._refusals = counters
            self.log.warning("input_refused", src="daemon", moved=moved, total=counters)

    async def _start_status(self) -> None:
        if self.opts.status is None:
            return
        loop = asyncio.get_running_loop()
        self._status_transport, _ = await loop.create_datagram_endpoint(
            lambda: _StatusProto(self), local_addr=self.opts.status
        )
        host, port = self._status_transport.get_extra_info("sockname")[:2]
        self.status_address = (host, port)

    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        try:
            await self.transport.start()
            await self._start_status()
        except OSError as exc:
            self.log.error("startup_failed", src="daemon", detail=str(exc))
            self.transport.close()
            return 1
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, self.stopping.set)
        loop.add_signal_handler(signal.SIGUSR1, self.log_status)
        self.log.info(
            "agent_started",
            src="daemon",
            mission=str(self.opts.mission_path),
            mavlink=str(self.opts.connection),
            peers=str(self.opts.peers),
            peers_mode=self.opts.peers.mode,
            heartbeat_from=self.transport.local_address,
            status=self.status_address,
            loop=self.opts.loop_name,
            heartbeat_period_s=self.cfg.heartbeat_period_s,
            lost_after_s=self.cfg.lost_after_s,
            pid=os.getpid(),
        )
        slack = self.cfg.slack_warning(self.cfg.expected_latency_s)
        if slack is not None:
            self.log.warning("slack_low", src="daemon", detail=slack)
        if self.verifier is None:
            self.log.error("heartbeats_unauthenticated", src="daemon",
                           detail="UNAUTHENTICATED: no swarm key (--key-file, $UAV_SWARM_KEY_FILE, /etc/uav-swarm/swarm.key, "
                                  "~/.config/uav-swarm/swarm.key): anyone on the network can send heartbeats, and any "
                                  "local process can send control requests")
        else:
            self.log.info("heartbeats_authenticated", src="daemon", key_ids=self.verifier.keys.ids,
                          signing_key_id=self.verifier.keys.signing_id, key_source=self.opts.key_source)
        if self.opts.vehicle_key is not None:
            self.log.info("vehicle_link_signed", src="daemon")
        # Everything allocated so far (modules, the MAVLink dialect, the mission) lives as long
        # as the process: keep it out of the collector's scans, which otherwise run often
        # under the steady churn of datagrams.
        gc.freeze()
        vehicle_task = asyncio.create_task(self.vehicle.run(), name="vehicle")
        tick_task = asyncio.create_task(self._tick_loop(), name="tick")
        stop_task = asyncio.create_task(self.stopping.wait())
        done, _ = await asyncio.wait({vehicle_task, tick_task, stop_task}, return_when=asyncio.FIRST_COMPLETED)
        code = 0
        for t in (vehicle_task, tick_task):
            if t in done and t.exception() is not None:
                self.log.error("task_failed", src="daemon", task=t.get_name(), detail=repr(t.exception()))
                code = 1
        # shutdown: stop sending first, then the vehicle's safe state, bounded in time
        self.stopping.set()
        self.transport.close()
        tick_task.cancel()
        try:
            result = await asyncio.wait_for(self.vehicle.safe_stop(self.opts.safe_state, timeout_s=0.5), 0.7)
        except TimeoutError:
            result = "timeout"
        vehicle_task.cancel()
        await asyncio.wait({vehicle_task, tick_task}, timeout=0.2)
        if self._status_transport is not None:
            self._status_transport.close()
        self.log.info("agent_stopped", src="daemon", safe_state=self.opts.safe_state, result=result,
                      transport=self.transport.counters.as_dict())
        return code
