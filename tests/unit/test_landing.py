"""Landing within 2 m of home: LAND only over home and slow, and flown as a descent onto home."""
from __future__ import annotations

import math
from pathlib import Path

import pytest

from agent.protocol.contingency import LAND_SWITCH_MAX_SPEED_MPS
from agent.protocol.core import Agent, Setpoint, VehicleSample
from agent.protocol.events import FlightPhase, SetpointKind
from agent.protocol.mission import Mission
from launcher.scenario import load_scenario
from launcher.virtual import VirtualSwarm
from sitl import model
from tests.unit.swarms import build

ROOT = Path(__file__).resolve().parents[2]
HOME = (0.0, 0.0)


def _returning(vx: float, vy: float, at: tuple[float, float] = (2.0, 0.0)) -> Agent:
    scn = build(uavs=[(1, HOME, 0)], targets=[(0, 1, (0, 150))], duration_s=60.0)
    a = Agent(1, Mission.from_file(scn.mission_file), scn.mission_file.protocol)
    a.update_vehicle(100.0, VehicleSample(at[0], at[1], 60.0, vx, vy, 0.0, True))
    a.end_mission(100.0)
    return a


def test_a_fast_uav_inside_the_arrival_radius_keeps_flying_to_home():
    a = _returning(8.0, 0.0)  # 2 m from home at 8 m/s, as after an avoidance manoeuvre
    sp = a.tick(100.0).setpoint
    assert sp is not None and sp.kind is SetpointKind.GOTO and (sp.x, sp.y) == HOME
    assert a.phase is FlightPhase.RETURNING


def test_a_slow_uav_inside_the_arrival_radius_lands_on_home():
    a = _returning(0.0, LAND_SWITCH_MAX_SPEED_MPS * 0.9)
    sp = a.tick(100.0).setpoint
    assert sp is not None and sp.kind is SetpointKind.LAND and (sp.x, sp.y) == HOME
    assert a.phase is FlightPhase.LANDING


def test_the_virtual_swarm_flies_land_as_a_descent_onto_the_setpoint():
    scn = build(uavs=[(1, HOME, 0)], targets=[(0, 1, (0, 150))], duration_s=60.0)
    sw = VirtualSwarm(scn)
    u = sw.uavs[1]
    u.airborne_once = True
    u.state = model.State(2.5, 0.0, 20.0)
    u.command = sw._command(u, Setpoint(SetpointKind.LAND, 0.0, 0.0, 0.0, speed=5.0))
    for _ in range(400):
        sw._physics(0.1)
    assert u.state.z < 0.01 and math.hypot(u.state.x, u.state.y) < 0.1


@pytest.mark.parametrize("name", ["experiment-6uav", "quick"])
def test_every_uav_lands_within_2_m_of_home(name):
    scn = load_scenario(ROOT / "configs" / f"{name}.toml")
    sw = VirtualSwarm(scn)
    sw.run()
    for uav, u in sw.uavs.items():
        hx, hy = sw.mission.homes[uav]
        assert math.hypot(u.state.x - hx, u.state.y - hy) <= 2.0, f"UAV {uav} landed {math.hypot(u.state.x - hx, u.state.y - hy):.2f} m from home"
        assert u.state.z < 1.0
