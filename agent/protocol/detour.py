"""The way round static obstacles: a tangent detour for a UAV whose straight way is blocked.

ORCA (``avoidance.py``) is a local method: it picks the safe velocity nearest to the wanted
one, and when the goal lies behind an obstacle, or behind two obstacles whose clearances
overlap, the nearest safe velocity is a stop, tick after tick. A UAV wedged into the notch
between two such discs hovers there for ever. This rule changes only the velocity the UAV
*wants*, never the safety step: when the straight segment to the goal runs through the
clearance of a static obstacle and ORCA's answer is far slower than wanted, the wanted
velocity turns to the tangent of the blocking obstacles on one side, and ORCA is asked
again with it. ORCA still checks every constraint, so every clearance it keeps is kept.

* Only static obstacles count (mission obstacles, keep-outs of silent UAVs): live
  neighbours move and are avoided reciprocally.
* A chain: discs whose clearances overlap, or leave a gap narrower than ``2 * slack_m``
  (a UAV in its middle would be less than ``slack_m`` from either), are one obstacle. The
  UAV aims along the outermost tangent of the whole chain, as seen from where it is,
  ``slack_m`` outside the clearance.
* Blocked: the segment to the goal comes within ``slack_m`` of a clearance, so a way
  through a closed gap does not count as open.
* Side: the shorter way round the chain's convex hull from the UAV to the goal; a tie goes
  right, as in ORCA's keep-right rule. The side is the caller's state: it is kept, tick
  after tick, until the goal is visible again, so the UAV does not turn back and forth.
* A gap between two discs of ``2 * slack_m`` or more beyond both clearances is open: the
  chains are separate. Another chain in the way of the tangent is gone round on the same side.
* No way: the goal inside a clearance, or the UAV or the goal enclosed by a chain. Then
  the wanted velocity is left as it is and the UAV holds where ORCA stops it.

Pure: no clock, no randomness, no I/O; plain floats (a handful of discs).
"""
from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

from agent.protocol.avoidance import AvoidanceParams, Rows

__all__ = ["LEFT", "NO_DETOUR", "RIGHT", "Detour", "DetourParams", "detour"]

NO_DETOUR = 0
LEFT = 1  # counter-clockwise from the direction of the goal
RIGHT = -1  # clockwise: the side a tie goes to, as ORCA's keep-right
_TOL = 1e-6  # a segment grazing a clearance to within this does not count as blocked
_MAX_CHAINS = 4  # chains gone round in turn when another lies in the way of the tangent
_HULL_SAMPLES = 24  # points per disc of the polygon that contains the chain


@dataclass(frozen=True)
class DetourParams:
    """When a UAV detours, and how close it aims to a clearance."""

    slack_m: float = 1.0  # gaps narrower than twice this are closed; the tangent aims this far outside
    slow_fraction: float = 0.5  # ORCA's answer slower than this share of the wanted speed: stalled


@dataclass(frozen=True)
class Detour:
    """The velocity to ask ORCA for, and the side to keep (``NO_DETOUR``: none)."""

    desired: tuple[float, float]
    side: int


@dataclass(frozen=True)
class _Disc:
    x: float
    y: float
    r: float  # the clearance: obstacle radius + safety radius + margin


def detour(pos: Rows, goal: Rows, desired: Rows, chosen: Rows, obstacles: Rows, params: AvoidanceParams,
           side: int = NO_DETOUR, tuning: DetourParams = DetourParams()) -> Detour:
    """The wanted velocity for this tick, turned round the static obstacles if they block.

    ``pos``/``goal`` are horizontal points, ``desired`` the velocity wanted toward the goal,
    ``chosen`` ORCA's answer for it, ``obstacles`` rows ``[x, y, radius]`` as given to
    ``choose_velocity``, ``side`` what the previous tick returned. Deterministic: the same
    inputs give the same answer.
    """
    want = (float(desired[0]), float(desired[1]))
    speed = math.hypot(*want)
    px, py, gx, gy = float(pos[0]), float(pos[1]), float(goal[0]), float(goal[1])
    if not (speed > 0.0 and math.isfinite(speed) and all(map(math.isfinite, (px, py, gx, gy)))):
        return Detour(want, NO_DETOUR)
    discs = _discs(obstacles, params)
    if not discs or any(math.hypot(gx - d.x, gy - d.y) < d.r - _TOL for d in discs):
        return Detour(want, NO_DETOUR)  # nothing static, or the goal inside a clearance: no way to it
    first = _first_blocking(px, py, gx, gy, discs, tuning.slack_m)
    if first is None:
        return Detour(want, NO_DETOUR)  # the goal is visible: fly to it
    if _extent(gx, gy, 0.0, _chain(first, discs, tuning.slack_m), discs, tuning.slack_m) is None:
        return Detour(want, NO_DETOUR)  # the goal is enclosed by the chain in the way: no way to it
    if side == NO_DETOUR:
        if math.hypot(float(chosen[0]), float(chosen[1])) >= tuning.slow_fraction * speed:
            return Detour(want, NO_DETOUR)  # ORCA gets round by itself
        side = _shorter_side(px, py, gx, gy, discs, tuning.slack_m)
    heading = _aim(px, py, gx, gy, discs, side, tuning.slack_m)
    if heading is None:
        return Detour(want, NO_DETOUR)  # enclosed: no tangent leads out
    return Detour((speed * math.cos(heading), speed * math.sin(heading)), side)


