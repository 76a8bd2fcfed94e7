"""One seeded randomized campaign over the virtual-time swarm, checking every guarantee.

    python benchmarks/soak.py --n 1000 --workers 2 --seed 0 [--loss 0] [--minutes M] [--out DIR]
    python benchmarks/soak.py --replay FILE          # one failing scenario again, with its verdicts

``generate(seed)`` draws a scenario (the dict ``launcher.scenario.scenario_from_dict`` takes),
``run(scenario)`` flies it in virtual time while measuring every pair's separation at every
physics step from the vehicles' true states, and ``check(scenario, run)`` returns the
violations of the guarantees below. Assignments are taken from the protocol's events
(``start_target``, ``target_taken``, ``claim_yielded``, ``self_cut_off``, ``resumed``, a
restarted agent's ``agent_started``) and the agents' targets at spawn, never from the 1 Hz
telemetry.

Notation, all fields of the scenario: T = heartbeat_period_s, Δ = lost_after_s
(lost_after_periods × T), c = control_period_s, L = the largest radio latency_s, J = the
largest jitter_s, r = safety_radius_m, m = avoidance_margin_m, h = layer_separation_m,
v = cruise_speed_mps, I = conflict_time_interval_s, s = contention_settle_periods. The
bounds are the constants' docstrings (``BOUNDS``), written so they can go to docs/protocol.md.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import heapq
import json
import math
import multiprocessing as mp
import random
import sys
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from launcher.scenario import Scenario, load_scenario, scenario_from_dict  # noqa: E402 - found through the sys.path entry above
from launcher.virtual import VirtualSwarm  # noqa: E402 - found through the sys.path entry above

# ---------------------------------------------------------------------------------------------
# Guarantees and their bounds (formulas of config fields; copied into docs/protocol.md)
# ---------------------------------------------------------------------------------------------
GUARANTEES = ("detection", "false_positive", "false_cut_off", "uniqueness", "coverage", "recovery", "insert", "separation", "determinism")

BOUNDS = {
    "detection": "every UAV p that heard q freshly for 2T + L + J + c before q fell silent to it (cut, partition, "
                 "freeze, crash, vehicle link) and that stays connected itself emits `lost` q within "
                 "D = Δ + T + c + L + J of the fault (of the newest instant of q a relay can still bring it, after a "
                 "partition changes); at loss 0 not before Δ − T − c (premature: a clock, not a loss)",
    "false_positive": "at loss 0, a `lost` q by p needs q to have been silent to p at some instant of [t − D, t]",
    "false_cut_off": "a UAV that heard and was heard by k ≥ 1 peers throughout [t − Δ, t] never cuts itself off, "
                     "unless all k·⌊Δ/T⌋ heartbeats could be lost with probability loss^(k·⌊Δ/T⌋) ≥ 1e-6",
    "uniqueness": "two UAVs connected to each other never hold one target for longer than S = Δ + 2T + c + L + J "
                  "(S + Δ under loss); at the end the agents' targets are the ones the events say",
    "coverage": "a high-priority target (priority above the lowest) with no holder in a connected group, whose holder "
                "failed (cut, frozen, crashed, vehicle link down, cut off; a holder alive behind a partition still covers it), is re-held "
                "within B = D + (s + 1)·T + I + max((1.5·d + 2(r + m))/v + v/a + |z − z_mission|/1.5, 2Δ + h/climb_rate) "
                "(+ Δ + T for a UAV that joined or reconnected less than Δ + T before) of the moment the group's designated "
                "UAVs (eligible: live, not cut off, not RTL, on a lower-priority target or unassigned; of these the lowest "
                "tier, Fig. 4) became who they are; d, z: the nearest designated UAV's distance and height, a = 2.5 m/s²",
    "recovery": "an unassigned UAV with a free lowest-priority target in its group (free as for coverage) takes one within B; a target_taken "
                "is never of a target a connected UAV has held for longer than T + L + J + 2c (Δ under loss)",
    "insert": "a UAV inserted mid-run starts unassigned (its agent holds no target at spawn)",
    "separation": "every pair airborne (z > 0.5 m) with |Δz| < h keeps a horizontal distance ≥ 2r, "
                  "measured at every physics step from the vehicles' true states",
    "determinism": "a rerun of the same scenario and seed gives byte-identical events and telemetry (md5)",
}

UNASSIGNED = 10**6  # tier of a UAV with no target: below every priority
AIRBORNE_Z_M = 0.5  # what the virtual swarm reports to the agents as airborne
ACCEL_MPS2 = 2.5  # sitl.model.Limits().max_accel_mps2
DESCENT_MPS = 1.5  # sitl.model.Limits().max_descent_mps
HOLDER_SHARE = 0.6  # at least this share of scenarios aims its first fault at a priority-1 holder
DETERMINISM_EVERY = 5  # every 5th scenario (by index) is run twice
META = "soak-meta "  # description marker followed by JSON (clock offsets) a replay needs


@dataclass(frozen=True)
class Violation:
    guarantee: str
    message: str
    t: float | None = None
    uavs: tuple[int, ...] = ()


@dataclass
class PairApproach:
    """Closest same-layer approach of one pair of airborne vehicles, and the situation at that step."""

    uavs: tuple[int, int]
    distance_m: float
    t: float
    context: dict[str, Any] = field(default_factory=dict)


@dataclass
class SoakRun:
    """What one run produced: the launcher's record plus true-state measurements."""

    events: list[dict[str, Any]]
    telemetry: Sequence[tuple[Any, ...]]
    spawn_targets: dict[int, tuple[float, int | None]] = field(default_factory=dict)  # uav: (t, target at spawn)
    final_targets: dict[int, int | None] = field(default_factory=dict)
    approaches: list[PairApproach] = field(default_factory=list)
    digest: str = ""
    rerun_digest: str | None = None
    wall_s: float = 0.0


# ---------------------------------------------------------------------------------------------
# Fault kinds: one table; a kind whose actions the loader refuses is skipped
# ---------------------------------------------------------------------------------------------
@dataclass
class Plan:
    """What a fault generator may know about the scenario being drawn."""

    rng: random.Random
    ids: list[int]
    inserted: dict[int, float]
    holders: dict[int, int]  # target -> file holder
    priority: dict[int, int]
    points: dict[int, tuple[float, float]]
    homes: dict[int, tuple[float, float]]
    T: float
    delta: float
    window: tuple[float, float]
    end_s: float

    def at(self) -> float:
        return round(self.rng.uniform(*self.window), 2)

    def flying(self, t: float) -> list[int]:
        return [u for u in self.ids if self.inserted.get(u, 0.0) < t - 5.0]

    def p1_holder(self) -> int | None:
        p1 = sorted((self.priority[t], t) for t in self.holders)
        return self.holders[p1[0][1]] if p1 and self.priority[p1[0][1]] < max(self.priority.values()) else None

    def later(self, t: float, lo: float, hi: float) -> float | None:
        """A time lo–hi after t, or None (the fault lasts) when that is past the end."""
        u = round(t + self.rng.uniform(lo, hi), 2)
        return u if u < self.end_s - 1.0 else None

    def likely_replacer(self, victim: int, t: float) -> int | None:
        """The nearest UAV of the lowest tier to the victim's target (who the protocol will send)."""
        tgt = next((k for k, v in self.holders.items() if v == victim), None)
        if tgt is None:
            return None
        held = {v: k for k, v in self.holders.items()}
        cand = [u for u in self.flying(t) if u != victim]
        if not cand:
            return None
        def tier(u: int) -> int:
            return self.priority.get(held.get(u, -1), 10**6)

        def pos(u: int) -> tuple[float, float]:
            return self.points[held[u]] if u in held else self.homes[u]

        low = max(tier(u) for u in cand)
        px, py = self.points[tgt]
        return min((u for u in cand if tier(u) == low), key=lambda u: math.hypot(pos(u)[0] - px, pos(u)[1] - py))


def _cut(p: Plan, victim: int, t: float, back: float | None) -> list[dict]:
    ev = [{"at_s": t, "action": "cut", "uav": victim}]
    return ev + ([{"at_s": back, "action": "restore", "uav": victim}] if back is not None else [])


def _f_cut(p: Plan, victim: int) -> list[dict]:
    t = p.at()
    return _cut(p, victim, t, None if p.rng.random() < 0.3 else p.later(t, p.delta + p.T, 45.0))


def _f_short_cut(p: Plan, victim: int) -> list[dict]:
    t = p.at()
    return _cut(p, victim, t, p.later(t, 0.2 * p.delta, 1.5 * p.delta))


