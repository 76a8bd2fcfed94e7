"""summary.json tells the truth: assignments from events, detections by those who heard, replacements in a window.

Each test builds a run's records by hand (the events a run would log, and 1 Hz telemetry
that disagrees with them) and checks the summary against what happened.
"""
from __future__ import annotations

from launcher.rundir import TelemetryRow
from launcher.summary import losses, replacement_window_s, summarize
from tests.unit.swarms import build

HIGH, LOW = 1, 3


def _scn(events: list[dict], inserted: bool = False):
    uavs = [(1, (0, 0), 0), (2, (60, 0), 1)] + ([(3, (120, 0), None)] if inserted else [])
    return build(uavs=uavs, targets=[(0, HIGH, (0, 150)), (1, LOW, (60, 150))], events=events, duration_s=120.0)


def _rows(t: float, targets: dict[int, int]) -> list[TelemetryRow]:
    return [TelemetryRow(t, u, 0.0, 0.0, 60.0, 0, 0, 0, "ON_TARGET", tg) for u, tg in targets.items()]


def _fault(t: float, action: str, uav: int) -> dict:
    return {"t": t, "kind": "fault", "action": action, "uav": uav}


def test_cut_off_uavs_are_not_counted_as_able_to_take_a_free_target():
    scn = _scn([{"at_s": 10.0, "action": "cut", "uav": 1}, {"at_s": 10.5, "action": "cut", "uav": 2}])
    events = [_fault(10.0, "cut", 1), _fault(10.5, "cut", 2),
              {"t": 13.0, "kind": "self_cut_off", "uav": 1, "target": 0, "reason": "silence"},
              {"t": 13.5, "kind": "self_cut_off", "uav": 2, "target": 1, "reason": "silence"}]
    s = summarize(scn, "virtual", 0, events, _rows(100.0, {1: -1, 2: -1}))
    assert not [v for v in s["violations"] if "could take it" in v]
    assert s["final_assignment"] == {"0": None, "1": None}


def test_an_able_uav_beside_an_empty_high_target_is_still_reported():
    scn = _scn([{"at_s": 10.0, "action": "cut", "uav": 1}])
    events = [_fault(10.0, "cut", 1), {"t": 13.0, "kind": "self_cut_off", "uav": 1, "target": 0, "reason": "silence"}]
    s = summarize(scn, "virtual", 0, events, _rows(100.0, {1: -1, 2: 1}))
    assert "high-priority target 0 empty at the end while UAVs [2] could take it" in s["violations"]


def test_a_uav_inserted_after_a_cut_is_not_a_late_detector():
    scn = _scn([{"at_s": 20.0, "action": "cut", "uav": 1}, {"at_s": 30.0, "action": "insert", "uav": 3}], inserted=True)
    delta = scn.mission_file.protocol.lost_after_s
    events = [_fault(20.0, "cut", 1), {"t": 20.0 + delta + 0.5, "kind": "lost", "uav": 2, "subject": 1, "via": "timeout"},
              _fault(30.0, "insert", 3), {"t": 30.0, "kind": "agent_started", "uav": 3, "target": None},
              {"t": 33.0, "kind": "lost", "uav": 3, "subject": 1, "via": "heartbeat"}]
    s = summarize(scn, "virtual", 0, events, [])
    [loss] = s["losses"]
    assert loss["detected_at_s"] == {"2": 20.0 + delta + 0.5}
    assert loss["learned_by_later_joiners_at_s"] == {"3": 33.0}
    assert not [v for v in s["violations"] if "detected the loss" in v]


def test_the_lost_target_is_the_one_the_events_say_not_the_last_sample():
    scn = _scn([{"at_s": 20.0, "action": "cut", "uav": 1}, {"at_s": 25.4, "action": "cut", "uav": 2}])
    delta = scn.mission_file.protocol.lost_after_s
    events = [_fault(20.0, "cut", 1), {"t": 20.0 + delta, "kind": "lost", "uav": 2, "subject": 1, "via": "timeout"},
              {"t": 25.3, "kind": "target_taken", "uav": 2, "target": 0, "previous": 1, "replaced": 1, "cost": 10.0},
              _fault(25.4, "cut", 2), {"t": 28.0, "kind": "self_cut_off", "uav": 2, "target": 0, "reason": "silence"}]
    telemetry = _rows(25.0, {1: 0, 2: 1}) + _rows(26.0, {1: -1, 2: 1})  # sampled before the take; a stale row after
    l1, l2 = losses(scn, events, telemetry)
    assert l1["replacement"] is not None and l1["replacement"]["uav"] == 2 and l1["replacement"]["arrived_at_s"] == 25.3
    assert l2["uav"] == 2 and l2["target"] == 0


def test_a_replacement_is_credited_only_within_the_window_of_a_detected_loss():
    scn = _scn([{"at_s": 20.0, "action": "cut", "uav": 1}, {"at_s": 21.2, "action": "restore", "uav": 1}])
    late = 20.0 + replacement_window_s(scn) + 30.0
    events = [_fault(20.0, "cut", 1), _fault(21.2, "restore", 1),  # shorter than Δ: nobody detects it
              {"t": late, "kind": "target_taken", "uav": 2, "target": 0, "previous": 1, "replaced": 1, "cost": 5.0}]
    [loss] = losses(scn, events)
    assert loss["detected_at_s"] == {} and loss["replacement"] is None
    # detected, but the take comes after the window: another cause
    detected = [*events[:2], {"t": 21.0, "kind": "lost", "uav": 2, "subject": 1, "via": "timeout"}]
    [loss] = losses(scn, [*detected, events[2]])
    assert loss["replacement"] is None
    inside = {**events[2], "t": 40.0}
    [loss] = losses(scn, [*detected, inside])
    assert loss["replacement"]["uav"] == 2


def test_a_take_naming_another_replaced_holder_is_not_this_losses_replacement():
    scn = _scn([{"at_s": 20.0, "action": "cut", "uav": 1}])
    events = [_fault(20.0, "cut", 1), {"t": 23.0, "kind": "lost", "uav": 2, "subject": 1, "via": "timeout"},
              {"t": 30.0, "kind": "target_taken", "uav": 2, "target": 0, "previous": 1, "replaced": 7, "cost": 5.0}]
    [loss] = losses(scn, events)
    assert loss["replacement"] is None
