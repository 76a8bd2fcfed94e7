"""Behaviour of agent.avoidance.choose_velocity, flown in virtual time.

Each scenario moves simulated UAVs with the shared vehicle model (sitl.model.step, with its
2.5 m/s² acceleration limit) at the protocol's 0.2 s control period. Every step each UAV
asks for the velocity toward its goal, lets the avoidance choose, and flies the answer.
Separation is asserted at every step with no numeric slack: the module keeps a slightly
larger internal radius (safety + margin) precisely so that 2 x 15 m holds for the real
airframe, acceleration lag included.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from unittest import mock

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.protocol import avoidance
from agent.protocol.avoidance import AvoidanceParams, choose_velocity
from sitl import model

PARAMS = AvoidanceParams()
DT = 0.2  # ProtocolConfig.control_period_s
CRUISE = 5.0
ARRIVED_M = 2.0
MIN_SEPARATION = 2 * PARAMS.safety_radius_m  # 30 m, asserted exactly
NO_OBSTACLES = np.zeros((0, 3))


@dataclass
class Uav:
    """A simulated UAV: its vehicle state and the waypoints it flies in turn."""

    uav_id: int
    state: model.State
    waypoints: list[tuple[float, float]]
    loop: bool = False  # patrol: start over after the last waypoint
    leg: int = 0
    arrivals: list[float] = field(default_factory=list)

    @property
    def goal(self) -> np.ndarray:
        return np.array(self.waypoints[self.leg % len(self.waypoints)], dtype=float)

    @property
    def done(self) -> bool:
        return not self.loop and self.leg >= len(self.waypoints)


def make(uav_id: int, x: float, y: float, waypoints, z: float = 60.0, loop: bool = False) -> Uav:
    return Uav(uav_id, model.State(x=x, y=y, z=z), list(waypoints), loop)


def desired_toward(state: model.State, goal: np.ndarray) -> np.ndarray:
    """Cruise toward the goal, braking so as to stop on it (v² = 2·a·d, and 1/s near it)."""
    delta = goal - np.array([state.x, state.y])
    dist = float(np.hypot(*delta))
    if dist < 1e-9:
        return np.zeros(2)
    speed = min(CRUISE, math.sqrt(2.0 * 1.5 * dist), dist)
    return delta / dist * speed


@dataclass
class Flight:
    """What a simulation run measured."""

    min_separation: float  # smallest horizontal distance of any same-layer pair
    min_obstacle_clearance: float  # smallest (distance to centre - obstacle radius)
    duration_s: float
    all_done: bool


def fly(uavs: list[Uav], obstacles: np.ndarray = NO_OBSTACLES, t_max: float = 180.0,
        stop_when_done: bool = True, on_step=None) -> Flight:
    """Fly the swarm in virtual time until every non-patrolling UAV is home or ``t_max``."""
    min_sep = min_clear = math.inf
    t = 0.0
    ids = np.array([u.uav_id for u in uavs])
    while t < t_max:
        pos = np.array([[u.state.x, u.state.y, u.state.z] for u in uavs])
        vel = np.array([[u.state.vx, u.state.vy, u.state.vz] for u in uavs])
        commands = []
        for i, u in enumerate(uavs):
            others = np.arange(len(uavs)) != i
            want = desired_toward(u.state, u.goal) if not u.done else np.zeros(2)
            v = choose_velocity(u.uav_id, pos[i], vel[i], want, ids[others], pos[others],
                                vel[others], obstacles, PARAMS)
            if on_step is not None:
                on_step(u, want, v)
            commands.append(v)
        for u, v in zip(uavs, commands, strict=True):
            u.state = model.step(u.state, model.velocity(float(v[0]), float(v[1]), 0.0), DT)
        t += DT
        min_sep = min(min_sep, _min_same_layer_distance(uavs))
        min_clear = min(min_clear, _min_obstacle_clearance(uavs, obstacles))
        for u in uavs:
            if not u.done and np.hypot(u.state.x - u.goal[0], u.state.y - u.goal[1]) < ARRIVED_M:
                u.arrivals.append(t)
                u.leg += 1
        if stop_when_done and all(u.done or u.loop for u in uavs):
            break
    return Flight(min_sep, min_clear, t, all(u.done or u.loop for u in uavs))


def _min_same_layer_distance(uavs: list[Uav]) -> float:
    best = math.inf
    for i, a in enumerate(uavs):
        for b in uavs[i + 1:]:
            if abs(a.state.z - b.state.z) <= PARAMS.layer_separation_m:
                best = min(best, math.hypot(a.state.x - b.state.x, a.state.y - b.state.y))
    return best


def _min_obstacle_clearance(uavs: list[Uav], obstacles: np.ndarray) -> float:
    best = math.inf
    for u in uavs:
        for ox, oy, r in obstacles:
            best = min(best, math.hypot(u.state.x - ox, u.state.y - oy) - r)
    return best


# ------------------------------------------------------------------------ scenarios


def test_head_on_pair_passes_with_separation():
    uavs = [make(514, 0.0, 0.0, [(200.0, 0.0)]), make(515, 200.0, 0.0, [(0.0, 0.0)])]
    flight = fly(uavs, t_max=120.0)
    assert flight.all_done, "an exactly head-on pair must not stall nose to nose"
    assert flight.min_separation >= MIN_SEPARATION


def test_head_on_pair_turns_to_each_own_right():
    """Reciprocity: the two swerve in opposite world directions, each to its own right."""
    a = choose_velocity(514, np.array([0.0, 0.0, 60.0]), np.array([5.0, 0.0, 0.0]), np.array([5.0, 0.0]),
                        np.array([515]), np.array([[80.0, 0.0, 60.0]]), np.array([[-5.0, 0.0, 0.0]]),
                        NO_OBSTACLES, PARAMS)
    b = choose_velocity(515, np.array([80.0, 0.0, 60.0]), np.array([-5.0, 0.0, 0.0]), np.array([-5.0, 0.0]),
                        np.array([514]), np.array([[0.0, 0.0, 60.0]]), np.array([[5.0, 0.0, 0.0]]),
                        NO_OBSTACLES, PARAMS)
    assert a[1] < -0.1  # heading east, right is south
    assert b[1] > 0.1  # heading west, right is north
    np.testing.assert_allclose(a, -b, atol=1e-9)  # mirror images: equal shares


def test_crossing_pair_at_right_angles():
    uavs = [make(514, 0.0, -150.0, [(0.0, 150.0)]), make(515, -150.0, 0.0, [(150.0, 0.0)])]
    flight = fly(uavs, t_max=150.0)
    assert flight.all_done
    assert flight.min_separation >= MIN_SEPARATION


def test_eight_uavs_swap_to_antipodal_points_through_the_centre():
    radius = 120.0
    uavs = []
    for k in range(8):
        a = 2.0 * math.pi * k / 8
        x, y = radius * math.cos(a), radius * math.sin(a)
        uavs.append(make(514 + k, x, y, [(-x, -y)]))
    flight = fly(uavs, t_max=240.0)
    assert flight.all_done, "no deadlock in the symmetric swap"
    assert flight.min_separation >= MIN_SEPARATION


def test_flies_around_a_static_obstacle_to_a_goal_behind_it():
    obstacles = np.array([[100.0, 0.0, 25.0]])
    uavs = [make(514, 0.0, 0.0, [(200.0, 0.0)])]  # the straight line runs through the centre
    flight = fly(uavs, obstacles, t_max=150.0)
    assert flight.all_done, "must not stop in front of the obstacle"
    assert flight.min_obstacle_clearance >= PARAMS.safety_radius_m


def test_pair_crossing_between_two_obstacles():
    obstacles = np.array([[100.0, 40.0, 10.0], [100.0, -40.0, 10.0], [100.0, 100.0, 15.0]])
    uavs = [make(514, 0.0, 0.0, [(200.0, 0.0)]), make(515, 200.0, 10.0, [(0.0, 10.0)])]
    flight = fly(uavs, obstacles, t_max=240.0)
    assert flight.all_done
    assert flight.min_separation >= MIN_SEPARATION
    assert flight.min_obstacle_clearance >= PARAMS.safety_radius_m


def test_replacement_flight_crosses_a_patrol_route():
    patrol = make(514, -120.0, 0.0, [(120.0, 0.0), (-120.0, 0.0)], loop=True)
    replacement = make(520, 0.0, -160.0, [(0.0, 160.0)])
    flight = fly([patrol, replacement], t_max=200.0, stop_when_done=False)
    assert replacement.done and replacement.arrivals[0] < 120.0
    assert len(patrol.arrivals) >= 3, "the patrol keeps shuttling"
    assert flight.min_separation >= MIN_SEPARATION


def test_lower_id_keeps_right_of_way_when_goals_conflict():
    """Goals 20 m apart cannot both be held; the lower ID gets its own, the other gives way."""
    low = make(514, 0.0, 0.0, [(60.0, 0.0)])
    high = make(515, 100.0, 0.0, [(40.0, 0.0)])
    flight = fly([low, high], t_max=150.0, stop_when_done=False)
    assert low.arrivals and low.arrivals[0] < 120.0
    assert math.hypot(low.state.x - 60.0, low.state.y) < ARRIVED_M
    assert flight.min_separation >= MIN_SEPARATION


def test_uav_hovering_on_its_goal_lets_a_crossing_uav_through():
    hover = make(514, 0.0, 0.0, [(0.0, 0.0)])
    transit = make(515, -150.0, 0.0, [(150.0, 0.0)])
    flight = fly([hover, transit], t_max=150.0)
    assert flight.all_done
    assert flight.min_separation >= MIN_SEPARATION


def test_uavs_on_different_layers_pass_straight_over_each_other():
    low = make(514, 0.0, 0.0, [(200.0, 0.0)], z=60.0)
    high = make(515, 200.0, 0.0, [(0.0, 0.0)], z=75.0)  # at the safe altitude
    changed = []

    def record(_u, want, v):
        changed.append(not np.array_equal(want, v))

    fly([low, high], t_max=120.0, on_step=record)
    assert low.done and high.done
    assert not any(changed), "a UAV on another layer is not an obstacle"
    assert abs(low.state.y) < 1e-9 and abs(high.state.y) < 1e-9


# ------------------------------------------------------------------------ single calls


def _call(desired, others_pos=None, others_vel=None, ids=None, obstacles=NO_OBSTACLES,
          pos=(0.0, 0.0, 60.0), vel=(0.0, 0.0, 0.0), own_id=514):
    others_pos = np.zeros((0, 3)) if others_pos is None else np.asarray(others_pos, dtype=float)
    others_vel = np.zeros_like(others_pos) if others_vel is None else np.asarray(others_vel, dtype=float)
    ids = np.arange(515, 515 + len(others_pos)) if ids is None else np.asarray(ids)
    return choose_velocity(own_id, np.asarray(pos, dtype=float), np.asarray(vel, dtype=float),
                           np.asarray(desired, dtype=float), ids, others_pos, others_vel,
                           np.asarray(obstacles, dtype=float), PARAMS)


@pytest.mark.parametrize("desired", [(0.0, 0.0), (3.0, -4.0), (0.123456789, 1.0 / 3.0), (-1e-7, 2e-9)])
def test_desired_returned_exactly_when_nobody_is_near(desired):
    far = [[800.0, 0.0, 60.0], [0.0, -900.0, 62.0], [30.0, 0.0, 90.0]]  # far, or other layer
    out = _call(desired, far, [[-5.0, 0.0, 0.0], [0.0, 5.0, 0.0], [0.0, 0.0, 0.0]],
                obstacles=[[500.0, 500.0, 40.0]], vel=(*desired, 0.0))
    assert np.array_equal(out, np.asarray(desired))
    assert np.array_equal(_call(desired), np.asarray(desired))


def test_orbit_setpoint_unchanged_beside_a_parallel_neighbour():
    """A neighbour flying alongside, clear of the protected radius, is no reason to deviate."""
    out = _call((0.0, 4.0), [[60.0, 0.0, 60.0]], [[0.0, 4.0, 0.0]], vel=(0.0, 4.0, 0.0))
    assert np.array_equal(out, np.array([0.0, 4.0]))


def test_desired_above_cruise_is_capped():
    out = _call((30.0, 40.0))
    assert math.hypot(*out) <= PARAMS.max_speed_mps
    np.testing.assert_allclose(out / np.linalg.norm(out), [0.6, 0.8])


def test_overlapping_pair_escapes_outward():
    out = _call((0.0, 0.0), [[10.0, 0.0, 60.0]])  # 10 m apart, 30 m required
    assert out[0] < -0.5  # away from the neighbour to the east


@pytest.mark.parametrize("desired", [(0.0, 0.0), (5.0, 0.0)])
def test_coincident_uavs_part_in_opposite_directions(desired):
    here = [[0.0, 0.0, 60.0]]
    a = _call(desired, here, ids=[515], own_id=514)
    b = _call(desired, here, ids=[514], own_id=515)
    assert np.all(np.isfinite(a)) and np.all(np.isfinite(b))
    assert a[0] * b[0] < 0.0


def test_inside_an_obstacle_escapes_outward():
    out = _call((0.0, 0.0), obstacles=[[5.0, 0.0, 20.0]])
    assert out[0] < -0.5
    centre = _call((0.0, 0.0), obstacles=[[0.0, 0.0, 20.0]])
    assert np.all(np.isfinite(centre)) and np.linalg.norm(centre) > 0.5


def test_inputs_are_not_modified():
    pos, vel = np.array([0.0, 0.0, 60.0]), np.array([1.0, 0.0, 0.0])
    op, ov = np.array([[40.0, 0.0, 60.0]]), np.array([[-3.0, 0.0, 0.0]])
    obs = np.array([[0.0, 50.0, 10.0]])
    copies = [a.copy() for a in (pos, vel, op, ov, obs)]
    choose_velocity(514, pos, vel, np.array([5.0, 0.0]), np.array([515]), op, ov, obs, PARAMS)
    for before, after in zip(copies, (pos, vel, op, ov, obs), strict=True):
        assert np.array_equal(before, after)


# ------------------------------------------------------------------------ property

coord = st.floats(-400.0, 400.0, allow_nan=False)
speed = st.floats(-12.0, 12.0, allow_nan=False)
height = st.floats(50.0, 85.0, allow_nan=False)


@st.composite
def situations(draw):
    n = draw(st.integers(0, 8))
    pos = np.array([draw(coord), draw(coord), draw(height)])
    others = []
    for _ in range(n):
        if draw(st.booleans()):  # near, often overlapping or coincident
            p = pos + np.array([draw(st.sampled_from([0.0, 1e-9, 5.0, 29.9, 30.0])), draw(st.floats(-40, 40)),
                                draw(st.floats(-12, 12))])
        else:
            p = np.array([draw(coord), draw(coord), draw(height)])
        others.append(p)
    others_pos = np.array(others).reshape(-1, 3)
    others_vel = np.array([[draw(speed), draw(speed), 0.0] for _ in range(n)]).reshape(-1, 3)
    ids = np.array(draw(st.lists(st.integers(0, 65535), min_size=n, max_size=n)), dtype=int)
    m = draw(st.integers(0, 4))
    obstacles = np.array([[draw(coord), draw(coord), draw(st.floats(0.0, 60.0))] for _ in range(m)]).reshape(-1, 3)
    if m and draw(st.booleans()):
        obstacles[0, :2] = pos[:2]  # sitting on an obstacle's centre
    return dict(own_id=draw(st.integers(0, 65535)), pos=pos,
                vel=np.array([draw(speed), draw(speed), 0.0]), desired=np.array([draw(speed), draw(speed)]),
                others_ids=ids, others_pos=others_pos, others_vel=others_vel, obstacles=obstacles)


@settings(max_examples=4 * settings.default.max_examples, deadline=None)
@given(situations())
def test_output_is_finite_and_within_max_speed(case):
    out = choose_velocity(params=PARAMS, **case)
    assert out.shape == (2,)
    assert np.all(np.isfinite(out))
    assert math.hypot(out[0], out[1]) <= PARAMS.max_speed_mps


@settings(max_examples=5 * settings.default.max_examples, deadline=None)
@given(situations())
def test_few_and_vectorized_paths_give_the_same_step(case):
    """A handful of inputs runs in plain floats, a crowd in numpy: the same half-planes, the same answer."""
    here, z = complex(case["pos"][0], case["pos"][1]), case["pos"][2]
    scene = (case["own_id"], here, z, complex(case["vel"][0], case["vel"][1]), case["others_ids"],
             case["others_pos"], case["others_vel"], case["obstacles"], PARAMS)
    normal, offset = avoidance._constraints(*scene)
    few_normal, few_offset = avoidance._constraints_few(*scene)
    assert len(few_normal) == len(normal)
    assert np.allclose(few_normal, normal, rtol=1e-9, atol=1e-9)
    assert np.allclose(few_offset, offset, rtol=1e-9, atol=1e-9)
    few = choose_velocity(params=PARAMS, **case)
    with mock.patch.object(avoidance, "FEW", -1):
        vectorized = choose_velocity(params=PARAMS, **case)
    assert np.allclose(few, vectorized, rtol=0.0, atol=1e-7)
