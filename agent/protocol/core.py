"""The agent's sans-IO state machine: (now, event) in; datagrams, a setpoint and events out.

No clock, socket, thread or unseeded randomness here: the daemon, the virtual-time swarm
and the launcher feed the same ``Agent`` with GPS time and bytes, so every protocol
decision is made in this one place (docs/architecture.md).
"""
from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple, TypeVar, cast

import numpy as np

from agent.protocol import heartbeat as hb
from agent.protocol.auth import OwnSends
from agent.protocol.autopilot import GuidedCopter
from agent.protocol.avoidance import AvoidanceParams, Rows, choose_velocity
from agent.protocol.config import ProtocolConfig
from agent.protocol.contingency import LAND_SWITCH_MAX_SPEED_MPS
from agent.protocol.detection import LostClaims, SelfWatch, own_echoes, suspect_stale
from agent.protocol.detour import NO_DETOUR, DetourParams, detour
from agent.protocol.events import Event, EventKind, FlightPhase, SetpointKind
from agent.protocol.fitness import fix_ok, reach_m
from agent.protocol.fusion import HeartbeatTable
from agent.protocol.handsoff import HandsOff
from agent.protocol.handsoff import keepouts as hands_off_keepouts
from agent.protocol.heartbeat import COST, NONE_ID, VX, VY, VZ, Mode, Status, X, Y, Z
from agent.protocol.keepout import (
    KeepOut,
    KeepOutParams,
    Silent,
    hold_point,
    keepouts,
    layers_crossed,
    mission_course,
    occupied,
    standoff_goal,
)
from agent.protocol.mission import Mission, TargetTracker
from agent.protocol.recovery import Recovery, StartGate
from agent.protocol.relay import RelaySchedule
from agent.protocol.replacement import Peer, Replacement

US = 1_000_000
_T = TypeVar("_T")
Neighbours = tuple[Rows, Rows, Rows]  # ids, positions, velocities of the neighbours handed to avoidance
STALE_ENTRY_PERIODS = 60  # an entry stamped more than this many Δ in our past never creates a row
_LOST = int(Status.LOST)
_CUT_OFF = int(Status.CUT_OFF)
_GONE = _LOST | _CUT_OFF
_RTL = int(Mode.RTL)
_SAFE_HOLD = int(Mode.SAFE_HOLD)
_HANDS_OFF = int(Mode.HANDS_OFF)
_NO_IDS = np.empty(0, dtype=int)
_NO_ROWS = np.empty((0, 3))
_NO_OBSTACLES = np.empty((0, 3))
DETOUR = DetourParams()  # when a UAV stalled in front of static obstacles goes round them


@dataclass(frozen=True, slots=True)
class VehicleSample:
    """Own vehicle state in the mission frame (ENU metres about the origin)."""

    x: float
    y: float
    z: float
    vx: float = 0.0
    vy: float = 0.0
    vz: float = 0.0
    airborne: bool = True
    battery_pct: float | None = None  # remaining, as the vehicle reports it; None: unknown
    fix_type: int = 3  # GPS fix type (MAVLink GPS_FIX_TYPE): 3 = 3D
    h_acc_m: float | None = None  # horizontal position accuracy; None: unknown
    ekf_ok: bool = True  # the EKF has a good absolute position


@dataclass(frozen=True, slots=True)
class Setpoint:
    """What the vehicle should fly: a position (goto), a velocity, or land here and disarm."""

    kind: SetpointKind
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    vz: float = 0.0
    speed: float | None = None


class Deadlines(NamedTuple):
    """What ``Agent.deadlines`` reports: GPS times, None when nothing of the kind is pending."""

    heartbeat: float  # the next heartbeat (-inf: the very first, at once)
    timeout: float | None  # a UAV goes stale, or we are cut off by silence
    fusion: float  # the queued datagrams are next due to be fused
    mission_end: float | None


@dataclass
class Output:
    datagrams: list[bytes] = field(default_factory=list)
    setpoint: Setpoint | None = None
    events: list[Event] = field(default_factory=list)


# What ``Agent.receive`` takes: a datagram's bytes as read (possibly a view into a read
# buffer), or the datagram already decoded.
Incoming = bytes | bytearray | memoryview | hb.Datagram


