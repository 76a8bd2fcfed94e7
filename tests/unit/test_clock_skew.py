"""Loss detection with clocks that disagree (fusion.fresh_us): local-clock ages, GPS time for order only."""
import pytest

from agent.protocol.fusion import HeartbeatTable
from launcher.virtual import VirtualSwarm
from tests.unit.swarms import build
from tests.unit.test_fusion import cat, e

CUT_AT = 30.0


def skewed_run(skew: float, latency: float):
    """Five UAVs whose clocks read −S, −S/2, 0, +S/2, +S; UAV 5 (clock +S) is cut at CUT_AT."""
    ids = [1, 2, 3, 4, 5]
    offsets = dict(zip(ids, [-skew, -skew / 2, 0.0, skew / 2, skew], strict=True))
    scn = build(
        uavs=[(u, (40.0 * u, 0.0), u - 1) for u in ids],
        targets=[(u - 1, 1 if u == 5 else 3, (40.0 * u, 0.0)) for u in ids],
        events=[{"at_s": CUT_AT, "action": "cut", "uav": 5}],
        duration_s=CUT_AT + 15.0,
        latency_s=latency,
        heartbeat_period_s=0.5,
        control_period_s=0.1,
        max_clock_skew_s=2.0,
    )
    return scn, VirtualSwarm(scn, clock_offset_s=offsets).run().events


@pytest.mark.parametrize("skew", [0.9, -0.9])
def test_no_false_loss_and_detection_within_delta_plus_t_plus_latency(skew):
    """Pairwise disagreement 1.8 s, latency 0.2 s, Δ = 2 s: by GPS age a UAV whose clock is
    behind looks 1.8 s staler than it is (false loss before the cut), and one whose clock is
    ahead is noticed 1.8 s late. Aged by the observer's own clock neither happens."""
    latency = 0.2
    scn, events = skewed_run(skew, latency)
    cfg = scn.mission_file.protocol
    lost = [ev for ev in events if ev["kind"] == "lost" and ev.get("via") == "timeout"]
    assert not [ev for ev in lost if ev["t"] < CUT_AT], "false loss before the cut"
    cut_off = [ev for ev in events if ev["kind"] == "self_cut_off"]
    assert [ev["uav"] for ev in cut_off] == [5]
    noticed = {ev["uav"]: ev["t"] for ev in lost if ev["subject"] == 5}
    assert set(noticed) == {1, 2, 3, 4}
    bound = cfg.lost_after_s + cfg.heartbeat_period_s + latency
    assert max(noticed.values()) - CUT_AT <= bound + 1e-6, noticed


def test_entries_from_beyond_the_skew_bound_are_refused_and_counted():
    t = HeartbeatTable(1, 8)
    t.merge(cat(e(2, 100), e(3, 500)), 200, now_us=150)
    assert t.get(3) is None and t.rejected_future == 1
    assert t.fresh_us[t._slot[2]] == 150


def test_a_row_ages_by_the_local_time_it_last_got_newer():
    t = HeartbeatTable(1, 8)
    t.merge(cat(e(2, 1_000)), 10**9, now_us=5_000)
    t.merge(cat(e(2, 900)), 10**9, now_us=7_000)  # older news (a relay): no fresher
    assert t.fresh_us[t._slot[2]] == 5_000
    t.merge(cat(e(2, 1_001)), 10**9, now_us=9_000)
    assert t.fresh_us[t._slot[2]] == 9_000
    assert t.oldest_alive_fresh_us() == 9_000


def test_the_old_field_name_still_loads():
    from agent.protocol.config import ProtocolConfig
    assert ProtocolConfig(max_future_skew_s=1.5).max_clock_skew_s == 1.5
