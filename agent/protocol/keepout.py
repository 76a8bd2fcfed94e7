"""Keep-out volumes of silent UAVs: losing a UAV from the network never removes it from the sky.

A UAV held lost is still flying something the swarm can bound: its last fused state and the
contingencies it may be following (docs/protocol.md, "Silent UAVs"):

(a) self cut-off (§4): it goes on with its mission until it has heard nobody for Δ, brakes,
    climbs over its hold point to ``safe_altitude_m`` and holds there until it reconnects;
(b) dead companion computer: the autopilot flies the last setpoint (a velocity target until
    GUID_TIMEOUT, a position target until it is reached), brakes and hovers;
(c) the GCS failsafe (FS_GCS_ENABLE = 5): FS_GCS_TIMEOUT after the agent's last heartbeat
    the vehicle lands where it is, at ArduCopter's LAND speeds;
(d) alive behind a partition: UAVs that fell silent together (last entries within 2T + c)
    were hearing each other and may still be, so none of them cuts itself off. Each flies its
    mission on: its last position and its known course (its target's waypoints in TRANSIT and
    ON_TARGET, its want's in CONTENDING; home after the mission's end) stay covered while it
    is silent. A lone silent UAV is either cut off or failed: (a)–(c) bound it.

Each volume is a few discs (x, y, r), each with a z-range, evaluated at one instant: the
silent time (our clock, since the row last got newer) is an argument, so the module is pure.
A disc on the mission layer clears when its contingency has provably left that layer
(c: landed); a UAV that may hold on the safe layer keeps its disc there while it is silent.
"""
from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from agent.protocol.contingency import FS_GCS_TIMEOUT_S, GUID_TIMEOUT_S, land_descent_mps, land_time_s
from agent.protocol.heartbeat import Mode
from agent.protocol.mission import Target

ACCEL_MPS2 = 2.5  # the airframe's horizontal acceleration (ArduCopter WPNAV_ACCEL 250 cm/s²): braking distance v²/2a
PAD_Z_M = 2.0  # vertical tracking error of a hold or a climb
_EAST = (1.0, 0.0)


@dataclass(frozen=True, slots=True)
class KeepOutParams:
    """The configuration fields the volumes are built from (ProtocolConfig and the mission)."""

    heartbeat_period_s: float  # T
    lost_after_s: float  # Δ
    control_period_s: float  # c
    mission_altitude_m: float
    safe_altitude_m: float
    climb_rate_mps: float
    max_speed_mps: float  # fastest airframe of the swarm
    safety_radius_m: float  # r
    margin_m: float  # m: also the disc's position pad
    layer_separation_m: float  # h
    time_margin_s: float = 2.0  # added to every bound in time
    clock_skew_s: float = 0.0  # max_clock_skew_s: how far two UAVs' GPS clocks may disagree

    @property
    def contact_m(self) -> float:
        """Centre-to-centre clearance of two UAVs: 2 (r + m)."""
        return 2 * (self.safety_radius_m + self.margin_m)

    @property
    def cut_off_by_s(self) -> float:
        """Latest silent time at which a cut-off UAV has cut itself off: Δ + T + c."""
        return self.lost_after_s + self.heartbeat_period_s + self.control_period_s

    @property
    def failsafe_by_s(self) -> float:
        """Latest silent time at which the GCS failsafe of a dead agent starts: T + c + FS_GCS_TIMEOUT."""
        return self.heartbeat_period_s + self.control_period_s + FS_GCS_TIMEOUT_S

    @property
    def together_s(self) -> float:
        """Silent UAVs whose last entries are stamped (their own GPS clocks) within this of each
        other fell silent together, as the far side of a partition does: 2T + c + skew (one
        heartbeat each, a tick, and the clocks' disagreement)."""
        return 2 * self.heartbeat_period_s + self.control_period_s + self.clock_skew_s

    def slot_altitude_m(self, rank: int) -> float:
        """Altitude a cut-off UAV flies home at, blind: one slot per mission UAV above the safe layer."""
        return self.safe_altitude_m + (1 + rank) * 1.5 * self.layer_separation_m


@dataclass(frozen=True, slots=True)
class Silent:
    """What the table says about one lost UAV, and what the mission says about it."""

    uav: int
    x: float
    y: float
    z: float
    vx: float
    vy: float
    silent_s: float  # our clock: since its row last got newer
    heard_us: int  # GPS time of its newest entry: orders the silent UAVs the same way everywhere
    cut_off: bool  # already cut off (CUT_OFF bit or SAFE_HOLD) when last heard
    homebound: bool  # flying home (RTL) when last heard
    home: tuple[float, float]
    rank: int  # its rank among the mission's UAV IDs
    course: tuple[tuple[float, float], ...] = ()  # where it flies on if alive (``mission_course``)


