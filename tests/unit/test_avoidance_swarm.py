"""Avoidance inside the whole agent, in virtual time: the core's own flights keep 30 m."""
import pytest

from launcher.summary import min_separation, obstacle_clearance
from launcher.virtual import VirtualSwarm
from tests.unit.swarms import build


def run(scn):
    sw = VirtualSwarm(scn, telemetry_period_s=0.2)
    rec = sw.run()
    return sw, rec


@pytest.mark.parametrize("cut_at", [58.0, 62.0])  # without avoidance these two come within 9 m and 6 m
def test_replacement_flight_crossing_a_patrol_route_keeps_separation(cut_at):
    """UAV 2 flies from its low target to a vacated high one straight across UAV 3's patrol.

    The patrol is itself high priority, so its UAV is not a candidate and keeps shuttling.
    """
    scn_dict = dict(
        uavs=[(1, (0.0, 200.0), 0), (2, (0.0, 0.0), 1), (3, (-100.0, 100.0), 2)],
        targets=[(0, 1, (0.0, 200.0)), (1, 3, (0.0, 0.0)), (2, 1, (-100.0, 100.0))],
        events=[{"at_s": cut_at, "action": "cut", "uav": 1}],
        duration_s=cut_at + 80.0,
        avoidance_enabled=True,
        cruise_speed_mps=5.0,
    )
    scn = build(**scn_dict)
    # make target 2 a patrol across the replacement route
    mf = scn.mission_file
    patrol = mf.targets[2].model_copy(update={"mode": "patrol", "points": [(-100.0, 100.0), (100.0, 100.0)]})
    scn.mission_file = mf.model_copy(update={"targets": [mf.targets[0], mf.targets[1], patrol]})
    sw, rec = run(scn)
    took = [e for e in rec.events if e.get("kind") == "target_taken" and e.get("target") == 0]
    assert [e["uav"] for e in took] == [2]
    sep, _ = min_separation(rec.telemetry, mf.protocol.layer_separation_m)
    assert sep is not None and 30.0 <= sep < 40.0, "the two met, and kept 30 m"
    assert sw.uavs[2].agent.target == 0 and sw.uavs[3].agent.target == 2


def test_flight_around_an_obstacle_to_a_target_behind_it():
    scn = build(uavs=[(1, (0.0, 0.0), 0)], targets=[(0, 1, (0.0, 200.0))], duration_s=120.0, avoidance_enabled=True, cruise_speed_mps=5.0)
    from agent.protocol.mission import ObstacleSpec
    scn.mission_file = scn.mission_file.model_copy(update={"obstacles": [ObstacleSpec(center=(0.0, 100.0), radius_m=20.0)]})
    _sw, rec = run(scn)
    last = [r for r in rec.telemetry if r[1] == 1][-1]
    assert abs(last[2]) < 3.0 and abs(last[3] - 200.0) < 3.0, "reached the target"
    assert obstacle_clearance(scn, rec.telemetry) >= scn.mission_file.protocol.safety_radius_m
