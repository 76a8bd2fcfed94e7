"""The vehicle's mode logic without sockets: fed real pymavlink messages, stepped in simulated time."""
from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl.params import ParamError, Params, parse_param_assignment
from sitl.vehicle import Vehicle, VehicleConfig

DT = 0.02
GCS = mavlink.MAVLink(None, srcSystem=250, srcComponent=190)


def decoded(msg: mavlink.MAVLink_message) -> mavlink.MAVLink_message:
    """Round-trip through the codec so the vehicle sees exactly what a socket would deliver."""
    parser = mavlink.MAVLink(None)
    return parser.parse_buffer(msg.pack(GCS))[0]


class Sim:
    def __init__(self, **params: float) -> None:
        self.v = Vehicle(VehicleConfig(5, (0.0, 0.0), boot_delay_s=0.1, params=params), lambda t: int(t * 1e6))
        self.t = 0.0
        self.run(0.2)

    def run(self, seconds: float, until=None) -> None:
        for _ in range(round(seconds / DT)):
            self.t += DT
            self.v.tick(self.t, DT)
            if until is not None and until(self.v):
                return

    def send(self, msg: mavlink.MAVLink_message) -> list[mavlink.MAVLink_message]:
        self.v.outbox.clear()
        self.v.handle(decoded(msg), self.t)
        return list(self.v.outbox)

    def command(self, command: int, *params: float) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        out = self.send(GCS.command_long_encode(5, 1, command, 0, *p))
        return next(m.result for m in out if m.get_type() == "COMMAND_ACK")

    def mode(self, number: int) -> int:
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, 1, number)

    def airborne(self, alt: float) -> None:
        assert self.mode(4) == 0 and self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        assert self.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt) == 0
        self.run(60, until=lambda v: v.state.z > alt - 0.05)


def test_rtl_climbs_to_rtl_alt_returns_and_disarms():
    sim = Sim(RTL_LOIT_TIME=0, WPNAV_SPEED_DN=300, LAND_SPEED=200)
    sim.airborne(5)
    sim.send(GCS.set_position_target_local_ned_encode(0, 5, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b110111111000,
                                                      40, 30, -5, 0, 0, 0, 0, 0, 0, 0, 0))
    sim.run(30, until=lambda v: math.hypot(v.state.x - 30, v.state.y - 40) < 0.1)
    assert sim.mode(6) == 0
    peak = 0.0
    for _ in range(3000):
        sim.run(DT)
        peak = max(peak, sim.v.state.z)
        if not sim.v.armed:
            break
    assert peak == pytest.approx(15.0, abs=0.3)  # RTL_ALT 1500 cm
    assert not sim.v.armed and sim.v.state.z == 0.0
    assert math.hypot(sim.v.state.x, sim.v.state.y) < 0.3


def test_land_descends_at_land_speed_and_disarms():
    sim = Sim(LAND_SPEED=100, LAND_ALT_LOW=500)
    sim.airborne(12)
    assert sim.command(mavlink.MAV_CMD_NAV_LAND) == 0
    sim.run(2.5)
    assert sim.v.state.vz == pytest.approx(-1.5, abs=0.05)  # WPNAV_SPEED_DN above LAND_ALT_LOW
    sim.run(20, until=lambda v: v.state.z < 3.0)
    sim.run(1.5)
    assert sim.v.state.vz == pytest.approx(-1.0, abs=0.05)  # LAND_SPEED below it
    sim.run(20, until=lambda v: not v.armed)
    assert not sim.v.armed and sim.v.mode == "LAND"


def test_velocity_target_stops_after_guid_timeout():
    sim = Sim()
    sim.airborne(5)
    sim.send(GCS.set_position_target_local_ned_encode(0, 5, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b110111000111,
                                                      0, 0, 0, 2, 0, 0, 0, 0, 0, 0, 0))
    sim.run(2)
    assert sim.v.state.vy == pytest.approx(2.0, abs=0.01)  # NED x (north) is ENU y
    sim.run(3)
    assert abs(sim.v.state.vy) < 0.05


def test_do_change_speed_caps_guided_goto():
    sim = Sim(WPNAV_SPEED=1000)
    sim.airborne(5)
    assert sim.command(mavlink.MAV_CMD_DO_CHANGE_SPEED, 1, 4.0, -1) == 0
    sim.send(GCS.set_position_target_local_ned_encode(0, 5, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b110111111000,
                                                      0, 200, -5, 0, 0, 0, 0, 0, 0, 0, 0))
    sim.run(10)
    assert sim.v.state.vx == pytest.approx(4.0, abs=0.01)