@dataclass(frozen=True, slots=True)
class KeepOut:
    """A disc a silent UAV's centre may be in, over a z-range."""

    uav: int
    x: float
    y: float
    r: float
    z_lo: float
    z_hi: float

    def on_layer(self, z: float, layer_m: float) -> bool:
        """Whether a UAV at height z is on one layer with some point of the disc's z-range."""
        return self.z_lo < z + layer_m and self.z_hi > z - layer_m


def keepouts(silent: Sequence[Silent], p: KeepOutParams, ended: bool = False) -> list[KeepOut]:
    """Every disc of every silent UAV, now. Hold points are predicted in the order the UAVs
    fell silent (GPS time of their last entry), each clear of the holds before it: the rule
    a cut-off UAV applies to itself (``hold_point``), applied by everyone to everyone."""
    out: list[KeepOut] = []
    held: list[KeepOut] = []  # safe-layer holds of the UAVs silent before this one
    group = fell_silent_together(silent, p)
    for s in sorted(silent, key=lambda s: (s.heard_us, s.uav)):
        mine = _volume(s, p, held, ended)
        held += [k for k in mine if k.z_hi >= p.safe_altitude_m]
        out += mine
        if s.uav in group:
            out += _alive(s, p, ended)
    return out


def fell_silent_together(silent: Sequence[Silent], p: KeepOutParams) -> set[int]:
    """The silent UAVs, not cut off when last heard, whose last entries are stamped within
    ``together_s`` of another such UAV's: the far side of a partition, alive and on its mission.
    Stamps, not our receive times: stale rows relayed to us at once did not fall silent together."""
    live = sorted((s.heard_us / 1e6, s.uav) for s in silent if not s.cut_off)
    out: set[int] = set()
    for (t0, u0), (t1, u1) in itertools.pairwise(live):
        if t1 - t0 <= p.together_s:
            out |= {u0, u1}
    return out


def mission_course(mode: int, target: int | None, want: int | None, targets: Mapping[int, Target]) -> tuple[tuple[float, float], ...]:
    """Where a UAV in ``mode`` (its heartbeat's mode) flies on if it is alive: its target's
    waypoints (TRANSIT, ON_TARGET) or its want's (CONTENDING), a loop closed for patrols and
    orbits. Our own target too: each side of a partition may take the other side's targets,
    so both wait at the standoff (the uniqueness rule settles it at the heal)."""
    goal = want if mode == Mode.CONTENDING else target if mode in (Mode.TRANSIT, Mode.ON_TARGET) else None
    if goal is None or goal not in targets:
        return ()
    wps = targets[goal].waypoints
    return wps + wps[:1] if len(wps) > 1 else wps


def _alive(s: Silent, p: KeepOutParams, ended: bool) -> list[KeepOut]:
    """(d): its last position and its course on its layer, then (after the mission's end) the
    way home from any point of it and the landing there; while it is silent. Its avoidance
    detours are not covered: widening the capsule by contact distance trapped live UAVs
    between keep-outs (the campaign's avoidance failures doubled)."""
    r = p.margin_m + _braking_m(_speed(s))
    lo, hi = min(s.z, p.mission_altitude_m) - PAD_Z_M, max(s.z, p.mission_altitude_m) + PAD_Z_M
    pts = [(s.x, s.y), *s.course]
    discs = [(s.x, s.y, r)]
    for (x0, y0), (x1, y1) in itertools.pairwise(pts):
        discs += _capsule(x0, y0, x1, y1, r)
    out = [KeepOut(s.uav, x, y, rr, lo, hi) for x, y, rr in discs]
    if ended:
        out += [KeepOut(s.uav, x, y, rr, 0.0, hi) for x0, y0 in dict.fromkeys(pts)
                for x, y, rr in _capsule(x0, y0, s.home[0], s.home[1], r)]
    return out


def _volume(s: Silent, p: KeepOutParams, held: list[KeepOut], ended: bool) -> list[KeepOut]:
    if s.homebound:
        return _homebound(s, p)
    return _self_cut_off(s, p, held, ended) + _dead_companion(s, p)


def _speed(s: Silent) -> float:
    return math.hypot(s.vx, s.vy)


def _braking_m(v: float) -> float:
    return v * v / (2 * ACCEL_MPS2)


