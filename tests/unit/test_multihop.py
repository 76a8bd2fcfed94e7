"""Range-limited radios: losses detected over several hops, within the hop bound, in both heartbeat modes."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from launcher.radio import RangeSpec, hop_counts, range_adjacency
from launcher.scenario import load_scenario, scenario_from_dict
from launcher.summary import detection_bound_s, summarize
from launcher.virtual import VirtualSwarm
from tests.unit.swarms import holders

ROOT = __import__("pathlib").Path(__file__).resolve().parents[2]
RANGE_M = 400.0


def _run(scn):
    sw = VirtualSwarm(scn)
    rec = sw.run()
    return sw, summarize(scn, "virtual", sw.seed, rec.events, rec.telemetry, separation=sw.separation,
                         bandwidth=sw.radio_summary()), rec.events


@pytest.mark.parametrize("name", ["multihop-ladder", "multihop-ladder-budgeted"])
def test_a_loss_two_hops_away_is_detected_replaced_and_recovered(name):
    scn = load_scenario(ROOT / "configs" / f"{name}.toml")
    _, s, events = _run(scn)
    (loss,) = s["losses"]
    assert sorted(set(loss["hops"].values())) == [1, 2, 3, 4]
    assert set(loss["detected_at_s"]) == set(loss["hops"])  # everyone, however far
    for obs, t in loss["detected_at_s"].items():
        assert t - loss["cut_at_s"] <= detection_bound_s(scn.mission_file.protocol, scn.radio, loss["hops"][obs]) + 1e-6
    assert loss["replacement"]["uav"] == 6 and loss["replacement"]["arrived_at_s"] is not None
    assert loss["recovery"] == {"target": 5, "arrived_at_s": loss["recovery"]["arrived_at_s"]}
    false = [e for e in events if e["kind"] == "lost" and e["subject"] != 1 and e["uav"] != 1]
    assert false == []  # 0 % loss: no false loss at any hop count
    assert s["min_separation_m"] >= 30.0
    assert s["violations"] == []
    assert s["bandwidth"]["counters"]["out_of_range"] > 0  # the far ends never heard each other directly


@st.composite
def chains(draw):
    """UAVs on a random chain with hops of 150-380 m (so the graph is connected), a victim whose
    loss leaves it connected, a heartbeat mode, and maybe a partition that heals."""
    n = draw(st.integers(4, 7))
    pts = [(0.0, 0.0)]
    for _ in range(n - 1):
        step = draw(st.floats(150, 380))
        ang = draw(st.floats(-1.2, 1.2))
        x, y = pts[-1]
        pts.append((x + step * np.cos(ang), y + step * np.sin(ang)))
    xyz = np.array([(x, y, 30.0) for x, y in pts])
    adj = range_adjacency(RangeSpec(range_m=RANGE_M), xyz)
    keep = [v for v in range(n) if (hop_counts(np.delete(np.delete(adj, v, 0), v, 1), 0 if v else 1) >= 0).all()]
    victim = draw(st.sampled_from(keep))
    mode = draw(st.sampled_from(["full", "budgeted"]))
    split = draw(st.booleans())
    return pts, victim, mode, split, draw(st.integers(0, 2**16))


@settings(max_examples=max(4, settings.default.max_examples // 12), deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(chains())
def test_every_live_uav_learns_of_every_loss_within_the_hop_bound(chain):
    pts, victim, mode, split, seed = chain
    n = len(pts)
    ids = list(range(1, n + 1))
    events = [{"at_s": 20.0, "action": "cut", "uav": ids[victim]}]
    if split:  # afterwards: a partition across the chain, then the heal
        events += [{"at_s": 40.0, "action": "partition", "groups": [ids[: n // 2], ids[n // 2:]]},
                   {"at_s": 60.0, "action": "heal"}]
    scn = scenario_from_dict({
        "name": "chain", "duration_s": 110.0, "seed": seed,
        "protocol": {"heartbeat_period_s": 0.5, "control_period_s": 0.1, "cruise_speed_mps": 10.0, "avoidance_enabled": False,
                     "heartbeat_mode": mode, "heartbeat_budget_bytes": 300, "relay_every_periods": 2},
        "radio": {"latency_s": 0.02, "jitter_s": 0.01, "range": {"range_m": RANGE_M}},
        "targets": [{"id": i, "priority": 3, "points": [list(p)]} for i, p in enumerate(pts)],
        "uavs": [{"id": u, "home": list(pts[i]), "target": i} for i, u in enumerate(ids)],
        "events": events,
    })
    sw, s, _ = _run(scn)
    (loss,) = s["losses"]
    live = {str(u) for u in ids if u != ids[victim]}
    assert set(loss["detected_at_s"]) == live
    for obs, t in loss["detected_at_s"].items():
        assert 1 <= loss["hops"][obs] <= n - 1
        assert t - 20.0 <= detection_bound_s(scn.mission_file.protocol, scn.radio, loss["hops"][obs]) + 1e-6
    for target, us in holders(sw).items():
        assert len(us) == 1, f"target {target} held by {us} after the heal"