def _others(p: Plan, victim: int, t: float, k: int) -> list[int]:
    pool = [u for u in p.flying(t) if u != victim]
    return [victim, *p.rng.sample(pool, min(k, len(pool)))]


def _f_simultaneous(p: Plan, victim: int) -> list[dict]:
    t = p.at()
    back = None if p.rng.random() < 0.3 else p.later(t, p.delta, 40.0)
    return [e for u in _others(p, victim, t, p.rng.randint(1, 2)) for e in _cut(p, u, t, back)]


def _f_staggered(p: Plan, victim: int) -> list[dict]:
    t = p.at()
    out = []
    for u in _others(p, victim, t, p.rng.randint(1, 2)):
        out += _cut(p, u, t, None if p.rng.random() < 0.3 else p.later(t, p.delta, 40.0))
        t = round(t + p.rng.uniform(0.3, 3 * p.delta), 2)
        if t >= p.end_s - 1.0:
            break
    return out


def _f_replacer_cut(p: Plan, victim: int) -> list[dict]:
    t = p.at()
    out = _cut(p, victim, t, p.later(t, 20.0, 50.0))
    t2 = round(t + p.delta + p.rng.uniform(1.0, 8.0), 2)
    rep = p.likely_replacer(victim, t)
    if rep is not None and t2 < p.end_s - 1.0:
        out += _cut(p, rep, t2, None if p.rng.random() < 0.4 else p.later(t2, p.delta, 30.0))
    return out


