"""The small ArduCopter parameter set the simulated autopilot really uses.

Names, units and defaults follow ArduCopter so that a client written for the real
autopilot (or a ground station) reads and sets the same parameters here. Speeds are in
cm/s and altitudes in cm, as in ArduCopter; the vehicle converts at use.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl.model import Limits

_DEFAULT_LIMITS = Limits()

# ArduCopter's FS_GCS_ENABLE values (Copter::failsafe_gcs_on_event): the action's name, and
# the mode this simulator enters for it. SmartRTL and AUTO's DO_LAND_START are not simulated,
# so their fallbacks are taken, as ArduCopter does without a SmartRTL path or a landing
# sequence in the mission. Any other non-zero value lands, as ArduCopter's default case.
FS_GCS_ACTIONS: dict[int, tuple[str, str]] = {
    1: ("RTL", "RTL"),
    2: ("RTL", "RTL"),  # "continue mission in AUTO": no AUTO here, so RTL
    3: ("SmartRTL or RTL", "RTL"),
    4: ("SmartRTL or Land", "LAND"),
    5: ("Land", "LAND"),
    6: ("Auto DO_LAND_START or RTL", "RTL"),
    7: ("Brake or Land", "BRAKE"),
}
FS_GCS_DEFAULT_ACTION = ("Land", "LAND")
FS_OPTION_CONTINUE_IF_LANDING = 1 << 3  # FS_OPTIONS bit 3
FS_OPTION_GCS_CONTINUE_IF_PILOT_CONTROL = 1 << 4  # FS_OPTIONS bit 4


def fs_gcs_action(value: float) -> tuple[str, str] | None:
    """FS_GCS_ENABLE's action (name, mode), or None when the failsafe is off."""
    number = int(value)
    if number == 0:
        return None
    return FS_GCS_ACTIONS.get(number, FS_GCS_DEFAULT_ACTION)


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: its default and MAVLink value type (REAL32 or an integer type)."""

    default: float
    ptype: int = mavlink.MAV_PARAM_TYPE_REAL32


PARAM_SPECS: dict[str, ParamSpec] = {
    "SYSID_THISMAV": ParamSpec(1, mavlink.MAV_PARAM_TYPE_INT16),
    # the GCS whose HEARTBEATs feed the GCS failsafe; SYSID_MYGCS before ArduCopter 4.8
    "MAV_GCS_SYSID": ParamSpec(255, mavlink.MAV_PARAM_TYPE_INT16),
    "ARMING_CHECK": ParamSpec(1, mavlink.MAV_PARAM_TYPE_INT32),
    "DISARM_DELAY": ParamSpec(10, mavlink.MAV_PARAM_TYPE_INT8),
    "WPNAV_SPEED": ParamSpec(_DEFAULT_LIMITS.max_speed_mps * 100.0),
    "WPNAV_ACCEL": ParamSpec(_DEFAULT_LIMITS.max_accel_mps2 * 100.0),
    "WPNAV_SPEED_UP": ParamSpec(_DEFAULT_LIMITS.max_climb_mps * 100.0),
    "WPNAV_SPEED_DN": ParamSpec(_DEFAULT_LIMITS.max_descent_mps * 100.0),
    "PILOT_ACCEL_Z": ParamSpec(_DEFAULT_LIMITS.max_vaccel_mps2 * 100.0, mavlink.MAV_PARAM_TYPE_INT16),
    "RTL_ALT": ParamSpec(1500, mavlink.MAV_PARAM_TYPE_INT32),
    "RTL_ALT_FINAL": ParamSpec(0, mavlink.MAV_PARAM_TYPE_INT16),
    "RTL_SPEED": ParamSpec(0, mavlink.MAV_PARAM_TYPE_INT16),
    "RTL_LOIT_TIME": ParamSpec(5000, mavlink.MAV_PARAM_TYPE_INT32),
    "LAND_SPEED": ParamSpec(50, mavlink.MAV_PARAM_TYPE_INT16),
    "LAND_SPEED_HIGH": ParamSpec(0, mavlink.MAV_PARAM_TYPE_INT16),
    "LAND_ALT_LOW": ParamSpec(1000, mavlink.MAV_PARAM_TYPE_INT16),
    "FS_GCS_ENABLE": ParamSpec(0, mavlink.MAV_PARAM_TYPE_INT8),
    "FS_GCS_TIMEOUT": ParamSpec(5.0),
    "FS_OPTIONS": ParamSpec(0, mavlink.MAV_PARAM_TYPE_INT32),
    "GUID_TIMEOUT": ParamSpec(3.0),
    "STAT_RUNTIME": ParamSpec(0, mavlink.MAV_PARAM_TYPE_INT32),  # s; sent unsolicited, as ArduCopter does
    "BATT_CAPACITY": ParamSpec(10000, mavlink.MAV_PARAM_TYPE_INT32),  # mAh
    "BATT_LOW_MAH": ParamSpec(0),  # mAh left that starts the low-battery failsafe; 0: off (ArduCopter's default)
    "BATT_LOW_TIMER": ParamSpec(10, mavlink.MAV_PARAM_TYPE_INT8),  # s below the threshold before it fires
    "BATT_FS_LOW_ACT": ParamSpec(0, mavlink.MAV_PARAM_TYPE_INT8),  # 0 none, 1 Land, 2 RTL, ... (sitl.health)
    "SIM_BATT_AMP": ParamSpec(20.0),  # A drawn in flight (ArduPilot SITL derives it from the motors)
    "FENCE_ENABLE": ParamSpec(0, mavlink.MAV_PARAM_TYPE_INT8),
    "FENCE_TYPE": ParamSpec(7, mavlink.MAV_PARAM_TYPE_INT8),  # bit 0 max altitude, bit 1 circle (bit 2 polygon: none here)
    "FENCE_ACTION": ParamSpec(1, mavlink.MAV_PARAM_TYPE_INT8),  # 0 report, 1 RTL or Land, 2 Land, 3/5 SmartRTL.., 4 Brake
    "FENCE_ALT_MAX": ParamSpec(100.0),  # m above home
    "FENCE_RADIUS": ParamSpec(300.0),  # m about home
}

PARAM_NAMES: tuple[str, ...] = tuple(sorted(PARAM_SPECS))
_INT_TYPES = {
    mavlink.MAV_PARAM_TYPE_INT8,
    mavlink.MAV_PARAM_TYPE_INT16,
    mavlink.MAV_PARAM_TYPE_INT32,
    mavlink.MAV_PARAM_TYPE_UINT8,
}


class ParamError(ValueError):
    """A parameter name or value the autopilot cannot accept."""


class Params:
    """A vehicle's live parameter values, typed like ArduCopter's."""

    def __init__(self, overrides: dict[str, float] | None = None) -> None:
        self._values = {name: float(spec.default) for name, spec in PARAM_SPECS.items()}
        for name, value in (overrides or {}).items():
            self.set(name, value)

    def __getitem__(self, name: str) -> float:
        return self._values[name]

    def set(self, name: str, value: float) -> float:
        """Store ``value`` (rounded for integer parameters) and return what was stored."""
        name = name.upper()
        spec = PARAM_SPECS.get(name)
        if spec is None:
            raise ParamError(f"unknown parameter {name}")
        value = float(value)
        if not math.isfinite(value):
            raise ParamError(f"{name}: value must be finite")
        if spec.ptype in _INT_TYPES:
            value = float(round(value))
        self._values[name] = value
        return value

    def ptype(self, name: str) -> int:
        return PARAM_SPECS[name].ptype

    def index(self, name: str) -> int:
        return PARAM_NAMES.index(name)

    def items(self) -> list[tuple[str, float]]:
        return [(name, self._values[name]) for name in PARAM_NAMES]

    def limits(self, extra_speed_mps: float = 0.0) -> Limits:
        """The model's envelope from WPNAV_*/LAND_* so parameter changes take effect at once."""
        v = self._values
        descent = max(v["WPNAV_SPEED_DN"], v["LAND_SPEED"], v["LAND_SPEED_HIGH"]) / 100.0
        return Limits(
            max_speed_mps=max(v["WPNAV_SPEED"] / 100.0, v["RTL_SPEED"] / 100.0, extra_speed_mps, 0.1),
            max_accel_mps2=max(v["WPNAV_ACCEL"] / 100.0, 0.1),
            max_climb_mps=max(v["WPNAV_SPEED_UP"] / 100.0, 0.1),
            max_descent_mps=max(descent, 0.1),
            max_vaccel_mps2=max(v["PILOT_ACCEL_Z"] / 100.0, 0.1),
        )


def parse_param_assignment(text: str) -> tuple[str, float]:
    """``NAME=VALUE`` from the command line, checked against the known set."""
    name, sep, value = text.partition("=")
    name = name.strip().upper()
    if not sep or name not in PARAM_SPECS:
        raise ParamError(f"expected NAME=VALUE with a known parameter, got {text!r}")
    try:
        return name, float(value)
    except ValueError as exc:
        raise ParamError(f"{name}: {value!r} is not a number") from exc
