"""Collision avoidance (§5): the nearest safe horizontal velocity, by optimal reciprocal
collision avoidance (ORCA, van den Berg et al. 2011), the reciprocal form of the
velocity-obstacle method of Fiorini & Shiller (1998).

Why ORCA rather than plain velocity obstacles: with a plain VO both UAVs of a pair see the
other as a fixed-velocity obstacle and both swerve by the full amount, often to the same side,
which makes them oscillate ("reciprocal dance"). ORCA gives each pair a pair of half-planes in
velocity space whose boundaries are mirror images, so each UAV takes half of the avoidance
effort and the two always turn away from each other. Static obstacles (circles from the
mission file) get the same construction with the obstacle taking no share.

The feasible set is convex (half-planes intersected with the speed disk), so the nearest safe
velocity is the solution of a tiny 2-D linear program with a quadratic objective, solved
exactly by the incremental method (Seidel / de Berg) with each one-dimensional step
vectorized over the earlier constraints. If the constraints cannot all be met (a crowd, or a
pair already too close), the velocity that violates the worst constraint least is taken.

Conventions fixed here and relied on by the tests and docs/avoidance.md:

* Layers: a neighbour more than ``layer_separation_m`` above or below is on another layer and
  is ignored (a UAV at its safe altitude passes over the ones still on the mission layer).
* Clearance: UAV centres keep ``2 * (safety_radius_m + margin_m)`` from each other and
  ``obstacle_radius + safety_radius_m + margin_m`` from an obstacle centre. The margin absorbs
  the acceleration lag of the airframe so that the promised ``2 * safety_radius_m`` holds.
* Keep right: near head-on, the escape point on the velocity obstacle is turned by
  ``keep_right_deg`` towards the right-hand side. Rotation commutes with the sign flip
  between the two UAVs of a pair, so both turn to their own right and the pair stays
  reciprocal. Without it an exactly head-on pair only brakes and the two stall nose to nose.
* Right of way: within ``standoff_gap_m`` outside contact the lower ID keeps right of way:
  it takes no share of the avoidance and, if it has come to a stop, it ignores the higher
  ID entirely; the higher ID takes the full share and therefore gives way. Both sides
  decide from the pair's distance and their two IDs only, so they agree. A pair already
  overlapping is not a question of right of way: both escape with equal shares.
* Nothing near: if the desired velocity breaks no constraint it is returned unchanged, so
  hover and orbit setpoints are flown exactly.

The function is pure: no clock, no randomness, no I/O. It reads only its arguments.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

Rows = Sequence[Any] | NDArray[Any]  # an array, or plain sequences of numbers (the few-neighbour path)

__all__ = ["AvoidanceParams", "choose_velocity"]

_EPS = 1e-9
# Up to this many neighbours and obstacles the step runs in plain Python complex numbers:
# a numpy call costs ~0.5-1 µs whatever its length, and the vectorized step makes about a
# hundred of them, while one constraint in plain floats costs a few µs. Both paths compute
# the same geometry; tests/unit/test_avoidance.py holds them to the same answers.
FEW = 24

# Per-constraint geometry: relative position, relative velocity, combined radius,
# 1 / horizon, own share of the avoidance (complex plane vectors, real scalars).
_Terms = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


@dataclass(frozen=True)
class AvoidanceParams:
    """Tuning of the avoidance step. Units are in the names; defaults suit 5 m/s multicopters."""

    safety_radius_m: float = 15.0  # each UAV's protected radius; pairs keep 2x this
    layer_separation_m: float = 10.0  # |dz| above this: other layer, ignored
    # 8 s: at a 10 m/s closing speed avoidance starts ~110 m apart, early enough that a
    # 2.5 m/s² airframe turns gently, short enough that a crowd is not frozen by far UAVs.
    time_horizon_s: float = 8.0
    max_speed_mps: float = 5.0  # cruise speed cap for the result
    obstacle_time_horizon_s: float = 5.0  # obstacles do not move: a shorter look-ahead suffices
    margin_m: float = 3.0  # added to safety_radius_m internally: acceleration lag, heartbeat age, the autopilot's own approach
    escape_time_s: float = 1.0  # an overlapping pair aims to be apart again within this
    keep_right_deg: float = 15.0  # near head-on, the turn towards the right-hand side
    standoff_gap_m: float = 5.0  # within this of contact the lower ID has right of way
    standoff_speed_mps: float = 0.5  # a UAV slower than this counts as stopped


def choose_velocity(
    own_id: int,
    pos: Rows,
    vel: Rows,
    desired: Rows,
    others_ids: Rows,
    others_pos: Rows,
    others_vel: Rows,
    obstacles: Rows,
    params: AvoidanceParams,
) -> NDArray[np.float64]:
    """Horizontal velocity to fly: the one nearest to ``desired`` that keeps clear.

    ``pos``/``vel`` are the own (3,) ENU state, ``desired`` the (2,) wanted horizontal
    velocity, ``others_*`` the (n,) IDs and (n, 3) states of the fresh neighbours, and
    ``obstacles`` (m, 3) rows ``[x, y, radius]``; arrays or plain sequences. The result is
    finite with norm at most ``params.max_speed_mps``.
    """
    vmax = float(params.max_speed_mps)
    pref = _clip_speed(_finite_or_zero(float(desired[0]), float(desired[1])), vmax)
    px, py, pz = float(pos[0]), float(pos[1]), float(pos[2])
    v_own = _finite_or_zero(float(vel[0]), float(vel[1]))
    if not (math.isfinite(px) and math.isfinite(py) and math.isfinite(pz)):
        return np.array((pref.real, pref.imag))  # own position unknown: nothing to avoid with
    if len(others_ids) + len(obstacles) <= FEW:
        best = _solve_few(*_constraints_few(own_id, complex(px, py), pz, v_own, others_ids, others_pos,
                                            others_vel, obstacles, params), pref, vmax)
    else:
        normal, offset = _constraints(own_id, complex(px, py), pz, v_own, np.asarray(others_ids),
                                      np.asarray(others_pos), np.asarray(others_vel), np.asarray(obstacles), params)
        best = _solve(normal, offset, pref, vmax) if normal.size else pref
    best = _clip_speed(_finite_or_zero(best.real, best.imag), vmax)
    return np.array((best.real, best.imag))


def _finite_or_zero(x: float, y: float) -> complex:
    """The plane vector (x, y), or zero if not finite: a stop is always a flyable answer."""
    return complex(x, y) if math.isfinite(x) and math.isfinite(y) else 0j


def _clip_speed(v: complex, vmax: float) -> complex:
    """Scale ``v`` down to ``vmax``; vectors already inside are returned bit-for-bit."""
    s = math.hypot(v.real, v.imag)  # not abs(): callers measure with math.hypot, which can differ by an ulp
    if s <= vmax:
        return v
    out = v * (vmax / s)
    return out if math.hypot(out.real, out.imag) <= vmax else out * (1.0 - 1e-12)  # rounding must not exceed the cap


# --------------------------------------------------------------------------- constraints
#
# Plane vectors are complex numbers (x + iy): a turn is one multiplication, a dot product
# is Re(a * conj(b)). This halves the number of array operations, which is what the cost of
# a step with a hundred neighbours is made of.


def _constraints(own_id: int, here: complex, z: float, v_own: complex, others_ids: np.ndarray,
                 others_pos: np.ndarray, others_vel: np.ndarray, obstacles: np.ndarray,
                 params: AvoidanceParams) -> tuple[np.ndarray, np.ndarray]:
    """Half-planes ``Re(v * conj(normal)) >= offset`` that can bind, obstacles first.

    Obstacles come first because the incremental solver fits later constraints into the
    earlier ones, and an obstacle never gives way.
    """
    r_own = params.safety_radius_m + params.margin_m
    groups = [g for g in (_obstacle_terms(here, v_own, obstacles, r_own, params),
                          _neighbour_terms(own_id, here, z, v_own, others_ids, others_pos,
                                           others_vel, r_own, params)) if g is not None]
    if not groups:
        return np.empty(0, complex), np.empty(0)
    rel_p, rel_v, radius, inv_tau, share = (
        np.concatenate(parts) for parts in zip(*groups, strict=True)) if len(groups) > 1 else groups[0]
    normal, u_n = _orca(rel_p, rel_v, radius, inv_tau, params)
    offset = (v_own * normal.conj()).real + share * u_n
    keep = offset > -params.max_speed_mps  # else the whole speed disk already satisfies it
    return normal[keep], offset[keep]


def _obstacle_terms(here: complex, v_own: complex, obstacles: np.ndarray, r_own: float,
                    params: AvoidanceParams) -> _Terms | None:
    """Relative geometry of the static circles reachable within their horizon, or None."""
    obs = np.asarray(obstacles, dtype=float).reshape(-1, 3)
    if obs.shape[0] == 0:
        return None
    rel_p = obs[:, 0] + 1j * obs[:, 1] - here
    radius = np.abs(obs[:, 2]) + r_own
    tau = params.obstacle_time_horizon_s
    near = (np.abs(rel_p) < radius + tau * params.max_speed_mps).nonzero()[0]  # NaN: False
    if near.size == 0:
        return None
    rel_p = rel_p[near]
    rel_p = _nudge_coincident(rel_p, np.abs(rel_p), True)
    k = near.size
    return rel_p, np.full(k, v_own), radius[near], np.full(k, 1.0 / tau), np.ones(k)


def _neighbour_terms(own_id: int, here: complex, z: float, v_own: complex, others_ids: np.ndarray,
                     others_pos: np.ndarray, others_vel: np.ndarray, r_own: float,
                     params: AvoidanceParams) -> _Terms | None:
    """Relative geometry and own share of the same-layer neighbours that could be met in time.

    A neighbour further than the two UAVs can close within the horizon, each at the larger
    of its speed and the cruise speed, cannot matter and is left out before any other work
    (non-finite rows fail the comparisons and go too). Returns None if none is left.
    """
    op = np.asarray(others_pos, dtype=float).reshape(-1, 3)
    if op.shape[0] == 0:
        return None
    ov = np.asarray(others_vel, dtype=float).reshape(-1, 3)
    rel = op - (here.real, here.imag, z)
    sq = rel * rel
    radius = 2.0 * r_own
    vmax, tau = params.max_speed_mps, params.time_horizon_s
    speed = np.sqrt(np.maximum(ov[:, 0] * ov[:, 0] + ov[:, 1] * ov[:, 1], vmax * vmax))
    reach = (radius + tau * vmax) + tau * speed
    near = ((sq[:, 0] + sq[:, 1] < reach * reach)
            & (sq[:, 2] <= params.layer_separation_m ** 2)).nonzero()[0]
    if near.size == 0:
        return None
    rel_p = rel[near, 0] + 1j * rel[near, 1]
    rel_v = v_own - (ov[near, 0] + 1j * ov[near, 1])
    lower = own_id < np.asarray(others_ids).reshape(-1)[near]
    dist = np.abs(rel_p)
    # Overlapping pairs both escape (equal shares); right of way applies only just outside.
    standoff = (dist < radius + params.standoff_gap_m) & (dist > radius)
    share = np.where(standoff, np.where(lower, 0.0, 1.0), 0.5)
    rel_p = _nudge_coincident(rel_p, dist, lower)
    if abs(v_own) < params.standoff_speed_mps and (standoff & lower).any():
        # A stopped UAV with right of way ignores those that must give way, or nobody moves.
        keep = ~(standoff & lower)
        rel_p, rel_v, share = rel_p[keep], rel_v[keep], share[keep]
    k = rel_p.size
    if k == 0:
        return None
    return rel_p, rel_v, np.full(k, radius), np.full(k, 1.0 / tau), share


def _nudge_coincident(rel_p: np.ndarray, dist: np.ndarray, lower: np.ndarray | bool) -> np.ndarray:
    """Give coincident centres a direction to part in: east or west, opposite for a pair."""
    same = dist < 1e-6
    if same.any():
        rel_p = np.where(same, np.where(lower, 1e-6, -1e-6), rel_p)
    return rel_p


def _orca(rel_p: np.ndarray, rel_v: np.ndarray, radius: np.ndarray, inv_tau: np.ndarray,
          params: AvoidanceParams) -> tuple[np.ndarray, np.ndarray]:
    """Outward normal of the truncated VO at the escape point, and ``u . normal``.

    ``u`` is the change of relative velocity that leaves the VO. The escape point is the
    nearest one on a cone leg, or on the cutoff arc turned right by ``keep_right_deg``; an
    overlapping pair instead aims to be apart within ``escape_time_s``. A turned point is
    still on the boundary of the (convex) VO and the normal is the tangent there, so each
    half-plane still excludes the whole VO; past the arc's end the right leg takes over.
    """
    dist = np.abs(rel_p)
    overlap = dist <= radius
    inv_t = np.where(overlap, 1.0 / params.escape_time_s, inv_tau)
    w = rel_v - rel_p * inv_t
    w_len = np.abs(w)
    p_conj_hat = rel_p.conj() / dist
    wp = w * p_conj_hat  # real part: w . p_hat, imaginary part: det(p_hat, w)
    w_dot_p = wp.real
    on_arc = overlap | ((w_dot_p < 0.0) & (w_dot_p * w_dot_p > (radius * w_len / dist) ** 2))
    sin_a = np.minimum(radius / dist, 1.0)
    # (sin a + i cos a) * p_hat is -i * (p_hat turned right by a): the right leg's outward
    # normal; its mirror image, the left leg's, uses the conjugate turn.
    leg_turn = sin_a + 1j * np.sqrt(1.0 - sin_a * sin_a)
    is_left = wp.imag > 0.0
    leg_n = np.where(is_left, leg_turn.conj(), leg_turn) / -p_conj_hat
    tiny = w_len < 1e-12
    unit_w = w / np.where(tiny, 1.0, w_len)
    if tiny.any():
        unit_w = np.where(tiny, -1.0 / p_conj_hat, unit_w)  # no relative motion: straight out
    turned = unit_w * _turn(params.keep_right_deg)
    normal = np.where(on_arc, np.where(overlap, unit_w, turned), leg_n)
    past_end = on_arc & ~overlap & ((turned * p_conj_hat).real > -sin_a)
    if past_end.any():
        normal = np.where(past_end, leg_turn / -p_conj_hat, normal)
    n_conj = normal.conj()
    # Leg tangents pass through the apex of the cone; arc tangents touch the cutoff circle.
    u_n = np.where(~on_arc | past_end, -(rel_v * n_conj).real, radius * inv_t - (w * n_conj).real)
    return normal, u_n


def _turn(degrees: float) -> complex:
    """Unit complex number turning a vector left (counter-clockwise) by ``degrees``."""
    rad = math.radians(degrees)
    return complex(math.cos(rad), math.sin(rad))


# --------------------------------------------------------------------------- linear program


def _solve(normal: np.ndarray, offset: np.ndarray, pref: complex, vmax: float) -> complex:
    """Nearest point to ``pref`` in the speed disk meeting every half-plane, else least-bad.

    Incremental 2-D programme: while the current best point meets the constraints it stays
    optimal; at the first one it breaks, the new optimum lies on that constraint's line.
    """
    v = pref  # kept exactly when nothing binds: hover and orbit setpoints stay exact
    i, k = 0, normal.size
    n_conj = normal.conj()
    while i < k:
        bad = (v * n_conj[i:]).real < offset[i:] - _EPS
        first = int(bad.argmax())
        if not bad[first]:
            return v
        i += first
        step = _on_line(i, normal, offset, pref, vmax)
        if step is None:
            return _least_violation(normal, offset, pref, vmax)
        v = step
        i += 1
    return v


def _on_line(i: int, normal: np.ndarray, offset: np.ndarray, pref: complex, vmax: float) -> complex | None:
    """Best point on line ``i`` inside the disk and constraints ``0..i-1``; None if empty."""
    n, b = complex(normal[i]), float(offset[i])
    if abs(b) > vmax:
        return None
    origin, along = b * n, n * 1j  # the line is origin + t * along, origin ⟂ along
    half = math.sqrt(vmax * vmax - b * b)
    lo, hi = -half, half
    if i:
        denom = (along * normal[:i].conj()).real
        numer = offset[:i] - (origin * normal[:i].conj()).real
        flat = np.abs(denom) < 1e-12
        if (flat & (numer > _EPS)).any():
            return None  # parallel and wholly on the forbidden side
        t = numer / np.where(flat, 1.0, denom)
        up, down = (denom > 0.0) & ~flat, (denom < 0.0) & ~flat
        if up.any():
            lo = max(lo, float(t[up].max()))
        if down.any():
            hi = min(hi, float(t[down].min()))
        if lo > hi + 1e-9:
            return None
    t_best = min(max(((pref - origin) * along.conjugate()).real, lo), hi)
    return origin + t_best * along


# Search patterns of the fallback, for a unit speed disk: rings, then a 5 x 5 square.
_RINGS = (np.array([1.0, 2.0, 3.0])[:, None] / 3.0
          * np.exp(1j * np.linspace(0.0, 2.0 * math.pi, 16, endpoint=False))).ravel()
_SQUARE = (np.linspace(-1.0, 1.0, 5)[:, None] + 1j * np.linspace(-1.0, 1.0, 5)[None, :]).ravel()


def _least_violation(normal: np.ndarray, offset: np.ndarray, pref: complex, vmax: float) -> complex:
    """Velocity in the disk whose worst constraint is broken least, when none meets them all.

    A deterministic coarse-to-fine search: rings over the whole disk, then two finer squares
    around the best point so far. Ties go to the point nearer the desired velocity.
    """
    best = _best_candidate(np.concatenate(((0.0, pref), vmax * _RINGS)), normal, offset, pref)
    for scale in (0.2 * vmax, 0.05 * vmax):
        cand = np.concatenate(((best,), best + scale * _SQUARE))
        size = np.abs(cand)
        cand = np.where(size > vmax, cand * (vmax / np.maximum(size, 1e-300)), cand)
        best = _best_candidate(cand, normal, offset, pref)
    return best


def _best_candidate(cand: np.ndarray, normal: np.ndarray, offset: np.ndarray, pref: complex) -> complex:
    """The candidate with the largest worst-case slack, nearer to ``pref`` on a tie."""
    slack = (cand[:, None] * normal.conj()[None, :]).real - offset[None, :]
    score = slack.min(axis=1) - 1e-6 * np.abs(cand - pref)
    return complex(cand[int(np.argmax(score))])


# --------------------------------------------------------------------------- few constraints
#
# The same construction, one constraint at a time in plain complex numbers, for the common
# case of a handful of neighbours. Each function mirrors its vectorized namesake above.


def _constraints_few(own_id: int, here: complex, z: float, v_own: complex, others_ids: Rows,
                     others_pos: Rows, others_vel: Rows, obstacles: Rows,
                     params: AvoidanceParams) -> tuple[list[complex], list[float]]:
    """``_constraints`` for a few inputs: the binding half-planes as lists, obstacles first."""
    r_own = params.safety_radius_m + params.margin_m
    vmax = params.max_speed_mps
    normals: list[complex] = []
    offsets: list[float] = []
    for rel_p, rel_v, radius, inv_tau, share in _terms_few(own_id, here, z, v_own, others_ids, others_pos,
                                                           others_vel, obstacles, r_own, params):
        normal, u_n = _orca_one(rel_p, rel_v, radius, inv_tau, params)
        offset = (v_own * normal.conjugate()).real + share * u_n
        if offset > -vmax:
            normals.append(normal)
            offsets.append(offset)
    return normals, offsets


def _terms_few(own_id: int, here: complex, z: float, v_own: complex, others_ids: Rows,
               others_pos: Rows, others_vel: Rows, obstacles: Rows, r_own: float,
               params: AvoidanceParams) -> list[tuple[complex, complex, float, float, float]]:
    """``_obstacle_terms`` then ``_neighbour_terms``, one input at a time."""
    vmax = params.max_speed_mps
    terms = []
    tau = params.obstacle_time_horizon_s
    for ox, oy, orad in _rows(obstacles, 3):
        rel_p = complex(ox - here.real, oy - here.imag)
        radius = abs(orad) + r_own
        dist = abs(rel_p)
        if dist < radius + tau * vmax:  # NaN: False
            terms.append((rel_p if dist >= 1e-6 else 1e-6 + 0j, v_own, radius, 1.0 / tau, 1.0))
    radius, tau = 2.0 * r_own, params.time_horizon_s
    near_r, layer2 = radius + tau * vmax, params.layer_separation_m ** 2
    stopped = abs(v_own) < params.standoff_speed_mps
    for uav, (x, y, oz), (vx, vy, _vz) in zip(_rows(others_ids, 1), _rows(others_pos, 3), _rows(others_vel, 3), strict=True):
        rx, ry, rz = x - here.real, y - here.imag, oz - z
        reach = near_r + tau * math.sqrt(max(vx * vx + vy * vy, vmax * vmax))
        if not (rx * rx + ry * ry < reach * reach and rz * rz <= layer2):
            continue
        rel_p = complex(rx, ry)
        lower = own_id < uav
        dist = abs(rel_p)
        standoff = radius < dist < radius + params.standoff_gap_m
        if standoff and lower and stopped:
            continue  # a stopped UAV with right of way ignores those that must give way
        share = (0.0 if lower else 1.0) if standoff else 0.5
        if dist < 1e-6:
            rel_p = complex(1e-6 if lower else -1e-6)
        terms.append((rel_p, v_own - complex(vx, vy), radius, 1.0 / tau, share))
    return terms


def _rows(values: Rows, width: int) -> Sequence[Any]:
    """Rows of an array as lists of Python numbers (plain sequences pass through)."""
    if isinstance(values, np.ndarray):
        rows: list[Any] = values.reshape(-1, width).tolist() if width > 1 else values.reshape(-1).tolist()
        return rows
    return values


def _orca_one(rel_p: complex, rel_v: complex, radius: float, inv_tau: float,
              params: AvoidanceParams) -> tuple[complex, float]:
    """``_orca`` for one constraint: the outward normal at the escape point and ``u . normal``."""
    dist = abs(rel_p)
    overlap = dist <= radius
    inv_t = 1.0 / params.escape_time_s if overlap else inv_tau
    w = rel_v - rel_p * inv_t
    w_len = abs(w)
    p_conj_hat = rel_p.conjugate() / dist
    wp = w * p_conj_hat
    on_arc = overlap or (wp.real < 0.0 and wp.real * wp.real > (radius * w_len / dist) ** 2)
    sin_a = min(radius / dist, 1.0)
    leg_turn = complex(sin_a, math.sqrt(1.0 - sin_a * sin_a))
    if not on_arc:
        normal = (leg_turn.conjugate() if wp.imag > 0.0 else leg_turn) / -p_conj_hat
        return normal, -(rel_v * normal.conjugate()).real
    unit_w = -1.0 / p_conj_hat if w_len < 1e-12 else w / w_len
    if overlap:
        normal = unit_w
    else:
        normal = unit_w * _turn(params.keep_right_deg)
        if (normal * p_conj_hat).real > -sin_a:  # past the arc's end: the right leg
            normal = leg_turn / -p_conj_hat
            return normal, -(rel_v * normal.conjugate()).real
    return normal, radius * inv_t - (w * normal.conjugate()).real


def _solve_few(normal: list[complex], offset: list[float], pref: complex, vmax: float) -> complex:
    """``_solve`` over lists."""
    v = pref
    for i, (n, b) in enumerate(zip(normal, offset, strict=True)):
        if (v * n.conjugate()).real >= b - _EPS:
            continue
        step = _on_line_few(i, normal, offset, pref, vmax)
        if step is None:
            return _least_violation(np.array(normal, complex), np.array(offset), pref, vmax)
        v = step
    return v


def _on_line_few(i: int, normal: list[complex], offset: list[float], pref: complex, vmax: float) -> complex | None:
    """``_on_line`` over lists."""
    n, b = normal[i], offset[i]
    if abs(b) > vmax:
        return None
    origin, along = b * n, n * 1j
    half = math.sqrt(vmax * vmax - b * b)
    lo, hi = -half, half
    for m, c in zip(normal[:i], offset[:i], strict=True):
        m_conj = m.conjugate()
        denom = (along * m_conj).real
        numer = c - (origin * m_conj).real
        if abs(denom) < 1e-12:
            if numer > _EPS:
                return None  # parallel and wholly on the forbidden side
        elif denom > 0.0:
            lo = max(lo, numer / denom)
        else:
            hi = min(hi, numer / denom)
    if lo > hi + 1e-9:
        return None
    t_best = min(max(((pref - origin) * along.conjugate()).real, lo), hi)
    return origin + t_best * along
