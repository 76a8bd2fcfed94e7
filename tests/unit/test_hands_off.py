"""Hands off (agent/protocol/core.py ``Agent.set_hands_off``, agent/protocol/handsoff.py): a
vehicle in a mode its agent did not command is replaced like a lost holder, avoided as a
keep-out, and recovers from where it is once handed back."""
from __future__ import annotations

import math
from pathlib import Path

import pytest

from agent.protocol import heartbeat as hb
from agent.protocol.handsoff import HandsOff, keepout
from agent.protocol.keepout import KeepOutParams, occupied
from launcher.scenario import load_scenario
from launcher.virtual import VirtualSwarm
from tests.unit.swarms import build

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
P = KeepOutParams(heartbeat_period_s=1.0, lost_after_s=4.0, control_period_s=0.2, mission_altitude_m=30.0,
                  safe_altitude_m=45.0, climb_rate_mps=2.5, max_speed_mps=10.0, safety_radius_m=15.0,
                  margin_m=3.0, layer_separation_m=10.0)


def test_the_keepout_covers_a_period_of_flight_at_full_acceleration_and_reaches_the_ground() -> None:
    still = keepout(HandsOff(1, 0.0, 60.0, 30.0, 0.0, 0.0, 0.0), P)
    assert math.isclose(still.r, 3.0 + 2.5 / 2)  # margin + a t²/2 over T = 1 s
    assert still.z_lo == 0.0 and still.z_hi > 30.0 + 2.5
    moving = keepout(HandsOff(1, 0.0, 60.0, 30.0, 4.0, 3.0, 1.0), P)  # 5 m/s, an entry 1 s old: 2 s ahead
    assert math.isclose(moving.r, 3.0 + 5.0 * 2.0 + 2.5 * 4.0 / 2)
    assert occupied(0.0, 60.0 + moving.r + P.contact_m - 0.5, 30.0, [moving], P)


def _three(events: list[dict]) -> VirtualSwarm:
    scn = build([(1, (0.0, -40.0), 1), (2, (40.0, -40.0), 2), (3, (-40.0, -40.0), 0)],
                [(0, 3, (-60.0, 40.0)), (1, 1, (0.0, 60.0)), (2, 3, (60.0, 40.0))],
                events=events, duration_s=70.0, avoidance_enabled=True, cruise_speed_mps=5.0)
    return VirtualSwarm(scn)


def test_the_core_commands_nothing_and_claims_nothing_while_hands_off() -> None:
    sw = _three([{"at_s": 30, "action": "rc-mode", "uav": 1, "mode": "LOITER"}])
    seen: list[tuple[float, object, int, int]] = []

    def watch(s: VirtualSwarm) -> None:
        a = s.uavs[1].agent
        if s.t >= 30.0:
            own = a.own_entry(s._gps(1))[0]
            seen.append((s.t, a.hands_off, int(own["mode"]), int(own["target"])))

    rec = sw.run(watch)
    assert all(ho is not None and mode == hb.Mode.HANDS_OFF and target == hb.NONE_ID for _, ho, mode, target in seen)
    off = [e for e in rec.events if e.get("kind") == "hands_off"]
    assert off == [{"t": 30.0, "kind": "hands_off", "uav": 1, "mode": "LOITER", "target": 1}]
    assert not [e for e in rec.events if e["uav"] == 1 and e.get("kind", "").startswith(("contention", "target"))]
    # the vehicle hovers where the pilot left it: the agent's setpoints were not flown
    rows = [r for r in rec.telemetry if r.uav == 1 and r.t >= 33.0]  # once braked
    assert max(math.hypot(r.x - rows[0].x, r.y - rows[0].y) for r in rows) < 1.0
    assert {r.mode for r in rows} == {"HANDS_OFF"}