def test_bad_targets_are_ignored():
    sim = Sim()
    sim.airborne(5)
    before = sim.v.guided
    sim.send(GCS.set_position_target_local_ned_encode(0, 5, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b110111111000,
                                                      float("nan"), 0, -5, 0, 0, 0, 0, 0, 0, 0, 0))
    sim.send(GCS.set_position_target_local_ned_encode(0, 5, 1, 99, 0b110111111000, 1, 1, -5, 0, 0, 0, 0, 0, 0, 0, 0))
    sim.send(GCS.set_position_target_local_ned_encode(0, 6, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b110111111000,
                                                      50, 50, -5, 0, 0, 0, 0, 0, 0, 0, 0))  # another system's
    assert sim.v.guided == before
    assert sim.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, float("nan")) == mavlink.MAV_RESULT_FAILED


def heartbeat(mav: mavlink.MAVLink = GCS) -> mavlink.MAVLink_message:
    return mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)


def test_gcs_failsafe_counts_only_heartbeats_from_mav_gcs_sysid():
    """ArduCopter's rule: commands and other systems' HEARTBEATs do not feed the failsafe, and
    before the first HEARTBEAT from MAV_GCS_SYSID it never triggers."""
    sim = Sim(FS_GCS_ENABLE=1, FS_GCS_TIMEOUT=2)  # MAV_GCS_SYSID 255; GCS is system 250
    sim.airborne(5)
    sim.send(heartbeat())
    sim.run(5)
    assert sim.v.mode == "GUIDED" and not sim.v.failsafe  # 250 is not the GCS: never heard, never fails
    other = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    sim.v.handle(mavlink.MAVLink(None).parse_buffer(heartbeat(other).pack(other))[0], sim.t)
    for _ in range(3):  # commands are no HEARTBEAT
        sim.command(mavlink.MAV_CMD_DO_CHANGE_SPEED, 1, 3, -1)
        sim.run(0.9)
    assert sim.v.mode == "RTL" and sim.v.failsafe  # 2 s after the HEARTBEAT, 0.9 s after a command
    texts = [m.text for m in sim.v.outbox if m.get_type() == "STATUSTEXT"]
    assert sim.v.params["MAV_GCS_SYSID"] == 255 and "GCS Failsafe" in texts


def test_gcs_failsafe_land_pauses_then_descends_and_a_heartbeat_clears_it_in_that_mode():
    sim = Sim(FS_GCS_ENABLE=5, FS_GCS_TIMEOUT=2, MAV_GCS_SYSID=250)
    sim.airborne(10)
    sim.send(heartbeat())
    sim.run(1.9)
    assert sim.v.mode == "GUIDED"
    sim.run(0.2)
    assert sim.v.mode == "LAND" and sim.v.failsafe
    sim.run(3.5)
    assert sim.v.state.z == pytest.approx(10.0, abs=0.1)  # the land pause: 4 s to let a pilot take over
    sim.run(1.5)
    assert sim.v.state.vz < -0.4
    assert sim.send(heartbeat()) == []
    sim.run(DT)
    assert not sim.v.failsafe and sim.v.mode == "LAND"  # cleared at the next check; the mode stays
    assert [m.text for m in sim.v.outbox if m.get_type() == "STATUSTEXT"] == ["GCS Failsafe Cleared"]


@pytest.mark.parametrize("value, mode", [(1, "RTL"), (2, "RTL"), (3, "RTL"), (4, "LAND"), (5, "LAND"), (6, "RTL"),
                                         (7, "BRAKE"), (99, "LAND")])
def test_gcs_failsafe_actions_follow_arducopter(value, mode):
    sim = Sim(FS_GCS_ENABLE=value, FS_GCS_TIMEOUT=1, MAV_GCS_SYSID=250)
    sim.airborne(5)
    sim.send(heartbeat())
    sim.run(1.1)
    assert sim.v.mode == mode


def test_gcs_failsafe_disarms_on_the_ground_and_fs_options_continue_a_landing():
    ground = Sim(FS_GCS_ENABLE=1, FS_GCS_TIMEOUT=1, MAV_GCS_SYSID=250)
    assert ground.mode(4) == 0 and ground.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    ground.send(heartbeat())
    ground.run(1.1)
    assert not ground.v.armed and ground.v.mode == "GUIDED"
    landing = Sim(FS_GCS_ENABLE=1, FS_GCS_TIMEOUT=1, MAV_GCS_SYSID=250, FS_OPTIONS=8)
    landing.airborne(10)
    assert landing.command(mavlink.MAV_CMD_NAV_LAND) == 0
    landing.send(heartbeat())
    landing.run(1.1)
    assert landing.v.failsafe and landing.v.mode == "LAND"


