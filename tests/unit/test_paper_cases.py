"""Table 4, Cases 1-3 in virtual time: the paper's outcomes, detection within Δ + T."""
from pathlib import Path

import pytest

from launcher.scenario import load_scenario
from launcher.summary import summarize
from launcher.virtual import VirtualSwarm

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def run(case: int, seed: int | None = None):
    scn = load_scenario(CONFIGS / f"paper-case{case}.toml")
    sw = VirtualSwarm(scn, seed)
    rec = sw.run()
    return scn, rec, summarize(scn, "virtual", sw.seed, rec.events, rec.telemetry, separation=sw.separation)


@pytest.fixture(scope="module", params=[1, 2, 3])
def case(request):
    return request.param, *run(request.param)


EXPECTED = {
    # case: (lost UAV, its target, replacer or None, target the lost UAV recovers to)
    1: (9, 9, 0, 0),
    2: (0, 0, None, 0),
    3: (1, 1, 0, 0),
}


def test_outcome_matches_the_paper(case):
    n, _scn, _rec, s = case
    lost, target, replacer, recovered = EXPECTED[n]
    [loss] = s["losses"]
    assert loss["uav"] == lost and loss["target"] == target
    if replacer is None:
        assert loss["replacement"] is None
    else:
        assert loss["replacement"]["uav"] == replacer and loss["replacement"]["target"] == target
        assert loss["replacement"]["arrived_at_s"] < loss["restored_at_s"]
    assert loss["recovery"]["target"] == recovered
    fa = s["final_assignment"]
    assert fa[str(target)] == (replacer if replacer is not None else lost)
    assert fa[str(recovered)] == lost


def test_every_other_uav_detects_the_loss_within_delta_plus_t(case):
    _n, _scn, _rec, s = case
    [loss] = s["losses"]
    others = {str(u) for u in s["uavs"]} - {str(loss["uav"])}
    assert set(loss["detected_at_s"]) == others
    bound = s["params"]["lost_after_s"] + s["params"]["heartbeat_period_s"]
    for t in loss["detected_at_s"].values():
        assert loss["cut_at_s"] < t <= loss["cut_at_s"] + bound


def test_cut_off_uav_climbs_to_the_safe_altitude_and_holds(case):
    _n, scn, rec, s = case
    [loss] = s["losses"]
    q = loss["uav"]
    held = [r for r in rec.telemetry if r[1] == q and loss["cut_at_s"] + 20 <= r[0] <= loss["restored_at_s"]]
    assert held and all(abs(r[4] - scn.mission_file.protocol.safe_altitude_m) < 1.0 for r in held)
    assert all(r[8] == "SAFE_HOLD" for r in held)


def test_protocol_invariants_hold(case):
    _n, _scn, _rec, s = case
    assert [v for v in s["violations"] if "separation" not in v] == []


def test_a_run_is_reproducible_from_its_seed():
    a = run(3, seed=7)[1]
    b = run(3, seed=7)[1]
    assert a.events == b.events and a.telemetry == b.telemetry
