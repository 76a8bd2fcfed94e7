"""The MAVLink dialect the vehicle link speaks (ArduPilot's, MAVLink 2), and the constants
of what the vehicle state sends and reads: command and result names, EKF health flags,
setpoint type masks and the telemetry rates it asks for.
"""
from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink

__all__ = [
    "COMMAND_NAMES",
    "EKF_BAD",
    "EKF_REQUIRED",
    "MASK_POSITION",
    "MASK_VELOCITY",
    "RESULT_NAMES",
    "STREAMS",
    "UNIX_US_PLAUSIBLE",
    "mavlink",
]

RESULT_NAMES: dict[int, str] = {
    0: "ACCEPTED",
    1: "TEMPORARILY_REJECTED",
    2: "DENIED",
    3: "UNSUPPORTED",
    4: "FAILED",
    5: "IN_PROGRESS",
    6: "CANCELLED",
}
COMMAND_NAMES: dict[int, str] = {
    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: "SET_MESSAGE_INTERVAL",
    mavlink.MAV_CMD_DO_SET_MODE: "DO_SET_MODE",
    mavlink.MAV_CMD_COMPONENT_ARM_DISARM: "ARM_DISARM",
    mavlink.MAV_CMD_NAV_TAKEOFF: "NAV_TAKEOFF",
    mavlink.MAV_CMD_DO_CHANGE_SPEED: "DO_CHANGE_SPEED",
}

# EKF_STATUS_REPORT flags ArduCopter needs before a GUIDED take-off
EKF_REQUIRED: int = (
    mavlink.EKF_ATTITUDE
    | mavlink.EKF_VELOCITY_HORIZ
    | mavlink.EKF_VELOCITY_VERT
    | mavlink.EKF_POS_HORIZ_REL
    | mavlink.EKF_POS_HORIZ_ABS
    | mavlink.EKF_POS_VERT_ABS
)
EKF_BAD: int = mavlink.EKF_CONST_POS_MODE | mavlink.EKF_UNINITIALIZED | mavlink.EKF_GPS_GLITCHING

# POSITION_TARGET_TYPEMASK
_IGN_POS = 1 | 2 | 4
_IGN_VEL = 8 | 16 | 32
_IGN_ACC = 64 | 128 | 256
_IGN_YAW = 1024 | 2048
MASK_POSITION = _IGN_VEL | _IGN_ACC | _IGN_YAW
MASK_VELOCITY = _IGN_POS | _IGN_ACC | _IGN_YAW

# Telemetry on the agent's link, Hz; None turns a default stream off. Like ArduPilot, the
# rates belong to the link (serial port) the request came in on, so a ground station on
# another link keeps its own. Every message is a wake-up of the agent: it asks only for
# what it reads, the rest at 1 Hz. GLOBAL_POSITION_INT comes at the driver's
# ``position_rate_hz``, the rate the agent uses it at.
STREAMS: dict[int, float | None] = {
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT: 1.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,  # battery remaining, for the heartbeat entry
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: None,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: None,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: None,
}

UNIX_US_PLAUSIBLE = 1_000_000_000 * 1_000_000  # µs: after 2001, so not a time-since-boot