def test_a_mode_change_sends_a_heartbeat_at_once_when_switched_on():
    sim = Sim()
    sim.v.config.heartbeat_on_mode_change = True
    out = sim.send(GCS.command_long_encode(5, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0))
    assert [m.get_type() for m in out] == ["COMMAND_ACK", "HEARTBEAT"] and out[1].custom_mode == 4
    assert [m.get_type() for m in sim.send(GCS.command_long_encode(5, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 4,
                                                                  0, 0, 0, 0, 0))] == ["COMMAND_ACK"]  # same mode
    quiet = Vehicle(VehicleConfig(5, heartbeat_on_mode_change=False), lambda t: 0)
    quiet.set_mode("GUIDED")
    assert quiet.outbox == []


def test_before_the_fix_lat_lon_are_zero_and_gps_time_is_zero():
    v = Vehicle(VehicleConfig(5, (30.0, 40.0), boot_delay_s=9.0), lambda t: int((1e9 + t) * 1e6))
    v.tick(1.0, DT)
    m = v.msg_global_position_int()
    assert (m.lat, m.lon) == (0, 0) and v.msg_system_time().time_unix_usec == 0
    v.tick(9.0, DT)
    m = v.msg_global_position_int()
    assert m.lat != 0 and m.lon != 0
    plain = Vehicle(VehicleConfig(5, (30.0, 40.0), boot_delay_s=9.0, zero_position_before_fix=False), lambda t: 0)
    assert plain.msg_global_position_int().lat != 0


def test_readiness_can_come_long_after_the_fix():
    v = Vehicle(VehicleConfig(5, boot_delay_s=2.0, ready_after_s=40.0), lambda t: int((1e9 + t) * 1e6))
    v.tick(3.0, DT)
    assert v.fixed and not v.ready and v.msg_gps_raw_int().fix_type == 3
    assert v.arming_refusal() == "PreArm: Need Position Estimate"
    v.tick(40.0, DT)
    assert v.ready and v.arming_refusal() is None


def test_gps_time_offset_and_truncation_to_the_second_of_the_start():
    start = 1_700_000_000.7
    clock = lambda t: int((start + t) * 1e6)  # noqa: E731
    a = Vehicle(VehicleConfig(1, boot_delay_s=0.0, gps_whole_second=True), clock)
    b = Vehicle(VehicleConfig(2, boot_delay_s=0.0, gps_whole_second=True, gps_offset_s=0.5), clock)
    for v in (a, b):
        v.tick(10.0, DT)
    assert a.msg_system_time().time_unix_usec == 1_700_000_010_000_000  # .7 truncated away
    assert b.msg_system_time().time_unix_usec == 1_700_000_011_000_000  # started in the next second
    c = Vehicle(VehicleConfig(3, boot_delay_s=0.0, gps_offset_s=-1.25), clock)
    c.tick(10.0, DT)
    assert c.msg_system_time().time_unix_usec == 1_700_000_009_450_000


def test_timesync_requests_and_unsolicited_param_values():
    v = Vehicle(VehicleConfig(5, boot_delay_s=0.0, timesync=True, unsolicited_params=True), lambda t: 0)
    t = 0.0
    while t < 31.0:
        t = round(t + DT, 6)
        v.tick(t, DT)
    syncs = [m for m in v.outbox if m.get_type() == "TIMESYNC"]
    params = [m for m in v.outbox if m.get_type() == "PARAM_VALUE"]
    assert len(syncs) == 3 and all(m.tc1 == 0 and m.ts1 > 0 for m in syncs)
    assert [(m.param_id, m.param_value, m.param_index) for m in params] == [("STAT_RUNTIME", 30.0, 65535)]


def test_an_unknown_parameter_read_gets_param_error():
    sim = Sim()
    out = sim.send(GCS.param_request_read_encode(5, 1, b"SYSID_MYGCS", -1))
    assert [m.get_type() for m in out] == ["PARAM_ERROR"]
    assert out[0].param_id == "SYSID_MYGCS" and out[0].error == mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST
    out = sim.send(GCS.param_request_read_encode(5, 1, b"MAV_GCS_SYSID", -1))
    assert out[0].param_value == 255 and out[0].param_type == mavlink.MAV_PARAM_TYPE_INT16


def test_auto_disarm_on_the_ground_after_disarm_delay():
    sim = Sim(DISARM_DELAY=4)
    assert sim.mode(4) == 0 and sim.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    sim.run(3.5)
    assert sim.v.armed
    sim.run(1.0)
    assert not sim.v.armed


