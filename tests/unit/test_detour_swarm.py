"""The core flies the detour (agent.protocol.detour) in a virtual-time swarm.

One UAV takes off in the notch between two obstacles whose clearances overlap, its target
behind them: the stall seen in a virtual run, with the keep-out columns (3 m + 15 m) as
mission obstacles of the same 18 m radius. The core keeps the detour's side from tick to
tick; ORCA still checks every step, so the clearance holds.
"""
from __future__ import annotations

import math
from pathlib import Path
from unittest import mock

from agent.protocol import core
from agent.protocol.detour import NO_DETOUR, Detour
from launcher.scenario import load_scenario, scenario_from_dict
from launcher.virtual import VirtualSwarm

HOME, TARGET = (-3.2, -33.9), (-80.0, -40.0)
COLUMNS = [(-26.7, -4.9), (-40.0, -40.0)]
RADIUS = 18.0
SAFETY = 15.0
CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def notch_swarm(duration_s: float = 90.0) -> VirtualSwarm:
    return VirtualSwarm(scenario_from_dict({
        "name": "notch",
        "duration_s": duration_s,
        "protocol": {"avoidance_enabled": True},
        "targets": [{"id": 0, "priority": 1, "points": [list(TARGET)]}],
        "uavs": [{"id": 514, "home": list(HOME), "target": 0}],
        "obstacles": [{"center": list(c), "radius_m": RADIUS} for c in COLUMNS],
    }))


def _distance_to_target(rows) -> float:
    last = [r for r in rows if r.uav == 514][-1]
    return math.hypot(last.x - TARGET[0], last.y - TARGET[1])


def _min_clearance(rows) -> float:
    return min(math.hypot(r.x - cx, r.y - cy) - RADIUS for r in rows if r.z > 1.0 for cx, cy in COLUMNS)


def test_the_core_flies_round_the_columns_to_its_target():
    rows = notch_swarm().run().telemetry
    assert _distance_to_target(rows) < 3.0  # the arrival radius
    assert _min_clearance(rows) >= SAFETY


def test_without_the_detour_the_same_uav_hovers_in_the_notch():
    """The scene is the stall: with the rule switched off the target is never reached."""
    def never(pos, goal, desired, chosen, *args, **kwargs):
        return Detour((float(desired[0]), float(desired[1])), NO_DETOUR)

    with mock.patch.object(core, "detour", never):
        rows = notch_swarm().run().telemetry
    assert _distance_to_target(rows) > 60.0


def test_neighbours_that_slow_a_uav_down_start_no_detour():
    """paper-case1: at take-off the UAVs slow each other down with an obstacle far along
    their straight way; ORCA for the obstacles alone is not slowed, so no detour starts
    and the case flies as it did without the rule."""
    real, engaged = core.Agent._way_round, []

    def spy(agent, *args, **kwargs):
        around = real(agent, *args, **kwargs)
        if around is not None:
            engaged.append((agent.id, around))
        return around

    with mock.patch.object(core.Agent, "_way_round", spy):
        VirtualSwarm(load_scenario(CONFIGS / "paper-case1.toml")).run()
    assert engaged == []
