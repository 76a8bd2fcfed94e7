"""One simulated ArduCopter: flight modes, arming, GUIDED targets, failsafe, telemetry.

Sans-IO: ``handle(msg, now)`` consumes a decoded MAVLink message, ``tick(now, dt)``
advances the physics and the mode logic, ``due(now)`` yields the telemetry that is due.
Everything the vehicle says goes to ``outbox`` as pymavlink message objects; the server
packs and sends them. ``now`` is simulation seconds since boot.

The frame is sitl.model's local ENU about the mission origin; MAVLink's NED and
lat/lon/alt appear only in the messages built here. The EKF origin (what
LOCAL_POSITION_NED and MAV_FRAME_LOCAL_NED are relative to) is the vehicle's home, as in
ArduPilot, where the EKF origin is set where the vehicle boots.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavkit.geo import Origin
from mavkit.modes import CopterMode
from sitl import model
from sitl.health import FENCE_ACTIONS, Battery, GpsQuality, batt_fs_action, fence_breach
from sitl.model import Command, State
from sitl.params import (
    FS_OPTION_CONTINUE_IF_LANDING,
    FS_OPTION_GCS_CONTINUE_IF_PILOT_CONTROL,
    PARAM_NAMES,
    ParamError,
    Params,
    fs_gcs_action,
)

# The ArduCopter modes this simulator flies, by name.
MODES: dict[str, int] = {m.name: int(m) for m in (
    CopterMode.STABILIZE, CopterMode.ALT_HOLD, CopterMode.GUIDED, CopterMode.LOITER, CopterMode.RTL,
    CopterMode.LAND, CopterMode.POSHOLD, CopterMode.BRAKE,
)}
MODE_NAMES: dict[int, str] = {number: name for name, number in MODES.items()}
HOLD_MODES = {"STABILIZE", "ALT_HOLD", "LOITER", "POSHOLD", "BRAKE"}
NOT_ARMABLE = {"LAND", "BRAKE", "RTL"}
FORCE_MAGIC = 21196  # ArduPilot's "force" value for arm/disarm param2
G = 9.80665

# Default telemetry rates (Hz), close to what a ground station asks ArduCopter for.
DEFAULT_RATES: dict[int, float] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 2.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 4.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 4.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 4.0,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: 2.0,
    mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT: 1.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
}

# ArduPilot's REQUEST_DATA_STREAM groups, restricted to the messages this vehicle has.
STREAM_GROUPS: dict[int, tuple[int, ...]] = {
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: (
        mavlink.MAVLINK_MSG_ID_SYS_STATUS, mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE),
    mavlink.MAV_DATA_STREAM_POSITION: (
        mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
    mavlink.MAV_DATA_STREAM_EXTRA1: (mavlink.MAVLINK_MSG_ID_ATTITUDE,),
    mavlink.MAV_DATA_STREAM_EXTRA2: (mavlink.MAVLINK_MSG_ID_VFR_HUD,),
    mavlink.MAV_DATA_STREAM_EXTRA3: (mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT),
}
STREAM_GROUPS[mavlink.MAV_DATA_STREAM_ALL] = tuple(m for g in STREAM_GROUPS.values() for m in g)

EKF_READY_FLAGS = (
    mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_HORIZ | mavlink.EKF_VELOCITY_VERT | mavlink.EKF_POS_HORIZ_REL
    | mavlink.EKF_POS_HORIZ_ABS | mavlink.EKF_POS_VERT_ABS | mavlink.EKF_PRED_POS_HORIZ_REL
    | mavlink.EKF_PRED_POS_HORIZ_ABS
)
EKF_BOOT_FLAGS = mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_VERT | mavlink.EKF_POS_VERT_ABS
SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_AHRS | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY | mavlink.MAV_SYS_STATUS_PREARM_CHECK
)
NOT_READY_SENSORS = mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_PREARM_CHECK
# No fence here, and none breached: ArduPilot sets the geofence health bit whenever its fence has
# not failed, present or not; a ground station reads a clear bit as "fence breach".
FENCE_HEALTHY = mavlink.MAV_SYS_STATUS_GEOFENCE
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
)
FIRMWARE_VERSION = (4 << 24) | (5 << 16) | (7 << 8) | 255  # reported as ArduCopter 4.5.7 official
LAND_PAUSE_S = 4.0  # a failsafe's LAND holds this long before descending (ArduCopter's land pause)
TIMESYNC_PERIOD_S = 10.0  # ArduCopter asks for a TIMESYNC this often
STAT_RUNTIME_PERIOD_S = 30.0  # and saves (and sends) STAT_RUNTIME this often
PARAM_INDEX_UNKNOWN = 65535  # ArduCopter's param_index in PARAM_VALUEs it sends by name
# What ArduCopter SITL prints on its first MAVLink port as it boots (console text before and
# between the first frames), as ArduCopter V4.8.0-dev SITL printed it.
BOOT_BANNER = (b"\n\nInit ArduCopter V4.8.0-dev (531699d6)\n\nFree RAM: 524288\nBooting 0/0\n"
               b"0 0 0 AP_Logger_File: buffer size=204800\n")

POS_IGNORE = 0b111
VEL_IGNORE = 0b111 << 3
GLOBAL_FRAMES = {
    mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
}
AMSL_FRAMES = {mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT}


@dataclass
class Stream:
    """A periodic message: its interval (None = off) and when it is next due."""

    interval: float | None
    next_due: float = 0.0


@dataclass
class Rtl:
    """Progress through ArduCopter's RTL: climb, return, loiter, descend or land."""

    stage: str = "climb"
    alt: float = 15.0
    since: float = 0.0


