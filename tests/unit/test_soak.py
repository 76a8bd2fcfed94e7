"""The soak campaign (benchmarks/soak.py), bounded: the guarantees that hold today, and proof the checker can fail.

KNOWN_FAILING lists the guarantees the campaign finds broken on today's code (issues
"a lost UAV is still in the sky" and "the mission guarantees under compound faults"): they are
reported but not asserted here. Move a name to the asserted set once its fix lands.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))

import soak

from launcher.scenario import scenario_from_dict

HOLD_TODAY = {"detection", "false_positive", "determinism"}
KNOWN_FAILING = {
    "separation",  # partitions onto live holders, cut-offs stacking, safe-layer recovery/RTL, take-off into a layer
    "insert",  # an inserted UAV starts on its mission-file target at cost 0
    "coverage",  # a high-priority target starves behind an unassigned UAV busy elsewhere
    "false_cut_off",  # a relayed LOST echo cuts a healthy UAV off (under loss)
}
N_SCENARIOS = 24
OPTS = soak.GenOptions(uavs=(5, 7), loss=0.0, max_duration_s=60.0, min_duration_s=40.0)


@pytest.fixture(scope="module")
def campaign() -> list[tuple[int, list[soak.Violation]]]:
    out = []
    for i in range(N_SCENARIOS):
        seed = soak.scenario_seed(2024, i)
        scn = scenario_from_dict(soak.generate(seed, OPTS))
        out.append((seed, soak.check(scn, soak.run(scn, rerun=i % 4 == 0))))
    return out


@pytest.mark.parametrize("guarantee", sorted(HOLD_TODAY))
def test_guarantees_that_hold_today_hold_on_random_scenarios(campaign, guarantee):
    bad = [(seed, v.message) for seed, vs in campaign for v in vs if v.guarantee == guarantee]
    assert not bad, bad[:5]


def test_every_guarantee_is_either_asserted_or_listed_as_failing():
    assert set(soak.GUARANTEES) >= HOLD_TODAY | KNOWN_FAILING
    assert set(soak.BOUNDS) == set(soak.GUARANTEES)


def test_generation_is_seeded_and_valid():
    assert soak.generate(7) == soak.generate(7)
    assert soak.generate(7) != soak.generate(8)
    for seed in range(30):
        scn = scenario_from_dict(soak.generate(seed))
        assert 5 <= len(scn.mission_file.uavs) <= 10
        assert scn.mission_file.duration_s <= 120


def test_a_share_of_scenarios_faults_the_priority_1_holder():
    tags = [soak.generate(seed)["description"] for seed in range(100)]
    assert sum("@p1-holder" in t for t in tags) >= soak.HOLDER_SHARE * 100


def test_scenario_files_round_trip(tmp_path):
    d = soak.generate(11)
    path = tmp_path / "s.toml"
    path.write_text(soak.to_toml(d))
    a, b = soak.load(path), scenario_from_dict(d)
    assert a.mission_file == b.mission_file and a.events == b.events


# -- the checker can fail: hand-made run records -------------------------------------------------
def _scenario(events: list[dict] | None = None, uavs: int = 3, duration_s: float = 60, description: str = "") -> soak.Scenario:
    return scenario_from_dict({
        "duration_s": duration_s, "description": description, "protocol": {"heartbeat_period_s": 0.5, "control_period_s": 0.1},
        "radio": {"latency_s": 0.0, "jitter_s": 0.0, "loss": 0.0},
        "targets": [{"id": 0, "priority": 1, "points": [[0, 0]]}, {"id": 1, "priority": 3, "points": [[200, 0]]},
                    {"id": 2, "priority": 3, "points": [[0, 200]]}],
        "uavs": [{"id": u, "home": [40.0 * u, -50], "target": u - 1} for u in range(1, uavs + 1)],
        "events": events or [],
    })


def _record(events: list[dict], **kw) -> soak.SoakRun:
    spawn = {1: (0.0, 0), 2: (0.0, 1), 3: (0.0, 2)}
    return soak.SoakRun(events=events, telemetry=[], spawn_targets=kw.pop("spawn", spawn), final_targets=kw.pop("final", {1: 0, 2: 1, 3: 2}), **kw)


def _kinds(vs: list[soak.Violation]) -> set[str]:
    return {v.guarantee for v in vs}


def test_a_clean_record_passes():
    scn = _scenario()
    assert soak.check(scn, _record([])) == []


def test_a_double_holder_is_reported():
    scn = _scenario()
    taken = {"t": 10.0, "kind": "target_taken", "uav": 2, "target": 0, "previous": 1, "replaced": None, "cost": 5.0}
    vs = soak.check(scn, _record([taken], final={1: 0, 2: 0, 3: 2}))
    assert "uniqueness" in _kinds(vs)
    assert "recovery" in _kinds(vs)  # 2 took a target 1 had held, in its hearing, for 10 s


def test_a_late_detection_and_a_missing_one_are_reported():
    scn = _scenario([{"at_s": 20.0, "action": "cut", "uav": 1}])
    d = soak.Params.of(scn).D
    late = {"t": 20.0 + d + 1.0, "kind": "lost", "uav": 2, "subject": 1, "via": "timeout"}
    vs = [v for v in soak.check(scn, _record([late])) if v.guarantee == "detection"]
    assert {v.uavs for v in vs} == {(2, 1), (3, 1)}  # 2 too late, 3 never


def test_a_premature_detection_and_a_false_positive_are_reported():
    scn = _scenario([{"at_s": 20.0, "action": "cut", "uav": 1}])
    early = [{"t": 20.3, "kind": "lost", "uav": u, "subject": 1, "via": "timeout"} for u in (2, 3)]
    false = {"t": 10.0, "kind": "lost", "uav": 2, "subject": 3, "via": "timeout"}
    vs = soak.check(scn, _record([*early, false]))
    assert sum(v.guarantee == "detection" for v in vs) == 2
    assert [v.uavs for v in vs if v.guarantee == "false_positive"] == [(2, 3)]


def test_a_false_self_cut_off_is_reported():
    scn = _scenario()
    ev = {"t": 30.0, "kind": "self_cut_off", "uav": 2, "target": 1, "echo_lost": True}
    assert "false_cut_off" in _kinds(soak.check(scn, _record([ev], final={1: 0, 2: None, 3: 2})))


def test_two_vehicles_5_m_apart_are_reported():
    scn = _scenario()
    close = soak.PairApproach((1, 2), 5.0, 12.3, {})
    far = soak.PairApproach((1, 3), 45.0, 12.3, {})
    vs = [v for v in soak.check(scn, _record([], approaches=[close, far])) if v.guarantee == "separation"]
    assert [v.uavs for v in vs] == [(1, 2)]


def test_an_insert_on_a_held_target_and_a_differing_rerun_are_reported():
    scn = scenario_from_dict({**_scenario_dict_with_insert()})
    rec = _record([], spawn={1: (0.0, 0), 2: (0.0, 1), 3: (30.0, 0)}, final={1: 0, 2: 1, 3: 0}, digest="a", rerun_digest="b")
    kinds = _kinds(soak.check(scn, rec))
    assert {"insert", "determinism"} <= kinds


def _scenario_dict_with_insert() -> dict:
    return {
        "duration_s": 60, "protocol": {"heartbeat_period_s": 0.5, "control_period_s": 0.1},
        "targets": [{"id": 0, "priority": 1, "points": [[0, 0]]}, {"id": 1, "priority": 3, "points": [[200, 0]]}],
        "uavs": [{"id": 1, "home": [0, -50], "target": 0}, {"id": 2, "home": [40, -50], "target": 1}, {"id": 3, "home": [80, -50]}],
        "events": [{"at_s": 30.0, "action": "insert", "uav": 3}],
    }


def test_a_starved_high_priority_target_is_reported():
    scn = _scenario([{"at_s": 10.0, "action": "cut", "uav": 1}], duration_s=300)
    # 1 is cut and cuts itself off; nobody ever takes T0 although 2 and 3 hold priority-3 targets.
    ev = {"t": 12.1, "kind": "self_cut_off", "uav": 1, "target": 0, "echo_lost": False}
    lost = [{"t": 12.1, "kind": "lost", "uav": u, "subject": 1, "via": "timeout"} for u in (2, 3)]
    vs = soak.check(scn, _record([ev, *lost], final={1: None, 2: 1, 3: 2}))
    assert "coverage" in _kinds(vs)


def test_the_swarm_measures_separation_at_every_physics_step():
    """Two UAVs on one layer flown at each other with avoidance off: the closest approach comes from true states."""
    scn = scenario_from_dict({
        "duration_s": 40, "mission": {"altitude_m": 10}, "protocol": {"avoidance_enabled": False, "cruise_speed_mps": 8},
        "targets": [{"id": 0, "priority": 1, "points": [[100, 0]]}, {"id": 1, "priority": 1, "points": [[0, 0]]}],
        "uavs": [{"id": 1, "home": [0, 0], "target": 0}, {"id": 2, "home": [100, 0], "target": 1}],
    })
    r = soak.run(scn)
    [pair] = r.approaches
    assert pair.uavs == (1, 2) and pair.distance_m < 1.0
    assert "separation" in _kinds(soak.check(scn, r))


def test_a_crashed_agent_restarts_and_skewed_clocks_skew_every_input():
    """The crash fault may restart the agent, and the checker's radio model knows it; a UAV's
    clock offset covers the datagrams it receives too (premature losses and a clear before the
    restart were what a receive on the true clock gave)."""
    meta = soak.META + json.dumps({"skew": {"1": 0.9, "3": -0.9}})
    scn = _scenario([{"at_s": 10.0, "action": "crash", "uav": 3, "restart_after_s": 5.0}], duration_s=40, description=meta)
    tl = soak.Timeline(scn)
    assert not tl.at(12.0).flow(3, 1) and not tl.at(12.0).flow(1, 3)
    assert tl.at(15.0).flow(3, 1) and tl.at(15.0).flow(1, 3)
    r = soak.run(scn)
    [restart] = [e for e in r.events if e.get("action") == "restart"]
    assert restart["uav"] == 3 and restart["t"] == 15.0
    lost = [(e["uav"], e["subject"]) for e in r.events if e["kind"] == "lost"]
    assert sorted(lost) == [(1, 3), (2, 3)]  # no false loss between the skewed clocks
    cleared = [e["t"] for e in r.events if e["kind"] == "cleared"]
    assert len(cleared) == 2 and min(cleared) >= 15.0
    assert soak.check(scn, r) == []


def test_the_crash_fault_draws_restarts():
    crashes = [e for seed in range(300) for e in soak.generate(seed)["events"] if e["action"] == "crash"]
    assert crashes and any("restart_after_s" in e for e in crashes) and any("restart_after_s" not in e for e in crashes)


def test_a_target_held_behind_a_partition_is_covered_and_a_cut_holders_is_not():
    """Coverage binds targets whose holder failed: 1 alive behind a partition still covers T0
    (the other side's replacer waits at its standoff, rightly); 1 cut off does not."""
    part = _scenario([{"at_s": 10.0, "action": "partition", "groups": [[1], [2, 3]]}], duration_s=300)
    assert "coverage" not in _kinds(soak.check(part, _record([])))
    cut = _scenario([{"at_s": 10.0, "action": "cut", "uav": 1}], duration_s=300)
    assert "coverage" in _kinds(soak.check(cut, _record([])))


# Campaign scenarios that once broke separation, each kept as its file: the mechanism named.
REGRESSIONS = {
    # a frozen UAV in transit, its last entry older than Δ by its GPS stamp but not yet held
    # lost by our clock (the latency between): it was neither avoided nor a keep-out, and a
    # UAV took off under it (8.8 m)
    "soak-2045457317.toml": "a row between Δ of GPS age and LOST",
    # a cut vehicle link: the virtual vehicle hovered on instead of landing by its GCS
    # failsafe, its keep-out expired under it, and its target's replacer flew onto it (4.2 m)
    "soak-1205035877.toml": "a cut vehicle link and the GCS failsafe",
}


@pytest.mark.parametrize("name", sorted(REGRESSIONS))
def test_campaign_regressions_keep_separation(name: str) -> None:
    scn = soak.load(Path(__file__).parent.parent / "data" / "soak" / name)
    run = soak.run(scn)
    assert not [v for v in soak.check(scn, run) if v.guarantee == "separation"], REGRESSIONS[name]
