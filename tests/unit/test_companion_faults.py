"""Companion-computer faults in virtual time: a frozen or crashed agent, its vehicle on its own autopilot."""
from __future__ import annotations

import math

import pytest

from agent.protocol.contingency import FS_GCS_TIMEOUT_S, GUID_TIMEOUT_S, LAND_SPEED_HIGH_MPS, LAND_SPEED_MPS
from launcher.autopilot import VirtualAutopilot
from launcher.scenario import CrashEvent, FreezeEvent, scenario_from_dict
from launcher.virtual import AgentProcess, VirtualSwarm
from sitl import model
from tests.unit.swarms import build

FREEZE_AT = 60.0


def _swarm(events: list[dict], duration_s: float = 120.0) -> tuple[VirtualSwarm, list[tuple[float, model.State, AgentProcess]]]:
    """UAV 1 holds T0 (priority 1), UAV 2 holds T1; ``events`` are applied to UAV 1."""
    scn = build(uavs=[(1, (0, 0), 0), (2, (80, 0), 1)], targets=[(0, 1, (0, 150)), (1, 3, (80, 150))],
                events=events, duration_s=duration_s)
    sw = VirtualSwarm(scn)
    track: list[tuple[float, model.State, AgentProcess]] = []
    sw.run(on_tick=lambda s: track.append((s.t, s.uavs[1].state, s.uavs[1].process)))
    return sw, track


def _at(track, t: float) -> model.State:
    return min(track, key=lambda r: abs(r[0] - t))[1]


def test_the_loader_takes_freeze_thaw_and_crash():
    base = {"targets": [{"id": 0, "priority": 1, "points": [[0, 0]]}], "uavs": [{"id": 1, "home": [0, 0]}]}
    scn = scenario_from_dict({**base, "events": [{"at_s": 1, "action": "freeze", "uav": 1}, {"at_s": 2, "action": "thaw", "uav": 1},
                                                {"at_s": 3, "action": "crash", "uav": 1, "restart_after_s": 4}]})
    assert [type(e) for e in scn.events] == [FreezeEvent, FreezeEvent, CrashEvent]
    assert scn.events[2].restart_after_s == 4
    with pytest.raises(Exception, match="restart_after_s"):
        scenario_from_dict({**base, "events": [{"at_s": 1, "action": "freeze", "uav": 1, "restart_after_s": 4}]})


def test_a_frozen_agent_stops_and_its_vehicle_holds_then_lands_where_it_is():
    sw, track = _swarm([{"at_s": FREEZE_AT, "action": "freeze", "uav": 1}])
    frozen = _at(track, FREEZE_AT)
    held = _at(track, FREEZE_AT + FS_GCS_TIMEOUT_S - 0.5)
    assert held.z == pytest.approx(frozen.z, abs=0.5) and math.hypot(held.x - frozen.x, held.y - frozen.y) < 1.0
    # the GCS failsafe: land where it is, fast high up and slow below LAND_ALT_LOW
    high = [r for r in track if r[0] > FREEZE_AT + FS_GCS_TIMEOUT_S + 2 and r[1].z > 12]
    low = [r for r in track if r[1].z < 8 and r[1].z > 1 and r[0] > FREEZE_AT]
    assert high and all(r[1].vz == pytest.approx(-LAND_SPEED_HIGH_MPS, abs=0.05) for r in high[1:])
    assert low and all(r[1].vz == pytest.approx(-LAND_SPEED_MPS, abs=0.05) for r in low[1:])
    end = sw.uavs[1].state
    assert end.z == 0.0 and math.hypot(end.x - frozen.x, end.y - frozen.y) < 1.0
    # the core was never ticked again: it sent nothing, and its peer declared it lost
    lost = [e for e in sw.record.events if e.get("kind") == "lost" and e.get("subject") == 1 and e["uav"] == 2]
    cfg = sw.cfg
    assert lost and FREEZE_AT < lost[0]["t"] <= FREEZE_AT + cfg.lost_after_s + cfg.heartbeat_period_s + cfg.control_period_s
    assert not any(e["uav"] == 1 and e["t"] > FREEZE_AT for e in sw.record.events if e.get("kind") != "fault")