def _self_cut_off(s: Silent, p: KeepOutParams, held: list[KeepOut], ended: bool) -> list[KeepOut]:
    """(a): flies on for up to Δ + T + c, brakes, moves to its hold point, climbs and holds."""
    v = _speed(s)
    top = (p.slot_altitude_m(s.rank) if ended else p.safe_altitude_m) + PAD_Z_M
    if s.cut_off:  # already holding, or climbing to its hold over here
        r = p.margin_m + _braking_m(v)
        return [KeepOut(s.uav, s.x, s.y, r, min(s.z, p.safe_altitude_m) - PAD_Z_M, top), *_home_column(s, p, top, ended)]
    drift = v * p.cut_off_by_s + _braking_m(v)
    hx, hy = hold_point(s.x, s.y, held, p, s.home)
    shift = math.hypot(hx - s.x, hy - s.y)
    climb_from = p.cut_off_by_s + v / ACCEL_MPS2 + shift / p.max_speed_mps
    lo = s.z - PAD_Z_M if s.silent_s <= climb_from else min(
        p.safe_altitude_m, s.z + p.climb_rate_mps * (s.silent_s - climb_from)) - PAD_Z_M
    r = drift + p.margin_m
    return [KeepOut(s.uav, x, y, rr, lo, top) for x, y, rr in _capsule(s.x, s.y, hx, hy, r)] + _home_column(s, p, top, ended)


def _home_column(s: Silent, p: KeepOutParams, top: float, ended: bool) -> list[KeepOut]:
    """After the mission's end a cut-off UAV flies home blind at its slot and lands there."""
    if not ended:
        return []
    return [KeepOut(s.uav, s.home[0], s.home[1], p.margin_m, 0.0, top)]


def _dead_companion(s: Silent, p: KeepOutParams) -> list[KeepOut]:
    """(b) then (c): the last setpoint flown on, then LAND where it stopped; gone once landed."""
    if s.silent_s > failsafe_clear_s(s.z, p):
        return []
    v = _speed(s)
    reach = v * max(GUID_TIMEOUT_S, p.failsafe_by_s) + _braking_m(v)
    ux, uy = (s.vx / v, s.vy / v) if v > 1e-6 else _EAST
    ex, ey = s.x + ux * reach, s.y + uy * reach
    hi = _land_height(s.z, s.silent_s - p.failsafe_by_s)  # at the latest start and the slowest rate: no pad
    return [KeepOut(s.uav, x, y, r, 0.0, hi) for x, y, r in _capsule(s.x, s.y, ex, ey, p.margin_m)]


def _homebound(s: Silent, p: KeepOutParams) -> list[KeepOut]:
    """A UAV flying home when last heard: its path home on its layer, then its landing there."""
    return [KeepOut(s.uav, x, y, r, 0.0, s.z + PAD_Z_M)
            for x, y, r in _capsule(s.x, s.y, s.home[0], s.home[1], p.margin_m + _braking_m(_speed(s)))]


def failsafe_clear_s(z: float, p: KeepOutParams) -> float:
    """Silent time after which a dead companion's vehicle has provably landed from height z:
    T + c + FS_GCS_TIMEOUT + land_time(z) + margin."""
    return p.failsafe_by_s + land_time_s(z) + p.time_margin_s


def layer_clear_s(z: float, layer_z: float, p: KeepOutParams) -> float:
    """Silent time after which a dead companion's vehicle landing from z is below the layer at
    ``layer_z`` (at or under ``layer_z − h``): the part of the standoff the failsafe costs."""
    below = layer_z - p.layer_separation_m
    t, h = 0.0, z
    while h > below and h > 0:
        step = min(0.5, h)
        t += step / land_descent_mps(h)
        h -= step
    return p.failsafe_by_s + t + p.time_margin_s


def _land_height(z: float, t: float) -> float:
    """Height t seconds into LAND from z, at the slowest it may be (the latest start)."""
    h = z
    while t > 0 and h > 0:
        rate = land_descent_mps(h)
        step = min(t, 0.5 / rate)
        h -= rate * step
        t -= step
    return max(0.0, h)


def _capsule(x0: float, y0: float, x1: float, y1: float, r: float) -> list[tuple[float, float, float]]:
    """Discs covering the segment (x0, y0)-(x1, y1) widened by r: spaced at most r apart, each
    grown by half the spacing."""
    length = math.hypot(x1 - x0, y1 - y0)
    if length < 1e-9:
        return [(x0, y0, r)]
    n = max(1, math.ceil(length / max(r, 1.0)))
    grow = length / n / 2
    return [(x0 + (x1 - x0) * k / n, y0 + (y1 - y0) * k / n, r + grow) for k in range(n + 1)]


