"""The mission-file target is provisional (recovery.StartGate): an inserted UAV starts unassigned."""
from launcher.virtual import VirtualSwarm
from tests.unit.swarms import build

INSERT_AT = 40.0


def test_an_inserted_uav_starts_unassigned_and_the_holder_keeps_its_target():
    """UAV 3's [[uavs]] entry names the priority-1 T0, but UAV 3 is inserted only at 40 s;
    meanwhile UAV 1 leaves the priority-3 T1 to replace it on T0. The inserted UAV must not
    claim T0 at cost 0 (UAV 1 would yield to a UAV still on the ground): it starts
    unassigned and recovers onto the free T1."""
    scn = build(
        uavs=[(1, (0.0, 40.0), 1), (2, (100.0, 0.0), 2), (3, (0.0, -60.0), 0)],
        targets=[(0, 1, (0.0, 0.0)), (1, 3, (0.0, 40.0)), (2, 3, (100.0, 0.0))],
        events=[{"at_s": INSERT_AT, "action": "insert", "uav": 3}],
        duration_s=90.0,
    )
    events = VirtualSwarm(scn).run().events
    assert not [e for e in events if e["kind"] == "claim_yielded"]
    start = {e["uav"]: e["target"] for e in events if e["kind"] == "start_target"}
    assert start == {1: 1, 2: 2, 3: None}
    taken = [(e["uav"], e["target"]) for e in events if e["kind"] == "target_taken"]
    assert taken == [(1, 0), (3, 1)]
    assert [(e["uav"], e["target"]) for e in events if e["kind"] == "recovery_done"] == [(3, 1)]


def test_a_swarm_starting_together_keeps_the_mission_file_targets():
    scn = build(
        uavs=[(1, (0.0, 0.0), 0), (2, (100.0, 0.0), 1), (3, (0.0, 60.0), 2)],
        targets=[(0, 1, (0.0, 0.0)), (1, 3, (100.0, 0.0)), (2, 3, (0.0, 100.0))],
        duration_s=30.0,
        loss=0.3,
        seed=3,
    )
    events = VirtualSwarm(scn).run().events
    assert {e["uav"]: e["target"] for e in events if e["kind"] == "start_target"} == {1: 0, 2: 1, 3: 2}
    assert not [e for e in events if e["kind"] in ("target_taken", "claim_yielded")]
