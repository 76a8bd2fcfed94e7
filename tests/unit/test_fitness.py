"""Battery, fix and EKF in the heartbeat (wire version 2) and who may contend (agent/protocol/fitness.py)."""
from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest

from agent.protocol import heartbeat as hb
from agent.protocol.config import ProtocolConfig
from agent.protocol.core import Agent, VehicleSample
from agent.protocol.fitness import fix_ok, reach_m
from agent.protocol.mission import Mission
from launcher.scenario import load_scenario
from launcher.virtual import VirtualSwarm
from tests.unit.swarms import build

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
CFG = ProtocolConfig()


def test_a_fix_is_trusted_only_in_3d_with_a_good_ekf_and_a_known_accuracy_within_the_bound() -> None:
    assert fix_ok(3, 12, 0, CFG) and fix_ok(4, hb.H_ACC_UNKNOWN, 0, CFG) and fix_ok(3, 50, 0, CFG)
    assert not fix_ok(2, 12, 0, CFG)  # 2D
    assert not fix_ok(3, 51, 0, CFG)  # 5.1 m > max_position_error_m
    assert not fix_ok(3, 12, int(hb.Status.EKF_BAD), CFG)


def test_the_reach_is_what_the_battery_above_the_reserve_flies_before_the_hold() -> None:
    assert reach_m(hb.BATTERY_UNKNOWN, CFG) == math.inf
    # (60 - 20) % of 1200 s = 480 s, less 120 s of hold: 360 s at 5 m/s
    assert reach_m(60, CFG) == pytest.approx(1800.0)
    assert reach_m(25, CFG) < 0 and reach_m(10, CFG) < 0


def _entry(agent: Agent, sample: VehicleSample) -> np.void:
    agent.update_vehicle(100.0, sample)
    (data,) = agent.tick(100.0).datagrams
    return hb.decode(data).entries[0]


def test_the_entry_carries_the_vehicles_battery_fix_accuracy_and_ekf_and_version_1_is_refused() -> None:
    scn = build([(1, (0.0, 0.0), 0)], [(0, 1, (0.0, 50.0))])
    agent = Agent(1, Mission.from_file(scn.mission_file), scn.mission_file.protocol)
    e = _entry(agent, VehicleSample(1.0, 2.0, 30.0, battery_pct=63.4, fix_type=3, h_acc_m=1.23, ekf_ok=False))
    assert (int(e["battery"]), int(e["fix"]), int(e["h_acc_dm"])) == (63, 3, 12)
    assert e["status"] & hb.Status.EKF_BAD
    unknown = _entry(Agent(1, agent.mission, agent.cfg), VehicleSample(1.0, 2.0, 30.0))
    assert (int(unknown["battery"]), int(unknown["h_acc_dm"])) == (hb.BATTERY_UNKNOWN, hb.H_ACC_UNKNOWN)
    assert hb.ENTRY_LEN == 54 and hb.VERSION == 2
    data = bytearray(hb.encode(1, 0, 0, hb.empty_entries(1), hb.empty_entries(0))[0])
    struct.pack_into("<B", data, 2, 1)
    with pytest.raises(hb.HeartbeatDecodeError) as err:
        hb.decode(bytes(data))
    assert err.value.reason == "unknown_version"


def test_an_unfit_nearest_uav_neither_contends_nor_keeps_the_farther_one_from_it() -> None:
    """UAV 2 is much nearer T1 than UAV 3, but its fix is bad: UAV 3 takes T1 (UAV 2 would
    otherwise win the distance check and, not contending, starve the target)."""
    scn = build([(1, (0.0, -40.0), 1), (2, (30.0, -40.0), 2), (3, (-40.0, -40.0), 0)],
                [(0, 3, (-80.0, 40.0)), (1, 1, (0.0, 60.0)), (2, 3, (45.0, 50.0))],
                events=[{"at_s": 25, "action": "gps-degrade", "uav": 2, "fix_type": 3, "eph_m": 9.0},
                        {"at_s": 30, "action": "rc-mode", "uav": 1, "mode": "LOITER"}],
                duration_s=80.0, avoidance_enabled=True, cruise_speed_mps=5.0)
    rec = VirtualSwarm(scn).run()
    assert not [e for e in rec.events if e.get("uav") == 2 and e.get("kind", "").startswith("contention")]
    taken = [(e["uav"], e["target"]) for e in rec.events if e.get("kind") == "target_taken" and e["t"] >= 30]
    assert taken == [(3, 1)]


def test_a_uav_that_cannot_reach_and_hold_the_target_above_its_reserve_does_not_contend() -> None:
    scn = build([(1, (0.0, -40.0), 1), (2, (30.0, -40.0), 2), (3, (-40.0, -40.0), 0)],
                [(0, 3, (-80.0, 40.0)), (1, 1, (0.0, 60.0)), (2, 3, (45.0, 50.0))],
                events=[{"at_s": 25, "action": "battery", "uav": 2, "remaining_pct": 30},  # 120 s left: no hold
                        {"at_s": 30, "action": "rc-mode", "uav": 1, "mode": "LOITER"}],
                duration_s=80.0, avoidance_enabled=True, cruise_speed_mps=5.0)
    rec = VirtualSwarm(scn).run()
    assert not [e for e in rec.events if e.get("uav") == 2 and e.get("kind", "").startswith("contention")]
    assert [(e["uav"], e["target"]) for e in rec.events if e.get("kind") == "target_taken" and e["t"] >= 30] == [(3, 1)]


@pytest.mark.slow(seconds=10)
@pytest.mark.parametrize("name, vacated_at, replacer, mode", [
    ("battery-failsafe-3uav", 40.0, 2, "LAND"),  # 14 % at 30 s: 10 s under 15 %, then the failsafe lands it
    ("gps-degrade-3uav", 30.0, 3, "LOITER"),  # UAV 2's fix degraded at 25 s: UAV 3 alone replaces
])
def test_the_acceptance_scenarios_in_virtual_time(name: str, vacated_at: float, replacer: int, mode: str) -> None:
    """Hands off on the priority-1 holder, exactly one replacement of T1, 2r kept on one layer at
    every physics step; the degraded would-be replacer enters no contention."""
    sw = VirtualSwarm(load_scenario(CONFIGS / f"{name}.toml"))
    rec = sw.run()
    min_sep, where = sw.separation.min_separation()
    assert min_sep is not None and min_sep >= 2 * sw.cfg.safety_radius_m, (min_sep, where)
    off = [(e["uav"], e["mode"], e["t"]) for e in rec.events if e.get("kind") == "hands_off"]
    assert off == [(1, mode, vacated_at)]
    taken = [(e["uav"], e["target"]) for e in rec.events if e.get("kind") == "target_taken" and e["t"] >= vacated_at]
    assert taken == [(replacer, 1)]
    if name.startswith("gps"):
        assert not [e for e in rec.events if e.get("uav") == 2 and e.get("kind", "").startswith("contention")]
    else:  # landed where it was, and stays down: the failsafe's landing is the pilot's to undo
        assert sw.uavs[1].state.z < 0.5 and sw.uavs[1].agent.target is None