def _f_partition(p: Plan, victim: int) -> list[dict]:
    t = p.at()
    rest = [u for u in p.ids if u != victim]
    p.rng.shuffle(rest)
    k = p.rng.randint(0, max(0, len(rest) // 2))
    groups = [sorted([victim, *rest[:k]]), sorted(rest[k:])]
    if len(rest) >= 4 and p.rng.random() < 0.2:
        groups = [groups[0], sorted(rest[k:][: len(rest[k:]) // 2]), sorted(rest[k:][len(rest[k:]) // 2 :])]
    groups = [g for g in groups if g]
    out = [{"at_s": t, "action": "partition", "groups": groups}]
    heal = None if p.rng.random() < 0.25 else p.later(t, p.delta, 50.0)
    return out + ([{"at_s": heal, "action": "heal"}] if heal is not None else [])


def _f_vehicle_link(p: Plan, victim: int) -> list[dict]:
    t = p.at()
    out = [{"at_s": t, "action": "vehicle-link", "state": "cut", "uav": victim}]
    back = p.later(t, 0.5 * p.delta, 30.0)
    return out + ([{"at_s": back, "action": "vehicle-link", "state": "restore", "uav": victim}] if back is not None else [])


def _f_freeze(p: Plan, victim: int) -> list[dict]:
    t = p.at()
    back = p.later(t, 0.5 * p.delta, 40.0)
    return [{"at_s": t, "action": "freeze", "uav": victim}] + ([{"at_s": back, "action": "thaw", "uav": victim}] if back is not None else [])


def _f_crash(p: Plan, victim: int) -> list[dict]:
    t = p.at()
    ev: dict[str, Any] = {"at_s": t, "action": "crash", "uav": victim}
    back = None if p.rng.random() < 0.3 else p.later(t, 0.5 * p.delta, 40.0)
    if back is not None:  # the agent's command line runs again (a supervisor's restart)
        ev["restart_after_s"] = round(back - t, 2)
    return [ev]


@dataclass(frozen=True)
class FaultKind:
    name: str
    weight: float
    make: Callable[[Plan, int], list[dict]]
    probe: tuple[dict, ...]  # events the loader must accept for this kind to be drawn
    holder: bool = True  # may be aimed at a target holder


_U = {"uav": 1}
FAULT_KINDS: tuple[FaultKind, ...] = (
    FaultKind("cut", 3.0, _f_cut, ({"action": "cut", **_U}, {"action": "restore", **_U})),
    FaultKind("short_cut", 1.0, _f_short_cut, ({"action": "cut", **_U},)),
    FaultKind("simultaneous_cuts", 1.0, _f_simultaneous, ({"action": "cut", **_U},)),
    FaultKind("staggered_cuts", 1.0, _f_staggered, ({"action": "cut", **_U},)),
    FaultKind("replacer_cut", 1.5, _f_replacer_cut, ({"action": "cut", **_U},)),
    FaultKind("partition", 2.0, _f_partition, ({"action": "partition", "groups": [[1], [2]]}, {"action": "heal"})),
    FaultKind("vehicle_link", 0.5, _f_vehicle_link, ({"action": "vehicle-link", "state": "cut", **_U},)),
    FaultKind("freeze", 2.0, _f_freeze, ({"action": "freeze", **_U}, {"action": "thaw", **_U})),
    FaultKind("crash", 1.0, _f_crash, ({"action": "crash", "restart_after_s": 5.0, **_U},)),
)

# How each scenario action changes who hears whom (the checker's model of the radio). A new
# action the loader accepts is added here and in FAULT_KINDS, nowhere else.
#   cut: neither sends nor receives; link_down: its vehicle link is cut (it sends stale
#   states); frozen, crashed: its agent is paused or dead. Of these follow mute (its
#   information stops being fresh) and deaf (fuses nothing): LinkState.derive.
#   "restart" is no scenario action: the swarm starts a crashed agent again restart_after_s
#   after its crash (Timeline schedules it).
def _partition(s: LinkState, e: dict[str, Any]) -> None:
    s.groups = [frozenset(g) for g in e["groups"]]


def _heal(s: LinkState, e: dict[str, Any]) -> None:
    s.groups = None


def _vehicle_link(s: LinkState, e: dict[str, Any]) -> None:
    if e["uav"] in s.alive:  # the swarm ignores a UAV not spawned yet
        (s.link_down.add if e["state"] == "cut" else s.link_down.discard)(e["uav"])


def _freeze(s: LinkState, e: dict[str, Any]) -> None:
    if e["uav"] in s.alive and e["uav"] not in s.crashed:  # nothing to pause when not spawned or dead
        s.frozen.add(e["uav"])


def _thaw(s: LinkState, e: dict[str, Any]) -> None:
    s.frozen.discard(e["uav"])


def _crash(s: LinkState, e: dict[str, Any]) -> None:
    if e["uav"] in s.alive and e["uav"] not in s.crashed:
        s.crashed.add(e["uav"])
        s.frozen.discard(e["uav"])


def _restart(s: LinkState, e: dict[str, Any]) -> None:
    s.crashed.discard(e["uav"])


ACTION_EFFECTS: dict[str, Callable[[LinkState, dict[str, Any]], None]] = {
    "cut": lambda s, e: s.cut.add(e["uav"]),
    "restore": lambda s, e: s.cut.discard(e["uav"]),
    "partition": _partition,
    "heal": _heal,
    "insert": lambda s, e: s.alive.add(e["uav"]),
    "vehicle-link": _vehicle_link,
    "freeze": _freeze,
    "thaw": _thaw,
    "crash": _crash,
    "restart": _restart,
}

_SUPPORTED: dict[str, bool] = {}


def supported(kind: FaultKind) -> bool:
    """Whether this checkout's scenario loader accepts the kind's actions (tried, not assumed)."""
    if kind.name not in _SUPPORTED:
        probe = {"targets": [{"id": 0, "priority": 1, "points": [[0, 0]]}],
                 "uavs": [{"id": 1, "home": [0, 0]}, {"id": 2, "home": [50, 0]}],
                 "events": [{"at_s": 1.0, **e} for e in kind.probe]}
        try:
            scenario_from_dict(probe)
            _SUPPORTED[kind.name] = True
        except Exception:  # any refusal means "not in this version"
            _SUPPORTED[kind.name] = False
    return _SUPPORTED[kind.name]


# ---------------------------------------------------------------------------------------------
# Scenario generation
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class GenOptions:
    uavs: tuple[int, int] = (5, 10)
    loss: float | None = None  # None: a third at 0, the rest uniform in [0, 0.4]
    max_duration_s: float = 120.0
    min_duration_s: float = 60.0
    skew_s: float = 0.0  # per-UAV GPS clock offsets uniform in [−skew, skew]


def _timing(rng: random.Random) -> dict[str, float]:
    """T, Δ/T, control period, latency and jitter, keeping L + J + T + 2c ≤ Δ (no false loss at loss 0)."""
    T = rng.choice([0.2, 0.25, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0, 1.2, 1.5, 2.0])
    periods = rng.choice([4, 4, 4, 3, 5, 6])
    delta = periods * T
    cps = [c for c in (0.1, 0.2, 0.25, 0.5, 1.0) if c <= T and c <= (delta - T) / 2.5]
    cp = rng.choice(cps)
    lat, jit = rng.uniform(0, 0.5), rng.uniform(0, 0.2)
    room = delta - T - 2 * cp
    if lat + jit > room:
        scale = room / (lat + jit)
        lat, jit = lat * scale, jit * scale
    return {"T": T, "periods": periods, "cp": cp, "latency": round(lat, 3), "jitter": round(jit, 3)}


def _spread(rng: random.Random, n: int, side: float, spacing: float, avoid: Sequence[tuple[float, float]] = ()) -> list[tuple[float, float]]:
    """Up to n points in a side × side square, pairwise ≥ spacing apart (rejection sampling)."""
    pts: list[tuple[float, float]] = []
    for _ in range(200 * n):
        if len(pts) == n:
            break
        q = (round(rng.uniform(0, side), 1), round(rng.uniform(0, side), 1))
        if all(math.hypot(q[0] - a[0], q[1] - a[1]) >= spacing for a in [*pts, *avoid]):
            pts.append(q)
    return pts


def _ids(rng: random.Random, n: int) -> list[int]:
    style = rng.random()
    if style < 0.35:
        return list(range(1, n + 1))
    if style < 0.6:
        return list(range(514, 514 + n))
    ids = set(rng.sample(range(0, 65535), n - 1)) | {65534}
    while len(ids) < n:
        ids.add(rng.randrange(65535))
    return sorted(ids)


def _targets(rng: random.Random, n: int, side: float, spacing: float) -> list[dict]:
    m = max(2, n + rng.randint(-2, 2))
    out = []
    for i, (x, y) in enumerate(_spread(rng, m, side, spacing)):
        t: dict[str, Any] = {"id": i, "priority": rng.choices([1, 2, 3], [0.3, 0.15, 0.55])[0], "points": [[x, y]]}
        roll = rng.random()
        if roll < 0.2:
            t.update(mode="orbit", radius_m=round(rng.uniform(8, 20), 1))
        elif roll < 0.3:
            ang = rng.uniform(0, 2 * math.pi)
            t.update(mode="patrol", points=[[x, y], [round(x + 60 * math.cos(ang), 1), round(y + 60 * math.sin(ang), 1)]])
        out.append(t)
    out[0]["priority"], out[-1]["priority"] = 1, 3
    return out


def _protocol(rng: random.Random, tm: dict[str, float]) -> dict[str, Any]:
    alt = round(rng.uniform(10, 40), 1)
    return {
        "heartbeat_period_s": tm["T"], "lost_after_periods": tm["periods"], "control_period_s": tm["cp"],
        "cruise_speed_mps": round(rng.uniform(5, 10), 1), "safe_altitude_m": round(alt + rng.uniform(12, 30), 1),
        "conflict_time_interval_s": rng.choice([1.0, 1.5, 2.0]), "safety_radius_m": rng.choice([15.0, 15.0, 10.0, 12.0]),
        "max_swarm_size": 256, "_alt": alt,
    }


def _homes(rng: random.Random, ids: list[int], inserted: set[int], spacing: float, side: float, targets: list[dict]) -> dict[int, list[float]]:
    """A row of homes below the area; some inserted UAVs start under a target or patrol route."""
    x0 = side / 2 - spacing * (len(ids) - 1) / 2
    homes = {u: [round(x0 + k * spacing, 1), -60.0] for k, u in enumerate(ids)}
    for u in sorted(inserted):
        if rng.random() < 0.4:
            t = rng.choice(targets)
            (ax, ay), (bx, by) = t["points"][0], t["points"][-1]
            f = rng.random()
            homes[u] = [round(ax + f * (bx - ax) + rng.uniform(-20, 20), 1), round(ay + f * (by - ay) + rng.uniform(-20, 20), 1)]
    return homes


def _uav_entries(rng: random.Random, ids: list[int], inserted: dict[int, float], homes: dict, targets: list[dict]) -> list[dict]:
    """Start targets by x order (few crossings); inserted UAVs sometimes name a target left free in the file."""
    flying = [u for u in ids if u not in inserted]
    by_x = sorted(targets, key=lambda t: t["points"][0][0])
    high = [t for t in by_x if t["priority"] == 1][:1]
    pool = high + [t for t in by_x if t not in high]
    rest = pool[len(high):]
    picked = high + (rest[: len(flying) - len(high)] if rng.random() < 0.7 else rng.sample(rest, max(0, min(len(rest), len(flying) - len(high)))))
    chosen = sorted(picked[: len(flying)], key=lambda t: t["points"][0][0])
    drop = {k for k, t in enumerate(chosen) if t not in high and rng.random() < 0.03}
    # with fewer targets than flying UAVs, the last ones start unassigned
    assigned = {u: t["id"] for k, (u, t) in enumerate(zip(sorted(flying, key=lambda u: homes[u][0]), chosen, strict=False)) if k not in drop}
    free = [t["id"] for t in targets if t["id"] not in assigned.values()]
    for u in inserted:
        if free and rng.random() < 0.5:
            assigned[u] = free.pop(rng.randrange(len(free)))
    return [{"id": u, "home": homes[u], **({"target": assigned[u]} if u in assigned else {})} for u in ids]


def generate(seed: int, opts: GenOptions = GenOptions()) -> dict[str, Any]:
    """A random scenario dict, reproducible from the seed (and the options)."""
    rng = random.Random(seed)
    n = rng.randint(*opts.uavs)
    tm = _timing(rng)
    proto = _protocol(rng, tm)
    alt = proto.pop("_alt")
    r, margin = proto["safety_radius_m"], 3.0
    side = round(math.exp(rng.uniform(math.log(200), math.log(2000))), 1)
    duration = round(rng.uniform(opts.min_duration_s, opts.max_duration_s), 1)
    targets = _targets(rng, n, side, 2 * (r + margin) + 2 * 20 + 12)
    ids = _ids(rng, n)
    k_ins = rng.choices([0, 1, 2], [0.5, 0.35, 0.15])[0]
    inserted = {u: round(rng.uniform(15, 0.7 * duration), 2) for u in rng.sample(ids, k_ins)}
    homes = _homes(rng, ids, set(inserted), 2 * (r + margin) + 6, side, targets)
    uavs = _uav_entries(rng, ids, inserted, homes, targets)
    loss = opts.loss if opts.loss is not None else (0.0 if rng.random() < 1 / 3 else round(rng.uniform(0, 0.4), 3))
    end_s = round(duration * rng.uniform(0.75, 0.92), 1) if rng.random() < 0.85 else duration
    plan = Plan(rng, ids, inserted, {u["target"]: u["id"] for u in uavs if "target" in u and u["id"] not in inserted},
                {t["id"]: t["priority"] for t in targets}, {t["id"]: (t["points"][0][0], t["points"][0][1]) for t in targets},
                {u: (h[0], h[1]) for u, h in homes.items()}, tm["T"], tm["T"] * tm["periods"],
                (min(8.0 + alt / 2.5, 0.4 * end_s), max(0.45 * end_s, end_s - 15.0)), end_s)
    events, tags = _faults(plan)
    events += [{"at_s": t, "action": "insert", "uav": u} for u, t in inserted.items()]
    if end_s < duration:
        events.append({"at_s": end_s, "action": "end"})
    meta: dict[str, Any] = {"faults": tags}
    if opts.skew_s > 0:
        meta["skew"] = {str(u): round(rng.uniform(-opts.skew_s, opts.skew_s), 3) for u in ids}
    return {
        "name": f"soak-{seed}", "description": f"soak seed {seed} {META}{json.dumps(meta, separators=(',', ':'))}",
        "duration_s": duration, "seed": seed, "mission": {"altitude_m": alt}, "protocol": proto,
        "radio": {"latency_s": tm["latency"], "jitter_s": tm["jitter"], "loss": loss},
        "targets": targets, "uavs": uavs, "events": sorted(events, key=lambda e: e["at_s"]),
    }


def _faults(plan: Plan) -> tuple[list[dict], list[str]]:
    """1–3 faults; the first one hits the priority-1 holder in at least HOLDER_SHARE of scenarios."""
    kinds = [k for k in FAULT_KINDS if supported(k)]
    rng = plan.rng
    events: list[dict] = []
    tags = []
    for i in range(rng.randint(1, 3)):
        kind = rng.choices(kinds, [k.weight for k in kinds])[0]
        aim_holder = i == 0 and kind.holder and rng.random() < HOLDER_SHARE + 0.1
        victim = plan.p1_holder() if aim_holder else None
        if victim is None:
            victim = rng.choice(plan.flying(plan.window[0]) or plan.ids)
        events += kind.make(plan, victim)
        tags.append(kind.name + ("@p1-holder" if aim_holder and victim == plan.p1_holder() else ""))
    return events, tags


def scenario_meta(scn: Scenario) -> dict[str, Any]:
    desc = scn.mission_file.description
    return json.loads(desc.split(META, 1)[1]) if META in desc else {}


# ---------------------------------------------------------------------------------------------
# Running: the virtual swarm, measured at every physics step
# ---------------------------------------------------------------------------------------------
class SoakSwarm(VirtualSwarm):
    """The virtual swarm, plus true-state separation at every physics step and the agents' targets at spawn.

    ``skew`` offsets UAVs' GPS clocks: the swarm's own ``clock_offset_s``, so every input of
    a core (datagrams, vehicle samples, ticks, a restart's new core) is on its UAV's clock
    and its events come back on the scenario's."""

    def __init__(self, scenario: Scenario, skew: dict[int, float] | None = None) -> None:
        self.spawn_targets: dict[int, tuple[float, int | None]] = {}
        mf = scenario.mission_file
        self._index = {u.id: k for k, u in enumerate(sorted(mf.uavs, key=lambda u: u.id))}
        self._order = sorted(self._index)
        n = len(self._order)
        self._best = np.full((n, n), np.inf)
        self._ctx: dict[tuple[int, int], PairApproach] = {}
        self._layer = mf.protocol.layer_separation_m
        self._limit = 2 * mf.protocol.safety_radius_m
        super().__init__(scenario, clock_offset_s=skew)

    def _spawn(self, uav: int) -> None:
        super()._spawn(uav)
        self.spawn_targets[uav] = (round(getattr(self, "t", 0.0), 6), self.uavs[uav].agent.target)

    def after_physics_step(self, t: float) -> None:
        super().after_physics_step(t)
        self._measure(t)

    def _measure(self, t: float) -> None:
        """Pairwise horizontal distance of airborne same-layer vehicles from SimUav.state, vectorized."""
        p = self.vehicle_positions()  # rows in sorted-ID order, as self._order
        up = p[:, 2] > AIRBORNE_Z_M
        if up.sum() < 2:
            return
        hd = np.hypot(p[:, None, 0] - p[None, :, 0], p[:, None, 1] - p[None, :, 1])
        near = np.abs(p[:, None, 2] - p[None, :, 2]) < self._layer
        ok = np.triu(near & up[:, None] & up[None, :], 1)
        better = ok & (hd < self._best)
        if not better.any():
            return
        self._best[better] = hd[better]
        for i, j in zip(*np.nonzero(better & (hd < self._limit)), strict=True):
            a, b = self._order[i], self._order[j]
            self._ctx[(a, b)] = PairApproach((a, b), round(float(hd[i, j]), 3), round(t, 3), self._context(a, b))
        for i, j in zip(*np.nonzero(better & (hd >= self._limit)), strict=True):
            a, b = self._order[i], self._order[j]
            self._ctx[(a, b)] = PairApproach((a, b), round(float(hd[i, j]), 3), round(t, 3))

    def _context(self, a: int, b: int) -> dict[str, Any]:
        """The situation at a close approach, for sorting violations into mechanisms."""
        def one(uav: int) -> dict[str, Any]:
            u = self.uavs[uav]
            s = u.state
            return {"uav": uav, "z": round(s.z, 2), "vz": round(s.vz, 2), "mode": u.agent.mode().name,
                    "radio_cut": uav in self.radio.cut, "taking_off": not u.airborne_once, "vehicle_link": u.vehicle_link}
        cut = a in self.radio.cut or b in self.radio.cut
        return {"a": one(a), "b": one(b), "partitioned": not cut and not self.radio.connected(a, b)}

    def approaches(self) -> list[PairApproach]:
        return [self._ctx[k] for k in sorted(self._ctx)]


def digest(events: list[dict[str, Any]], telemetry: Sequence[tuple[Any, ...]]) -> str:
    return hashlib.md5(json.dumps(events, sort_keys=True).encode() + repr(telemetry).encode()).hexdigest()


def run(scn: Scenario, rerun: bool = False) -> SoakRun:
    """Fly the scenario (twice when ``rerun``) and collect what ``check`` reads."""
    skew = {int(k): v for k, v in scenario_meta(scn).get("skew", {}).items()}
    t0 = time.perf_counter()
    sw = SoakSwarm(scn, skew)
    rec = sw.run()
    wall = time.perf_counter() - t0
    out = SoakRun(rec.events, rec.telemetry, dict(sw.spawn_targets), {u: s.agent.target for u, s in sw.uavs.items()},
                  sw.approaches(), digest(rec.events, rec.telemetry), wall_s=wall)
    if rerun:
        again = SoakSwarm(scn, skew).run()
        out.rerun_digest = digest(again.events, again.telemetry)
    return out


# ---------------------------------------------------------------------------------------------
# Checking: the radio as the scenario sets it, the protocol as its events say
# ---------------------------------------------------------------------------------------------
@dataclass
class LinkState:
    alive: set[int]
    cut: set[int] = field(default_factory=set)
    link_down: set[int] = field(default_factory=set)
    frozen: set[int] = field(default_factory=set)
    crashed: set[int] = field(default_factory=set)
    groups: list[frozenset[int]] | None = None
    mute: set[int] = field(default_factory=set)  # of the above (derive): its information stops being fresh
    deaf: set[int] = field(default_factory=set)  # of the above (derive): fuses nothing

    def derive(self) -> None:
        self.mute = self.link_down | self.frozen | self.crashed
        self.deaf = self.frozen | self.crashed

    def copy(self) -> LinkState:
        return LinkState(set(self.alive), set(self.cut), set(self.link_down), set(self.frozen), set(self.crashed),
                         None if self.groups is None else list(self.groups), set(self.mute), set(self.deaf))

    def same_side(self, a: int, b: int) -> bool:
        if self.groups is None:
            return True
        ga = next((g for g in self.groups if a in g), None)
        gb = next((g for g in self.groups if b in g), None)
        return ga is gb

    def flow(self, q: int, p: int) -> bool:
        """Fresh information from q reaches p."""
        return (q != p and q in self.alive and p in self.alive and q not in self.cut and p not in self.cut
                and q not in self.mute and p not in self.deaf and self.same_side(p, q))

    def active(self, p: int) -> bool:
        return p in self.alive and p not in self.cut and p not in self.deaf

    def components(self) -> list[set[int]]:
        """Groups of UAVs that hear each other both ways (a silent or cut UAV is alone)."""
        left = sorted(self.alive)
        comps = []
        while left:
            a = left.pop(0)
            comp = {a} | {b for b in left if self.flow(a, b) and self.flow(b, a)}
            left = [b for b in left if b not in comp]
            comps.append(comp)
        return comps


def _on_grid(t: float, cp: float) -> float:
    """The first control tick at or after t: where the swarm applies what is due at t."""
    return round(math.ceil(t / cp - 1e-9) * cp, 6)


class Timeline:
    """Radio and fault state as piecewise-constant segments, on the control-tick grid the swarm applies events on."""

    def __init__(self, scn: Scenario) -> None:
        mf = scn.mission_file
        cp = mf.protocol.control_period_s
        state = LinkState({u.id for u in mf.uavs} - scn.inserted)
        self.times = [0.0]
        self.states = [state.copy()]
        self.end = mf.duration_s
        restarts: list[tuple[float, int]] = []  # (tick, uav): crashed agents the swarm starts again
        for e in scn.events:
            d = e.model_dump()
            if d["action"] not in ACTION_EFFECTS:
                continue
            t = _on_grid(e.at_s, cp)
            while restarts and restarts[0][0] < t - 1e-9:  # a restart due at t comes after t's events, as in the swarm
                tr, u = heapq.heappop(restarts)
                self._apply(state, tr, {"action": "restart", "uav": u})
            killed = d["action"] == "crash" and d["uav"] in state.alive and d["uav"] not in state.crashed
            self._apply(state, t, d)
            if killed and d.get("restart_after_s") is not None:
                heapq.heappush(restarts, (_on_grid(t + d["restart_after_s"], cp), d["uav"]))
        for tr, u in sorted(restarts):
            if tr <= self.end + 1e-9:
                self._apply(state, tr, {"action": "restart", "uav": u})

    def _apply(self, state: LinkState, t: float, d: dict[str, Any]) -> None:
        ACTION_EFFECTS[d["action"]](state, d)
        state.derive()
        if self.times[-1] == t:
            self.states[-1] = state.copy()
        else:
            self.times.append(t)
            self.states.append(state.copy())

    def at(self, t: float) -> LinkState:
        k = int(np.searchsorted(self.times, t + 1e-9, side="right")) - 1
        return self.states[max(k, 0)]

    def segments(self, t0: float, t1: float) -> Iterable[tuple[float, float, LinkState]]:
        for k, ts in enumerate(self.times):
            te = self.times[k + 1] if k + 1 < len(self.times) else math.inf
            if te > t0 and ts < t1:
                yield max(ts, t0), min(te, t1), self.states[k]

    def always(self, t0: float, t1: float, pred: Callable[[LinkState], bool]) -> bool:
        return all(pred(s) for _, _, s in self.segments(t0, t1))

    def ever(self, t0: float, t1: float, pred: Callable[[LinkState], bool]) -> bool:
        return any(pred(s) for _, _, s in self.segments(t0, t1 + 1e-9))


@dataclass
class Params:
    T: float
    delta: float
    cp: float
    lat: float
    jit: float
    loss: float
    D: float
    S: float
    hold_known: float
    n_slack: int

    @classmethod
    def of(cls, scn: Scenario) -> Params:
        cfg, r = scn.mission_file.protocol, scn.radio
        lat = max([r.latency_s] + [e.latency_s for e in scn.events if getattr(e, "action", "") == "latency"])
        jit = max([r.jitter_s] + [e.jitter_s for e in scn.events if getattr(e, "action", "") == "latency"])
        loss = max([r.loss] + [e.loss for e in scn.events if getattr(e, "action", "") == "loss"])
        T, delta, cp = cfg.heartbeat_period_s, cfg.lost_after_s, cfg.control_period_s
        D = delta + T + cp + lat + jit
        S = delta + 2 * T + cp + lat + jit + (delta if loss > 0 else 0.0)
        known = delta if loss > 0 else T + lat + jit + 2 * cp
        return cls(T, delta, cp, lat, jit, loss, D, S, known, math.floor((delta - lat - jit - cp) / T + 1e-9))


@dataclass
class ProtoState:
    holder: dict[int, int]  # uav -> target
    cut_off: set[int]
    rtl: set[int]


def proto_timeline(scn: Scenario, run_: SoakRun) -> list[tuple[float, ProtoState]]:
    """Assignments, cut-offs and RTL over time, from spawn targets and events only.

    A restarted agent (``agent_started`` after a crash) is a new core: it holds what it
    starts with, and is neither cut off nor returning home until its own events say so."""
    st = ProtoState({}, set(), set())
    changes: list[tuple[float, str, dict]] = [(t, "spawn", {"uav": u, "target": tg}) for u, (t, tg) in run_.spawn_targets.items()]
    changes += [(e["t"], e["kind"], e) for e in run_.events
                if e.get("kind") in ("target_taken", "start_target", "claim_yielded", "self_cut_off", "resumed", "reconnected", "rtl", "agent_started")]
    changes.sort(key=lambda c: c[0])
    out: list[tuple[float, ProtoState]] = [(0.0, ProtoState({}, set(), set()))]
    for t, kind, e in changes:
        u = e["uav"]
        if kind == "agent_started":
            st.cut_off.discard(u)
            st.rtl.discard(u)
        if kind in ("spawn", "target_taken", "start_target", "agent_started"):
            st.holder.pop(u, None) if e["target"] is None else st.holder.__setitem__(u, e["target"])
        elif kind in ("claim_yielded", "self_cut_off", "resumed"):
            st.holder.pop(u, None)
            if kind == "self_cut_off":
                st.cut_off.add(u)
        elif kind == "reconnected":
            st.cut_off.discard(u)
        elif kind == "rtl":
            st.rtl.add(u)
        snap = ProtoState(dict(st.holder), set(st.cut_off), set(st.rtl))
        if out[-1][0] == t:
            out[-1] = (t, snap)
        else:
            out.append((t, snap))
    return out


def check(scn: Scenario, run_: SoakRun) -> list[Violation]:
    """Every guarantee of ``BOUNDS`` on one run."""
    tl, prm = Timeline(scn), Params.of(scn)
    out = _check_detection(scn, run_, tl, prm)
    out += _check_false_positive(run_, tl, prm)
    out += _check_cut_offs(scn, run_, tl, prm)
    proto = proto_timeline(scn, run_)
    out += _check_groups(scn, run_, tl, prm, proto)
    out += _check_takes(run_, tl, prm, proto)
    out += _check_inserts(scn, run_, proto)
    out += _check_separation(scn, run_)
    if run_.rerun_digest is not None and run_.rerun_digest != run_.digest:
        out.append(Violation("determinism", f"rerun md5 {run_.rerun_digest} != {run_.digest}"))
    return out


def _lost_events(run_: SoakRun) -> dict[tuple[int, int], list[tuple[float, bool]]]:
    """(observer, subject) -> [(t, lost?)] from `lost` and `cleared` events."""
    out: dict[tuple[int, int], list[tuple[float, bool]]] = defaultdict(list)
    for e in run_.events:
        if e.get("kind") in ("lost", "cleared"):
            out[(e["uav"], e["subject"])].append((e["t"], e["kind"] == "lost"))
    return out


def _held_lost(marks: list[tuple[float, bool]], t: float) -> bool:
    state = False
    for tm, lost in marks:
        if tm > t + 1e-9:
            break
        state = lost
    return state


def _heard(q: int, p: int) -> Callable[[LinkState], bool]:
    """The predicate: fresh information from q reaches p."""
    return lambda s: s.flow(q, p)


def _unheard(q: int, p: int) -> Callable[[LinkState], bool]:
    return lambda s: not s.flow(q, p)


def _unheard_by_active(q: int, p: int) -> Callable[[LinkState], bool]:
    """p is active and hears nothing fresh from q."""
    return lambda s: s.active(p) and not s.flow(q, p)


def _mutual(a: int, b: int) -> Callable[[LinkState], bool]:
    """a and b hear each other."""
    return lambda s: s.flow(a, b) and s.flow(b, a)


def _silences(tl: Timeline) -> Iterable[tuple[float, int, int]]:
    """(t, q, p): information from q stops reaching p at t."""
    for k in range(1, len(tl.times)):
        before, after = tl.states[k - 1], tl.states[k]
        for q in before.alive:
            for p in before.alive:
                if before.flow(q, p) and not after.flow(q, p):
                    yield tl.times[k], q, p


def _relayed_freshness(tl: Timeline) -> list[dict[tuple[int, int], float]]:
    """Per segment, the newest instant of q's own information p can hold by the segment's end.

    q's information reaches p directly, or later through a UAV that heard q before a partition
    changed: p's clock for q's loss starts from that newest instant, not from the direct cut.
    """
    fresh: dict[tuple[int, int], float] = {}
    out = []
    for k, s in enumerate(tl.states):
        te = tl.times[k + 1] if k + 1 < len(tl.times) else tl.end
        prev = dict(fresh)
        for q in s.alive:
            for p in s.alive:
                if s.flow(q, p):
                    fresh[(q, p)] = te
                    continue
                relays = [r for r in s.alive if r != p and r not in s.cut and r not in s.deaf and s.active(p) and s.same_side(r, p)]
                best = max((prev.get((q, r), -math.inf) for r in relays), default=-math.inf)
                if best > fresh.get((q, p), -math.inf):
                    fresh[(q, p)] = best
        out.append(dict(fresh))
    return out


def _detections(run_: SoakRun, tl: Timeline, prm: Params) -> Iterable[tuple[float, int, int, float | None, float]]:
    """(fault time, q, p, first `lost` q by p at or after it, deadline) for every pair the detection bound applies to."""
    marks = _lost_events(run_)
    warm = 2 * prm.T + prm.lat + prm.jit + prm.cp
    fresh = _relayed_freshness(tl)
    for t0, q, p in _silences(tl):
        if t0 - warm < 0 or not tl.always(t0 - warm, t0, _heard(q, p)) or _held_lost(marks[(p, q)], t0 - 1e-6):
            continue
        k0 = int(np.searchsorted(tl.times, t0 + 1e-9, side="right")) - 1
        f = max([t0] + [fresh[k].get((q, p), t0) for k in range(k0, len(tl.times)) if tl.times[k] <= t0 + prm.D + 1e-9])
        if f + prm.D > tl.end or not tl.always(t0, f + prm.D, _unheard_by_active(q, p)):
            continue
        got = [t for t, lost in marks[(p, q)] if lost and t0 - 1e-9 <= t]
        yield t0, q, p, (got[0] if got else None), f


def _check_detection(scn: Scenario, run_: SoakRun, tl: Timeline, prm: Params) -> list[Violation]:
    out = []
    for t0, q, p, t, f in _detections(run_, tl, prm):
        if t is None or t > f + prm.D + 1e-6:
            late = f"at {t - t0:.2f} s" if t is not None else "never"
            relay = f" (relayed until {f:.2f} s)" if f > t0 else ""
            out.append(Violation("detection", f"UAV {p} detected the loss of {q} (silent from {t0:.2f} s{relay}) {late} > D = {prm.D:.2f} s", t0, (p, q)))
        elif prm.loss == 0 and f == t0 and t < t0 + prm.delta - prm.T - prm.cp - 1e-6:
            out.append(Violation("detection", f"UAV {p} held {q} lost {t - t0:.2f} s after it fell silent, before Δ − T − c = {prm.delta - prm.T - prm.cp:.2f} s", t, (p, q)))
    return out


def _check_false_positive(run_: SoakRun, tl: Timeline, prm: Params) -> list[Violation]:
    if prm.loss > 0:
        return []
    out = []
    for e in run_.events:
        if e.get("kind") != "lost":
            continue
        p, q, t = e["uav"], e["subject"], e["t"]
        if not tl.ever(max(0.0, t - prm.D), t, _unheard(q, p)):
            out.append(Violation("false_positive", f"UAV {p} held {q} lost at {t:.2f} s with no fault between them and no loss", t, (p, q)))
    return out


def _check_cut_offs(scn: Scenario, run_: SoakRun, tl: Timeline, prm: Params) -> list[Violation]:
    n_hb = max(1, math.floor(prm.delta / prm.T + 1e-9))
    out = []
    for e in run_.events:
        if e.get("kind") != "self_cut_off":
            continue
        u, t = e["uav"], e["t"]
        peers = [v for v in tl.at(t).alive if v != u and tl.always(max(0.0, t - prm.delta), t, _mutual(u, v))]
        if peers and prm.loss ** (len(peers) * n_hb) < 1e-6:
            why = "its echo came back marked LOST" if e.get("echo_lost") else "it heard nobody"
            out.append(Violation("false_cut_off", f"UAV {u} cut itself off at {t:.2f} s ({why}) while it heard and was heard by {sorted(peers)}"
                                 f" (loss {prm.loss:.2f}, dropped target {e.get('target')})", t, (u,)))
    return out


def _coverage_bound(scn: Scenario, prm: Params, d: float, dz: float, joined: bool) -> float:
    """B for one designated UAV at horizontal distance d and height dz off the mission layer."""
    cfg = scn.mission_file.protocol
    travel = (1.5 * d + 2 * (cfg.safety_radius_m + cfg.avoidance_margin_m)) / cfg.cruise_speed_mps + cfg.cruise_speed_mps / ACCEL_MPS2
    climb_out = 2 * prm.delta + cfg.layer_separation_m / cfg.climb_rate_mps
    return (prm.D + (cfg.contention_settle_periods + 1) * prm.T + cfg.conflict_time_interval_s
            + max(travel + abs(dz) / DESCENT_MPS, climb_out) + (prm.delta + prm.T if joined else 0.0))


def _position(telemetry: Sequence[tuple[Any, ...]], uav: int, t: float) -> tuple[float, float, float] | None:
    """Where a UAV was at the last 1 Hz sample not after t: for a bound's distance only, never for assignments."""
    best = None
    for row in telemetry:
        if row[0] > t + 1e-9:
            break
        if row[1] == uav:
            best = (row[2], row[3], row[4])
    return best


def _horizon(scn: Scenario) -> float:
    ends = [e.at_s for e in scn.events if getattr(e, "action", "") == "end"]
    return min(ends) if ends else scn.mission_file.duration_s


def _check_groups(scn: Scenario, run_: SoakRun, tl: Timeline, prm: Params, proto: list[tuple[float, ProtoState]]) -> list[Violation]:
    """Uniqueness, coverage and recovery, over the intervals where neither radio nor assignments change."""
    mf = scn.mission_file
    prio = {t.id: t.priority for t in mf.targets}
    refs = {t.id: tuple(t.points[0]) for t in mf.targets}
    horizon = _horizon(scn)
    times = sorted({t for t in tl.times if t < horizon} | {t for t, _ in proto if t < horizon} | {0.0})
    doubles: dict[tuple[int, frozenset[int]], float] = {}
    spells: dict[tuple[str, int, frozenset[int]], tuple[float, float]] = {}  # (guarantee, target, UAVs) -> (since, B)
    out: list[Violation] = []
    pk = 0
    for t in times:
        while pk + 1 < len(proto) and proto[pk + 1][0] <= t + 1e-9:
            pk += 1
        ps, ls = proto[pk][1], tl.at(t)
        now_doubles: set[tuple[int, frozenset[int]]] = set()
        now_spells: dict[tuple[str, int, frozenset[int]], list[int]] = {}  # key -> targets its bound is measured to
        for comp in ls.components():
            held = _held(comp, ps)
            now_doubles |= {(tgt, frozenset(us)) for tgt, us in held.items() if len(us) > 1}
            if len(comp) > 1:
                now_spells.update(_spells(comp, held | _held_behind_partition(comp, ps, ls), ps, ls, prio))
        out += _close_doubles(doubles, now_doubles, t, prm)
        out += _close_spells(spells, set(now_spells), t, prio)
        for pair in now_doubles - set(doubles):
            doubles[pair] = t
        for key in set(now_spells) - set(spells):
            spells[key] = (t, min(_bound_for(scn, run_, prm, u, tg, t, refs) for u in key[2] for tg in now_spells[key]))
    out += _close_doubles(doubles, set(), horizon, prm)
    out += _close_spells(spells, set(), horizon, prio)
    return out + _final_truth(run_)


def _held(comp: set[int], ps: ProtoState) -> dict[int, list[int]]:
    held: dict[int, list[int]] = defaultdict(list)
    for u in sorted(comp):
        if u in ps.holder and u not in ps.cut_off:
            held[ps.holder[u]].append(u)
    return held


def _held_behind_partition(comp: set[int], ps: ProtoState, ls: LinkState) -> dict[int, list[int]]:
    """Targets held by a live UAV outside the group that has not failed (not cut, frozen, crashed,
    without its vehicle link, cut off or going home): it is alive behind a partition and still on
    its target, so the target is covered, and a replacer of this group waiting at its standoff is
    right. Coverage and recovery bounds apply to targets whose holder actually failed."""
    held: dict[int, list[int]] = defaultdict(list)
    for u in sorted(ps.holder):
        if (u not in comp and u in ls.alive and u not in ls.cut and u not in ls.mute and u not in ps.cut_off
                and u not in ps.rtl):
            held[ps.holder[u]].append(u)
    return held


def _spells(comp: set[int], held: dict, ps: ProtoState, ls: LinkState, prio: dict[int, int]) -> dict[tuple[str, int, frozenset[int]], list[int]]:
    """What must end within B in this group: each free high-priority target with its designated UAVs
    (coverage), and each idle UAV while a target is free (recovery, measured to the nearest free target
    of the best priority, the one it must pick)."""
    lowest = max(prio.values())
    free = [tg for tg in prio if tg not in held]
    out: dict[tuple[str, int, frozenset[int]], list[int]] = {}
    for tg in free:
        movers = _designated(comp, tg, ps, ls, prio, lowest) if prio[tg] < lowest else frozenset()
        if movers:
            out[("coverage", tg, movers)] = [tg]
    if free:
        best = min(prio[tg] for tg in free)
        firsts = [tg for tg in free if prio[tg] == best]
        for u in comp:
            if _idle(u, ps, ls):
                out[("recovery", -1, frozenset([u]))] = firsts
    return out


def _close_spells(open_: dict, now: set, t: float, prio: dict) -> list[Violation]:
    """End the spells that are over at t; those longer than their bound B are violations."""
    out = []
    for key in sorted((k for k in open_ if k not in now), key=lambda k: (k[0], k[1], sorted(k[2]))):
        since, bound = open_.pop(key)
        g, tgt, us = key
        if t - since <= bound + 1e-6:
            continue
        if g == "coverage":
            msg = f"target {tgt} (priority {prio[tgt]}) had no holder in the group of {sorted(us)} for {t - since:.1f} s from {since:.1f} s while they could take it"
        else:
            msg = f"UAV {min(us)} stayed unassigned for {t - since:.1f} s from {since:.1f} s while a target was free in its group"
        out.append(Violation(g, f"{msg} (bound B = {bound:.1f} s)", since, tuple(sorted(us))))
    return out


def _close_doubles(open_: dict, now: set, t: float, prm: Params) -> list[Violation]:
    """End the double claims that are over at t; those that lasted longer than S are violations."""
    out = []
    for key in [k for k in open_ if k not in now]:
        since = open_.pop(key)
        if t - since > prm.S + 1e-6:
            tgt, us = key
            out.append(Violation("uniqueness", f"target {tgt} held by {sorted(us)} together for {t - since:.2f} s from {since:.2f} s (> S = {prm.S:.2f} s)", since, tuple(sorted(us))))
    return out


def _designated(comp: set[int], tgt: int, ps: ProtoState, ls: LinkState, prio: dict[int, int], lowest: int) -> frozenset[int]:
    """The UAVs of the group the protocol sends to a free target: eligible ones of the lowest tier (Fig. 4)."""
    p = prio[tgt]
    tiers = {}
    for u in comp:
        if u in ps.cut_off or u in ps.rtl or not ls.active(u):
            continue
        tier = prio.get(ps.holder.get(u, -1), UNASSIGNED)
        if tier == UNASSIGNED or (p < tier and p < lowest):
            tiers[u] = tier
    low = max(tiers.values(), default=None)
    return frozenset(u for u, tier in tiers.items() if tier == low)


def _idle(u: int, ps: ProtoState, ls: LinkState) -> bool:
    """Unassigned, connected, not cut off and not returning home: recovery must find it a free target."""
    return u not in ps.holder and u not in ps.cut_off and u not in ps.rtl and ls.active(u)


def _bound_for(scn: Scenario, run_: SoakRun, prm: Params, u: int, tgt: int, t: float, refs: dict) -> float:
    mf = scn.mission_file
    home = next(x.home for x in mf.uavs if x.id == u)
    x, y, z = _position(run_.telemetry, u, t) or (home[0], home[1], 0.0)
    joined = max([run_.spawn_targets.get(u, (0.0, None))[0]]
                 + [e["t"] for e in run_.events if e.get("kind") in ("reconnected", "agent_started") and e["uav"] == u and e["t"] <= t])
    d = math.hypot(x - refs[tgt][0], y - refs[tgt][1])
    return _coverage_bound(scn, prm, d, z - mf.mission.altitude_m, t - joined < prm.delta + prm.T)


def _final_truth(run_: SoakRun) -> list[Violation]:
    """The events must account for every agent's final target."""
    held: dict[int, int | None] = {u: tg for u, (_, tg) in run_.spawn_targets.items()}
    for e in run_.events:
        if e.get("kind") in ("target_taken", "start_target", "agent_started"):
            held[e["uav"]] = e["target"]
        elif e.get("kind") in ("claim_yielded", "self_cut_off", "resumed"):
            held[e["uav"]] = None
    return [Violation("uniqueness", f"UAV {u} ends on target {tg} but its events say {held.get(u)}", None, (u,))
            for u, tg in sorted(run_.final_targets.items()) if held.get(u) != tg]


def _check_takes(run_: SoakRun, tl: Timeline, prm: Params, proto: list[tuple[float, ProtoState]]) -> list[Violation]:
    """Nobody takes a target that a UAV it hears has held for long enough to be known."""
    out = []
    for e in sorted((e for e in run_.events if e.get("kind") == "target_taken"), key=lambda e: e["t"]):
        u, tgt, t = e["uav"], e["target"], e["t"]
        before = [ps for tp, ps in proto if tp < t - 1e-9]
        for h in {v for ps in before for v, tg in ps.holder.items() if tg == tgt and v != u}:
            start = _held_since(proto, h, tgt, t)
            if start is not None and t - start > prm.hold_known + 1e-6 and tl.always(start, t, _mutual(h, u)):
                out.append(Violation("recovery", f"UAV {u} took target {tgt} at {t:.2f} s, held by {h} (heard by {u}) since {start:.2f} s", t, (u, h)))
    return out


def _held_since(proto: list[tuple[float, ProtoState]], h: int, tgt: int, t: float) -> float | None:
    """Since when h has held tgt without a break, as of just before t; None if it does not hold it then."""
    start = None
    for tp, ps in proto:
        if tp >= t - 1e-9:
            break
        holds = ps.holder.get(h) == tgt and h not in ps.cut_off
        start = (start if start is not None else tp) if holds else None
    return start


def _check_inserts(scn: Scenario, run_: SoakRun, proto: list[tuple[float, ProtoState]]) -> list[Violation]:
    out = []
    for u in sorted(scn.inserted):
        if u not in run_.spawn_targets:
            continue
        t, tgt = run_.spawn_targets[u]
        if tgt is None:
            continue
        holders = [v for tp, ps in proto if tp < t - 1e-9 for v, tg in ps.holder.items() if tg == tgt and v != u]
        last = next((ps for tp, ps in reversed(proto) if tp < t - 1e-9), None)
        now = sorted({v for v, tg in (last.holder.items() if last else ()) if tg == tgt and v != u})
        held = f", held by {now}" if now else (" (free)" if not holders else "")
        yielded = [e for e in run_.events if e.get("kind") == "claim_yielded" and e.get("to") == u]
        extra = f"; {[(e['uav'], e['t']) for e in yielded]} yielded it to {u}" if yielded else ""
        out.append(Violation("insert", f"UAV {u} inserted at {t:.2f} s starts on target {tgt} at cost 0{held}{extra}", t, (u,)))
    return out


def classify(ctx: dict[str, Any], scn: Scenario) -> str:
    """Which mechanism a close approach belongs to (issue: partitions, stacks, safe layer, take-off)."""
    if not ctx:
        return "other"
    cfg, alt = scn.mission_file.protocol, scn.mission_file.mission.altitude_m
    a, b = ctx["a"], ctx["b"]
    if ctx["partitioned"]:
        on = ctx["a"]["mode"] == "ON_TARGET" or ctx["b"]["mode"] == "ON_TARGET"
        return "partition onto a live holder" if on else "partitioned UAVs crossing blind"
    if a["taking_off"] or b["taking_off"]:
        return "take-off into a layer"

    def safe(x: dict[str, Any]) -> bool:
        return abs(x["z"] - cfg.safe_altitude_m) < cfg.layer_separation_m and abs(x["z"] - alt) >= cfg.layer_separation_m / 2

    def held(x: dict[str, Any]) -> bool:
        return bool(x["mode"] == "SAFE_HOLD")

    if held(a) and held(b):
        return "cut-offs stacking on the safe layer"
    if safe(a) and safe(b):
        return "recovery/RTL on the safe layer"
    if held(a) or held(b) or a["radio_cut"] or b["radio_cut"]:
        return "into a silent UAV in its layer"
    return "other (avoidance)"


def _check_separation(scn: Scenario, run_: SoakRun) -> list[Violation]:
    limit = 2 * scn.mission_file.protocol.safety_radius_m
    return [Violation("separation", f"UAVs {p.uavs[0]} and {p.uavs[1]} came to {p.distance_m:.2f} m at {p.t:.1f} s (< 2r = {limit:.0f} m): "
                                    f"{classify(p.context, scn)} {_ctx_str(p.context)}", p.t, p.uavs)
            for p in run_.approaches if p.distance_m < limit - 1e-6]


def _ctx_str(ctx: dict[str, Any]) -> str:
    if not ctx:
        return ""

    def f(x: dict[str, Any]) -> str:
        return f"{x['uav']}:{x['mode']}@{x['z']:.0f}m{'/cut' if x['radio_cut'] else ''}{'/takeoff' if x['taking_off'] else ''}"

    return f"[{f(ctx['a'])} {f(ctx['b'])}{' partitioned' if ctx['partitioned'] else ''}]"


# ---------------------------------------------------------------------------------------------
# Statistics beside the verdicts
# ---------------------------------------------------------------------------------------------
def stats(scn: Scenario, run_: SoakRun, tl: Timeline, prm: Params) -> dict[str, Any]:
    """Detections, false losses per connected pair-hour, the closest approach: for the campaign's table."""
    pair_s = sum((te - ts) * sum(1 for q in s.alive for p in s.alive if s.flow(q, p))
                 for ts, te, s in tl.segments(0.0, scn.mission_file.duration_s))
    false_losses = 0
    lags = []
    for e in run_.events:
        if e.get("kind") == "lost":
            p, q, t = e["uav"], e["subject"], e["t"]
            if not tl.ever(max(0.0, t - prm.D), t, _unheard(q, p)):
                false_losses += 1
    lags = [t - f - prm.delta for _, _, _, t, f in _detections(run_, tl, prm) if t is not None]
    mins = [a.distance_m for a in run_.approaches]
    meta = scenario_meta(scn)
    return {"pair_hours": pair_s / 3600, "false_losses": false_losses, "slack": prm.n_slack, "loss": prm.loss,
            "detections": len(lags), "max_lag_minus_delta": max(lags) if lags else None,
            "min_sep": min(mins) if mins else None, "faults": meta.get("faults", []), "wall_s": run_.wall_s,
            "holder_fault": any("@p1-holder" in f for f in meta.get("faults", []))}


# ---------------------------------------------------------------------------------------------
# Files and the campaign
# ---------------------------------------------------------------------------------------------
def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML for {type(v).__name__}")


def to_toml(d: dict[str, Any]) -> str:
    """The scenario dict as a TOML scenario file (scalars, tables, arrays of tables: all a scenario uses)."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in d.items() if not isinstance(v, (dict, list)) or (isinstance(v, list) and v and not isinstance(v[0], dict))]
    for k, v in d.items():
        if isinstance(v, dict):
            lines += ["", f"[{k}]"] + [f"{kk} = {_toml_value(vv)}" for kk, vv in v.items()]
    for k, v in d.items():
        if isinstance(v, list) and v and isinstance(v[0], dict):
            for item in v:
                lines += ["", f"[[{k}]]"] + [f"{kk} = {_toml_value(vv)}" for kk, vv in item.items()]
    return "\n".join(lines) + "\n"


def load(path: str | Path) -> Scenario:
    p = Path(path)
    return scenario_from_dict(json.loads(p.read_text()), str(p)) if p.suffix == ".json" else load_scenario(p)


@dataclass(frozen=True)
class Job:
    index: int
    seed: int
    opts: GenOptions


def scenario_seed(campaign_seed: int, index: int) -> int:
    return int(np.random.SeedSequence([campaign_seed, index]).generate_state(1)[0])


def run_one(job: Job) -> dict[str, Any]:
    """Generate, run and check one scenario (a worker's whole job); plain data back for pickling."""
    d = generate(job.seed, job.opts)
    scn = scenario_from_dict(d, f"soak-{job.seed}")
    r = run(scn, rerun=job.index % DETERMINISM_EVERY == 0)
    vs = check(scn, r)
    st = stats(scn, r, Timeline(scn), Params.of(scn))
    st["mechanisms"] = [classify(p.context, scn) for p in r.approaches if p.distance_m < 2 * scn.mission_file.protocol.safety_radius_m - 1e-6]
    return {"seed": job.seed, "index": job.index, "scenario": d, "violations": [dataclasses.asdict(v) for v in vs], "stats": st}


def report(results: list[dict[str, Any]], out_dir: Path, wall_s: float) -> int:
    """The table of violations per guarantee, the failing scenarios' files and replay commands; exit status."""
    per: dict[str, list[int]] = defaultdict(list)
    count: Counter[str] = Counter()
    for r in results:
        for g in {v["guarantee"] for v in r["violations"]}:
            per[g].append(r["seed"])
        count.update(v["guarantee"] for v in r["violations"])
    n = len(results)
    print(f"\n{n} scenarios, {wall_s:.0f} s wall ({sum(r['stats']['wall_s'] for r in results) / max(n, 1):.2f} s per scenario run)")
    print(f"{'guarantee':<16}{'violations':>11}{'scenarios':>11}  examples (seeds)")
    for g in GUARANTEES:
        print(f"{g:<16}{count[g]:>11}{len(per[g]):>11}  {' '.join(map(str, per[g][:4]))}")
    _print_stats(results)
    failing = [r for r in results if r["violations"]]
    if failing:
        out_dir.mkdir(parents=True, exist_ok=True)
        print(f"\n{len(failing)} failing scenarios:")
    for r in failing:
        path = out_dir / f"soak-{r['seed']}.toml"
        path.write_text(to_toml(r["scenario"]))
        gs = sorted({v["guarantee"] for v in r["violations"]})
        print(f"  seed {r['seed']}: {', '.join(gs)}: {path}  (python benchmarks/soak.py --replay {path})")
        for g in gs:
            first = next(v for v in r["violations"] if v["guarantee"] == g)
            print(f"      {g}: {first['message'][:200]}")
    if failing:
        (out_dir / "violations.json").write_text(json.dumps([{k: r[k] for k in ("seed", "violations", "stats")} for r in failing], indent=1))
    return 1 if failing else 0


def _print_stats(results: list[dict[str, Any]]) -> None:
    st = [r["stats"] for r in results]
    holder = sum(s["holder_fault"] for s in st)
    print(f"\nscenarios with a fault on the priority-1 holder: {holder} ({holder / max(len(st), 1):.0%}, minimum share {HOLDER_SHARE:.0%} targeted)")
    lags = [s["max_lag_minus_delta"] for s in st if s["max_lag_minus_delta"] is not None]
    print(f"detections measured: {sum(s['detections'] for s in st)}; latest detection − Δ: {max(lags) if lags else float('nan'):.2f} s")
    mech = Counter(m for s in st for m in s["mechanisms"])
    if mech:
        print("separation violations by mechanism: " + "; ".join(f"{k}: {v}" for k, v in mech.most_common()))
    kinds = Counter(f.split("@")[0] for s in st for f in s["faults"])
    print("fault kinds drawn: " + ", ".join(f"{k} {v}" for k, v in sorted(kinds.items())))
    rows: dict[tuple[str, str], list[float]] = defaultdict(lambda: [0.0, 0.0])
    for s in st:
        if s["loss"] > 0:
            key = ("≥ 3" if s["slack"] >= 3 else str(max(s["slack"], 1)) if s["slack"] >= 2 else "≤ 1", f"{min(int(s['loss'] * 10), 3) * 10}–{min(int(s['loss'] * 10), 3) * 10 + 10} %")
            rows[key][0] += s["false_losses"]
            rows[key][1] += s["pair_hours"]
    if rows:
        print("false losses per connected pair-hour (slack n = ⌊(Δ − L − J − c)/T⌋, loss band): " +
              "; ".join(f"n {k[0]}, {k[1]}: {v[0] / v[1]:.3g} ({v[0]:.0f} in {v[1]:.1f} h)" for k, v in sorted(rows.items()) if v[1] > 0))


def campaign(args: argparse.Namespace) -> int:
    opts = GenOptions(uavs=tuple(args.uavs), loss=args.loss, max_duration_s=args.duration, min_duration_s=min(60.0, args.duration), skew_s=args.skew)
    jobs = [Job(i, scenario_seed(args.seed, i), opts) for i in range(args.n)]
    t0 = time.perf_counter()
    deadline = t0 + args.minutes * 60 if args.minutes else math.inf
    results = []
    with mp.get_context("fork").Pool(args.workers) as pool:
        for k, r in enumerate(pool.imap_unordered(run_one, jobs)):
            results.append(r)
            if (k + 1) % 10 == 0 or k + 1 == len(jobs):
                bad = sum(1 for x in results if x["violations"])
                print(f"\r{k + 1}/{len(jobs)} scenarios, {bad} failing, {time.perf_counter() - t0:.0f} s", end="", file=sys.stderr, flush=True)
            if time.perf_counter() > deadline:
                pool.terminate()
                break
    print(file=sys.stderr)
    results.sort(key=lambda r: r["index"])
    return report(results, Path(args.out), time.perf_counter() - t0)


def replay(path: str) -> int:
    scn = load(path)
    r = run(scn, rerun=True)
    vs = check(scn, r)
    print(f"{path}: seed {scn.mission_file.seed}, {len(r.events)} events, {r.wall_s:.2f} s")
    for v in vs:
        print(f"  {v.guarantee}: {v.message}")
    print("no violations" if not vs else f"{len(vs)} violations")
    return 1 if vs else 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=100, help="number of scenarios")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0, help="campaign seed: the same seed gives the same scenarios")
    ap.add_argument("--loss", type=float, default=None, help="radio loss of every scenario (0: the zero-loss guarantees)")
    ap.add_argument("--minutes", type=float, default=None, help="stop after this much wall time")
    ap.add_argument("--duration", type=float, default=120.0, help="longest scenario, s")
    ap.add_argument("--uavs", type=int, nargs=2, default=(5, 10), metavar=("MIN", "MAX"), help="swarm size range (3–41)")
    ap.add_argument("--skew", type=float, default=0.0, help="per-UAV GPS clock offsets uniform in [−S, S] s")
    ap.add_argument("--out", default="soak-out", help="where failing scenarios are written")
    ap.add_argument("--replay", metavar="FILE", help="run one scenario file and print its violations")
    args = ap.parse_args(argv)
    if args.replay:
        return replay(args.replay)
    return campaign(args)


if __name__ == "__main__":
    sys.exit(main())
