"""Auto-replacement (§4.3, Figs. 4-6, Table 3) and the steady-state uniqueness rule.

Who takes part: a UAV on a target of lower priority than a vacated one, or unassigned.
Only the lowest tier present moves first (Fig. 4). Task A: the UAV picks the free target
of the highest priority, nearest first, and must be the nearest of its tier within Δd
(Lemma 4.3.1). Task B, contention: it announces want-to-target and its cost, with
cost(0) = d(0) and cost(k) = min(cost(k-1), d(k)) (Lemma 4.3.2), and withdraws as soon as
another contender's announced cost is lower. Since costs only fall, an old cost of a rival
bounds its present one, so a withdrawal is never wrong (Lemma 4.3.3). Conflict prevention:
contenders with the same cost and the same previous-target priority wait
time_interval × rank, rank by ascending ID (Lemma 4.3.4). The replacer takes the target
when it reaches it.

Latency can still leave two UAVs both sure they won (the paper's case ii of Lemma 4.3.3),
and a healed partition can bring two holders of one target together. Uniqueness rule: of
two live UAVs holding the same target, the one with the larger (cost, ID) yields and runs
recovery. Both compare the same wire values, so exactly one yields.

Busy contenders (the paper is silent). A UAV contending for another target is busy: it
neither gates the tier check nor the distance check for this one, else an unassigned UAV
flying to a far low-priority target would keep every holder of a priority-3 target from
replacing a just-lost priority-1 holder until it arrived (starvation). And a contender
drops its contention (``contention_abandoned``, reason "better_target") when a free target
of strictly higher priority appears for which it is eligible; it then enters contention
for that one like anyone else. Lemmas 4.3.1-4.3.4 are untouched: they are about the UAVs
contending for one target, and both changes only let more UAVs into a contention or take
one out of another. Uniqueness still holds because every contention is decided by its
own cost rule: if a busy UAV and a holder of a priority-3 target both enter for the
vacated target, they are two contenders of one contention, and the lower announced cost
wins (Lemma 4.3.3, the uniqueness rule for latency's double claims). The target left
behind stays free, or is contended for by the others, whose costs it no longer undercuts.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agent.protocol.config import ProtocolConfig
from agent.protocol.events import Event, EventKind
from agent.protocol.mission import Mission, Target


def f32(x: float) -> float:
    """Round as the wire does, so a UAV compares its own cost exactly as others see it."""
    return float(np.float32(x))


@dataclass(frozen=True, slots=True)
class Peer:
    """A live UAV as the contention sees it (from the fused table, or oneself)."""

    uav: int
    x: float
    y: float
    target: int | None
    want: int | None
    cost: float
    tier: int
    active: bool  # takes part in the mission (not cut off, not returning home)
    fix_ok: bool = True  # its position can be trusted (fitness.fix_ok)
    reach_m: float = math.inf  # how far its battery takes it to a target it can then hold (fitness.reach_m)


@dataclass
class Contention:
    target: int
    cost: float
    entered_at: float
    wait_until: float  # hold still until then: settle, then conflict prevention
    ranked: bool = False


@dataclass
class Decision:
    """What the contention concluded this tick (at ``t``), with the events it reports."""

    t: float = 0.0
    fly_to: int | None = None  # target to fly toward (None: hold position while contending, or not contending)
    waiting: bool = False
    took: int | None = None
    took_cost: float = 0.0
    yielded: int | None = None
    events: list[Event] = field(default_factory=list)


def distance(p: Peer, t: Target) -> float:
    return math.hypot(t.reference[0] - p.x, t.reference[1] - p.y)


def can_take(p: Peer, t: Target) -> bool:
    """Fit for ``t``: a trusted position, and the battery to reach and hold it (agent/protocol/fitness.py).
    An unfit UAV neither contends nor gates anyone's tier or distance check."""
    return p.fix_ok and distance(p, t) <= p.reach_m


