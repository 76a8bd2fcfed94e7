"""Virtual-time swarm: N protocol cores, the shared vehicle model and a seeded radio.

Everything advances on one simulated clock, so a run is reproducible from (scenario, seed)
and a 600 s case takes seconds. The agents are the same ``agent.core.Agent`` the daemon
drives; this module only moves their datagrams, flies their setpoints and applies events.
"""
from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

from agent.protocol import heartbeat as hb
from agent.protocol.core import Agent, Setpoint, VehicleSample
from agent.protocol.events import SetpointKind
from agent.protocol.mission import Mission
from launcher.autopilot import VirtualAutopilot
from launcher.radio import BandwidthMeter, LinkConditions, RadioModel
from launcher.rundir import TelemetryRow
from launcher.scenario import (
    BatteryEvent,
    CrashEvent,
    CutEvent,
    EndEvent,
    FreezeEvent,
    GpsDegradeEvent,
    HealEvent,
    InsertEvent,
    LatencyEvent,
    LossEvent,
    PartitionEvent,
    RcModeEvent,
    Scenario,
    VehicleLinkEvent,
)
from launcher.separation import SeparationMeter
from sitl import model

GPS_START_S = 1_700_000_000.0  # the swarm's GPS clock at scenario time 0 (any fixed UTC instant)
PHYSICS_DT_S = 0.1
SOCKET_BUFFER_DATAGRAMS = 256  # a frozen agent's UDP socket keeps about this many datagrams (rmem ≈ 208 KiB)


class AgentProcess(StrEnum):
    """The companion computer's agent: running, paused (SIGSTOP) or dead (SIGKILL)."""

    RUNNING = "running"
    FROZEN = "frozen"
    CRASHED = "crashed"


@dataclass
class SimUav:
    uav: int
    agent: Agent
    state: model.State
    inbox: list[hb.Datagram] = field(default_factory=list)
    command: model.Command = field(default_factory=model.hold)
    airborne_once: bool = False
    vehicle_link: bool = True
    landed: bool = False
    process: AgentProcess = AgentProcess.RUNNING
    autopilot: VirtualAutopilot = field(default_factory=VirtualAutopilot)


@dataclass
class RunRecord:
    """What a run produced, in scenario seconds: protocol events and telemetry rows."""

    events: list[dict[str, Any]] = field(default_factory=list)
    telemetry: list[TelemetryRow] = field(default_factory=list)


