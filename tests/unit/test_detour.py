"""The way round static obstacles (agent.protocol.detour), flown in a kinematic loop.

Every 0.1 s the UAV wants the velocity toward its goal, ORCA (``choose_velocity``) answers,
the detour rule may turn the wanted velocity to a tangent, ORCA answers again, and the
position moves by the answer. The loop has no acceleration limit, so any clearance lost
is the rule's, not the airframe's. Both ORCA paths (plain floats, numpy) are flown.
"""
from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from unittest import mock

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from agent.protocol import avoidance
from agent.protocol.avoidance import AvoidanceParams, choose_velocity
from agent.protocol.detour import LEFT, NO_DETOUR, RIGHT, DetourParams, detour

PARAMS = AvoidanceParams()
TUNING = DetourParams()
DT = 0.1
CRUISE = 5.0
ARRIVED_M = 2.0
CLEARANCE = PARAMS.safety_radius_m  # promised beyond an obstacle row's radius (ORCA keeps + margin)
OWN = PARAMS.safety_radius_m + PARAMS.margin_m

# Seen in a virtual run: keep-out columns of silent UAVs, radius 3 m + 15 m safety radius.
NOTCH = ((-3.2, -33.9), (-80.0, -40.0), [(-26.7, -4.9, 18.0), (-40.0, -40.0, 18.0)])
CORNER = ((-43.4, -46.8), (-160.0, -40.0), [(-80.0, -40.0, 18.0), (-40.5, -10.9, 18.0)])


@dataclass
class Flight:
    reached: bool
    duration_s: float
    min_clearance: float  # smallest (distance to centre - obstacle radius) over the flight
    sides: list[int] = field(default_factory=list)  # the side after each step
    path: list[tuple[float, float]] = field(default_factory=list)


