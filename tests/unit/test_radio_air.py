"""The air (launcher/radio.py): range, Gilbert–Elliott bursts and the shared channel.

Each test drives the radio model the virtual swarm and the medium share, with positions set
as the swarm sets them from the vehicles' true states.
"""
from __future__ import annotations

import numpy as np
import pytest

from agent.protocol.mission import MissionFileError
from launcher.radio import Air, BurstSpec, CapacitySpec, LinkConditions, RadioModel, RangeSpec, hop_counts, range_adjacency
from launcher.scenario import scenario_from_dict

UAVS = [1, 2, 3, 4]


def radio(air: Air) -> RadioModel:
    return RadioModel(default=LinkConditions(0.01, 0.0, 0.0), air=air)


def line(air: Air, spacing_m: float) -> None:
    air.set_positions(UAVS, np.array([(spacing_m * i, 0.0, 30.0) for i in range(len(UAVS))]))


def test_disk_range_delivers_within_range_only_and_counts_the_rest():
    air = Air(UAVS, seed=1, range_=RangeSpec(model="disk", range_m=400))
    line(air, 300.0)
    got = radio(air).deliveries(1, UAVS, np.random.default_rng(0), now=0.0, nbytes=100)
    assert [r for r, _ in got] == [2]  # 300 m; 600 m and 900 m are out of range
    assert air.counters["out_of_range"] == 2
    got = radio(air).deliveries(2, UAVS, np.random.default_rng(0), now=0.0, nbytes=100)
    assert sorted(r for r, _ in got) == [1, 3]


def test_log_distance_loss_grows_with_distance():
    spec = RangeSpec(model="log_distance", range_m=400, path_loss_exponent=3.0, fading_sigma_db=4.0)
    air = Air([1, 2], seed=3, range_=spec)
    rates = {}
    for d in (200.0, 400.0, 800.0):
        air.set_positions([1, 2], np.array([(0.0, 0.0, 30.0), (d, 0.0, 30.0)]))
        rng = np.random.default_rng(0)
        rates[d] = np.mean([len(radio(air).deliveries(1, [2], rng, now=0.0)) for _ in range(2000)])
    # margin ±9 dB at half and double the range, over a 4 dB fading: Φ(±2.26) = 0.988 / 0.012
    assert rates[200.0] > 0.95
    assert 0.4 < rates[400.0] < 0.6
    assert rates[800.0] < 0.05
    assert spec.hearing_m > 800  # where 1 % still arrive: the channel is shared that far


def test_gilbert_elliott_loses_in_bursts_at_its_long_run_rate():
    burst = BurstSpec(mean_good_s=4.0, mean_bad_s=1.0, loss_good=0.0, loss_bad=1.0)
    air = Air([1, 2], seed=5, burst=burst)
    rng = np.random.default_rng(0)
    got = np.array([len(radio(air).deliveries(1, [2], rng, now=0.1 * i)) for i in range(50_000)])
    lost = 1 - got
    assert abs(lost.mean() - burst.mean_loss) < 0.03  # 0.2
    runs = np.diff(np.flatnonzero(np.diff(np.concatenate(([0], lost, [0]))) != 0))[::2]
    # a burst lasts 1 s on average: about 10 datagrams at 10/s; independent loss at 20 % gives runs of 1.25
    assert runs.mean() > 6


def test_channel_queues_up_to_its_limit_then_drops_and_counts():
    cap = CapacitySpec(bytes_per_s=1000, max_queue_s=1.0)
    air = Air(UAVS, seed=0, capacity=cap)
    r = radio(air)
    rng = np.random.default_rng(0)
    delays = []
    for sender in UAVS:  # all at t = 0, 500 bytes each: 0.5 s of air apiece
        got = r.deliveries(sender, UAVS, rng, now=0.0, nbytes=500)
        delays.append(sorted({round(d, 6) for _, d in got}))
    # waits 0, 0.5, 1.0 s then the fourth would wait 1.5 s > 1 s: dropped; each delay is wait + air + latency
    assert delays == [[0.51], [1.01], [1.51], []]
    assert air.counters["channel_full"] == 1
    assert air.counters["queued"] == 2
    assert air.describe(10.0)["utilisation"]["mean"] == pytest.approx(0.15)