@pytest.mark.slow(seconds=10)
def test_a_pilot_switch_on_the_priority_1_holder_in_virtual_time() -> None:
    """configs/rc-loiter-3uav.toml: LOITER on UAV 1 (T1, priority 1) at 30 s, GUIDED back at 80 s.
    Hands off, exactly one replacement of T1, at least 2r between every pair on one layer at
    every physics step, and UAV 1 recovers to the target left free once handed back."""
    sw = VirtualSwarm(load_scenario(CONFIGS / "rc-loiter-3uav.toml"))
    rec = sw.run()
    min_sep, where = sw.separation.min_separation()
    assert min_sep is not None and min_sep >= 2 * sw.cfg.safety_radius_m, (min_sep, where)
    taken = [e for e in rec.events if e.get("kind") == "target_taken" and 30.0 <= e["t"] < 80.0]
    assert [(e["uav"], e["target"]) for e in taken] == [(2, 1)]
    # the replacer holds at the edge of the hovering vehicle's keep-out, never on top of it
    hover = [r for r in rec.telemetry if r.uav == 1 and 31.0 <= r.t < 80.0]
    near = [r for r in rec.telemetry if r.uav == 2 and 31.0 <= r.t < 80.0]
    gap = min(math.hypot(a.x - b.x, a.y - b.y) for a, b in zip(hover, near, strict=True))
    assert gap >= 2 * (sw.cfg.safety_radius_m + sw.cfg.avoidance_margin_m) - 3.0, gap
    on = [e for e in rec.events if e.get("kind") == "hands_on"]
    assert [(e["uav"], e["by"], e["t"]) for e in on] == [(1, "guided", 80.0)]
    done = [e for e in rec.events if e.get("kind") == "recovery_done" and e["uav"] == 1]
    assert done and done[0]["target"] == 2 and done[0]["t"] < 120.0


def _hands_off_peer(h_acc_dm: int) -> float:
    """The keep-out radius an agent builds for a peer announcing HANDS_OFF with this accuracy."""
    from agent.protocol.core import Agent, VehicleSample
    from agent.protocol.mission import Mission

    scn = build([(1, (0.0, 0.0), 0), (2, (50.0, 0.0), 1)], [(0, 1, (0.0, 50.0)), (1, 3, (50.0, 50.0))])
    agent = Agent(1, Mission.from_file(scn.mission_file), scn.mission_file.protocol)
    agent.update_vehicle(100.0, VehicleSample(0.0, 0.0, 60.0))
    peer = hb.empty_entries(1)
    peer[0]["uav"], peer[0]["mode"], peer[0]["gps_us"] = 2, int(hb.Mode.HANDS_OFF), 100_000_000
    peer[0]["f"][:3] = (50.0, 50.0, 60.0)
    peer[0]["target"] = peer[0]["want"] = peer[0]["replacement"] = hb.NONE_ID
    peer[0]["fix"], peer[0]["h_acc_dm"], peer[0]["battery"] = 3, h_acc_dm, 80
    agent.receive(100.0, hb.encode(2, 0, 100_000_000, peer, hb.empty_entries(0)))
    agent.tick(100.0)
    (k,) = [k for k in agent._keepouts if k.uav == 2]
    return k.r


def test_a_keepout_grows_by_the_reported_accuracy_beyond_the_distance_tolerance() -> None:
    good, unknown, bad = _hands_off_peer(12), _hands_off_peer(hb.H_ACC_UNKNOWN), _hands_off_peer(80)
    assert good == unknown  # 1.2 m is within Δd = 2 m: the margins cover it
    assert bad == pytest.approx(good + 8.0 - 2.0)


@pytest.mark.parametrize("argv, req", [
    (["rc-mode", "loiter", "515"], {"op": "rc_mode", "uav": 2, "mode": "LOITER"}),
    (["battery", "14", "515"], {"op": "battery", "uav": 2, "remaining_pct": 14.0}),
    (["gps-degrade", "515", "--eph", "8", "--ekf-bad"], {"op": "gps", "uav": 2, "fix_type": 3, "eph_m": 8.0, "ekf_ok": False}),
])
def test_uav_fault_sends_the_vehicle_events_to_the_sitl(argv: list[str], req: dict) -> None:
    """The same actions as the scenario events: one request each to the sitl's control interface."""
    from launcher.fault import _event, build_parser, event_request

    e = _event(build_parser().parse_args(argv))
    assert event_request(e, {514: 1, 515: 2}) == ("sitl", req)