def wanted(p: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Cruise toward the goal, braking to stop on it (as tests/unit/test_avoidance.py)."""
    delta = goal - p
    dist = float(np.hypot(*delta))
    if dist < 1e-9:
        return np.zeros(2)
    return delta / dist * min(CRUISE, math.sqrt(2.0 * 1.5 * dist), dist)


def fly(start, goal, obstacles, t_max: float = 120.0, use_detour: bool = True) -> Flight:
    obs = np.asarray(obstacles, dtype=float).reshape(-1, 3)
    p, g, v = np.array(start, dtype=float), np.array(goal, dtype=float), np.zeros(2)
    side, t = NO_DETOUR, 0.0
    flight = Flight(False, 0.0, _clearance(p, obs))
    while t < t_max:
        if math.hypot(*(g - p)) < ARRIVED_M:
            flight.reached = True
            break
        want = wanted(p, g)
        here, moving = (p[0], p[1], 41.0), (v[0], v[1], 0.0)
        out = choose_velocity(514, here, moving, want, [], [], [], obs, PARAMS)
        if use_detour:
            turn = detour(p, g, want, out, obs, PARAMS, side)
            side = turn.side
            if turn.desired != (want[0], want[1]):
                out = choose_velocity(514, here, moving, turn.desired, [], [], [], obs, PARAMS)
        v = np.array(out, dtype=float)
        p = p + v * DT
        t += DT
        flight.min_clearance = min(flight.min_clearance, _clearance(p, obs))
        flight.sides.append(side)
        flight.path.append((float(p[0]), float(p[1])))
    flight.duration_s = t
    return flight


def _clearance(p: np.ndarray, obs: np.ndarray) -> float:
    if len(obs) == 0:
        return math.inf
    return float(np.min(np.hypot(obs[:, 0] - p[0], obs[:, 1] - p[1]) - obs[:, 2]))


@contextmanager
def orca_path(name: str) -> Iterator[None]:
    """Run ORCA on its plain-float path ("few") or its numpy path ("numpy")."""
    if name == "numpy":
        with mock.patch.object(avoidance, "FEW", -1):
            yield
    else:
        yield


# ------------------------------------------------------------------------ the stalls seen


@pytest.mark.parametrize("path", ["few", "numpy"])
@pytest.mark.parametrize("scene", [NOTCH, CORNER], ids=["notch", "corner"])
def test_detour_reaches_the_goal_behind_two_columns(scene, path):
    """ORCA alone finds a stop the nearest safe velocity and hovers; the detour goes round."""
    start, goal, obs = scene
    with orca_path(path):
        stalled = fly(start, goal, obs, t_max=60.0, use_detour=False)
        flight = fly(start, goal, obs)
    assert not stalled.reached and math.dist(stalled.path[-1], start) < 1.0
    assert flight.reached, f"stopped at {flight.path[-1]}"
    assert flight.duration_s < 60.0  # the way round is ~120 m at 5 m/s
    assert flight.min_clearance >= CLEARANCE
    # Round the south of the column at (-40, -40) or (-80, -40): the columns' clearances
    # overlap, so the way between them is closed.
    assert min(y for _x, y in flight.path) < -40.0 - OWN - 18.0


@pytest.mark.parametrize("scene", [NOTCH, CORNER], ids=["notch", "corner"])
def test_both_orca_paths_fly_the_same_detour(scene):
    start, goal, obs = scene
    with orca_path("few"):
        few = fly(start, goal, obs)
    with orca_path("numpy"):
        vectorized = fly(start, goal, obs)
    assert few.sides == vectorized.sides
    np.testing.assert_allclose(few.path, vectorized.path, rtol=0.0, atol=1e-6)


@pytest.mark.parametrize("scene", [NOTCH, CORNER], ids=["notch", "corner"])
def test_the_side_is_taken_once_and_kept_until_the_goal_is_visible(scene):
    """No dithering: one side from the stall until the goal shows, then none."""
    start, goal, obs = scene
    flight = fly(start, goal, obs)
    changes = [s for k, s in enumerate(flight.sides) if k == 0 or s != flight.sides[k - 1]]
    assert changes == [LEFT, NO_DETOUR]  # heading west, the south side is the left


# ------------------------------------------------------------------------ single calls


def _turn(pos, goal, obstacles, chosen=(0.0, 0.0), side=NO_DETOUR, desired=None):
    desired = wanted(np.array(pos, float), np.array(goal, float)) if desired is None else desired
    return detour(pos, goal, desired, chosen, np.asarray(obstacles, dtype=float).reshape(-1, 3), PARAMS, side)


def test_nothing_changes_while_the_goal_is_visible():
    goal, obs = (200.0, 0.0), [(100.0, 60.0, 10.0)]  # beside the way, its clearance 28 m
    turn = _turn((0.0, 0.0), goal, obs)
    assert turn.side == NO_DETOUR and turn.desired == (5.0, 0.0)


def test_a_uav_orca_gets_round_is_left_alone():
    """Blocked, but ORCA's answer is not a stall: the wanted velocity is not touched."""
    turn = _turn((0.0, 0.0), (200.0, 0.0), [(60.0, 0.0, 10.0)], chosen=(4.0, -1.0))
    assert turn.side == NO_DETOUR and turn.desired == (5.0, 0.0)


def test_a_stalled_uav_aims_along_the_tangent_slack_outside_the_clearance():
    turn = _turn((0.0, 0.0), (200.0, 0.0), [(60.0, 0.0, 10.0)])
    rho = 10.0 + OWN + TUNING.slack_m
    heading = math.atan2(turn.desired[1], turn.desired[0])
    assert turn.side == RIGHT  # straight at the centre: a tie goes right
    assert heading == pytest.approx(-math.asin(rho / 60.0), abs=1e-9)
    assert math.hypot(*turn.desired) == pytest.approx(CRUISE)


def test_the_side_with_the_shorter_way_round_is_taken():
    """The way passes the centre 5 m to its south: round the south is shorter."""
    south = _turn((0.0, -5.0), (200.0, -5.0), [(100.0, 0.0, 20.0)], chosen=(0.0, 0.0))
    assert south.side == RIGHT and south.desired[1] < 0.0  # heading east, right is south
    north = _turn((0.0, 5.0), (200.0, 5.0), [(100.0, 0.0, 20.0)])
    assert north.side == LEFT and north.desired[1] > 0.0


def test_a_kept_side_is_kept_even_where_the_other_is_shorter():
    turn = _turn((0.0, 5.0), (200.0, 5.0), [(100.0, 0.0, 20.0)], chosen=(5.0, 0.0), side=RIGHT)
    assert turn.side == RIGHT and turn.desired[1] < 0.0


def test_a_chain_is_gone_round_as_one_obstacle():
    """Three discs across the way whose clearances overlap: the aim clears the outer one."""
    obs = [(100.0, -40.0, 10.0), (100.0, 0.0, 10.0), (100.0, 40.0, 10.0)]
    turn = _turn((0.0, 0.0), (200.0, 0.0), obs)
    end = obs[0] if turn.side == RIGHT else obs[2]
    heading = math.atan2(turn.desired[1], turn.desired[0])
    to_end = math.atan2(end[1], end[0])
    rho = end[2] + OWN + TUNING.slack_m
    assert abs(heading - to_end) == pytest.approx(math.asin(rho / math.hypot(end[0], end[1])), abs=1e-9)


def test_a_gap_wider_than_the_clearances_is_flown_through():
    """Two discs 4 m apart beyond both clearances: straight through, no detour."""
    half = 10.0 + OWN + 2.0
    obs = [(100.0, half, 10.0), (100.0, -half, 10.0)]
    flight = fly((0.0, 0.0), (200.0, 0.0), obs)
    assert flight.reached and set(flight.sides) == {NO_DETOUR}
    assert max(abs(y) for _x, y in flight.path) < 1e-9
    assert flight.min_clearance >= CLEARANCE


def test_a_goal_inside_a_clearance_gets_no_detour():
    turn = _turn((0.0, 0.0), (100.0, 0.0), [(110.0, 0.0, 10.0)])
    assert turn.side == NO_DETOUR and turn.desired == (5.0, 0.0)


def test_an_enclosed_uav_gets_no_detour():
    """Eight discs in a ring whose clearances overlap: no way out, the UAV holds."""
    ring = [(60.0 * math.cos(k * math.pi / 4), 60.0 * math.sin(k * math.pi / 4), 10.0) for k in range(8)]
    turn = _turn((0.0, 0.0), (200.0, 0.0), ring)
    assert turn.side == NO_DETOUR and turn.desired == (5.0, 0.0)
    enclosed_goal = _turn((-200.0, 0.0), (0.0, 0.0), ring)
    assert enclosed_goal.side == NO_DETOUR


def test_the_same_inputs_give_the_same_answer_and_are_not_modified():
    pos, goal = np.array([-3.2, -33.9]), np.array([-80.0, -40.0])
    obs = np.array(NOTCH[2])
    copies = pos.copy(), goal.copy(), obs.copy()
    answers = {_turn(pos, goal, obs) for _ in range(3)}
    assert len(answers) == 1
    for before, after in zip(copies, (pos, goal, obs), strict=True):
        assert np.array_equal(before, after)


# ------------------------------------------------------------------------ property


def way_exists(start, goal, obstacles, step: float = 1.0) -> bool:
    """A way on a 1 m grid that stays ``slack_m`` outside every clearance (a breadth-first search).

    The rule's own claim, that it reaches every goal such a way leads to, checked against a
    method that shares nothing with it.
    """
    obs = np.asarray(obstacles, dtype=float)
    reach = float(np.max(obs[:, 2])) + OWN + 10.0
    lo = np.minimum(np.min(obs[:, :2], axis=0), np.minimum(start, goal)) - reach
    hi = np.maximum(np.max(obs[:, :2], axis=0), np.maximum(start, goal)) + reach
    n = np.ceil((hi - lo) / step).astype(int) + 1
    xs, ys = np.meshgrid(lo[0] + step * np.arange(n[0]), lo[1] + step * np.arange(n[1]), indexing="ij")
    free = np.ones(xs.shape, dtype=bool)
    for ox, oy, r in obs:
        free &= np.hypot(xs - ox, ys - oy) >= r + OWN + TUNING.slack_m
    a = tuple(np.round((np.asarray(start) - lo) / step).astype(int))
    b = tuple(np.round((np.asarray(goal) - lo) / step).astype(int))
    if not (free[a] and free[b]):
        return False
    seen = np.zeros_like(free)
    seen[a] = True
    todo = deque([a])
    while todo:
        i, j = todo.popleft()
        if (i, j) == b:
            return True
        for k, m in ((i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)):
            if 0 <= k < n[0] and 0 <= m < n[1] and free[k, m] and not seen[k, m]:
                seen[k, m] = True
                todo.append((k, m))
    return False


@st.composite
def obstacle_fields(draw):
    """Up to seven discs between a start to the west and a goal to the east, often touching."""
    m = draw(st.integers(1, 7))
    discs = [(draw(st.floats(-60.0, 60.0)), draw(st.floats(-60.0, 60.0)), draw(st.floats(0.0, 25.0)))
             for _ in range(m)]
    start = (draw(st.floats(-150.0, -100.0)), draw(st.floats(-80.0, 80.0)))
    goal = (draw(st.floats(100.0, 150.0)), draw(st.floats(-80.0, 80.0)))
    return start, goal, discs


@pytest.mark.slow(40)
@settings(max_examples=max(10, settings.default.max_examples // 4), deadline=None,
          suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow])
@given(obstacle_fields())
# Found by this property: a UAV stopped in a 1.45 m slot between two chains, and one led
# into a 0.46 m slot whose straight way through counted as open.
@example(((-110.0, 44.0), (100.0, 0.0),
          [(0.0, -52.0, 0.0), (-52.0, -21.0, 22.25), (-2.0, 45.5, 23.5), (0.0, 14.0, 0.0), (0.0, 14.0, 0.0)]))
@example(((-100.0, 0.0), (104.0, 54.0), [(15.5, 8.0, 0.0), (0.0, 41.0, 0.0)]))
def test_random_obstacles_the_goal_is_reached_where_a_way_exists(scene):
    start, goal, obs = scene
    exists = way_exists(start, goal, obs)
    assume(exists or all(math.dist(p, o[:2]) > o[2] + OWN + TUNING.slack_m for p in (start, goal) for o in obs))
    flight = fly(start, goal, obs, t_max=240.0)
    assert flight.min_clearance >= CLEARANCE
    if exists:
        assert flight.reached, f"stopped at {flight.path[-1]}"
        kept = [s for k, s in enumerate(flight.sides) if k == 0 or s != flight.sides[k - 1]]
        assert len(kept) <= 8, f"the side changed {len(kept)} times"  # one per chain gone round


finite = st.floats(-400.0, 400.0, allow_nan=False)
anything = st.floats(allow_nan=True, allow_infinity=True)


@settings(deadline=None)
@given(st.tuples(finite, finite), st.tuples(finite, finite), st.tuples(finite, finite),
       st.lists(st.tuples(st.one_of(finite, anything), finite, st.floats(0.0, 60.0)), max_size=6),
       st.sampled_from([NO_DETOUR, LEFT, RIGHT]))
def test_any_input_gives_a_flyable_answer(pos, goal, desired, obstacles, side):
    """Never faster than wanted, finite, a known side; a non-finite obstacle row is ignored."""
    turn = detour(pos, goal, desired, (0.0, 0.0), obstacles, PARAMS, side)
    assert turn.side in (NO_DETOUR, LEFT, RIGHT)
    assert all(math.isfinite(c) for c in turn.desired)
    assert math.hypot(*turn.desired) <= math.hypot(*desired) * (1.0 + 1e-12) + 1e-12