def _discs(obstacles: Rows, params: AvoidanceParams) -> list[_Disc]:
    """The finite obstacle rows as clearance discs (the radius ORCA keeps from the centre)."""
    own = params.safety_radius_m + params.margin_m
    out = []
    for row in obstacles:
        x, y, r = float(row[0]), float(row[1]), float(row[2])
        if math.isfinite(x) and math.isfinite(y) and math.isfinite(r):
            out.append(_Disc(x, y, abs(r) + own))
    return out


def _blocks(px: float, py: float, qx: float, qy: float, d: _Disc, slack: float) -> float | None:
    """Where along p→q (0..1) the segment comes nearest the disc, if it comes within ``slack``
    of its clearance (never counting the disc's own ring round q, the end of the way).

    The slack makes a way through a closed gap (``_joined``) blocked, so the UAV is not led
    into a slot it cannot fly. A segment from inside that ring leading away from the centre
    is not blocked: ORCA is already taking the UAV out.
    """
    sx, sy = qx - px, qy - py
    length2 = sx * sx + sy * sy
    if length2 <= 0.0:
        return None
    t = ((d.x - px) * sx + (d.y - py) * sy) / length2
    if t <= 0.0:
        return None
    t = min(t, 1.0)
    reach = min(d.r + slack, math.hypot(qx - d.x, qy - d.y))
    if math.hypot(px + t * sx - d.x, py + t * sy - d.y) < reach - _TOL:
        return t
    return None


def _first_blocking(px: float, py: float, qx: float, qy: float, discs: Sequence[_Disc], slack: float,
                    skip: frozenset[int] = frozenset()) -> int | None:
    """Index of the disc that blocks p→q nearest to p, or None if q is visible."""
    best: tuple[float, int] | None = None
    for i, d in enumerate(discs):
        if i in skip:
            continue
        t = _blocks(px, py, qx, qy, d, slack)
        if t is not None and (best is None or t < best[0]):
            best = (t, i)
    return None if best is None else best[1]


def _chain(start: int, discs: Sequence[_Disc], slack: float) -> list[int]:
    """The discs joined to ``start`` through closed gaps (``_joined``), in breadth-first order."""
    seen, order = {start}, [start]
    k = 0
    while k < len(order):
        a = discs[order[k]]
        for j, b in enumerate(discs):
            if j not in seen and _joined(a, b, slack):
                seen.add(j)
                order.append(j)
        k += 1
    return order


