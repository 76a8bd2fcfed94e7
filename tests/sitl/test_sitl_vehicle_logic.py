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


def test_failsafe_waits_for_the_client_to_be_heard_then_fires_once():
    sim = Sim(FS_GCS_ENABLE=10, FS_GCS_TIMEOUT=2)  # 10: LOITER, this simulator's extension
    sim.v.controller_heard = None
    sim.v.armed, sim.v.landed, sim.v.mode = True, False, "GUIDED"
    sim.v.state = type(sim.v.state)(z=10.0)
    sim.run(5)
    assert sim.v.mode == "GUIDED"  # never heard: no failsafe
    sim.send(GCS.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0))
    sim.send(GCS.command_long_encode(5, 1, mavlink.MAV_CMD_DO_CHANGE_SPEED, 0, 1, 3, -1, 0, 0, 0, 0))
    sim.run(1.5)
    assert sim.v.mode == "GUIDED"
    sim.run(1.0)
    assert sim.v.mode == "LOITER" and sim.v.failsafe
    texts = [m.text for m in sim.v.outbox if m.get_type() == "STATUSTEXT"]
    assert "GCS Failsafe - LOITER" in texts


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
    assert out[0].get_type() == "PARAM_VALUE" and out[0].param_index == 0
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