@dataclass
class VehicleConfig:
    """One vehicle, and which of ArduCopter's habits it shows.

    Those a client can tell apart from a plain simulator are options: on by default where
    ArduCopter always behaves so and nothing relies on the old way (lat = lon = 0 before the
    GPS fix), off where they belong to SITL, cost test time or change timings tests rely on
    (a HEARTBEAT on every mode change: bring-up gets faster, and the core's start decision
    in the swarm test races the take-off; the boot banner, the 40 s readiness, the truncated
    GPS clock, TIMESYNC and unsolicited PARAM_VALUE).
    """

    sysid: int
    home: tuple[float, float] = (0.0, 0.0)
    origin: Origin = field(default_factory=Origin)
    boot_delay_s: float = 3.0  # GPS fix, position and GPS time from here
    params: dict[str, float] = field(default_factory=dict)
    ready_after_s: float | None = None  # EKF using GPS, armable (None: at the fix); ~40 s in ArduCopter SITL
    heartbeat_on_mode_change: bool = False
    zero_position_before_fix: bool = True
    boot_banner: bool = False
    gps_offset_s: float = 0.0  # this vehicle's GPS clock against the process's
    gps_whole_second: bool = False  # GPS time = start time truncated to the second + simulated time
    timesync: bool = False  # TIMESYNC requests every 10 s
    unsolicited_params: bool = False  # PARAM_VALUE of STAT_RUNTIME every 30 s

    @property
    def ready_s(self) -> float:
        return self.boot_delay_s if self.ready_after_s is None else max(self.ready_after_s, self.boot_delay_s)


