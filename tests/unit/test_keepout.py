"""Keep-out volumes of silent UAVs (agent/protocol/keepout.py): pure functions of the last state
and the silent time."""
from __future__ import annotations

import math

from agent.protocol.contingency import land_time_s
from agent.protocol.keepout import (
    KeepOutParams,
    Silent,
    failsafe_clear_s,
    hold_point,
    keepouts,
    layer_clear_s,
    occupied,
    standoff_goal,
)

P = KeepOutParams(heartbeat_period_s=1.0, lost_after_s=4.0, control_period_s=0.2, mission_altitude_m=60.0,
                  safe_altitude_m=75.0, climb_rate_mps=2.5, max_speed_mps=10.0, safety_radius_m=15.0,
                  margin_m=3.0, layer_separation_m=10.0)


def silent(silent_s: float, **kw: object) -> Silent:
    base: dict = dict(uav=9, x=100.0, y=-80.0, z=60.0, vx=0.0, vy=0.0, silent_s=silent_s, heard_us=1,
                      cut_off=False, homebound=False, home=(225.0, -260.0), rank=9)
    base.update(kw)
    return Silent(**base)


def on_mission_layer(ks: list, x: float = 100.0, y: float = -80.0) -> bool:
    return occupied(x, y, 60.0, ks, P)


def test_a_hovering_silent_holder_blocks_its_point_until_the_failsafe_has_it_below_the_layer() -> None:
    clear = layer_clear_s(60.0, 60.0, P)
    assert on_mission_layer(keepouts([silent(1.0)], P))
    assert on_mission_layer(keepouts([silent(clear - P.time_margin_s - 0.5)], P))
    assert not on_mission_layer(keepouts([silent(clear)], P))
    # T + c + FS_GCS_TIMEOUT, then LAND through 10 m at 1.5 m/s
    assert math.isclose(clear, 1.0 + 0.2 + 5.0 + 10.0 / 1.5 + P.time_margin_s, rel_tol=1e-3)


def test_the_safe_layer_hold_never_expires_while_silent() -> None:
    ks = keepouts([silent(10_000.0)], P)
    assert occupied(100.0, -80.0, 75.0, ks, P)
    assert not on_mission_layer(ks)


def test_a_dead_companion_is_gone_once_landed() -> None:
    ks = keepouts([silent(failsafe_clear_s(60.0, P) + 0.1)], P)
    assert all(k.z_lo >= 60.0 for k in ks)  # only the self-cut-off hold above is left
    assert failsafe_clear_s(60.0, P) == 1.0 + 0.2 + 5.0 + land_time_s(60.0) + P.time_margin_s


def test_a_moving_silent_uav_covers_its_blind_flight_along_its_velocity() -> None:
    ks = keepouts([silent(1.0, vx=5.0)], P)
    reach = 5.0 * (1.0 + 0.2 + 5.0) + 25.0 / 5.0  # the setpoint flown to the failsafe, then braking
    assert on_mission_layer(ks, 100.0 + reach, -80.0)
    assert not on_mission_layer(ks, 100.0 - 80.0, -80.0)


def test_cut_offs_over_one_point_hold_apart_in_the_order_they_fell_silent() -> None:
    a = silent(30.0, uav=1, heard_us=1, rank=0, home=(0.0, -100.0))
    b = silent(5.0, uav=2, heard_us=2, rank=1, home=(50.0, -100.0))
    ks = keepouts([b, a], P)
    holds = {k.uav: k for k in ks if k.z_hi >= P.safe_altitude_m and k.z_lo >= P.mission_altitude_m}
    assert set(holds) == {1}  # b is still on the mission layer, moving to its hold
    hx, hy = hold_point(100.0, -80.0, [k for k in ks if k.uav == 1 and k.z_hi >= 75.0], P, (50.0, -100.0))
    assert math.hypot(hx - 100.0, hy + 80.0) >= P.contact_m
    assert occupied(hx, hy, 75.0, [k for k in ks if k.uav == 2], P)  # everyone predicts b's hold there


def test_a_goal_inside_a_keep_out_moves_to_its_edge_on_our_side() -> None:
    ks = keepouts([silent(1.0)], P)
    gx, gy = standoff_goal(100.0, -80.0, 60.0, (0.0, -80.0), ks, P)
    assert gx < 100.0 - P.contact_m + 1e-6 and abs(gy + 80.0) < 1e-6
    assert standoff_goal(100.0, -80.0, 60.0, (0.0, -80.0), keepouts([silent(100.0)], P), P) == (100.0, -80.0)


def test_after_the_end_a_cut_off_uav_keeps_a_column_at_its_home() -> None:
    ks = keepouts([silent(100.0, cut_off=True, z=75.0)], P, ended=True)
    assert occupied(225.0, -260.0, 60.0, ks, P)
    assert max(k.z_hi for k in ks) >= P.slot_altitude_m(9)
