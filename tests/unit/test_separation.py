"""summary.json's separation comes from the vehicles' true states, every physics step."""
from __future__ import annotations

import numpy as np

from launcher.separation import SeparationMeter
from launcher.summary import min_separation, summarize
from launcher.virtual import VirtualSwarm
from tests.unit.swarms import build


def _crossing(meter: SeparationMeter, dt: float, z_b: float = 50.0) -> None:
    """UAV 1 flies east at 12 m/s, UAV 2 west, on one line: they meet at t = 5 s."""
    for k in range(int(10 / dt) + 1):
        t = k * dt
        p = meter.positions()
        p[0] = (-60 + 12 * t, 0.0, 50.0)
        p[1] = (60 - 12 * t, 3.0, z_b)
        meter.observe(t, p)


def test_a_pass_between_telemetry_samples_is_measured():
    fine = SeparationMeter([1, 2], layer_separation_m=10.0)
    _crossing(fine, 0.1)
    coarse = SeparationMeter([1, 2], layer_separation_m=10.0)
    _crossing(coarse, 0.9)  # a 1 Hz-like sample misses the meeting point
    assert fine.min_separation()[0] < 3.5
    assert coarse.min_separation()[0] > 5.0
    [a] = fine.closest_approach()
    assert a["pair"] == [1, 2] and a["same_layer"] and abs(a["t"] - 5.0) < 0.11


def test_pairs_on_different_layers_or_on_the_ground_do_not_count():
    m = SeparationMeter([1, 2], layer_separation_m=10.0)
    _crossing(m, 0.1, z_b=61.0)
    assert m.min_separation() == (None, [])
    [a] = m.closest_approach()
    assert not a["same_layer"] and a["distance_m"] < 3.5
    ground = SeparationMeter([1, 2, 3], layer_separation_m=10.0)
    p = ground.positions()
    p[0], p[1] = (0, 0, 0.4), (1, 0, 0.4)  # both below 0.5 m: not airborne
    ground.observe(0.0, p)  # UAV 3 not spawned (NaN)
    assert ground.min_separation() == (None, []) and ground.closest_approach() == []


def test_the_virtual_swarm_measures_every_physics_step_of_every_vehicle():
    scn = build(uavs=[(1, (0, 0), 0), (2, (60, 0), 1)], targets=[(0, 1, (0, 200)), (1, 3, (60, 200))],
                events=[{"at_s": 15.0, "action": "cut", "uav": 1}], duration_s=30.0)
    sw = VirtualSwarm(scn)
    rec = sw.run()
    steps = round(30.0 / 0.1)
    assert sw.separation.samples == steps
    s = summarize(scn, "virtual", sw.seed, rec.events, rec.telemetry, separation=sw.separation)
    [a] = s["closest_approach"]
    assert a["pair"] == [1, 2] and a["same_layer"]
    assert s["min_separation_m"] == a["distance_m"] <= min_separation(rec.telemetry, 10.0)[0] + 1e-9
    assert s["separation_samples"] == steps


def test_without_a_meter_the_summary_reports_separation_as_not_measured():
    scn = build(uavs=[(1, (0, 0), 0), (2, (60, 0), 1)], targets=[(0, 1, (0, 200)), (1, 3, (60, 200))], duration_s=10.0)
    rec = VirtualSwarm(scn).run()
    s = summarize(scn, "virtual", 0, rec.events, rec.telemetry)
    assert s["min_separation_m"] is None and s["closest_approach"] == []
    assert np.isfinite(min_separation(rec.telemetry, 10.0)[0] or np.inf)