def _wrap(a: float) -> float:
    """An angle brought into [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _extent(px: float, py: float, ref: float, chain: Sequence[int], discs: Sequence[_Disc],
            slack: float) -> tuple[float, float] | None:
    """The chain's shadow seen from p: (rightmost, leftmost) tangent angle relative to ``ref``.

    The centres' angles are unwrapped along the chain (joined discs are less than pi apart
    as seen from outside both), so the shadow is one interval even past +-pi. A chain
    whose joins wind around p encloses it: None.
    """
    theta: dict[int, float] = {}
    lo, hi = math.inf, -math.inf
    for i in chain:
        d = discs[i]
        phi = math.atan2(d.y - py, d.x - px) - ref
        joined = [j for j in theta if _joined(discs[i], discs[j], slack)]
        if joined:
            j = joined[0]
            theta[i] = theta[j] + _wrap(phi - theta[j])
            for j in joined:  # every other join must agree, or the chain winds around p
                if abs(theta[i] - theta[j] - _wrap(theta[i] - theta[j])) > 1.0:
                    return None
        else:
            theta[i] = _wrap(phi)
        dist = math.hypot(d.x - px, d.y - py)
        half = math.asin(min(1.0, (d.r + slack) / dist)) if dist > 0.0 else math.pi / 2
        lo, hi = min(lo, theta[i] - half), max(hi, theta[i] + half)
    if hi - lo >= 2.0 * math.pi:
        return None
    return lo, hi


def _joined(a: _Disc, b: _Disc, slack: float) -> bool:
    """A gap that leaves less than ``slack`` on either side of a UAV in its middle is closed."""
    return math.hypot(a.x - b.x, a.y - b.y) < a.r + b.r + 2.0 * slack


def _aim(px: float, py: float, gx: float, gy: float, discs: Sequence[_Disc], side: int,
         slack: float) -> float | None:
    """Heading along the outer tangent of the chain that blocks the goal, on ``side``.

    If another chain blocks the way to that tangent point, its tangent on the same side is
    taken instead, up to ``_MAX_CHAINS`` times: each turn goes further to the same side.
    """
    qx, qy = gx, gy
    used: frozenset[int] = frozenset()
    heading: float | None = None
    for _ in range(_MAX_CHAINS):
        first = _first_blocking(px, py, qx, qy, discs, slack, used)
        if first is None:
            break
        chain = _chain(first, discs, slack)
        ref = math.atan2(qy - py, qx - px)
        extent = _extent(px, py, ref, chain, discs, slack)
        if extent is None:
            return None
        heading = ref + (extent[1] if side == LEFT else extent[0])
        reach = _tangent_length(px, py, chain, discs, slack)
        qx, qy = px + reach * math.cos(heading), py + reach * math.sin(heading)
        used = used | frozenset(chain)
    return heading


def _tangent_length(px: float, py: float, chain: Sequence[int], discs: Sequence[_Disc], slack: float) -> float:
    """How far to look along a tangent for another chain: to the far side of this one."""
    far = 0.0
    for i in chain:
        d = discs[i]
        far = max(far, math.hypot(d.x - px, d.y - py) + d.r + slack)
    return far


def _shorter_side(px: float, py: float, gx: float, gy: float, discs: Sequence[_Disc], slack: float) -> int:
    """The side with the shorter way round the blocking chain's convex hull; a tie goes right.

    If the UAV or the goal lies inside the hull (in a bay of the chain), the side whose
    tangent turns least from the goal's direction is taken instead.
    """
    first = _first_blocking(px, py, gx, gy, discs, slack)
    if first is None:
        return RIGHT
    chain = _chain(first, discs, slack)
    ways = _hull_ways(px, py, gx, gy, [discs[i] for i in chain])
    if ways is None:
        extent = _extent(px, py, math.atan2(gy - py, gx - px), chain, discs, slack)
        if extent is None:
            return RIGHT
        ways = (-extent[0], extent[1])
    right, left = ways
    return LEFT if left < right - 1e-9 * (1.0 + right) else RIGHT


def _hull_ways(px: float, py: float, gx: float, gy: float, chain: Sequence[_Disc]) -> tuple[float, float] | None:
    """(right, left) lengths from p to g along the convex hull of p, g and the chain.

    The discs are replaced by polygons inscribed in their clearances: a UAV on the edge of
    a clearance is outside them. None if p or g is not a corner of the hull (a bay).
    """
    points = [(px, py), (gx, gy)]
    for d in chain:
        r = d.r
        points.extend((d.x + r * math.cos(2.0 * math.pi * k / _HULL_SAMPLES),
                       d.y + r * math.sin(2.0 * math.pi * k / _HULL_SAMPLES)) for k in range(_HULL_SAMPLES))
    hull = _convex_hull(points)
    if (px, py) not in hull or (gx, gy) not in hull:
        return None
    a, b = hull.index((px, py)), hull.index((gx, gy))
    n = len(hull)
    ccw = _path_length([hull[(a + k) % n] for k in range((b - a) % n + 1)])
    cw = _path_length([hull[(a - k) % n] for k in range((a - b) % n + 1)])
    # Going counter-clockwise round a hull listed counter-clockwise keeps it on the left:
    # that is passing it on its right-hand side, the UAV turning right (clockwise) first.
    return ccw, cw


def _convex_hull(points: Sequence[tuple[float, float]]) -> list[tuple[float, float]]:
    """Corners of the convex hull, counter-clockwise (Andrew's monotone chain)."""
    pts = sorted(set(points))
    if len(pts) < 3:
        return pts

    def cross(o: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple[float, float]] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0.0:
            lower.pop()
        lower.append(p)
    upper: list[tuple[float, float]] = []
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0.0:
            upper.pop()
        upper.append(p)
    return lower[:-1] + upper[:-1]


def _path_length(points: Sequence[tuple[float, float]]) -> float:
    return sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in itertools.pairwise(points))