class VirtualSwarm:
    def __init__(self, scenario: Scenario, seed: int | None = None, telemetry_period_s: float = 1.0,
                 clock_offset_s: dict[int, float] | None = None) -> None:
        self.scenario = scenario
        self.clock_offset_s = dict(clock_offset_s or {})  # per UAV: added to the GPS time its agent sees
        mf = scenario.mission_file
        self.seed = mf.seed if seed is None else seed
        self.rng = np.random.default_rng(self.seed)
        self.cfg = mf.protocol
        self.mission = Mission.from_file(mf)
        r = scenario.radio
        self.radio = RadioModel(default=LinkConditions(r.latency_s, r.jitter_s, r.loss), air=r.air([u.id for u in mf.uavs], self.seed))
        self.bandwidth = BandwidthMeter()
        self.limits = model.Limits(max_speed_mps=max(self.cfg.cruise_speed_mps, model.Limits().max_speed_mps))
        self.uavs: dict[int, SimUav] = {}
        self.separation = SeparationMeter([u.id for u in mf.uavs], self.cfg.layer_separation_m)
        self.pending = [u.id for u in mf.uavs if u.id in scenario.inserted]
        for u in mf.uavs:
            if u.id not in scenario.inserted:
                self._spawn(u.id)
        # datagrams in flight, bucketed by the control tick at which they are delivered
        self.in_flight: dict[int, list[tuple[np.ndarray, hb.Datagram]]] = defaultdict(list)
        self._k = 0
        self.t = 0.0
        self.record = RunRecord()
        self.telemetry_period_s = telemetry_period_s
        self._events = list(scenario.events)
        self._restarts: list[tuple[float, int]] = []  # (scenario s, uav): crashed agents to start again
        self._ended = False
        self.step_t = 0.0  # scenario time at the start of the physics step being flown

    def make_agent(self, uav: int) -> Agent:
        """A new protocol core for ``uav``: at spawn and at a crashed agent's restart (the hook
        a subclass overrides to wrap or instrument every agent)."""
        return Agent(uav, self.mission, self.cfg)

    def _spawn(self, uav: int) -> None:
        hx, hy = self.mission.homes[uav]
        self.uavs[uav] = SimUav(uav, self.make_agent(uav), model.State(hx, hy, 0.0))

    # -- scenario events -----------------------------------------------------
    def _apply(self, e) -> None:
        rec: dict[str, Any] = {"t": round(self.t, 6), "kind": "fault", "action": e.action}
        if isinstance(e, CutEvent):
            (self.radio.cut_uav if e.action == "cut" else self.radio.restore_uav)(e.uav)
            rec["uav"] = e.uav
        elif isinstance(e, LatencyEvent):
            self.radio.set_latency(e.latency_s, e.jitter_s, e.uav)
            rec.update(latency_s=e.latency_s, jitter_s=e.jitter_s, uav=e.uav)
        elif isinstance(e, LossEvent):
            self.radio.set_loss(e.loss, e.uav)
            rec.update(loss=e.loss, uav=e.uav)
        elif isinstance(e, PartitionEvent):
            self.radio.partition(e.groups)
            rec["groups"] = e.groups
        elif isinstance(e, HealEvent):
            self.radio.heal()
        elif isinstance(e, VehicleLinkEvent):
            u = self.uavs.get(e.uav)
            if u:
                self._vehicle_link(u, e.state == "restore")
            rec.update(uav=e.uav, state=e.state)
        elif isinstance(e, RcModeEvent):
            self._rc_mode(e)
            rec.update(uav=e.uav, mode=e.mode)
        elif isinstance(e, BatteryEvent | GpsDegradeEvent):
            self._health(e)
            rec.update(e.model_dump(exclude={"at_s", "action"}))
        elif isinstance(e, FreezeEvent | CrashEvent):
            self._companion_fault(e)
            rec["uav"] = e.uav
            if isinstance(e, CrashEvent) and e.restart_after_s is not None:
                rec["restart_after_s"] = e.restart_after_s
        elif isinstance(e, EndEvent):
            self._ended = True
            for u in self.uavs.values():
                if u.process is not AgentProcess.CRASHED:  # a frozen agent finds the request when thawed
                    u.agent.end_mission(self._gps(u.uav))
        elif isinstance(e, InsertEvent):
            rec["uav"] = e.uav
            if e.uav not in self.uavs:
                self._spawn(e.uav)
                self.record.events.append(rec)
                self._started(e.uav)
                return
        self.record.events.append(rec)

    def _started(self, uav: int) -> None:
        """Record a core started mid-run (insert, restart) with the target it holds at its start:
        the summary reads assignments from the events alone."""
        self.record.events.append({"t": round(self.t, 6), "kind": "agent_started", "uav": uav, "target": self.uavs[uav].agent.target})

    def _vehicle_link(self, u: SimUav, up: bool) -> None:
        """The link between companion computer and autopilot goes down or comes back. The
        autopilot hears its GCS (the agent) no more, so its GCS failsafe counts as for a silent
        agent (a real ArduCopter lands FS_GCS_TIMEOUT later); back up, the agent's driver takes
        a vehicle still in the air back, as after a thaw."""
        if up == u.vehicle_link:
            return
        u.vehicle_link = up
        if not up:
            u.agent.set_vehicle_link(self._gps(u.uav), False)
            u.autopilot.agent_stopped(self.t)
        elif u.process is AgentProcess.RUNNING:
            u.autopilot.agent_back(restarted=False)

    def _rc_mode(self, e: RcModeEvent) -> None:
        """The pilot switches the vehicle's mode; its running agent sees it in the next HEARTBEAT,
        as the vehicle driver does: any mode but GUIDED is hands off, GUIDED hands it back."""
        u = self.uavs.get(e.uav)
        if u is None:
            return
        u.autopilot.pilot_switch(e.mode)
        if u.process is AgentProcess.RUNNING:
            u.agent.set_hands_off(self._gps(e.uav), None if e.mode == "GUIDED" else e.mode,
                                  by="guided" if e.mode == "GUIDED" else "vehicle")

    def _health(self, e: BatteryEvent | GpsDegradeEvent) -> None:
        """The vehicle's battery or GPS changes; its agent reads it in the next position report."""
        u = self.uavs.get(e.uav)
        if u is None:
            return
        ap = u.autopilot
        if isinstance(e, BatteryEvent):
            ap.battery_pct = e.remaining_pct
        else:
            ap.fix_type, ap.h_acc_m, ap.ekf_ok = e.fix_type, e.eph_m, e.ekf_ok

    def _companion_fault(self, e: FreezeEvent | CrashEvent) -> None:
        """Pause, resume or kill an agent; its vehicle flies on under its own autopilot."""
        u = self.uavs.get(e.uav)
        if u is None or u.process is AgentProcess.CRASHED:
            return  # not flying yet, or dead: nothing to pause, resume or kill
        if e.action == "thaw":
            if u.process is AgentProcess.FROZEN:
                u.process = AgentProcess.RUNNING
                if u.vehicle_link:
                    u.autopilot.agent_back(restarted=False)
            return
        u.autopilot.agent_stopped(self.t)
        if e.action == "freeze":
            u.process = AgentProcess.FROZEN
            return
        u.process = AgentProcess.CRASHED
        u.inbox = []
        if isinstance(e, CrashEvent) and e.restart_after_s is not None:
            self._restarts.append((self.t + e.restart_after_s, e.uav))
            self._restarts.sort()

    def _restart(self, uav: int) -> None:
        """The crashed agent's command line again: a fresh core that finds its vehicle as it is
        (airborne or not) through its first vehicle sample, before its first tick."""
        u = self.uavs[uav]
        u.agent = self.make_agent(uav)
        u.process = AgentProcess.RUNNING
        u.inbox = []
        u.autopilot.agent_back(restarted=True)
        u.airborne_once = u.state.z > 0.5
        u.landed = False
        if self._ended:
            u.agent.end_mission(self._gps(uav))
        self.record.events.append({"t": round(self.t, 6), "kind": "fault", "action": "restart", "uav": uav})
        self._started(uav)

    # -- the loop --------------------------------------------------------------
    def _gps(self, uav: int | None = None) -> float:
        """The GPS time UAV ``uav``'s clock reads (its offset added), or the true one."""
        return GPS_START_S + self.t + (self.clock_offset_s.get(uav, 0.0) if uav is not None else 0.0)

    def run(self, on_tick: Callable[[VirtualSwarm], None] | None = None) -> RunRecord:
        """Run the whole scenario; ``on_tick`` (tests) sees the swarm after every control tick."""
        duration = self.scenario.mission_file.duration_s
        tick = self.cfg.control_period_s
        steps_per_tick = max(1, round(tick / PHYSICS_DT_S))
        dt = tick / steps_per_tick
        next_tel = 0.0
        n_ticks = round(duration / tick)
        for k in range(n_ticks + 1):
            self.t = k * tick
            self._k = k
            while self._events and self._events[0].at_s <= self.t + 1e-9:
                self._apply(self._events.pop(0))
            while self._restarts and self._restarts[0][0] <= self.t + 1e-9:
                self._restart(self._restarts.pop(0)[1])
            self._deliver()
            self._tick_agents()
            if on_tick is not None:
                on_tick(self)
            if self.t >= next_tel - 1e-9:
                self._sample_telemetry()
                next_tel += self.telemetry_period_s
            if k < n_ticks:
                for i in range(steps_per_tick):
                    self.step_t = self.t + i * dt
                    self._physics(dt)
                    self.after_physics_step(self.t + (i + 1) * dt)
        return self.record

    def _deliver(self) -> None:
        for receivers, dg in self.in_flight.pop(self._k, ()):
            for r in receivers.tolist():
                u = self.uavs.get(r)
                if u is None or u.process is AgentProcess.CRASHED:
                    continue
                u.inbox.append(dg)
                if u.process is AgentProcess.FROZEN and len(u.inbox) > SOCKET_BUFFER_DATAGRAMS:
                    del u.inbox[0]  # a full socket buffer drops what arrives; the newest matter here

    def _tick_agents(self) -> None:
        ids = sorted(self.uavs)
        id_array = np.array(ids, dtype=np.int64)
        tick = self.cfg.control_period_s
        if self.radio.air is not None:  # the air decides on where the vehicles truly are now
            self.radio.air.set_positions(ids, np.array([(s.x, s.y, s.z) for s in (self.uavs[u].state for u in ids)]))
        for uav in ids:
            u = self.uavs[uav]
            if u.process is not AgentProcess.RUNNING:
                continue  # a frozen or dead core neither fuses, ticks nor sends
            a = u.agent
            now = self._gps(uav)
            if u.inbox and a.fusion_due(now):  # the core's cadence, as in the daemon
                a.receive(now, u.inbox)
                u.inbox = []
            if u.vehicle_link:
                s = u.state
                ap = u.autopilot
                a.update_vehicle(now, VehicleSample(s.x, s.y, s.z, s.vx, s.vy, s.vz, s.z > 0.5, ap.battery_pct,
                                                    ap.fix_type, ap.h_acc_m, ap.ekf_ok))
            out = a.tick(now)
            for ev in out.events:
                d = ev.to_dict()
                d["t"] = round(ev.t - GPS_START_S - self.clock_offset_s.get(uav, 0.0), 6)  # scenario time
                self.record.events.append(d)
            if out.setpoint is not None and u.vehicle_link and u.autopilot.accepts_setpoints():
                u.command = self._command(u, out.setpoint)
                u.autopilot.setpoint(self.t)
            for data in out.datagrams:
                dg = hb.decode(data, self.cfg.datagram_budget_bytes)  # once per datagram, shared by all receivers
                self.bandwidth.sent(uav, self.t, len(data))
                got, delays = self.radio.deliveries_array(uav, id_array, self.rng, self.t, len(data))
                # delivered at the first tick at or after arrival (never the sending tick itself)
                due = np.maximum(self._k + 1, np.ceil((self.t + delays) / tick - 1e-9).astype(np.int64))
                if len(due) and due.min() == due.max():
                    self.in_flight[int(due[0])].append((got, dg))
                    continue
                for k in np.unique(due).tolist():
                    self.in_flight[k].append((got[due == k], dg))

    def radio_summary(self) -> dict[str, Any]:
        """The summary's bandwidth figures: bytes per UAV-second, and the air's drops and utilisation."""
        mf = self.scenario.mission_file
        out = self.bandwidth.summary([u.id for u in mf.uavs], mf.duration_s)
        if self.radio.air is not None:
            out.update(self.radio.air.describe(mf.duration_s))
        return out

    def _command(self, u: SimUav, sp: Setpoint) -> model.Command:
        """Fly a setpoint as the vehicle driver would: take off vertically, then track; LAND descends onto home."""
        s = u.state
        if sp.kind is SetpointKind.LAND:
            u.landed = True
            return model.goto(sp.x, sp.y, 0.0, sp.speed)  # a descent onto the setpoint's point (home), not where it is
        if not u.airborne_once:
            if s.z < 0.95 * sp.z:
                return model.goto(s.x, s.y, sp.z, sp.speed)
            u.airborne_once = True
        if sp.kind is SetpointKind.VELOCITY:
            return model.velocity(sp.vx, sp.vy, sp.vz)
        return model.goto(sp.x, sp.y, sp.z, sp.speed)

    def _physics(self, dt: float) -> None:
        """One step of every vehicle: the agent's last command, as its autopilot flies it."""
        for u in self.uavs.values():
            switched = u.autopilot.drain(self.step_t, dt, u.state.z > 0.5)
            if switched is not None and u.process is AgentProcess.RUNNING:
                u.agent.set_hands_off(self._gps(u.uav), switched)  # the failsafe's mode, seen in the next HEARTBEAT
            cmd = u.autopilot.command(self.step_t, u.command, u.state)
            u.state = model.step(u.state, cmd, dt, self.limits)

    def vehicle_positions(self) -> np.ndarray:
        """Every vehicle's true position now, one row per mission UAV in ``separation.uavs`` order (NaN: not spawned)."""
        p = self.separation.positions()
        index = self.separation.index
        for uav, u in self.uavs.items():
            s = u.state
            p[index[uav]] = (s.x, s.y, s.z)
        return p

    def after_physics_step(self, t: float) -> None:
        """The hook after every physics step, ``t`` the step's end (scenario s): the summary's
        separation is measured here from the vehicles' own states, whatever their agents know.
        Subclasses that watch each step extend it (and call it)."""
        self.separation.observe(t, self.vehicle_positions())

    def _sample_telemetry(self) -> None:
        for uav in sorted(self.uavs):
            u = self.uavs[uav]
            s = u.state
            a = u.agent
            self.record.telemetry.append(TelemetryRow(
                round(self.t, 3), uav, round(s.x, 3), round(s.y, 3), round(s.z, 3), round(s.vx, 3), round(s.vy, 3),
                round(s.vz, 3), a.mode().name, -1 if a.target is None else a.target,
            ))
