"""The failsafe parameters the agent sets (agent/protocol/failsafe.py), from the mission."""
from __future__ import annotations

import itertools
import math
from pathlib import Path

from agent.protocol.failsafe import failsafe_params
from agent.protocol.mission import Mission
from launcher.scenario import load_scenario

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def test_each_uav_returns_on_its_own_slot_inside_a_fence_that_holds_the_whole_mission() -> None:
    scn = load_scenario(CONFIGS / "experiment-6uav.toml")
    mission, cfg = Mission.from_file(scn.mission_file), scn.mission_file.protocol
    by_uav = {u: {p.name: p.value for p in failsafe_params(mission, cfg, u)} for u in mission.homes}
    rtl = sorted(v["RTL_ALT"] / 100 for v in by_uav.values())
    assert len(set(rtl)) == len(rtl) and rtl[0] > cfg.safe_altitude_m + cfg.layer_separation_m  # above the safe layer
    assert all(b - a >= cfg.layer_separation_m for a, b in itertools.pairwise(rtl))  # one layer apart
    for uav, v in by_uav.items():
        assert v["FENCE_ALT_MAX"] >= rtl[-1] + cfg.layer_separation_m and v["FENCE_ACTION"] == 2 and v["BATT_FS_LOW_ACT"] == 1
        hx, hy = mission.homes[uav]
        far = max(math.hypot(x - hx, y - hy) for t in mission.targets.values() for x, y in t.waypoints)
        assert v["FENCE_RADIUS"] >= far + max(100.0, 3 * 2 * (cfg.safety_radius_m + cfg.avoidance_margin_m))
        assert v["BATT_LOW_MAH"] == 15.0  # percent of the vehicle's capacity, converted when it is read


def test_a_compact_mission_still_leaves_room_for_avoidance_inside_the_fence() -> None:
    """Three UAVs homed 8 m apart with targets close by: the fence is not one contact distance
    out (24.5 m landed a UAV that avoidance had pushed past it)."""
    scn = load_scenario(CONFIGS / "freeze-3uav.toml")
    mission, cfg = Mission.from_file(scn.mission_file), scn.mission_file.protocol
    for uav in mission.homes:
        radius = {p.name: p.value for p in failsafe_params(mission, cfg, uav)}["FENCE_RADIUS"]
        hx, hy = mission.homes[uav]
        far = max(math.hypot(x - hx, y - hy) for t in mission.targets.values() for x, y in t.waypoints)
        assert radius >= far + 100.0