class Replacement:
    """One UAV's side of the contention for vacated targets."""

    def __init__(self, own_id: int, mission: Mission, config: ProtocolConfig) -> None:
        self.own_id = own_id
        self.mission = mission
        self.cfg = config
        self.contention: Contention | None = None
        self.withdrawn: dict[int, int] = {}  # target -> rival we withdrew for

    # -- Task A -------------------------------------------------------------
    def free_targets(self, me: Peer, peers: list[Peer]) -> list[Target]:
        held = {p.target for p in peers if p.target is not None} | ({me.target} if me.target is not None else set())
        return [t for tid, t in self.mission.targets.items() if tid not in held]

    def candidates(self, me: Peer, free: list[Target]) -> list[Target]:
        """Free targets worth moving for: higher priority than one's own, any if unassigned."""
        return [t for t in free if t.priority < me.tier]

    def pick(self, me: Peer, cands: list[Target]) -> Target | None:
        """The free target of the highest priority, nearest first, lowest ID on exact ties."""
        if not cands:
            return None
        return min(cands, key=lambda t: (t.priority, f32(distance(me, t)), t.id))

    def my_turn(self, me: Peer, t: Target, peers: list[Peer]) -> bool:
        """Fig. 4 gate: only the lowest tier below the target moves, and only its nearest within Δd.

        UAVs busy contending for another target count in neither test (see the module
        docstring: they would starve this target until they arrive elsewhere)."""
        tiers = [p.tier for p in peers if p.active and p.tier > t.priority and (p.want is None or p.want == t.id)
                 and can_take(p, t)]
        if tiers and max(tiers) > me.tier:
            return False
        mine = distance(me, t)
        for p in peers:
            if (p.active and p.tier == me.tier and (p.want is None or p.want == t.id) and can_take(p, t)
                    and mine > distance(p, t) + self.cfg.distance_tolerance_m):
                return False
        return True

    def _blocked(self, t: Target, peers: list[Peer]) -> bool:
        rival = self.withdrawn.get(t.id)
        if rival is None:
            return False
        if any(p.uav == rival and (p.want == t.id or p.target == t.id) for p in peers):
            return True
        del self.withdrawn[t.id]
        return False

    # -- the tick -----------------------------------------------------------
    def step(self, now: float, me: Peer, peers: list[Peer]) -> Decision:
        """Run one iteration of Fig. 4-6 for this UAV; ``peers`` are the other live UAVs."""
        d = Decision(now)
        if me.target is not None and self._must_yield(me, peers, d):
            return d
        if self.contention is not None:
            self._maybe_abandon(me, peers, d)
        if self.contention is None:
            self._maybe_enter(now, me, peers, d)
        if self.contention is not None:
            self._contend(now, me, peers, d)
        return d

    def _must_yield(self, me: Peer, peers: list[Peer], d: Decision) -> bool:
        rivals = [p for p in peers if p.active and p.target == me.target]
        if rivals and any((p.cost, p.uav) < (me.cost, me.uav) for p in rivals):
            keeper = min(rivals, key=lambda p: (p.cost, p.uav))
            d.yielded = me.target
            self._report(d, EventKind.CLAIM_YIELDED, target=me.target, to=keeper.uav, cost=me.cost)
            self.abandon()
            return True
        return False

    def _maybe_enter(self, now: float, me: Peer, peers: list[Peer], d: Decision) -> None:
        cands = [t for t in self.candidates(me, self.free_targets(me, peers)) if not self._blocked(t, peers) and can_take(me, t)]
        t = self.pick(me, cands)
        if t is None or not self.my_turn(me, t, peers):
            return
        cost = f32(distance(me, t))
        settle = self.cfg.contention_settle_periods * self.cfg.heartbeat_period_s
        self.contention = Contention(t.id, cost, now, now + settle)
        self._report(d, EventKind.CONTENTION_ENTERED, target=t.id, cost=cost)

    def _maybe_abandon(self, me: Peer, peers: list[Peer], d: Decision) -> None:
        """Drop the contention when a free target of strictly higher priority than the
        contended one appeared and this UAV may contend for it (Task A would pick it now)."""
        c = self.contention
        assert c is not None
        mine = self.mission.targets[c.target].priority
        better = [t for t in self.candidates(me, self.free_targets(me, peers))
                  if t.priority < mine and not self._blocked(t, peers) and can_take(me, t)]
        t = self.pick(me, better)
        if t is None or not self.my_turn(me, t, peers):
            return
        self._report(d, EventKind.CONTENTION_ABANDONED, target=c.target, cost=c.cost, reason="better_target", better=t.id)
        self.contention = None

    def _contend(self, now: float, me: Peer, peers: list[Peer], d: Decision) -> None:
        c = self.contention
        assert c is not None
        t = self.mission.targets[c.target]
        holders = [p for p in peers if p.active and p.target == c.target]
        if holders:
            self._withdraw(d, "taken", holders[0].uav, holders[0].cost)
            return
        if not can_take(me, t):  # the fix degraded or the battery ran down meanwhile
            self._report(d, EventKind.CONTENTION_ABANDONED, target=c.target, cost=c.cost, reason="unfit")
            self.contention = None
            return
        rivals = [p for p in peers if p.active and p.want == c.target and can_take(p, t)]
        lower = [p for p in rivals if p.cost < c.cost]
        if lower:
            best = min(lower, key=lambda p: (p.cost, p.uav))
            self._withdraw(d, "lower_cost", best.uav, best.cost)
            return
        dist = distance(me, t)
        c.cost = min(c.cost, f32(dist))
        if not c.ranked and now >= c.wait_until:
            self._rank(c, me, rivals, d)
        d.waiting = now < c.wait_until
        if d.waiting:
            return
        if dist <= self.cfg.arrival_radius_m:
            d.took, d.took_cost = c.target, c.cost
            self._report(d, EventKind.CONTENTION_WON, target=c.target, cost=c.cost)
            self.contention = None
            self.withdrawn.pop(t.id, None)
            return
        d.fly_to = c.target

    def _rank(self, c: Contention, me: Peer, rivals: list[Peer], d: Decision) -> None:
        """Conflict prevention: among equal costs and equal previous priority, wait time_interval × rank."""
        c.ranked = True
        ties = [p for p in rivals if p.cost == c.cost and p.tier == me.tier]
        rank = sum(1 for p in ties if p.uav < me.uav)
        if rank:
            c.wait_until += rank * self.cfg.conflict_time_interval_s
            self._report(d, EventKind.CONFLICT_WAIT, target=c.target, cost=c.cost, rank=rank,
                         wait_s=rank * self.cfg.conflict_time_interval_s)

    def _withdraw(self, d: Decision, reason: str, rival: int, rival_cost: float) -> None:
        c = self.contention
        assert c is not None
        self._report(d, EventKind.CONTENTION_WITHDRAWN, target=c.target, cost=c.cost, reason=reason, rival=rival,
                     rival_cost=rival_cost)
        self.withdrawn[c.target] = rival
        self.contention = None

    def _report(self, d: Decision, kind: EventKind, **fields: Any) -> None:
        d.events.append(Event(d.t, kind, self.own_id, fields))

    def abandon(self) -> None:
        """Drop any contention (cut off, mission end, yielding)."""
        self.contention = None
        self.withdrawn.clear()

    @property
    def want(self) -> int | None:
        return self.contention.target if self.contention else None

    @property
    def cost(self) -> float | None:
        return self.contention.cost if self.contention else None