def hold_point(x: float, y: float, held: Sequence[KeepOut], p: KeepOutParams,
               away: tuple[float, float]) -> tuple[float, float]:
    """Where a UAV cutting itself off at (x, y) holds on the safe layer: (x, y) when clear of
    the safe-layer holds in ``held`` by contact distance, else pushed radially out of each
    one in turn (from the disc's centre, or toward ``away`` — its home — when it is at the
    centre). Deterministic; a few passes settle overlapping holds."""
    for _ in range(8):
        moved = False
        for k in held:
            need = k.r + p.contact_m + p.margin_m
            dx, dy = x - k.x, y - k.y
            d = math.hypot(dx, dy)
            if d >= need:
                continue
            if d < 1.0:
                ax, ay = away[0] - k.x, away[1] - k.y
                a = math.hypot(ax, ay)
                dx, dy, d = (ax, ay, a) if a > 1e-6 else (*_EAST, 1.0)
            x, y, moved = k.x + dx / d * need, k.y + dy / d * need, True
        if not moved:
            break
    return x, y


def standoff_goal(gx: float, gy: float, z: float, here: tuple[float, float], discs: Sequence[KeepOut],
                  p: KeepOutParams) -> tuple[float, float]:
    """A goal inside a keep-out (grown by contact distance) moved to its edge,
    on the side we come from: the replacer's approach holds there until the disc clears.
    Where the discs of a capsule push the goal from one into the next, the first clear point
    on the way from the goal back to us, else here: never a goal inside a keep-out."""
    g0 = (gx, gy)
    for _ in range(4):
        moved = False
        for k in discs:
            if not k.on_layer(z, p.layer_separation_m):
                continue
            need = k.r + p.contact_m
            if math.hypot(gx - k.x, gy - k.y) >= need:
                continue
            dx, dy = here[0] - k.x, here[1] - k.y
            d = math.hypot(dx, dy)
            dx, dy, d = (dx, dy, d) if d > 1e-6 else (*_EAST, 1.0)
            gx, gy, moved = k.x + dx / d * need, k.y + dy / d * need, True
        if not moved:
            return gx, gy
    if not occupied(gx, gy, z, discs, p):
        return gx, gy
    gx, gy = g0
    n = max(1, math.ceil(math.hypot(here[0] - gx, here[1] - gy) / (p.contact_m / 2)))
    for j in range(1, n + 1):
        x, y = gx + (here[0] - gx) * j / n, gy + (here[1] - gy) * j / n
        if not occupied(x, y, z, discs, p):
            return x, y
    return here


def standoff_bound_s(p: KeepOutParams, speed_mps: float, cruise_mps: float) -> float:
    """Latest silent time (after the lost holder was last heard) by which a replacer that has
    reached its standoff arrives on the target, for a holder last seen at ``speed_mps`` on the
    mission layer: the failsafe's layer clearance (T + c + FS_GCS_TIMEOUT + LAND through the
    layer + margin), then the standoff distance flown at cruise speed (reach + pad + contact,
    plus accelerating and braking)."""
    reach = speed_mps * max(GUID_TIMEOUT_S, p.failsafe_by_s) + _braking_m(speed_mps)
    fly = (reach + p.margin_m + p.contact_m) / cruise_mps + 2 * cruise_mps / ACCEL_MPS2
    return layer_clear_s(p.mission_altitude_m, p.mission_altitude_m, p) + fly


def layers_crossed(z0: float, z1: float, p: KeepOutParams) -> list[float]:
    """The swarm's layers (mission, safe) a vertical move from z0 to z1 passes through on the way
    (more than h/2 from both ends): a climb back from a failsafe's partial landing, a thaw or a
    restored vehicle link to the safe layer crosses the mission layer, and must enter it only
    where it is clear, as any layer entry."""
    lo, hi = min(z0, z1), max(z0, z1)
    half = p.layer_separation_m / 2
    return [z for z in (p.mission_altitude_m, p.safe_altitude_m) if lo + half < z < hi - half]


def occupied(x: float, y: float, z: float, discs: Sequence[KeepOut], p: KeepOutParams) -> bool:
    """Whether some disc on the layer at z reaches within contact distance of (x, y)."""
    return any(k.on_layer(z, p.layer_separation_m) and math.hypot(x - k.x, y - k.y) < k.r + p.contact_m for k in discs)