def test_the_channel_is_shared_only_within_hearing():
    cap = CapacitySpec(bytes_per_s=1000, max_queue_s=0.0)
    air = Air(UAVS, seed=0, range_=RangeSpec(model="disk", range_m=100), capacity=cap)
    air.set_positions(UAVS, np.array([(0.0, 0, 30), (50.0, 0, 30), (5000.0, 0, 30), (5050.0, 0, 30)]))
    r = radio(air)
    rng = np.random.default_rng(0)
    assert [u for u, _ in r.deliveries(1, UAVS, rng, 0.0, 500)] == [2]
    assert [u for u, _ in r.deliveries(3, UAVS, rng, 0.0, 500)] == [4]  # far away: its own channel is free
    assert r.deliveries(2, UAVS, rng, 0.0, 500) == []  # heard 1's transmission: busy, and no queue
    assert air.counters["channel_full"] == 1


def test_the_air_leaves_the_link_conditions_draws_as_they_were():
    """With everyone in range, the air changes nothing of who gets a datagram or its delay:
    its own draws come from its own generator, the link conditions' from the run's."""
    plain = RadioModel(default=LinkConditions(0.02, 0.01, 0.3))
    air = Air(UAVS, seed=4, range_=RangeSpec(model="log_distance", range_m=1e5), burst=BurstSpec(loss_bad=0.0))
    line(air, 10.0)
    aired = RadioModel(default=LinkConditions(0.02, 0.01, 0.3), air=air)
    a, b = np.random.default_rng(9), np.random.default_rng(9)
    for i in range(50):
        got_a = plain.deliveries_array(1 + i % 4, np.array(UAVS), a)
        got_b = aired.deliveries_array(1 + i % 4, np.array(UAVS), b, now=0.1 * i, nbytes=500)
        assert got_a[0].tolist() == got_b[0].tolist()
        assert np.allclose(got_a[1], got_b[1])


def test_hops_over_a_line():
    xyz = np.array([(300.0 * i, 0.0, 0.0) for i in range(5)])
    hops = hop_counts(range_adjacency(RangeSpec(range_m=400), xyz), 0)
    assert hops.tolist() == [0, 1, 2, 3, 4]
    xyz[4] = (5000.0, 0, 0)
    assert hop_counts(range_adjacency(RangeSpec(range_m=400), xyz), 0).tolist() == [0, 1, 2, 3, -1]


def _scenario(radio: dict) -> dict:
    return {"name": "t", "duration_s": 10, "radio": radio, "targets": [{"id": 0, "priority": 1, "points": [[0, 0]]}],
            "uavs": [{"id": 1, "home": [0, 0], "target": 0}]}


def test_scenario_radio_sub_tables_and_their_errors():
    assert scenario_from_dict(_scenario({})).radio.air([1], 0) is None
    scn = scenario_from_dict(_scenario({"range": {"range_m": 500}, "capacity": {"bytes_per_s": 8000}}))
    assert scn.radio.range.range_m == 500 and scn.radio.capacity.max_queue_s == 0.1
    assert isinstance(scn.radio.air([1], 0), Air)
    with pytest.raises(MissionFileError, match=r"<scenario>: field 'radio\.range\.range_m'"):
        scenario_from_dict(_scenario({"range": {"range_m": -1}}))
    with pytest.raises(MissionFileError, match=r"field 'radio\.burst\.loss_bad'"):
        scenario_from_dict(_scenario({"burst": {"loss_bad": 2}}))
    with pytest.raises(MissionFileError, match=r"field 'radio\.range\.model'"):
        scenario_from_dict(_scenario({"range": {"range_m": 5, "model": "cone"}}))
