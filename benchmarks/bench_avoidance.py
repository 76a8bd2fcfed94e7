"""Time one avoidance step: 100 same-layer neighbours and 10 static obstacles.

Run: .venv/bin/python benchmarks/bench_avoidance.py        (add "few" for the small-scene table,
"detour" for the way round static obstacles)
Prints the median microseconds per call of agent.avoidance.choose_velocity for a few
scenes built from a fixed seed, so figures are comparable between runs and machines.
"few": scenes of k neighbours all within reach, on the plain-float path and forced onto
the vectorized one, to show where one overtakes the other (agent.avoidance.FEW).
"detour": agent.protocol.detour.detour on the stall seen in a virtual run (the side chosen
afresh, and kept), on a chain of ten discs, and with the goal visible.
"""
from __future__ import annotations

import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agent.protocol.avoidance import AvoidanceParams, choose_velocity

N_NEIGHBOURS = 100
N_OBSTACLES = 10
CALLS = 10000


def scene(rng: np.random.Generator, spacing_m: float, patrol: bool) -> tuple:
    """Own UAV at the origin heading east; neighbours on a jittered grid on its layer.

    ``spacing_m`` sets how crowded it is. With ``patrol`` the neighbours fly a common
    northward patrol (headings within ±30°), as a working swarm does; without it every
    neighbour flies a random heading, a stress case in which the constraints conflict.
    """
    side = int(np.ceil(np.sqrt(N_NEIGHBOURS + 1)))
    xs = (np.arange(side) - side // 2) * spacing_m
    grid = np.array([(x, y) for x in xs for y in xs if (x, y) != (0.0, 0.0)])[:N_NEIGHBOURS]
    grid = grid + rng.uniform(-0.2, 0.2, grid.shape) * spacing_m
    if patrol:
        heading = np.pi / 2 + rng.uniform(-np.pi / 6, np.pi / 6, N_NEIGHBOURS)
    else:
        heading = rng.uniform(0.0, 2.0 * np.pi, N_NEIGHBOURS)
    speed = rng.uniform(0.0, 5.0, N_NEIGHBOURS)
    others_pos = np.column_stack((grid, 60.0 + rng.uniform(-3.0, 3.0, N_NEIGHBOURS)))
    others_vel = np.column_stack((speed * np.cos(heading), speed * np.sin(heading), np.zeros(N_NEIGHBOURS)))
    half_width = 0.5 * side * spacing_m
    obstacles = np.column_stack((rng.uniform(-half_width, half_width, (N_OBSTACLES, 2)),
                                 rng.uniform(10.0, 40.0, N_OBSTACLES)))
    ids = np.arange(515, 515 + N_NEIGHBOURS)
    return ids, others_pos, others_vel, obstacles


def _active(args: tuple) -> int:
    """How many half-planes survived the cheap filters: what the solver had to consider."""
    from agent.protocol import avoidance

    own_id, pos, vel, _, ids, op, ov, obs, params = args
    normal, _ = avoidance._constraints(own_id, complex(pos[0], pos[1]), float(pos[2]), complex(vel[0], vel[1]),
                                       ids, op, ov, obs, params)
    return int(normal.size)


def time_scene(name: str, ids, others_pos, others_vel, obstacles) -> float:
    params = AvoidanceParams()
    pos = np.array([0.0, 0.0, 60.0])
    vel = np.array([4.0, 0.5, 0.0])
    desired = np.array([5.0, 0.0])
    args = (514, pos, vel, desired, ids, others_pos, others_vel, obstacles, params)
    for _ in range(200):  # warm caches and the allocator
        choose_velocity(*args)
    samples = []
    clock = time.perf_counter_ns
    for _ in range(CALLS):
        t0 = clock()
        choose_velocity(*args)
        samples.append(clock() - t0)
    med = statistics.median(samples) / 1000.0
    print(f"{name:<42s} {med:7.1f} us/call (median of {CALLS}), {_active(args)} binding-capable constraints")
    return med


def few_versus_vectorized(repeat: int = 300) -> None:
    """Median µs per call of both paths on random scenes of k near, same-layer neighbours."""
    from unittest import mock

    from agent.protocol import avoidance

    params = AvoidanceParams()
    for k in (2, 4, 8, 16, 24, 32):
        rng = np.random.default_rng(k)
        scenes = []
        for _ in range(repeat):
            pos = np.column_stack((rng.uniform(-80.0, 80.0, (k, 2)), np.full(k, 60.0)))
            vel = np.column_stack((rng.uniform(-5.0, 5.0, (k, 2)), np.zeros(k)))
            scenes.append((5, np.array([0.0, 0.0, 60.0]), np.array([4.0, 0.0, 0.0]), np.array([5.0, 0.0]),
                           np.arange(10, 10 + k), pos, vel, np.empty((0, 3)), params))
        medians = []
        for few in (True, False):
            with mock.patch.object(avoidance, "FEW", 10**6 if few else -1):
                samples = []
                for args in scenes:
                    t0 = time.perf_counter_ns()
                    choose_velocity(*args)
                    samples.append(time.perf_counter_ns() - t0)
            medians.append(statistics.median(samples) / 1000.0)
        print(f"{k:3d} neighbours: plain floats {medians[0]:6.1f} us, vectorized {medians[1]:6.1f} us")


def detour_steps(repeat: int = 5000) -> None:
    """Median µs per call of the detour rule on fixed scenes, as the core calls it."""
    from agent.protocol.detour import LEFT, NO_DETOUR, detour

    params = AvoidanceParams()
    notch = [(-26.7, -4.9, 18.0), (-40.0, -40.0, 18.0)]
    wall = [(100.0, -180.0 + 40.0 * k, 10.0) for k in range(10)]  # ten discs, clearances overlapping
    scenes = [
        ("notch stall, side chosen (hull)", (-3.2, -33.9), (-80.0, -40.0), notch, NO_DETOUR),
        ("notch stall, side kept", (-3.2, -33.9), (-80.0, -40.0), notch, LEFT),
        ("wall of 10 discs, side chosen (hull)", (0.0, 0.0), (200.0, 0.0), wall, NO_DETOUR),
        ("wall of 10 discs, side kept", (0.0, 0.0), (200.0, 0.0), wall, LEFT),
        ("goal visible, 10 discs", (0.0, 300.0), (200.0, 300.0), wall, NO_DETOUR),
    ]
    for name, pos, goal, obstacles, side in scenes:
        args = (pos, goal, (5.0, 0.0), (0.0, 0.0), obstacles, params, side)
        for _ in range(200):
            detour(*args)
        samples = []
        for _ in range(repeat):
            t0 = time.perf_counter_ns()
            detour(*args)
            samples.append(time.perf_counter_ns() - t0)
        print(f"{name:<42s} {statistics.median(samples) / 1000.0:7.1f} us/call (median of {repeat})")


def main() -> None:
    if "few" in sys.argv[1:]:
        few_versus_vectorized()
        return
    if "detour" in sys.argv[1:]:
        detour_steps()
        return
    rng = np.random.default_rng(20240514)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"choose_velocity, {N_NEIGHBOURS} neighbours + {N_OBSTACLES} obstacles "
          f"(1-min load average {load:.2f} on {os.cpu_count()} cores; other load inflates the figures)")
    time_scene("patrolling swarm, 60 m grid (reference)", *scene(rng, 60.0, patrol=True))
    time_scene("patrolling swarm, 100 m grid", *scene(rng, 100.0, patrol=True))
    time_scene("stress: random headings, 40 m grid", *scene(rng, 40.0, patrol=False))
    time_scene("stress: random headings, 31 m grid", *scene(rng, 31.0, patrol=False))


if __name__ == "__main__":
    main()