def test_param_index_read_and_set_errors():
    sim = Sim()
    out = sim.send(GCS.param_request_read_encode(5, 1, b"", 0))
    assert out[0].get_type() == "PARAM_VALUE" and out[0].param_index == 0  # by index: the index
    out = sim.send(GCS.param_set_encode(5, 1, b"NOT_A_PARAM", 1.0, mavlink.MAV_PARAM_TYPE_REAL32))
    assert [m.get_type() for m in out] == ["STATUSTEXT"]
    out = sim.send(GCS.param_set_encode(5, 1, b"WPNAV_SPEED", 250.0, mavlink.MAV_PARAM_TYPE_REAL32))
    assert out[0].param_value == 250.0 and sim.v._limits.max_speed_mps == pytest.approx(2.5)
    assert Params({"RTL_ALT": 1234.6})["RTL_ALT"] == 1235  # integer parameter
    with pytest.raises(ParamError):
        Params().set("RTL_ALT", float("inf"))
    with pytest.raises(ParamError):
        parse_param_assignment("RTL_ALT")


def test_heartbeat_reports_mode_and_armed_flag():
    sim = Sim()
    sim.airborne(3)
    hb = sim.v.msg_heartbeat()
    assert hb.custom_mode == 4 and hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.type == mavlink.MAV_TYPE_QUADROTOR and hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert sim.mode(17) == 0 and sim.v.msg_heartbeat().custom_mode == 17


def test_the_battery_drains_in_flight_and_its_failsafe_lands_once_below_batt_low_mah():
    sim = Sim(BATT_CAPACITY=1000, BATT_LOW_MAH=200, BATT_LOW_TIMER=2, BATT_FS_LOW_ACT=1, SIM_BATT_AMP=36)
    assert sim.v.msg_sys_status().battery_remaining == 100
    sim.airborne(10)  # 36 A: 10 mAh a second
    used = sim.v.battery.used_mah
    sim.run(10)
    assert sim.v.battery.used_mah - used == pytest.approx(100.0, rel=0.02)
    status = sim.v.msg_sys_status()
    assert status.battery_remaining == sim.v.battery.remaining_pct(1000) < 100 and status.current_battery == 3600
    sim.v.battery.set_remaining(21.0, 1000)  # 210 mAh left: below 200 in a second, then the 2 s timer
    sim.run(2.5)
    assert sim.v.mode == "GUIDED" and not sim.v.battery.failsafe
    sim.v.outbox.clear()
    sim.run(1.0)
    assert sim.v.mode == "LAND" and sim.v.battery.failsafe
    texts = [m.text for m in sim.v.outbox if m.get_type() == "STATUSTEXT"]
    assert any(t.startswith("Battery 1 is low") for t in texts) and "Battery failsafe: Land" in texts
    assert sim.v.msg_heartbeat().system_status == mavlink.MAV_STATE_CRITICAL
    assert sim.mode(4) == 0  # the pilot may take it back: the failsafe does not fire again
    sim.run(5)
    assert sim.v.mode == "GUIDED"


def test_the_gps_can_be_degraded_and_the_ekf_loses_its_absolute_position():
    sim = Sim()
    sim.run(0.2)
    good = sim.v.msg_gps_raw_int()
    assert (good.fix_type, good.eph, good.h_acc) == (3, 120, 1200)
    sim.v.set_gps(2, 8.5, False)
    bad, ekf = sim.v.msg_gps_raw_int(), sim.v.msg_ekf_status()
    assert (bad.fix_type, bad.eph, bad.h_acc) == (2, 850, 8500)
    assert not ekf.flags & mavlink.EKF_POS_HORIZ_ABS and ekf.flags & mavlink.EKF_GPS_GLITCHING
    sim.v.set_gps(3, 1.2, True)
    assert sim.v.msg_ekf_status().flags & mavlink.EKF_POS_HORIZ_ABS


def test_the_fence_lands_a_vehicle_that_leaves_its_circle_once_per_breach():
    sim = Sim(FENCE_ENABLE=1, FENCE_TYPE=3, FENCE_RADIUS=20, FENCE_ALT_MAX=30, FENCE_ACTION=2)
    sim.airborne(10)
    sim.send(GCS.set_position_target_local_ned_encode(0, 5, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b110111111000,
                                                      0, 40, -10, 0, 0, 0, 0, 0, 0, 0, 0))
    sim.run(20, until=lambda v: v.mode == "LAND")
    assert sim.v.mode == "LAND" and sim.v.fence_breached == "circle"
    assert 20.0 < math.hypot(sim.v.state.x, sim.v.state.y) < 25.0
    sim.v.outbox.clear()
    assert sim.mode(4) == 0  # the pilot takes it back outside: no second action until it was inside again
    sim.run(1.0)
    assert sim.v.mode == "GUIDED"
    assert not [m for m in sim.v.outbox if m.get_type() == "STATUSTEXT" and "Fence" in m.text]