class Vehicle:
    """An ArduCopter-like multicopter behind a MAVLink GUIDED interface."""

    def __init__(self, config: VehicleConfig, gps_clock_us: Callable[[float], int]) -> None:
        self.sysid = config.sysid
        self.home = config.home
        self.origin = config.origin
        self.config = config
        self.boot_delay_s = config.boot_delay_s
        self.gps_clock_us = gps_clock_us
        self.params = Params({"SYSID_THISMAV": config.sysid, **config.params})
        self._gps_offset_us = round(config.gps_offset_s * 1e6)
        self.mav = mavlink.MAVLink(None, srcSystem=config.sysid, srcComponent=mavlink.MAV_COMP_ID_AUTOPILOT1)
        self.state = State(x=config.home[0], y=config.home[1])
        self.accel = (0.0, 0.0)
        self.yaw = 0.0
        self.mode = "STABILIZE"
        self.armed = False
        self.landed = True
        self.landed_since = 0.0
        self.fixed = False  # GPS fix and position
        self.ready = False  # EKF using GPS: armable
        self.guided: Command = model.hold()
        self.guided_set_at = 0.0
        self.guided_speed: float | None = None
        self.rtl = Rtl()
        self.land_xy = config.home
        self.gcs_heard: float | None = None  # last HEARTBEAT from MAV_GCS_SYSID
        self.failsafe = False
        self.battery = Battery()
        self.gps = GpsQuality()
        self.fence_breached: str | None = None
        self.land_pause_until = -math.inf
        self._timesync_at = TIMESYNC_PERIOD_S
        self._runtime_at = STAT_RUNTIME_PERIOD_S
        self.outbox: list[mavlink.MAVLink_message] = []
        self.streams = {msg_id: Stream(1.0 / hz) for msg_id, hz in DEFAULT_RATES.items()}
        self.next_due = 0.0
        self._limits = self.params.limits()
        self.now = 0.0
        self.ignored_targets = 0

    # ----------------------------------------------------------------- input

    def handle(self, msg: mavlink.MAVLink_message, now: float) -> None:
        """React to one message from a client, as ArduCopter's GCS_MAVLINK would."""
        self.now = now
        if msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == int(self.params["MAV_GCS_SYSID"]):
            self.gcs_heard = now  # only this feeds the GCS failsafe, as in GCS_MAVLINK::handle_heartbeat
        target = getattr(msg, "target_system", 0)
        if target not in (0, self.sysid):
            return
        handler = _HANDLERS.get(msg.get_type())
        if handler is not None:
            handler(self, msg)

    def _on_command_long(self, msg: mavlink.MAVLink_message) -> None:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        at = len(self.outbox)
        self._ack(msg, msg.command, self._run_command(msg.command, p, None), at)

    def _on_command_int(self, msg: mavlink.MAVLink_message) -> None:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x / 1e7, msg.y / 1e7, msg.z)
        at = len(self.outbox)
        self._ack(msg, msg.command, self._run_command(msg.command, p, msg.frame), at)

    def _ack(self, msg: mavlink.MAVLink_message, command: int, result: int, at: int | None = None) -> None:
        """COMMAND_ACK to the sender, placed ahead of what the command itself produced (at ``at``)."""
        ack = self.mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        self.outbox.insert(len(self.outbox) if at is None else at, ack)

    def _run_command(self, command: int, p: tuple[float, ...], frame: int | None) -> int:
        handler = _COMMANDS.get(command)
        if handler is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        try:
            return handler(self, p, frame)
        except (ValueError, OverflowError) as exc:  # NaN/huge params: refuse, never crash
            self.say(mavlink.MAV_SEVERITY_WARNING, f"Bad command {command}: {exc}")
            return mavlink.MAV_RESULT_DENIED

    # ----------------------------------------------------------------- commands

    def _cmd_arm(self, p: tuple[float, ...], _frame: int | None) -> int:
        force = int(p[1]) == FORCE_MAGIC
        if p[0] == 0.0:
            if self.armed:
                self.disarm("command")
            return mavlink.MAV_RESULT_ACCEPTED
        if self.armed:
            return mavlink.MAV_RESULT_ACCEPTED
        refusal = None if force else self.arming_refusal()
        if refusal:
            self.say(mavlink.MAV_SEVERITY_CRITICAL, refusal)
            return mavlink.MAV_RESULT_FAILED
        self.armed = True
        self.landed = self.state.on_ground
        self.landed_since = self.now
        self.guided = model.hold()
        self.say(mavlink.MAV_SEVERITY_INFO, "Arming motors")
        return mavlink.MAV_RESULT_ACCEPTED

    def arming_refusal(self) -> str | None:
        """The pre-arm failure ArduCopter would report now, or None when armable."""
        if self.mode in NOT_ARMABLE:
            return "Arm: Mode not armable"
        if self.params["ARMING_CHECK"] != 0 and not self.ready:
            return "PreArm: Need Position Estimate"
        return None

    def disarm(self, why: str) -> None:
        self.armed = False
        self.guided = model.hold()
        self.say(mavlink.MAV_SEVERITY_INFO, f"Disarming motors ({why})")

    def _cmd_takeoff(self, p: tuple[float, ...], _frame: int | None) -> int:
        alt = float(p[6])
        if not (self.armed and self.mode == "GUIDED" and self.landed) or not math.isfinite(alt) or alt <= 0.0:
            return mavlink.MAV_RESULT_FAILED
        self.landed = False
        self._set_guided(model.goto(self.state.x, self.state.y, alt, self.guided_speed))
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_do_set_mode(self, p: tuple[float, ...], _frame: int | None) -> int:
        if not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_UNSUPPORTED
        return self._mode_result(int(p[1]))

    def _mode_result(self, custom_mode: int) -> int:
        name = MODE_NAMES.get(custom_mode)
        if name is None:
            self.say(mavlink.MAV_SEVERITY_WARNING, f"Mode change to {custom_mode} failed: unknown mode")
            return mavlink.MAV_RESULT_FAILED
        self.set_mode(name)
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_rtl(self, _p: tuple[float, ...], _frame: int | None) -> int:
        self.set_mode("RTL")
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_land(self, _p: tuple[float, ...], _frame: int | None) -> int:
        self.set_mode("LAND")
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_change_speed(self, p: tuple[float, ...], _frame: int | None) -> int:
        speed = float(p[1])
        if not math.isfinite(speed):
            raise ValueError("speed is not finite")
        if speed > 0.0:
            self.guided_speed = speed
            self._limits = self.params.limits(speed)
            if self.guided.kind is model.CommandKind.POSITION:
                self.guided = model.goto(self.guided.x, self.guided.y, self.guided.z, speed)
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_reposition(self, p: tuple[float, ...], frame: int | None) -> int:
        """MAV_CMD_DO_REPOSITION: fly to lat/lon/alt in GUIDED (switching if flag bit 0 says so)."""
        if self.mode != "GUIDED":
            if not int(p[1]) & mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE:
                return mavlink.MAV_RESULT_DENIED
            self.set_mode("GUIDED")
        if not self.armed or self.landed:
            return mavlink.MAV_RESULT_DENIED
        x, y, z = self._global_to_local(p[4], p[5], p[6], mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT if frame is None
                                        else frame)
        if p[0] > 0.0:
            self._cmd_change_speed((0.0, p[0]), None)
        self._set_guided(model.goto(x, y, z, self.guided_speed))
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_set_interval(self, p: tuple[float, ...], _frame: int | None) -> int:
        msg_id, interval_us = int(p[0]), float(p[1])
        if msg_id not in DEFAULT_RATES:
            return mavlink.MAV_RESULT_FAILED
        if interval_us < 0:
            interval = None
        elif interval_us == 0:
            interval = 1.0 / DEFAULT_RATES[msg_id]
        else:
            interval = max(interval_us / 1e6, 0.001)
        self._set_stream(msg_id, interval)
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_get_interval(self, p: tuple[float, ...], _frame: int | None) -> int:
        msg_id = int(p[0])
        stream = self.streams.get(msg_id)
        interval_us = 0 if stream is None else -1 if stream.interval is None else int(stream.interval * 1e6)
        self.emit(self.mav.message_interval_encode(msg_id, interval_us))
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, p: tuple[float, ...], _frame: int | None) -> int:
        build = _ON_DEMAND.get(int(p[0]))
        if build is None:
            return mavlink.MAV_RESULT_FAILED
        self.emit(build(self))
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_home(self, _p: tuple[float, ...], _frame: int | None) -> int:
        self.emit(self.msg_home_position())
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_capabilities(self, _p: tuple[float, ...], _frame: int | None) -> int:
        self.emit(self.msg_autopilot_version())
        return mavlink.MAV_RESULT_ACCEPTED

    # ----------------------------------------------------------------- other messages

    def _on_set_mode(self, msg: mavlink.MAVLink_message) -> None:
        if not msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        else:
            result = self._mode_result(msg.custom_mode)
        self._ack(msg, mavlink.MAVLINK_MSG_ID_SET_MODE, result)  # ArduPilot acks SET_MODE by message id

    def _on_target_global(self, msg: mavlink.MAVLink_message) -> None:
        mask = msg.type_mask
        pos = None
        if not mask & POS_IGNORE:
            if msg.coordinate_frame not in GLOBAL_FRAMES:
                return
            pos = self._global_to_local(msg.lat_int / 1e7, msg.lon_int / 1e7, msg.alt, msg.coordinate_frame)
        self._apply_target(pos, mask, (msg.vy, msg.vx, -msg.vz))

    def _on_target_local(self, msg: mavlink.MAVLink_message) -> None:
        mask, frame = msg.type_mask, msg.coordinate_frame
        east, north, up = msg.y, msg.x, -msg.z
        ve, vn, vu = msg.vy, msg.vx, -msg.vz
        if frame in (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED, mavlink.MAV_FRAME_BODY_FRD):
            east, north = self._body_to_earth(msg.x, msg.y)
            ve, vn = self._body_to_earth(msg.vx, msg.vy)
        pos = None
        if not mask & POS_IGNORE:
            if frame == mavlink.MAV_FRAME_LOCAL_NED:
                pos = (self.home[0] + east, self.home[1] + north, up)
            elif frame in (mavlink.MAV_FRAME_LOCAL_OFFSET_NED, mavlink.MAV_FRAME_BODY_NED,
                           mavlink.MAV_FRAME_BODY_OFFSET_NED, mavlink.MAV_FRAME_BODY_FRD):
                pos = (self.state.x + east, self.state.y + north, self.state.z + up)
            else:
                return
        self._apply_target(pos, mask, (ve, vn, vu))

    def _body_to_earth(self, forward: float, right: float) -> tuple[float, float]:
        """(east, north) of a body-frame (forward, right) vector at the current heading."""
        s, c = math.sin(self.yaw), math.cos(self.yaw)
        return forward * s + right * c, forward * c - right * s

    def _apply_target(self, pos: tuple[float, float, float] | None, mask: int,
                      vel: tuple[float, float, float]) -> None:
        """ArduCopter ignores targets unless armed, flying and in GUIDED."""
        if self.mode != "GUIDED" or not self.armed or self.landed:
            self.ignored_targets += 1
            return
        values = (pos or ()) + vel
        if not all(math.isfinite(v) for v in values):
            self.ignored_targets += 1
            return
        if pos is not None:
            self._set_guided(model.goto(pos[0], pos[1], max(pos[2], 0.0), self.guided_speed))
        elif not mask & VEL_IGNORE:
            self._set_guided(model.velocity(*vel))

    def _set_guided(self, cmd: Command) -> None:
        self.guided = cmd
        self.guided_set_at = self.now

    def _global_to_local(self, lat: float, lon: float, alt: float, frame: int) -> tuple[float, float, float]:
        x, y, z_amsl = self.origin.to_local(lat, lon, alt)
        return x, y, z_amsl if frame in AMSL_FRAMES else alt

    def _on_param_request_list(self, _msg: mavlink.MAVLink_message) -> None:
        for name in PARAM_NAMES:
            self.emit(self.msg_param(name, False))

    def _on_param_request_read(self, msg: mavlink.MAVLink_message) -> None:
        """PARAM_VALUE, or PARAM_ERROR DOES_NOT_EXIST for an unknown name or index, as ArduCopter 4.8 answers."""
        by_name = msg.param_index < 0
        name = msg.param_id if by_name else (
            PARAM_NAMES[msg.param_index] if msg.param_index < len(PARAM_NAMES) else None)
        if name in PARAM_NAMES:
            self.emit(self.msg_param(name, by_name))
        else:
            self.emit(self.mav.param_error_encode(msg.get_srcSystem(), msg.get_srcComponent(),
                                                  msg.param_id.encode("ascii"), msg.param_index,
                                                  mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST))

    def _on_param_set(self, msg: mavlink.MAVLink_message) -> None:
        name = msg.param_id.upper()
        try:
            self.params.set(name, msg.param_value)
        except ParamError as exc:
            self.say(mavlink.MAV_SEVERITY_WARNING, str(exc))
            return
        self._limits = self.params.limits(self.guided_speed or 0.0)
        self.emit(self.msg_param(name, True))

    def _on_request_data_stream(self, msg: mavlink.MAVLink_message) -> None:
        rate = msg.req_message_rate
        interval = 1.0 / rate if msg.start_stop and rate > 0 else None
        for msg_id in STREAM_GROUPS.get(msg.req_stream_id, ()):
            self._set_stream(msg_id, interval)

    def _on_mission_request_list(self, msg: mavlink.MAVLink_message) -> None:
        """No mission is stored; saying so stops ground stations from asking again."""
        self.emit(self.mav.mission_count_encode(
            msg.get_srcSystem(), msg.get_srcComponent(), 0, getattr(msg, "mission_type", 0)))

    def _on_timesync(self, msg: mavlink.MAVLink_message) -> None:
        if msg.tc1 == 0:
            self.emit(self.mav.timesync_encode(int(self.now * 1e9), msg.ts1))

    def _set_stream(self, msg_id: int, interval: float | None) -> None:
        self.streams[msg_id] = Stream(interval, self.now)
        self.next_due = self.now

    # ----------------------------------------------------------------- modes

    def set_mode(self, name: str) -> None:
        """Enter a flight mode: set up what the mode flies from here.

        ArduCopter sends a HEARTBEAT at once on a mode change, so a client sees the new mode
        within milliseconds, not at the next 1 Hz beat (``heartbeat_on_mode_change``).
        """
        changed = name != self.mode
        self.mode = name
        self.land_pause_until = -math.inf
        if changed and self.config.heartbeat_on_mode_change:
            self.emit(self.msg_heartbeat())
        if name == "GUIDED":
            self._set_guided(model.goto(self.state.x, self.state.y, self.state.z) if not self.landed
                             else model.hold())
        elif name == "LAND":
            self.land_xy = self._stopping_point()
        elif name == "RTL":
            rtl_alt = max(self.params["RTL_ALT"] / 100.0, self.state.z)
            self.rtl = Rtl("climb", rtl_alt, self.now)

    def tick(self, now: float, dt: float) -> None:
        """Advance physics and mode logic by ``dt`` seconds ending at ``now``."""
        self.now = now
        self._boot(now)
        self._housekeep_messages(now)
        self._check_failsafe()
        self.battery.drain(dt, self.params["SIM_BATT_AMP"], self.armed, not self.landed)
        self._check_battery()
        self._check_fence()
        if self.armed or not self.state.on_ground:
            self._fly(dt)
        if self.armed:
            self._check_ground()

    def _boot(self, now: float) -> None:
        """The GPS fix (position, GPS time, home) at the boot delay; the EKF using GPS at ``ready_s``."""
        if not self.fixed and now >= self.boot_delay_s:
            self.fixed = True
            self.emit(self.msg_gps_global_origin())
            self.emit(self.msg_home_position())
        if self.fixed and not self.ready and now >= self.config.ready_s:
            self.ready = True
            self.say(mavlink.MAV_SEVERITY_INFO, "EKF3 IMU0 is using GPS")

    def _housekeep_messages(self, now: float) -> None:
        """What ArduCopter sends unasked: a TIMESYNC request every 10 s, STAT_RUNTIME every 30 s."""
        if self.config.timesync and now >= self._timesync_at:
            self._timesync_at += TIMESYNC_PERIOD_S
            self.emit(self.mav.timesync_encode(0, int(now * 1e9)))
        if self.config.unsolicited_params and now >= self._runtime_at:
            self._runtime_at += STAT_RUNTIME_PERIOD_S
            self.params.set("STAT_RUNTIME", int(now))
            self.emit(self.msg_param("STAT_RUNTIME"))

    def _fly(self, dt: float) -> None:
        before = self.state
        self.state = model.step(before, self._command(), dt, self._limits)
        self.accel = ((self.state.vx - before.vx) / dt, (self.state.vy - before.vy) / dt)
        if math.hypot(self.state.vx, self.state.vy) > 1.0:
            self.yaw = math.atan2(self.state.vx, self.state.vy)

    def _command(self) -> Command:
        """What the position controller flies now, per mode."""
        if not self.armed:
            return model.velocity(0.0, 0.0, -self._limits.max_descent_mps)  # motors off: it sinks
        if self.landed:
            return model.hold()
        if self.mode == "GUIDED":
            if self.guided.kind is model.CommandKind.VELOCITY and \
                    self.now - self.guided_set_at > self.params["GUID_TIMEOUT"]:
                self.guided = model.hold()  # ArduCopter stops when velocity targets stop coming
            return self.guided
        if self.mode == "LAND":
            return self._land_command()
        if self.mode == "RTL":
            return self._rtl_command()
        return model.hold()

    def _land_command(self) -> Command:
        """Descend at LAND_SPEED_HIGH (or WPNAV_SPEED_DN), then LAND_SPEED below LAND_ALT_LOW, over land_xy.

        The target height is one second of descent below us, so the position controller asks
        for exactly the landing speed while holding the horizontal point.
        """
        if self.now < self.land_pause_until:
            return model.goto(self.land_xy[0], self.land_xy[1], self.state.z)
        low = self.state.z <= self.params["LAND_ALT_LOW"] / 100.0
        fast = self.params["LAND_SPEED_HIGH"] or self.params["WPNAV_SPEED_DN"]
        speed = abs(self.params["LAND_SPEED"] if low else fast) / 100.0
        return model.goto(self.land_xy[0], self.land_xy[1], self.state.z - speed)

    def _stopping_point(self) -> tuple[float, float]:
        """Where braking at WPNAV_ACCEL from the current velocity ends, as ArduCopter's LAND holds."""
        s, a = self.state, self._limits.max_accel_mps2
        speed = math.hypot(s.vx, s.vy)
        return s.x + s.vx * speed / (2.0 * a), s.y + s.vy * speed / (2.0 * a)

    def _rtl_command(self) -> Command:
        rtl, s, hx, hy = self.rtl, self.state, self.home[0], self.home[1]
        speed = (self.params["RTL_SPEED"] or self.params["WPNAV_SPEED"]) / 100.0
        if rtl.stage == "climb":
            if s.z >= rtl.alt - 0.2:
                rtl.stage = "return"
            return model.goto(s.x, s.y, rtl.alt, speed)
        if rtl.stage == "return":
            if math.hypot(hx - s.x, hy - s.y) < 0.5 and math.hypot(s.vx, s.vy) < 0.3:
                rtl.stage, rtl.since = "loiter", self.now
            return model.goto(hx, hy, rtl.alt, speed)
        if rtl.stage == "loiter" and self.now - rtl.since >= self.params["RTL_LOIT_TIME"] / 1000.0:
            rtl.stage = "final" if self.params["RTL_ALT_FINAL"] > 0 else "land"
        if rtl.stage == "final":
            return model.goto(hx, hy, self.params["RTL_ALT_FINAL"] / 100.0, speed)
        if rtl.stage == "land":
            self.land_xy = (hx, hy)
            return self._land_command()
        return model.goto(hx, hy, rtl.alt, speed)

    def _check_ground(self) -> None:
        """Touchdown ends LAND/RTL with a disarm; idling on the ground disarms after DISARM_DELAY."""
        s = self.state
        touched = s.z <= 0.0 and s.vz <= 0.0 and (self.mode != "GUIDED" or self.guided.z <= 0.0)
        if not self.landed and touched:
            self.landed, self.landed_since = True, self.now
            self.say(mavlink.MAV_SEVERITY_INFO, "Land complete")
            if self.mode in ("LAND", "RTL"):
                self.disarm("landed")
                return
        delay = self.params["DISARM_DELAY"]
        if self.landed and delay > 0 and self.now - self.landed_since >= delay:
            self.disarm("auto disarm")

    def _check_failsafe(self) -> None:
        """ArduCopter's GCS failsafe (Copter::failsafe_gcs_check).

        Only HEARTBEATs from the system ID in MAV_GCS_SYSID count; before the first one the
        failsafe never triggers. Silence for more than FS_GCS_TIMEOUT s sets it, in any
        mode, once; a HEARTBEAT heard within the timeout again clears it (the mode stays).
        """
        if fs_gcs_action(self.params["FS_GCS_ENABLE"]) is None or self.gcs_heard is None:
            return
        silent = self.now - self.gcs_heard
        timeout = max(self.params["FS_GCS_TIMEOUT"], 0.0)
        if silent < timeout and self.failsafe:
            self.failsafe = False
            self.say(mavlink.MAV_SEVERITY_WARNING, "GCS Failsafe Cleared")
        elif silent > timeout and not self.failsafe:
            self.failsafe = True
            self._failsafe_action()

    def _failsafe_action(self) -> None:
        """Copter::failsafe_gcs_on_event: disarm on the ground, the FS_OPTIONS exceptions, else the action."""
        action = fs_gcs_action(self.params["FS_GCS_ENABLE"])
        assert action is not None
        options = int(self.params["FS_OPTIONS"])
        if not self.armed:
            self.say(mavlink.MAV_SEVERITY_WARNING, "GCS Failsafe")
        elif self.landed:
            self.say(mavlink.MAV_SEVERITY_WARNING, "GCS Failsafe - Disarming")
            self.disarm("GCS failsafe")
        elif self._landing() and options & FS_OPTION_CONTINUE_IF_LANDING:
            self.say(mavlink.MAV_SEVERITY_WARNING, "GCS Failsafe - Continuing Landing")
        elif self.mode in HOLD_MODES - {"BRAKE"} and options & FS_OPTION_GCS_CONTINUE_IF_PILOT_CONTROL:
            self.say(mavlink.MAV_SEVERITY_WARNING, "GCS Failsafe - Continuing Pilot Control")
        else:
            self.say(mavlink.MAV_SEVERITY_WARNING, "GCS Failsafe")
            self._enter_failsafe_mode(action[1])

    def _check_battery(self) -> None:
        """ArduCopter's low-battery failsafe: once, below BATT_LOW_MAH for BATT_LOW_TIMER s, in flight."""
        p = self.params
        if not self.battery.low(self.now, p["BATT_CAPACITY"], p["BATT_LOW_MAH"], p["BATT_LOW_TIMER"]):
            return
        if self.battery.failsafe_acted:
            return
        self.battery.failsafe_acted = True
        action = batt_fs_action(p["BATT_FS_LOW_ACT"])
        self.say(mavlink.MAV_SEVERITY_CRITICAL, f"Battery 1 is low {self.battery.volts(p['BATT_CAPACITY']):.2f}V used "
                 f"{self.battery.used_mah:.0f} mAh")
        if action is None or not self.armed or self.landed:
            return
        self.say(mavlink.MAV_SEVERITY_CRITICAL, f"Battery failsafe: {action[0]}")
        if action[1] == "DISARM":
            self.disarm("battery failsafe")
        else:
            self._enter_failsafe_mode(action[1])

    def _check_fence(self) -> None:
        """ArduCopter's fence: armed and flying outside FENCE_ALT_MAX or FENCE_RADIUS about home, the
        FENCE_ACTION once per breach (again only after the vehicle was back inside)."""
        p, s = self.params, self.state
        breach = None if not self.armed or self.landed else fence_breach(
            p["FENCE_ENABLE"], p["FENCE_TYPE"], p["FENCE_ALT_MAX"], p["FENCE_RADIUS"], s.x, s.y, s.z, self.home)
        if breach is None or breach == self.fence_breached:
            self.fence_breached = breach
            return
        self.fence_breached = breach
        self.say(mavlink.MAV_SEVERITY_CRITICAL, f"Fence Breached: {breach}")
        mode = FENCE_ACTIONS.get(int(p["FENCE_ACTION"]), "LAND")
        if mode is not None and mode != self.mode:
            self._enter_failsafe_mode(mode)

    def set_gps(self, fix_type: int | None, eph_m: float | None, ekf_ok: bool | None) -> None:
        """A control request: the GPS fix type, horizontal accuracy and EKF position health from now on."""
        if fix_type is not None:
            self.gps.fix_type = fix_type
        if eph_m is not None:
            self.gps.eph_m = eph_m
        if ekf_ok is not None:
            self.gps.ekf_position_lost = not ekf_ok

    def _landing(self) -> bool:
        return self.mode == "LAND" or (self.mode == "RTL" and self.rtl.stage == "land")

    def _enter_failsafe_mode(self, mode: str) -> None:
        """The failsafe's mode; a LAND it enters pauses first (set_mode_land_with_pause)."""
        if mode != self.mode:
            self.set_mode(mode)
        if mode == "LAND":
            self.land_pause_until = self.now + LAND_PAUSE_S

    # ----------------------------------------------------------------- output

    def emit(self, msg: mavlink.MAVLink_message) -> None:
        self.outbox.append(msg)

    def say(self, severity: int, text: str) -> None:
        self.emit(self.mav.statustext_encode(severity, text.encode("ascii", "replace")[:50]))

    def due(self, now: float) -> None:
        """Queue every periodic message whose time has come."""
        if now < self.next_due:
            return
        soonest = math.inf
        for msg_id, stream in self.streams.items():
            if stream.interval is None:
                continue
            if now >= stream.next_due:
                self.emit(_ON_DEMAND[msg_id](self))
                stream.next_due = max(stream.next_due + stream.interval, now)
            soonest = min(soonest, stream.next_due)
        self.next_due = soonest

    def geodetic(self) -> tuple[float, float, float]:
        s = self.state
        return self.origin.to_global(s.x, s.y, s.z)

    def custom_mode(self) -> int:
        return MODES[self.mode]

    def msg_heartbeat(self) -> mavlink.MAVLink_message:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.mode in ("GUIDED", "RTL", "LAND"):
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        status = mavlink.MAV_STATE_CRITICAL if self.failsafe or self.battery.failsafe else (
            mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY)
        return self.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                         base, self.custom_mode(), status)

    def msg_sys_status(self) -> mavlink.MAVLink_message:
        health = (SENSORS if self.ready else SENSORS & ~NOT_READY_SENSORS) | FENCE_HEALTHY
        cap = self.params["BATT_CAPACITY"]
        amps = self.params["SIM_BATT_AMP"] * (0.0 if not self.armed else 0.1 if self.landed else 1.0)
        return self.mav.sys_status_encode(SENSORS, SENSORS, health, 150, round(self.battery.volts(cap) * 1000),
                                          round(amps * 100), self.battery.remaining_pct(cap), 0, 0, 0, 0, 0, 0)

    def _gps_us(self) -> int:
        """GPS time (UTC µs), 0 before the fix.

        With ``gps_whole_second`` the start time is truncated to the second, as in ArduPilot
        SITL, whose instances started in different seconds disagree by up to a second.
        """
        if not self.fixed:
            return 0
        start = self.gps_clock_us(0.0) + self._gps_offset_us
        if self.config.gps_whole_second:
            start -= start % 1_000_000
        return start + self.gps_clock_us(self.now) - self.gps_clock_us(0.0)

    def msg_system_time(self) -> mavlink.MAVLink_message:
        return self.mav.system_time_encode(self._gps_us(), self._boot_ms())

    def _boot_ms(self) -> int:
        return int(self.now * 1000.0) & 0xFFFFFFFF

    def _heading_cdeg(self) -> int:
        return int(math.degrees(self.yaw) * 100.0) % 36000

    def msg_gps_raw_int(self) -> mavlink.MAVLink_message:
        lat, lon, alt = self.geodetic() if self.fixed else (0.0, 0.0, 0.0)
        s = self.state
        fix, sats = (self.gps.fix_type, 10) if self.fixed else (mavlink.GPS_FIX_TYPE_NO_GPS, 0)
        eph = self.gps.eph_m if self.fixed else 99.99
        return self.mav.gps_raw_int_encode(self._gps_us(), fix, int(lat * 1e7), int(lon * 1e7), int(alt * 1000),
                                           min(65534, round(eph * 100)), 200, int(math.hypot(s.vx, s.vy) * 100),
                                           self._heading_cdeg(), sats, 0, round(eph * 1000), 2000, 300, 0, 0)

    def msg_global_position_int(self) -> mavlink.MAVLink_message:
        """Position; before the fix lat = lon = 0 (``zero_position_before_fix``), as ArduCopter sends."""
        lat, lon, alt = self.geodetic()
        if not self.fixed and self.config.zero_position_before_fix:
            lat = lon = 0.0
        s = self.state
        return self.mav.global_position_int_encode(
            self._boot_ms(), int(lat * 1e7), int(lon * 1e7), int(alt * 1000), int(s.z * 1000),
            int(s.vy * 100), int(s.vx * 100), int(-s.vz * 100), self._heading_cdeg())

    def msg_local_position_ned(self) -> mavlink.MAVLink_message:
        s = self.state
        return self.mav.local_position_ned_encode(self._boot_ms(), s.y - self.home[1], s.x - self.home[0], -s.z,
                                                  s.vy, s.vx, -s.vz)

    def msg_attitude(self) -> mavlink.MAVLink_message:
        ax, ay = self.accel
        s, c = math.sin(self.yaw), math.cos(self.yaw)
        forward, right = ax * s + ay * c, ax * c - ay * s
        return self.mav.attitude_encode(self._boot_ms(), math.atan(right / G), -math.atan(forward / G),
                                        math.atan2(math.sin(self.yaw), math.cos(self.yaw)), 0.0, 0.0, 0.0)

    def msg_vfr_hud(self) -> mavlink.MAVLink_message:
        s = self.state
        speed = math.hypot(s.vx, s.vy)
        throttle = 0 if not self.armed else (10 if self.landed else int(min(100.0, max(5.0, 45.0 + 10.0 * s.vz))))
        return self.mav.vfr_hud_encode(speed, speed, self._heading_cdeg() // 100, throttle,
                                       self.origin.alt + s.z, s.vz)

    def msg_ekf_status(self) -> mavlink.MAVLink_message:
        flags = EKF_READY_FLAGS if self.ready else EKF_BOOT_FLAGS
        variance = 0.05 if self.ready else 1.0
        pos_variance = variance
        if self.ready and self.gps.ekf_position_lost:  # no usable GPS position: dead reckoning, a glitch
            flags = (flags & ~(mavlink.EKF_POS_HORIZ_ABS | mavlink.EKF_PRED_POS_HORIZ_ABS)) | mavlink.EKF_GPS_GLITCHING
            pos_variance = 1.2
        return self.mav.ekf_status_report_encode(flags, variance, pos_variance, variance, variance, 0.0)

    def msg_extended_sys_state(self) -> mavlink.MAVLink_message:
        """Landed state, which companion computers read to know the vehicle is airborne."""
        if self.landed:
            landed = mavlink.MAV_LANDED_STATE_ON_GROUND
        elif self.mode == "LAND" or (self.mode == "RTL" and self.state.vz < -0.2):
            landed = mavlink.MAV_LANDED_STATE_LANDING
        else:
            landed = mavlink.MAV_LANDED_STATE_IN_AIR
        return self.mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, landed)

    def msg_home_position(self) -> mavlink.MAVLink_message:
        lat, lon, alt = self.origin.to_global(self.home[0], self.home[1], 0.0)
        return self.mav.home_position_encode(int(lat * 1e7), int(lon * 1e7), int(alt * 1000), 0.0, 0.0, 0.0,
                                             [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, self._gps_us())

    def msg_gps_global_origin(self) -> mavlink.MAVLink_message:
        lat, lon, alt = self.origin.to_global(self.home[0], self.home[1], 0.0)
        return self.mav.gps_global_origin_encode(int(lat * 1e7), int(lon * 1e7), int(alt * 1000), self._gps_us())

    def msg_autopilot_version(self) -> mavlink.MAVLink_message:
        return self.mav.autopilot_version_encode(CAPABILITIES, FIRMWARE_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                 0, 0, self.sysid)

    def msg_param(self, name: str, by_name: bool = True) -> mavlink.MAVLink_message:
        """PARAM_VALUE; one sent by name (a read by name, a set, unasked) has index 65535, as ArduCopter's."""
        index = PARAM_INDEX_UNKNOWN if by_name else self.params.index(name)
        return self.mav.param_value_encode(name.encode("ascii"), self.params[name], self.params.ptype(name),
                                           len(PARAM_NAMES), index)

    def banner(self) -> bytes:
        """The console text a TCP client gets on connecting while the vehicle boots (``boot_banner``)."""
        return BOOT_BANNER if self.config.boot_banner and not self.ready else b""

    def status(self) -> dict[str, object]:
        """A JSON-ready summary for the control interface."""
        s = self.state
        lat, lon, alt = self.geodetic()
        return {
            "sysid": self.sysid, "mode": self.mode, "armed": self.armed, "ready": self.ready,
            "landed": self.landed, "failsafe": self.failsafe, "gcs_sysid": int(self.params["MAV_GCS_SYSID"]),
            "local": {"x": round(s.x, 3), "y": round(s.y, 3), "z": round(s.z, 3)},
            "velocity": {"vx": round(s.vx, 3), "vy": round(s.vy, 3), "vz": round(s.vz, 3)},
            "global": {"lat": round(lat, 8), "lon": round(lon, 8), "alt": round(alt, 3)},
            "battery": {"remaining_pct": self.battery.remaining_pct(self.params["BATT_CAPACITY"]),
                        "used_mah": round(self.battery.used_mah, 1), "failsafe": self.battery.failsafe},
            "gps": {"fix_type": self.gps.fix_type, "eph_m": self.gps.eph_m, "ekf_ok": not self.gps.ekf_position_lost},
        }


_HANDLERS: dict[str, Callable[[Vehicle, mavlink.MAVLink_message], None]] = {
    "COMMAND_LONG": Vehicle._on_command_long,
    "COMMAND_INT": Vehicle._on_command_int,
    "SET_MODE": Vehicle._on_set_mode,
    "SET_POSITION_TARGET_GLOBAL_INT": Vehicle._on_target_global,
    "SET_POSITION_TARGET_LOCAL_NED": Vehicle._on_target_local,
    "PARAM_REQUEST_LIST": Vehicle._on_param_request_list,
    "PARAM_REQUEST_READ": Vehicle._on_param_request_read,
    "PARAM_SET": Vehicle._on_param_set,
    "REQUEST_DATA_STREAM": Vehicle._on_request_data_stream,
    "MISSION_REQUEST_LIST": Vehicle._on_mission_request_list,
    "TIMESYNC": Vehicle._on_timesync,
}

_COMMANDS: dict[int, Callable[[Vehicle, tuple[float, ...], int | None], int]] = {
    mavlink.MAV_CMD_COMPONENT_ARM_DISARM: Vehicle._cmd_arm,
    mavlink.MAV_CMD_NAV_TAKEOFF: Vehicle._cmd_takeoff,
    mavlink.MAV_CMD_DO_SET_MODE: Vehicle._cmd_do_set_mode,
    mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: Vehicle._cmd_rtl,
    mavlink.MAV_CMD_NAV_LAND: Vehicle._cmd_land,
    mavlink.MAV_CMD_DO_CHANGE_SPEED: Vehicle._cmd_change_speed,
    mavlink.MAV_CMD_DO_REPOSITION: Vehicle._cmd_reposition,
    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: Vehicle._cmd_set_interval,
    mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: Vehicle._cmd_get_interval,
    mavlink.MAV_CMD_REQUEST_MESSAGE: Vehicle._cmd_request_message,
    mavlink.MAV_CMD_GET_HOME_POSITION: Vehicle._cmd_home,
    mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: Vehicle._cmd_capabilities,
}

_ON_DEMAND: dict[int, Callable[[Vehicle], mavlink.MAVLink_message]] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: Vehicle.msg_heartbeat,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: Vehicle.msg_sys_status,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: Vehicle.msg_system_time,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: Vehicle.msg_gps_raw_int,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: Vehicle.msg_global_position_int,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: Vehicle.msg_local_position_ned,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: Vehicle.msg_attitude,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: Vehicle.msg_vfr_hud,
    mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT: Vehicle.msg_ekf_status,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: Vehicle.msg_extended_sys_state,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: Vehicle.msg_home_position,
    mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: Vehicle.msg_gps_global_origin,
    mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: Vehicle.msg_autopilot_version,
}
