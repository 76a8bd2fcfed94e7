"""A high-priority target does not starve behind a UAV busy contending elsewhere (replacement.py)."""
from launcher.virtual import VirtualSwarm
from tests.unit.swarms import build

CUT_AT = 30.0


def test_a_busy_contender_neither_gates_the_replacement_nor_keeps_its_far_target():
    """UAV 3 starts unassigned and contends for T2, a priority-3 target 2 km away. UAV 1,
    holding the priority-1 T0, is cut at 30 s. UAV 2 (on the priority-3 T1, 100 m from T0)
    must replace it at once: UAV 3, busy with T2, is not "a lower tier" that goes first.
    UAV 3 gives T2 up for the better T0 and, having the larger cost, withdraws again."""
    scn = build(
        uavs=[(1, (0.0, 0.0), 0), (2, (100.0, 0.0), 1), (3, (0.0, -300.0), None)],
        targets=[(0, 1, (0.0, 0.0)), (1, 3, (100.0, 0.0)), (2, 3, (0.0, -2300.0))],
        events=[{"at_s": CUT_AT, "action": "cut", "uav": 1}],
        duration_s=100.0,
    )
    events = VirtualSwarm(scn).run().events
    cfg = scn.mission_file.protocol
    took = [e for e in events if e["kind"] == "target_taken" and e["target"] == 0 and e["t"] > CUT_AT]
    assert took and took[0]["uav"] == 2, "T0 starved"
    # detection, the settle time of the contention and 100 m at 10 m/s
    assert took[0]["t"] - CUT_AT <= cfg.lost_after_s + cfg.heartbeat_period_s + cfg.contention_settle_periods * cfg.heartbeat_period_s + 100 / 10 + 2.0
    abandoned = [e for e in events if e["kind"] == "contention_abandoned" and e["uav"] == 3]
    assert abandoned and abandoned[0]["reason"] == "better_target" and abandoned[0]["target"] == 2 and abandoned[0]["better"] == 0
    holders = {}
    for e in events:
        if e["kind"] == "target_taken":
            holders = {u: t for u, t in holders.items() if t != e["target"] and u != e["uav"]}
            holders[e["uav"]] = e["target"]
    assert holders.get(2) == 0 and list(holders.values()).count(0) == 1