def test_a_thawed_agent_resumes_with_its_state():
    sw, track = _swarm([{"at_s": FREEZE_AT, "action": "freeze", "uav": 1}, {"at_s": FREEZE_AT + 2.0, "action": "thaw", "uav": 1}])
    a = sw.uavs[1].agent
    assert sw.uavs[1].process is AgentProcess.RUNNING
    assert a.target == 0 and a.seq > 0  # the same core, its target and its heartbeat count kept
    s = sw.uavs[1].state
    assert s.z > 50  # thawed before the failsafe: never landed
    assert any(r[2] is AgentProcess.FROZEN for r in track)


def test_a_crashed_agent_restarts_as_a_new_core_on_its_airborne_vehicle():
    made: list[int] = []

    class Counting(VirtualSwarm):
        def make_agent(self, uav):
            made.append(uav)
            return super().make_agent(uav)

    scn = build(uavs=[(1, (0, 0), 0), (2, (80, 0), 1)], targets=[(0, 1, (0, 150)), (1, 3, (80, 150))],
                events=[{"at_s": FREEZE_AT, "action": "crash", "uav": 1, "restart_after_s": 3.0}], duration_s=FREEZE_AT + 10)
    sw = Counting(scn)
    old = {}
    sw.run(on_tick=lambda s: old.setdefault("agent", s.uavs[1].agent) if s.t < FREEZE_AT else None)
    u = sw.uavs[1]
    assert made == [1, 2, 1] and u.agent is not old["agent"]
    assert u.process is AgentProcess.RUNNING and u.airborne_once
    assert u.agent.sample is not None and u.agent.sample.airborne  # it found its vehicle in the air
    assert {"t": FREEZE_AT + 3.0, "kind": "fault", "action": "restart", "uav": 1} in sw.record.events


def test_a_crashed_agent_without_restart_leaves_its_vehicle_to_the_failsafe():
    sw, _ = _swarm([{"at_s": FREEZE_AT, "action": "crash", "uav": 1}])
    assert sw.uavs[1].process is AgentProcess.CRASHED and sw.uavs[1].state.z == 0.0
    assert sw.uavs[1].autopilot.disarmed


def test_a_velocity_target_is_flown_until_the_guided_timeout_then_the_copter_brakes():
    ap = VirtualAutopilot()
    ap.setpoint(10.0)
    ap.agent_stopped(10.0)
    v = model.velocity(5.0, 0.0, 0.0)
    s = model.State(0, 0, 60, 5, 0, 0)
    assert ap.command(10.0 + GUID_TIMEOUT_S - 0.1, v, s) == v
    assert ap.command(10.0 + GUID_TIMEOUT_S, v, s).kind is model.CommandKind.NONE
    goto = model.goto(0, 100, 60)
    assert ap.command(10.0 + GUID_TIMEOUT_S + 1, goto, s) == goto  # a position target is held
    land = ap.command(10.0 + FS_GCS_TIMEOUT_S, goto, s)
    assert land == model.velocity(0.0, 0.0, -LAND_SPEED_HIGH_MPS)


def test_a_cut_vehicle_link_leaves_the_vehicle_to_its_gcs_failsafe_and_a_restored_one_is_taken_back():
    """The autopilot's GCS is the agent: with the link between them down it hears no GCS, and
    lands FS_GCS_TIMEOUT later as for a frozen agent (the keep-out's contingency (c) assumes
    it). A link back before the failsafe leaves the vehicle in the agent's hands."""
    cut = [{"at_s": FREEZE_AT, "action": "vehicle-link", "uav": 1, "state": "cut"}]
    sw, track = _swarm(cut)
    up = _at(track, FREEZE_AT)
    assert _at(track, FREEZE_AT + FS_GCS_TIMEOUT_S - 0.5).z == pytest.approx(up.z, abs=0.5)
    end = sw.uavs[1].state
    assert end.z == 0.0 and math.hypot(end.x - up.x, end.y - up.y) < 1.0
    short = [*cut, {"at_s": FREEZE_AT + FS_GCS_TIMEOUT_S - 2.0, "action": "vehicle-link", "uav": 1, "state": "restore"}]
    sw, track = _swarm(short)
    assert min(r[1].z for r in track if r[0] > FREEZE_AT) > up.z - 1.0
    assert sw.uavs[1].agent.target == 0 and not sw.uavs[1].autopilot.failsafe