class Agent:
    """One UAV's protocol state: heartbeat table, lost set, target, contention, recovery."""

    def __init__(
        self,
        uav_id: int,
        mission: Mission,
        config: ProtocolConfig,
        tagger: Callable[[bytes], bytes] | None = None,
        verifier: Callable[[hb.Datagram, float], str | None] | None = None,
    ) -> None:
        self.id = uav_id
        self.mission = mission
        self.cfg = config
        self.tagger = tagger
        self.verifier = verifier  # verifier(datagram, now): a rejection reason, or None when authentic and fresh
        # only the mission's UAVs are admitted, as senders and as entries (docs/security.md)
        self.listed = frozenset(mission.homes) | {uav_id}
        self.table = HeartbeatTable(uav_id, config.max_swarm_size, listed=self.listed)
        self.own_sends = OwnSends(2 * (config.lost_after_s + config.max_clock_skew_s) + config.heartbeat_period_s)
        self.twin: dict[str, Any] | None = None  # evidence of another agent with our ID, until released
        self.hands_off: dict[str, Any] | None = None  # the vehicle is flown by someone else (set_hands_off)
        self._stale_us = int(STALE_ENTRY_PERIODS * config.lost_after_s * US)
        self.start = StartGate(mission.initial_targets.get(uav_id))  # provisional until settled (recovery.StartGate)
        self.target: int | None = None
        self.tracker: TargetTracker | None = None
        self.claim_cost = 0.0
        self.replaced: int | None = None
        self.sample: VehicleSample | None = None
        self.sample_t = 0.0
        self.link_up = True
        self.watch = SelfWatch(config.lost_after_s, config.heartbeat_period_s)
        self.claims = LostClaims(config.heartbeat_period_s / 2)
        self.cut_off = False  # connectivity (the heartbeat's CUT_OFF bit); the flight follows ``phase``
        self.phase = FlightPhase.MISSION
        self.arrived = False
        self.replacement = Replacement(uav_id, mission, config)
        self.recovery = Recovery(settle_s=config.heartbeat_period_s)
        self.hold_xy: tuple[float, float] | None = None
        self.layer_z = mission.altitude_m  # the safe altitude from a cut-off until a target is taken again
        self.direct: dict[int, float] = {}
        self.next_hb: float | None = None
        self.relay = RelaySchedule(config, uav_id) if config.heartbeat_mode == "budgeted" else None  # None: the full table
        self.seq = 0
        self.counters: Counter[str] = Counter()
        self._events: list[Event] = []
        self._lost_us = int(config.lost_after_s * US)
        self._lost_s = config.lost_after_s
        self._avoid = AvoidanceParams(
            safety_radius_m=config.safety_radius_m, layer_separation_m=config.layer_separation_m,
            max_speed_mps=config.cruise_speed_mps, margin_m=config.avoidance_margin_m,
        )
        self._autopilot = GuidedCopter(max_speed_mps=config.cruise_speed_mps)
        self._fastest = GuidedCopter()  # how fast any airframe of the swarm may fly, for reach bounds
        self._keep = KeepOutParams(
            heartbeat_period_s=config.heartbeat_period_s, lost_after_s=config.lost_after_s,
            control_period_s=config.control_period_s, mission_altitude_m=mission.altitude_m,
            safe_altitude_m=config.safe_altitude_m, climb_rate_mps=config.climb_rate_mps,
            max_speed_mps=max(config.cruise_speed_mps, self._fastest.max_speed_mps), safety_radius_m=config.safety_radius_m,
            margin_m=config.avoidance_margin_m, layer_separation_m=config.layer_separation_m,
            clock_skew_s=config.max_clock_skew_s,
        )
        self._rank = {u: k for k, u in enumerate(sorted(mission.homes))}
        self._keepouts: list[KeepOut] = []  # this tick's keep-out discs of silent UAVs (keepout.py)
        self._cut_sources: frozenset[int] = frozenset()  # while cut off: the UAVs already lost before we were
        self._obstacles = np.array(mission.obstacles, dtype=float).reshape(-1, 3)
        self._obstacle_list = [tuple(o) for o in self._obstacles.tolist()]
        self._now = 0.0
        self._ticked_at: float | None = None  # the last tick: a gap over Δ means we were paused
        self._fused_at = -math.inf  # GPS time of the tick that last fused (see fusion_due)
        # a tenth of a tick of slack, so the ticks' jitter does not push a fusion a tick late
        self._fuse_every_s = config.fusion_every_s - 0.1 * config.control_period_s
        self._end_at: float | None = None  # when the mission ends, if that is still to come
        self._per_table: dict[str, tuple[tuple[Any, ...], Any]] = {}  # what _of_table keeps, by name
        # The way round static obstacles (detour.py): the goal it was chosen for and the side kept.
        self._detour: tuple[float, float, int] = (math.nan, math.nan, NO_DETOUR)

    # -- inputs ----------------------------------------------------------------
    def receive(self, now: float, datagrams: Iterable[Incoming]) -> None:
        """Datagrams from the network, as read in one pass: the core's one input door for them.

        Each datagram is checked alone (anything malformed or unauthentic is dropped and
        counted), then all fuse at once, as they would one at a time. Nothing of them is
        kept (entries are copied into the table): they may be views into a read buffer that
        is reused once this returns. A batch may instead hold already decoded
        ``heartbeat.Datagram``s, all of them (the virtual swarm decodes each datagram once
        for all its receivers): they skip the decoding, not the authentication.
        """
        if isinstance(datagrams, (bytes, bytearray, memoryview)):
            raise TypeError("Agent.receive takes a batch of datagrams, not one datagram's bytes")
        items = datagrams if isinstance(datagrams, list) else list(datagrams)
        if not items:
            return
        self.counters["datagrams_in"] += len(items)
        if isinstance(items[0], hb.Datagram):
            self._admit(now, cast(list[hb.Datagram], items), None)
        elif len(items) == 1:  # the common read of one datagram: decoded alone, no batch joins
            dg = self._decode(items[0])
            if dg is not None:
                self._admit(now, [dg], dg.entries)
        else:
            batch = hb.decode_many(items, self.cfg.datagram_budget_bytes)  # type: ignore[arg-type]
            for reason in batch.refused:
                self.counters[f"dropped_{reason}"] += 1
            if self.verifier is None and self.id not in batch.senders:
                self._fuse(now, batch.senders, batch.entries, lambda: batch.counts)
            else:
                self._admit(now, batch.datagrams(), batch.entries)

    def _decode(self, data: Incoming) -> hb.Datagram | None:
        """One datagram decoded, or None and counted why not."""
        try:
            return hb.decode(data, self.cfg.datagram_budget_bytes)  # type: ignore[arg-type]
        except hb.HeartbeatDecodeError as err:
            self.counters[f"dropped_{err.reason}"] += 1
            return None

    def _admit(self, now: float, dgs: list[hb.Datagram], joined: np.ndarray | None) -> None:
        """Fuse the authentic ones of decoded datagrams; ``joined``, when given, is all their
        entries end to end (what ``decode_many`` made)."""
        if self.verifier is None and all(dg.header.sender != self.id for dg in dgs):
            kept = dgs
        else:
            kept = [dg for dg in dgs if self._authentic(dg, now)]
        if not kept:
            return
        if joined is None or len(kept) != len(dgs):
            joined = kept[0].entries if len(kept) == 1 else np.frombuffer(b"".join([dg.body for dg in kept]), hb.ENTRY_DTYPE)
        self._fuse(now, [dg.header.sender for dg in kept], joined, lambda: [dg.header.count for dg in kept])

    def _authentic(self, dg: hb.Datagram, now: float) -> bool:
        """The verifier's verdict (all pass without one), and for a datagram with our ID whether it is a twin's."""
        own = dg.header.sender == self.id
        reason = "own" if own and self.verifier is None else None if self.verifier is None else self.verifier(dg, now)
        if reason == "own" and self.own_sends.foreign_datagram(dg, int(now * US)):
            reason = "duplicate_id"
            self._twin_seen(now, "datagram", dg.header.sent_us)
        if reason is not None:
            self.counters[f"dropped_{reason}"] += 1
        return reason is None

    def _twin_seen(self, now: float, via: str, stamp_us: int) -> None:
        """Another agent speaks with our ID: say so loudly (once until released) and claim nothing new."""
        self.counters["duplicate_id"] += 1
        if self.twin is None:
            self.twin = {"since": now, "via": via, "stamp": stamp_us / US}
            self.replacement.abandon()
            self._emit(now, EventKind.DUPLICATE_ID, via=via, stamp=stamp_us / US, target=self.target)
        self.twin["last"] = now

    def release_claims(self, now: float) -> bool:
        """An operator's release after a duplicate ID: claims resume (a twin still there is flagged again)."""
        if self.twin is None:
            return False
        self.twin = None
        self._emit(now, EventKind.DUPLICATE_ID_RELEASED)
        return True

    def set_hands_off(self, now: float, mode: str | None, by: str = "vehicle") -> None:
        """The vehicle is in ``mode``, which we did not command (a pilot, a ground station, the
        autopilot's failsafe), or handed back to us (``mode`` None, ``by`` says how).

        Hands off, the UAV commands nothing, holds no target (the protocol replaces it: its
        heartbeat says HANDS_OFF) and claims nothing. Handed back, it runs recovery from
        where it is, as a reconnected UAV: its old target has been taken meanwhile.
        """
        if mode is not None:
            if self.hands_off is None:
                self.hands_off = {"since": now, "mode": mode}
                self._emit(now, EventKind.HANDS_OFF, mode=mode, target=self.target)
                self._drop_target()
                self.recovery.finish()
            else:
                self.hands_off["mode"] = mode
            return
        if self.hands_off is None:
            return
        self.hands_off = None
        self.hold_xy = self._xy()
        self._emit(now, EventKind.HANDS_ON, by=by)
        if self.phase is FlightPhase.MISSION and not self.cut_off:
            self._emit(now, EventKind.RECOVERY_STARTED, **self.recovery.start(now, "hands_on"))

    def _fuse(self, now: float, senders: list[int], entries: np.ndarray, counts: Callable[[], list[int]] | None = None) -> None:
        """Fuse the entries of datagrams from ``senders``, end to end (``counts()`` entries
        each: asked only to cut out our own echo from a batch of several)."""
        if self.id in senders:  # our own, echoed back: counted, not fused
            if len(senders) == 1:
                self.counters["dropped_own"] += 1
                return
            mine = [s == self.id for s in senders]
            self.counters["dropped_own"] += sum(mine)
            all_counts = counts()  # type: ignore[misc]
            entries = entries[np.repeat(~np.array(mine), all_counts)]
            senders = [s for s, m in zip(senders, mine, strict=True) if not m]
            kept_counts = [c for c, m in zip(all_counts, mine, strict=True) if not m]
            counts = lambda: kept_counts  # noqa: E731
        if not senders:
            return
        if not self.listed.issuperset(senders):  # a sender the mission does not list: dropped whole
            keep = [s in self.listed for s in senders]
            self.counters["dropped_unlisted"] += keep.count(False)
            all_counts = counts()  # type: ignore[misc]
            entries = entries[np.repeat(np.array(keep), all_counts)]
            senders = [s for s, k in zip(senders, keep, strict=True) if k]
            kept_counts2 = [c for c, k in zip(all_counts, keep, strict=True) if k]
            counts = lambda: kept_counts2  # noqa: E731
            if not senders:
                return
        if len(senders) == 1:
            self.direct[senders[0]] = now
        else:
            self.direct.update(dict.fromkeys(senders, now))
        self.counters["datagrams_fused"] += len(senders)
        self.watch.heard(now)
        self._echoed(now, own_echoes(entries, self.id, senders, counts))
        now_us, refused, rows = int(now * US), self.table.rejected_future, self.table.n
        flipped, lost_now = self.table.merge(entries, now_us + int(self.cfg.max_clock_skew_s * US), len(senders) == 1, now_us,
                                             now_us - self._stale_us)
        if self.table.rejected_future != refused:
            self.counters["refused_future_entries"] += self.table.rejected_future - refused
        if self.start.pending and self.table.n > rows:
            self.start.first_heard(self.table.rows["mode"][rows : self.table.n].tolist(), int(Mode.GROUND))
        if len(flipped):
            uavs = self.table.rows["uav"][flipped]
            for uav, lost in zip(uavs.tolist(), lost_now.tolist(), strict=True):
                self._emit(now, EventKind.LOST if lost else EventKind.CLEARED, subject=uav, via="heartbeat")

    def _echoed(self, now: float, echoes: list[tuple[int, int, bool]]) -> None:
        """Our own entry as direct senders relayed it: the echo for the cut-off rule, and
        claims that we are lost, answered by a fresh heartbeat (detection.LostClaims)."""
        for sender, gps_us, lost in echoes:
            if self.own_sends.foreign_stamp(gps_us, int(now * US)):  # not an entry we sent: never a claim
                self.counters["foreign_echoes"] += 1
                if gps_us <= now * US:  # one in our future is a forgery's (refused beyond the skew bound)
                    self._twin_seen(now, "relayed", gps_us)
                    continue
                lost = False
            self.watch.echoed(now, sender, gps_us / US)
            if lost:
                self.counters["lost_claims_answered" if self.claims.claim(now) else "lost_claims_ignored"] += 1

    def update_vehicle(self, now: float, sample: VehicleSample) -> None:
        self.start.first_sample(sample.airborne)
        self.sample, self.sample_t = sample, now
        if not self.link_up:
            self.set_vehicle_link(now, True)

    def set_vehicle_link(self, now: float, up: bool) -> None:
        """A down vehicle link freezes the own entry's GPS time: the swarm sees it go stale."""
        if up != self.link_up:
            self.link_up = up
            self._emit(now, EventKind.VEHICLE_LINK_UP if up else EventKind.VEHICLE_LINK_DOWN)

    def end_mission(self, now: float, at: float | None = None) -> None:
        """The mission ends at GPS time ``at`` (now when not given): from then on the UAV
        flies home and lands. The one input for a scenario's end, a mission's duration
        running out and an operator's request alike.
        """
        if at is not None and at > now:
            self._end_at = at if self._end_at is None else min(self._end_at, at)
        else:
            self._go_home(now)

    def _go_home(self, now: float) -> None:
        if not self.phase.homebound:
            self.phase = FlightPhase.RETURNING
            self.replacement.abandon()
            self._emit(now, EventKind.RTL)

    # -- the tick ----------------------------------------------------------------
    def tick(self, now: float) -> Output:
        """Everything the core decides at ``now``: detection, its own connectivity, the
        protocol, the setpoint and (when due) a heartbeat."""
        self._now = now
        self._resumed(now)
        if self.fusion_due(now):
            self._fused_at = now  # the shell handed over what it had queued (see fusion_due)
        if self._end_at is not None and now >= self._end_at:
            self._go_home(now)
        self._detect(now)
        self._keepouts = self._all_keepouts(now)
        self._watch_self(now)
        sp = None
        if self.sample is not None and not self.cut_off and self.start.pending and self.twin is None:
            self._start_target(now)
        if self.hands_off is not None:
            pass  # flown by someone else: no setpoint, no claim
        elif self.sample is not None and not (self.start.pending and not self.sample.airborne):  # undecided: stay on the ground
            fly_to, waiting = self._protocol(now) if self.phase is FlightPhase.MISSION else (None, False)
            sp = self._take_off_gate(self._avoiding(self._setpoint(fly_to, waiting)))
        out = Output(setpoint=sp)
        if self.next_hb is None or now >= self.next_hb:
            out.datagrams = self._heartbeat(now)
            self.next_hb = (now if self.next_hb is None else self.next_hb) + self.cfg.heartbeat_period_s
            if self.next_hb <= now:  # we fell behind (paused process): do not burst
                self.next_hb = now + self.cfg.heartbeat_period_s
            self.claims.due(now)  # a scheduled heartbeat answers a pending claim too
        elif self.claims.due(now):
            out.datagrams = self._heartbeat(now, scheduled=False)  # a peer holds us lost: tell it at once
        out.events, self._events = self._events, []
        return out

    def _resumed(self, now: float) -> None:
        """A gap between ticks longer than Δ: we were paused (a frozen companion computer) and
        silent that long, so the swarm holds us lost and has replaced us. The target is given
        up and recovery runs, as for a reconnected UAV: claiming it back at its old cost would
        make its replacer yield to a UAV whose vehicle flew on by itself meanwhile."""
        last, self._ticked_at = self._ticked_at, now
        if last is None or now - last <= self._lost_s or self.target is None:
            return
        self._emit(now, EventKind.RESUMED, gap_s=round(now - last, 3), target=self.target)
        self._drop_target()
        self.hold_xy = self._xy()
        if self.phase is FlightPhase.MISSION:
            self._emit(now, EventKind.RECOVERY_STARTED, **self.recovery.start(now, "resumed"))

    def _start_target(self, now: float) -> None:
        """Keep the provisional mission-file target, or start unassigned (recovery.StartGate)."""
        if not self.start.due(now, self.watch.settled(now), self.watch.first_heard_s is not None, self._lost_s):
            return
        target = self.start.decide()
        if target is not None:
            self.target, self.tracker, self.claim_cost = target, TargetTracker(self.mission.targets[target]), 0.0
        self._emit(now, EventKind.START_TARGET, target=target, provisional=self.start.provisional)

    # -- timing --------------------------------------------------------------------
    def fusion_due(self, now: float) -> bool:
        """Whether the shell should hand over the datagrams it has queued before a tick at ``now``.

        On the first tick at least ``ProtocolConfig.fusion_every_s`` (T/2 by default) after
        the last fusion, less a tenth of a tick so the ticks' jitter does not push it a tick
        late, and on any tick on which a timeout falls due, so a heartbeat waiting unread
        never decides a loss or a cut-off. The daemon and the virtual swarm both follow it.
        A query: ``tick`` keeps the schedule.
        """
        since = now - self._fused_at
        return since >= self._fuse_every_s or since < 0 or self._timeout_due(now)

    def _timeout_due(self, now: float) -> bool:
        """Whether a tick at ``now`` would hold a UAV lost by timeout or find us cut off (by silence)."""
        due = self._stale_due_us()
        if due is not None and int(now * US) - due > 0:
            return True
        return self.watch.cut_off(now)

    def deadlines(self) -> Deadlines:
        """When the core next has something to do, each reason apart (GPS s; None: nothing pending)."""
        due = self._stale_due_us()
        heard = self.watch.last_heard_s
        return Deadlines(
            heartbeat=-math.inf if self.next_hb is None else self.next_hb,
            timeout=min((t for t in (None if due is None else (due + 1) / US,
                                     None if heard is None else heard + self._lost_s) if t is not None), default=None),
            fusion=self._fused_at + self._fuse_every_s,
            mission_end=self._end_at,
        )

    def next_deadline(self) -> float:
        """The earliest GPS time at which a tick has something to do (sans-IO style: the shell
        may sleep until then, feeding inputs as they come): the next heartbeat, timeout,
        fusion or the mission's end."""
        return min(t for t in self.deadlines() if t is not None)

    def _stale_due_us(self) -> int | None:
        """From when a live UAV is stale (its row not newer for Δ by our clock), or None if nobody can be."""
        def due() -> int | None:
            oldest = self.table.oldest_alive_fresh_us()
            return None if oldest is None else oldest + self._lost_us
        return self._of_table("stale_due_us", due)

    def _detect(self, now: float) -> None:
        now_us = int(now * US)
        due = self._stale_due_us()
        if due is None or now_us - due <= 0:
            return
        for uav in suspect_stale(self.table, now_us, self._lost_us).tolist():
            self._emit(now, EventKind.SUSPECTED, subject=uav)
            self._emit(now, EventKind.LOST, subject=uav, via="timeout")

    def _watch_self(self, now: float) -> None:
        why = self.watch.cut_off_reason(now)
        cut = why is not None
        if cut and not self.cut_off:
            self.cut_off = True
            if self.phase is FlightPhase.MISSION:
                self.phase = FlightPhase.SAFE_HOLD
            self._emit(now, EventKind.SELF_CUT_OFF, target=self.target, reason=why)
            self._drop_target()
            self.recovery.finish()
            self._cut_sources = self._lost_before_cut()
            self._keepouts = self._all_keepouts(now)
            self.hold_xy = self._hold_point()
            self.layer_z = self.cfg.safe_altitude_m
        elif not cut and self.cut_off:
            self.cut_off = False
            self._cut_sources = frozenset()
            self.layer_z = self.mission.altitude_m  # recover at the mission altitude, come down where it is clear
            if self.phase is FlightPhase.SAFE_HOLD:
                self.phase = FlightPhase.MISSION
            self._emit(now, EventKind.RECONNECTED)
            self._emit(now, EventKind.RECOVERY_STARTED, **self.recovery.start(now, "reconnected"))

    def _protocol(self, now: float) -> tuple[int | None, bool]:
        """Auto-replacement and recovery for this tick; returns (contention target to fly to, waiting)."""
        if not self.watch.settled(now) or self.twin is not None:
            # alone or just joined, the table does not yet show who holds what; or a twin
            # flies with our ID: keep what we hold, claim nothing new until released
            return None, False
        if self.target is None and not self.recovery.active:
            self._emit(now, EventKind.RECOVERY_STARTED, **self.recovery.start(now, "unassigned"))
        if self.recovery.active and not self.recovery.ready(now):
            return None, False
        if not self._worth_a_look():
            return None, False
        me, peers = self._peers()
        d = self.replacement.step(now, me, peers)
        self._events += d.events
        if d.yielded is not None:
            self._drop_target()
            self.hold_xy = self._xy()
            self._emit(now, EventKind.RECOVERY_STARTED, **self.recovery.start(now, "yielded"))
        if d.took is not None:
            self._take(now, d.took, d.took_cost)
        return d.fly_to, d.waiting

    def _worth_a_look(self) -> bool:
        """Cheap test before building the peer view: contention, a free better target, or a double claim."""
        if self.replacement.contention is not None or self.target is None:
            return True
        return self._of_table("unsettled", self._unsettled, self.target)

    def _unsettled(self) -> bool:
        """Another live UAV holds our target, or a target above ours is free."""
        view = self.table.view
        live = (view["status"] & _GONE) == 0
        held = view["target"][live]
        if (held == self.target).any():
            return True
        tier = self.mission.tier_of(self.target)
        held_set = set(held.tolist())
        return any(t.priority < tier and tid not in held_set and tid != self.target for tid, t in self.mission.targets.items())

    def _peers(self) -> tuple[Peer, list[Peer]]:
        x, y = self._at_standoff(*self._xy())
        battery, fix, h_acc, status = self._health()
        me = Peer(self.id, x, y, self.target, self.replacement.want, self._cost(), self.mission.tier_of(self.target), True,
                  fix_ok(fix, h_acc, status, self.cfg), reach_m(battery, self.cfg))
        return me, self._live_peers()

    def _health(self) -> tuple[int, int, int, int]:
        """The own vehicle's health as the wire carries it: battery %, fix type, accuracy (dm), status bits."""
        s = self.sample
        if s is None:
            return hb.BATTERY_UNKNOWN, 0, hb.H_ACC_UNKNOWN, 0
        battery = hb.BATTERY_UNKNOWN if s.battery_pct is None else max(0, min(100, round(s.battery_pct)))
        h_acc = hb.H_ACC_UNKNOWN if s.h_acc_m is None else max(0, min(hb.H_ACC_UNKNOWN - 1, round(s.h_acc_m * 10)))
        return battery, max(0, min(255, s.fix_type)), h_acc, 0 if s.ekf_ok else int(Status.EKF_BAD)

    def _at_standoff(self, x: float, y: float) -> tuple[float, float]:
        """Where the contention sees us: at the target's edge (arrival radius out) when we wait at
        the standoff of a keep-out over the contended target, so the contention completes as
        it would on arrival and the target is ours while its last holder clears; else here."""
        want = self.replacement.want
        if want is None or not self._keepouts:
            return x, y
        rx, ry = self.mission.targets[want].reference
        gx, gy = standoff_goal(rx, ry, self.mission.altitude_m, (x, y), self._keepouts, self._keep)
        if (gx, gy) == (rx, ry) or math.hypot(gx - x, gy - y) > self.cfg.arrival_radius_m:
            return x, y
        d = math.hypot(x - rx, y - ry)
        k = self.cfg.arrival_radius_m / d if d > 1e-9 else 0.0
        return rx + (x - rx) * k, ry + (y - ry) * k

    def _of_table(self, name: str, build: Callable[[], _T], *also: Any) -> _T:
        """``build()``, made again only when the table changes (its version or its row count)
        or ``also`` (what else the value depends on) does. The agent's one memo.

        The tick reads these views of the table every control period; the table changes
        only when heartbeats come, every T.
        """
        key = (self.table.version, self.table.n, *also)
        kept = self._per_table.get(name)
        if kept is None or kept[0] != key:
            kept = self._per_table[name] = (key, build())
        return cast(_T, kept[1])

    def _live_peers(self) -> list[Peer]:
        """The live rows of the table as Peers."""
        return self._of_table("peers", self._build_live_peers)

    def _build_live_peers(self) -> list[Peer]:
        view = self.table.view
        rows = view[(view["status"] & _LOST) == 0]
        f = rows["f"]
        tier_of = self.mission.tier_of
        peers = []
        cfg = self.cfg
        for uav, x, y, cost, target, want, st, mode, battery, fix, h_acc in zip(
            rows["uav"].tolist(), f[:, X].tolist(), f[:, Y].tolist(), f[:, COST].tolist(), rows["target"].tolist(),
            rows["want"].tolist(), rows["status"].tolist(), rows["mode"].tolist(), rows["battery"].tolist(),
            rows["fix"].tolist(), rows["h_acc_dm"].tolist(), strict=True,
        ):
            target = None if target == NONE_ID else target
            active = not (st & _CUT_OFF) and mode != _RTL and mode != _HANDS_OFF
            peers.append(Peer(uav, x, y, target, None if want == NONE_ID else want, cost, tier_of(target), active,
                              fix_ok(fix, h_acc, st, cfg), reach_m(battery, cfg)))
        return peers

    def _cost(self) -> float:
        c = self.replacement.cost
        return c if c is not None else self.claim_cost

    def _take(self, now: float, target: int, cost: float) -> None:
        old = self.target
        self.replaced = self._last_holder(target)
        self.target = target
        self.claim_cost = cost
        self.tracker = TargetTracker(self.mission.targets[target])
        self.arrived = True
        self.layer_z = self.mission.altitude_m
        self._emit(now, EventKind.TARGET_TAKEN, target=target, previous=old, replaced=self.replaced, cost=self.claim_cost)
        if self.recovery.active:
            self.recovery.finish()
            self._emit(now, EventKind.RECOVERY_DONE, target=target)

    def _last_holder(self, target: int) -> int | None:
        view = self.table.view
        rows = view[view["target"] == target]
        return int(rows["uav"][np.argmax(rows["gps_us"])]) if len(rows) else None

    def _drop_target(self) -> None:
        self.target = None
        self.tracker = None
        self.claim_cost = 0.0
        self.replaced = None
        self.arrived = False
        self.replacement.abandon()

    # -- outputs ---------------------------------------------------------------
    def _xy(self) -> tuple[float, float]:
        s = self.sample
        return (s.x, s.y) if s is not None else self.mission.homes.get(self.id, (0.0, 0.0))

    def _setpoint(self, fly_to: int | None, waiting: bool) -> Setpoint:
        alt = self.layer_z
        speed = self.cfg.cruise_speed_mps
        if self.phase.homebound:
            # Fly home on the layer with avoidance, then land: a plain autopilot RTL would not avoid anyone.
            hx, hy = self.mission.homes.get(self.id, self._xy())
            x, y = self._xy()
            fast = self.sample is not None and math.hypot(self.sample.vx, self.sample.vy) > LAND_SWITCH_MAX_SPEED_MPS
            if self.phase is FlightPhase.RETURNING and (math.hypot(hx - x, hy - y) > self.cfg.arrival_radius_m or fast):
                if self.cut_off:  # blind: home on the altitude slot of our rank, climbed to over here
                    alt = self._keep.slot_altitude_m(self._rank.get(self.id, len(self._rank)))
                    if self.sample is not None and self.sample.z < alt - 1.0:
                        cx, cy = self.hold_xy or (x, y)
                        return Setpoint(SetpointKind.GOTO, cx, cy, alt, speed=speed)
                return Setpoint(SetpointKind.GOTO, hx, hy, alt, speed=speed)  # LAND only over home and slow: it lands where it starts
            self.phase = FlightPhase.LANDING  # once over home, land whatever drifts: never climb back up
            return Setpoint(SetpointKind.LAND, hx, hy, 0.0, speed=speed)
        if self.phase is FlightPhase.SAFE_HOLD:
            hx, hy = self.hold_xy or self._xy()
            return Setpoint(SetpointKind.GOTO, hx, hy, self.cfg.safe_altitude_m, speed=speed)
        x, y = self._xy()
        if fly_to is not None:
            rx, ry = self.mission.targets[fly_to].reference
            return Setpoint(SetpointKind.GOTO, rx, ry, alt, speed=speed)
        if waiting or self.tracker is None:
            hx, hy = self.hold_xy or (x, y)
            self.hold_xy = (hx, hy)
            return Setpoint(SetpointKind.GOTO, hx, hy, alt, speed=speed)
        self.hold_xy = None
        wx, wy = self.tracker.waypoint(x, y, self.cfg.arrival_radius_m)
        if not self.arrived and math.hypot(self.tracker.target.reference[0] - x, self.tracker.target.reference[1] - y) <= self.cfg.arrival_radius_m:
            self.arrived = True
        return Setpoint(SetpointKind.GOTO, wx, wy, alt, speed=speed)

    def _avoiding(self, sp: Setpoint) -> Setpoint:
        """§5: replace a straight flight by the nearest velocity clear of UAVs and obstacles, when one is needed."""
        s = self.sample
        if not self.cfg.avoidance_enabled or sp.kind is not SetpointKind.GOTO or s is None or not s.airborne:
            return sp
        if abs(s.z - sp.z) > self.cfg.layer_separation_m / 2 and (self._layer_occupied(s.x, s.y, sp.z) or any(
                self._climb_blocked(s.x, s.y, z) for z in layers_crossed(s.z, sp.z, self._keep))):
            sp = replace(sp, z=s.z)  # velocity obstacles are horizontal: enter a layer (up or down) only where it is clear
        if self._keepouts:
            gx, gy = standoff_goal(sp.x, sp.y, sp.z, (s.x, s.y), self._keepouts, self._keep)
            if gx != sp.x or gy != sp.y:
                sp = replace(sp, x=gx, y=gy)  # the goal may still hold a silent UAV: wait at the edge of its keep-out
        want = self._autopilot.approach_velocity((s.x, s.y, s.z), (sp.x, sp.y, sp.z), sp.speed)
        desired = want[:2]
        ids, pos, vel = self._neighbours(s, desired)
        obstacles = self._near_obstacles(s)
        if len(ids) == 0 and len(obstacles) == 0:
            return sp
        here, moving = (s.x, s.y, s.z), (s.vx, s.vy, s.vz)
        v = choose_velocity(self.id, here, moving, desired, ids, pos, vel, obstacles, self._avoid)
        around = self._way_round(s, sp, desired, v, obstacles, len(ids) > 0)
        if around is not None:  # the straight way is blocked by static obstacles: a tangent round them
            v = choose_velocity(self.id, here, moving, around, ids, pos, vel, obstacles, self._avoid)
            return Setpoint(SetpointKind.VELOCITY, sp.x, sp.y, sp.z, float(v[0]), float(v[1]), want[2], sp.speed)
        if v[0] == desired[0] and v[1] == desired[1]:
            return sp  # nobody in the way: keep the exact position target
        # Velocity obstacles extrapolate the desired velocity over the whole horizon, past the
        # goal: near its goal a UAV would swerve around a neighbour it will never reach. Ask
        # again with the speed that just reaches the goal within the horizon.
        reach = math.hypot(sp.x - s.x, sp.y - s.y) / self._avoid.time_horizon_s
        speed = math.hypot(desired[0], desired[1])
        if speed > reach:
            slow = (desired[0] * (reach / speed), desired[1] * (reach / speed))
            v = choose_velocity(self.id, here, moving, slow, ids, pos, vel, obstacles, self._avoid)
            if v[0] == slow[0] and v[1] == slow[1]:
                return sp  # the braking approach is clear: the autopilot stops on the point
        return Setpoint(SetpointKind.VELOCITY, sp.x, sp.y, sp.z, float(v[0]), float(v[1]), want[2], sp.speed)

    def _way_round(self, s: VehicleSample, sp: Setpoint, desired: tuple[float, float], chosen: Rows,
                   near: np.ndarray, crowded: bool) -> tuple[float, float] | None:
        """The velocity to want round the static obstacles in the way to the setpoint, or None.

        detour.py decides; the side it took is kept here from tick to tick, so the UAV does
        not turn back and forth, and decided afresh for a goal more than a contact distance
        from the one it was taken for (another waypoint or target; a standoff goal slides).
        A stall counts only if the static obstacles alone make it: a UAV that neighbours slow
        down keeps its straight way (ORCA passes them reciprocally).
        """
        gx, gy, side = self._detour
        p = self._avoid
        if side != NO_DETOUR and math.hypot(sp.x - gx, sp.y - gy) > 2 * (p.safety_radius_m + p.margin_m):
            side = NO_DETOUR
            self._detour = (math.nan, math.nan, NO_DETOUR)
        if side == NO_DETOUR and (len(near) == 0 or math.hypot(chosen[0], chosen[1]) >= DETOUR.slow_fraction * math.hypot(*desired)):
            return None  # not stalled by anything static: the common case, and no work
        statics = self._static_obstacles(s)
        turn = detour((s.x, s.y), (sp.x, sp.y), desired, chosen, statics, p, side, DETOUR)
        if side == NO_DETOUR and turn.side != NO_DETOUR and crowded:
            # Blocked and slow: but is it the static obstacles that stop us? ORCA without the neighbours.
            alone = choose_velocity(self.id, (s.x, s.y, s.z), (s.vx, s.vy, s.vz), desired, _NO_IDS, _NO_ROWS,
                                    _NO_ROWS, near, p)
            turn = detour((s.x, s.y), (sp.x, sp.y), desired, alone, statics, p, side, DETOUR)
        if turn.side != side:
            self._detour = (sp.x, sp.y, turn.side)
        return turn.desired if turn.side != NO_DETOUR else None

    def _static_obstacles(self, s: VehicleSample) -> list[tuple[float, ...]]:
        """Every mission obstacle and every keep-out on our layer (as ``_near_obstacles`` makes
        them), near or not: a chain is gone round as a whole."""
        p = self._avoid
        rows = list(self._obstacle_list)
        rows.extend((k.x, k.y, k.r + p.safety_radius_m) for k in self._keepouts if k.on_layer(s.z, p.layer_separation_m))
        return rows

    def _neighbours(self, s: VehicleSample, desired: tuple[float, float]) -> Neighbours:
        """Same-layer, live, fresh neighbours near us, or none if no conflict lies within the horizon.

        Positions are brought forward to now along their last velocity, so a heartbeat's age
        does not eat into the safety margin. The conflict test (closest approach under the
        desired velocity, with one safety radius of slack) only spares the solver work: when
        any neighbour is in conflict, every near one is handed to it.
        """
        t = self.table
        n = t.n
        if n == 0:
            return _NO_IDS, _NO_ROWS, _NO_ROWS
        p = self._avoid
        f = t.f[:n]
        contact = 2 * (p.safety_radius_m + p.margin_m)
        reach = contact + p.time_horizon_s * (self.cfg.cruise_speed_mps + self._fastest.max_speed_mps)
        layer = p.layer_separation_m
        if n <= 32:  # a handful of rows: plain floats beat a dozen small numpy calls
            return self._neighbours_few(s, desired, reach, contact + p.safety_radius_m)
        def select() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            dx, dy = f[:, X] - s.x, f[:, Y] - s.y
            idx = np.nonzero((dx * dx + dy * dy <= reach * reach) & (np.abs(f[:, Z] - s.z) <= layer))[0]
            if len(idx) == 0:
                return _NO_IDS, _NO_ROWS, _NO_ROWS
            return self._neighbours_many(t, f, idx, s, desired, contact + p.safety_radius_m)

        # Nobody in the way, with every UAV in the table standing still, stays so until the
        # table changes, we move or we want another velocity: positions no longer move with
        # the heartbeats' age, and as rows age past their limits they only drop out. That
        # answer alone is kept (any other changes as the rows age); it saves a third of a
        # 100-UAV run (benchmarks/bench_core.py swarm).
        found: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

        def calm() -> bool:
            found.append(select())
            return len(found[0][0]) == 0 and self._table_still()

        if self._of_table("calm", calm, s.x, s.y, s.z, float(desired[0]), float(desired[1])):
            return _NO_IDS, _NO_ROWS, _NO_ROWS
        return found[0] if found else select()

    def _table_still(self) -> bool:
        """Every live UAV in the table reports zero velocity."""
        def still() -> bool:
            t, n = self.table, self.table.n
            f = t.f[:n]
            if t.any_lost:  # only the live rows count; with nobody lost, all are
                f = f[(t.status[:n] & _LOST) == 0]
            return not np.count_nonzero(f[:, VX : VZ + 1])
        return self._of_table("still", still)

    def _table_rows(self) -> list[tuple[Any, ...]]:
        """The table as tuples (uav, x, y, z, vx, vy, vz, status, gps_us), for the neighbour filter."""
        def rows() -> list[tuple[Any, ...]]:
            t, n = self.table, self.table.n
            cols = t.f[:n, :6].T.tolist()
            return list(zip(t.uav[:n].tolist(), *cols, t.status[:n].tolist(), t.gps[:n].tolist(), strict=True))
        return self._of_table("rows", rows)

    def _neighbours_few(self, s: VehicleSample, desired: tuple[float, float], reach: float, within: float) -> Neighbours:
        """The selection for a small table, in plain floats.

        A UAV just lost is climbing out of the layer where it was last seen (it cut itself
        off after Δ and climbs to the safe altitude): until it can have left, its last
        position stays an obstacle, so a replacer does not fly into it.
        """
        sx, sy, sz, r2, layer = s.x, s.y, s.z, reach * reach, self._avoid.layer_separation_m
        dvx, dvy = float(desired[0]), float(desired[1])
        horizon = self._avoid.time_horizon_s
        now_us = self._now * US
        rows = []
        conflict = False
        for uav, x, y, z, vx, vy, vz, st, g in self._table_rows():
            if (x - sx) ** 2 + (y - sy) ** 2 > r2 or abs(z - sz) > layer:
                continue
            age = (now_us - g) / US
            if st & _LOST:
                continue  # a lost UAV is a keep-out volume (keepout.py), not a neighbour: every other row is live
            a = max(age, 0.0)
            row = (uav, x + vx * a, y + vy * a, z + vz * a, vx, vy, vz)
            rows.append(row)
            conflict = conflict or _conflict(row[1] - sx, row[2] - sy, vx - dvx, vy - dvy, horizon, within)
        if not conflict:
            return _NO_IDS, _NO_ROWS, _NO_ROWS
        return [r[0] for r in rows], [r[1:4] for r in rows], [r[4:7] for r in rows]

    def _neighbours_many(self, t: HeartbeatTable, f: np.ndarray, idx: np.ndarray, s: VehicleSample, desired: tuple[float, float], within: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The same selection as the scalar loop above, vectorized for crowded neighbourhoods."""
        age = (self._now * US - t.gps[idx].astype(np.float64)) / US
        keep = (t.status[idx] & _LOST) == 0  # lost UAVs are keep-outs (keepout.py): every other row is live
        idx, age = idx[keep], np.maximum(age[keep], 0.0)
        if len(idx) == 0:
            return _NO_IDS, _NO_ROWS, _NO_ROWS
        fo = f[idx].astype(np.float64)
        vel = fo[:, VX : VZ + 1]
        pos = fo[:, X : Z + 1] + vel * age[:, None]
        px, py = pos[:, 0] - s.x, pos[:, 1] - s.y
        wx, wy = vel[:, 0] - desired[0], vel[:, 1] - desired[1]
        w2 = wx * wx + wy * wy
        tt = np.where(w2 < 1e-9, 0.0, np.minimum(np.maximum(-(px * wx + py * wy) / np.maximum(w2, 1e-9), 0.0), self._avoid.time_horizon_s))
        if not (np.hypot(px + wx * tt, py + wy * tt) < within).any():
            return _NO_IDS, _NO_ROWS, _NO_ROWS
        return t.uav[idx].astype(int), pos, vel

    def _layer_occupied(self, x: float, y: float, z: float) -> bool:
        """A keep-out, or a live, fresh UAV, on the layer at z within contact distance of (x, y)."""
        if self._keepouts and occupied(x, y, z, self._keepouts, self._keep):
            return True
        t = self.table
        n = t.n
        if n == 0:
            return False
        f = t.f[:n]
        p = self._avoid
        contact = 2 * (p.safety_radius_m + p.margin_m)
        near = (np.hypot(f[:, X] - x, f[:, Y] - y) < contact) & (np.abs(f[:, Z] - z) < self.cfg.layer_separation_m)
        return bool((near & ((t.status[:n] & _LOST) == 0)).any())

    def _near_obstacles(self, s: VehicleSample) -> np.ndarray:
        """The mission's obstacles near us, and the keep-outs on our layer as obstacles of
        radius r_k + r (the silent UAV's own protected radius on top of its disc)."""
        o = self._obstacles
        if len(o) == 0 and not self._keepouts:
            return o
        p = self._avoid
        within = p.obstacle_time_horizon_s * self.cfg.cruise_speed_mps + 1.0 + p.safety_radius_m + p.margin_m
        near = [o[k] for k, (x, y, r) in enumerate(self._obstacle_list) if math.hypot(x - s.x, y - s.y) - r <= within]
        for k in self._keepouts:
            r = k.r + p.safety_radius_m
            if k.on_layer(s.z, p.layer_separation_m) and math.hypot(k.x - s.x, k.y - s.y) - r <= within:
                near.append(np.array((k.x, k.y, r)))
        return np.array(near) if near else _NO_OBSTACLES

    # -- silent and hands-off UAVs -------------------------------------------------------
    def _all_keepouts(self, now: float) -> list[KeepOut]:
        """This tick's keep-outs: of the lost UAVs (keepout.py) and of the live ones hands off (handsoff.py)."""
        silent = self._silent_keepouts(now)
        rows = self._of_table("hands_off", self._hands_off_rows)
        if not len(rows) or self.cut_off:
            return self._grown(silent)
        t, now_us = self.table, now * US
        uavs = []
        for i in rows.tolist():
            x, y, z, vx, vy = (float(v) for v in t.f[i, [X, Y, Z, VX, VY]])
            uavs.append(HandsOff(int(t.uav[i]), x, y, z, vx, vy, max(0.0, (now_us - int(t.gps[i])) / US)))
        return self._grown(silent + hands_off_keepouts(uavs, self._keep))

    def _grown(self, discs: list[KeepOut]) -> list[KeepOut]:
        """Each UAV's discs grown by the horizontal accuracy its vehicle last reported (wire v2),
        beyond the GPS error Δd the margins already allow for: where it believed it was may be
        that far from where it is."""
        if not discs:
            return discs
        acc = self._of_table("accuracy", self._accuracies)
        if not acc:
            return discs
        return [replace(k, r=k.r + acc[k.uav]) if k.uav in acc else k for k in discs]

    def _accuracies(self) -> dict[int, float]:
        """Reported horizontal accuracy beyond Δd (m) by UAV, for the rows that report a worse one."""
        t, n = self.table, self.table.n
        allowed = self.cfg.distance_tolerance_m
        return {u: a / 10.0 - allowed for u, a in zip(t.uav[:n].tolist(), t.rows["h_acc_dm"][:n].tolist(), strict=True)
                if a / 10.0 > allowed and a < hb.H_ACC_UNKNOWN}

    def _hands_off_rows(self) -> np.ndarray:
        """Rows of live UAVs whose newest entry says HANDS_OFF."""
        t, n = self.table, self.table.n
        return np.nonzero((t.rows["mode"][:n] == _HANDS_OFF) & ((t.status[:n] & _LOST) == 0))[0]

    def _silent_keepouts(self, now: float) -> list[KeepOut]:
        """The keep-out discs of every lost UAV now (keepout.py); while we are cut off, only of
        those lost before we were (we hold everyone lost then, and see nobody)."""
        t = self.table
        n = t.n
        if n == 0 or not (t.any_lost or self._cut_sources):
            return []
        lost = np.nonzero((t.status[:n] & _LOST) != 0)[0]
        if self.cut_off or self._cut_sources:
            lost = np.array([i for i in lost.tolist() if int(t.uav[i]) in self._cut_sources], dtype=int)
        if len(lost) == 0:
            return []
        rows, mission = t.rows, self.mission
        silent = []
        for i in lost.tolist():
            uav, st, mode = int(t.uav[i]), int(t.status[i]), int(rows["mode"][i])
            x, y, z, vx, vy = (float(v) for v in t.f[i, [X, Y, Z, VX, VY]])
            silent.append(Silent(
                uav, x, y, z, vx, vy, now - int(t.fresh_us[i]) / US, int(t.gps[i]),
                cut_off=bool(st & _CUT_OFF) or mode == _SAFE_HOLD, homebound=mode == _RTL,
                home=mission.homes.get(uav, (x, y)), rank=self._rank.get(uav, len(self._rank)),
                course=mission_course(mode, int(rows["target"][i]), int(rows["want"][i]), mission.targets),
            ))
        return keepouts(silent, self._keep, ended=self.phase.homebound)

    def _lost_before_cut(self) -> frozenset[int]:
        """At our cut-off: the UAVs already lost, silent since before we last heard anyone."""
        heard = self.watch.last_heard_s
        t, n = self.table, self.table.n
        if heard is None or n == 0:
            return frozenset()
        before = int((heard - self.cfg.heartbeat_period_s) * US)
        lost = ((t.status[:n] & _LOST) != 0) & (t.fresh_us[:n] < before)
        return frozenset(int(u) for u in t.uav[:n][lost].tolist())

    def _hold_point(self) -> tuple[float, float]:
        """Where we hold on the safe layer once cut off: over here, or pushed clear of the safe-layer
        holds of the UAVs cut off before us (keepout.hold_point, the rule everyone predicts us by)."""
        x, y = self._xy()
        held = [k for k in self._keepouts if k.z_hi >= self.cfg.safe_altitude_m]
        return hold_point(x, y, held, self._keep, self.mission.homes.get(self.id, (x, y)))

    def _take_off_gate(self, sp: Setpoint | None) -> Setpoint | None:
        """On the ground, no take-off while the layer above may be entered by a live UAV before we
        are through it, or holds a keep-out: the take-off is vertical and cannot avoid anyone."""
        s = self.sample
        if sp is None or s is None or s.airborne or sp.kind is not SetpointKind.GOTO or not self.cfg.avoidance_enabled:
            return sp
        if sp.z <= self.cfg.layer_separation_m / 2 or not self._climb_blocked(s.x, s.y, sp.z):
            return sp
        self.counters["take_off_held"] += 1
        return None

    def _climb_blocked(self, x: float, y: float, z: float) -> bool:
        """A keep-out on the layer at z over (x, y), or a live UAV of that layer whose course comes
        within contact distance (plus a margin) of (x, y) before a climb from the ground is through it."""
        if self._keepouts and occupied(x, y, z, self._keepouts, self._keep):
            return True
        p = self._avoid
        horizon = z / self.cfg.climb_rate_mps + self._keep.time_margin_s
        within = 2 * (p.safety_radius_m + p.margin_m) + p.margin_m
        for _uav, ox, oy, oz, vx, vy, _vz, st, _g in self._table_rows():
            if st & _LOST or abs(oz - z) >= self.cfg.layer_separation_m:
                continue
            if _conflict(ox - x, oy - y, vx, vy, horizon, within):
                return True
        return False

    def mode(self) -> Mode:
        """The heartbeat's mode field: the flight phase, and within the mission what the protocol is at."""
        if self.hands_off is not None:
            return Mode.HANDS_OFF
        if self.phase.homebound:
            return Mode.RTL
        if self.phase is FlightPhase.SAFE_HOLD:
            return Mode.SAFE_HOLD
        if self.sample is None:
            return Mode.GROUND  # no vehicle report yet: nothing says the UAV is flying anywhere
        if self.replacement.contention is not None:
            return Mode.CONTENDING
        if self.start.pending and self.sample is not None and not self.sample.airborne:
            return Mode.GROUND
        if self.target is None:
            return Mode.UNASSIGNED
        if self.sample is not None and not self.sample.airborne:
            return Mode.GROUND
        return Mode.ON_TARGET if self.arrived else Mode.TRANSIT

    def own_entry(self, now: float) -> np.ndarray:
        e = hb.empty_entries(1)
        s = self.sample or VehicleSample(*self._xy(), 0.0)
        status = Status.NONE
        if self.cut_off:
            status |= Status.CUT_OFF
        if not self.link_up:
            status |= Status.LINK_STALE
        battery, fix, h_acc, health = self._health()
        e[0] = (  # one record assignment: a numpy call per field would cost more than the rest of the heartbeat
            self.id,
            min(0xFFFF, sum(1 for t in self.direct.values() if now - t <= self._lost_s)),
            min(0xFFFF, 1 + int((~self.table.lost_mask()).sum())),
            self.mode(),
            status | health,
            (s.x, s.y, s.z, s.vx, s.vy, s.vz, self._cost()),
            int((now if self.link_up else self.sample_t) * US),
            NONE_ID if self.replaced is None else self.replaced,
            NONE_ID if self.target is None else self.target,
            NONE_ID if self.replacement.want is None else self.replacement.want,
            battery,
            fix,
            h_acc,
        )
        return e

    def _heartbeat(self, now: float, scheduled: bool = True) -> list[bytes]:
        """The own entry and the others: the whole fused table, or in budgeted mode this period's
        choice (relay.py); an unscheduled answer to a claim then carries the own entry alone."""
        if self.sample is None:
            return []  # nothing true to say about ourselves yet
        own = self.own_entry(now)
        others = self.table.view
        if self.relay is not None:
            others = others[self.relay.select(others, self.tagger is not None)] if scheduled else others[:0]
            self.counters["relay_overdue"] = self.relay.overdue
        dgs = hb.encode(self.id, self.seq, int(now * US), own, others, self.cfg.datagram_budget_bytes, self.tagger,
                        getattr(self.tagger, "key_id", 0))
        self.seq = (self.seq + len(dgs)) & 0xFFFFFFFF
        self.own_sends.sent(int(now * US), dgs)
        self.watch.sent(now)
        self.counters["datagrams_out"] += len(dgs)
        return dgs

    def _emit(self, now: float, kind: EventKind, **fields: Any) -> None:
        self._events.append(Event(now, kind, self.id, fields))

    # -- introspection -----------------------------------------------------------
    def lost(self) -> set[int]:
        view = self.table.view
        return {int(u) for u in view["uav"][self.table.lost_mask()]}

    def status(self) -> dict[str, Any]:
        return {
            "uav": self.id,
            "mode": self.mode().name,
            "target": self.target,
            "want": self.replacement.want,
            "cost": self._cost(),
            "replaced": self.replaced,
            "cut_off": self.cut_off,
            "peers": sorted(int(u) for u in self.table.view["uav"]),
            "lost": sorted(self.lost()),
            "vehicle_link": self.link_up and self.sample is not None,  # up once the vehicle has reported
            "duplicate_id": None if self.twin is None else dict(self.twin),
            "hands_off": None if self.hands_off is None else dict(self.hands_off),
            "counters": {**self.counters, **{k: v for k, v in self.table.counters().items() if v}},
        }


def _conflict(px: float, py: float, wx: float, wy: float, horizon_s: float, within: float) -> bool:
    """Closest approach within the horizon, both on their present course, closer than ``within``.

    (px, py) is the neighbour's position relative to us, (wx, wy) its velocity relative to
    the one we want to fly.
    """
    w2 = wx * wx + wy * wy
    tt = 0.0 if w2 < 1e-9 else min(max(-(px * wx + py * wy) / w2, 0.0), horizon_s)
    return math.hypot(px + wx * tt, py + wy * tt) < within
