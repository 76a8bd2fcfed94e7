"""The simulated vehicle's battery and GPS quality: what drains, what can be degraded.

Pure state, advanced by the vehicle's tick. The battery draws ``SIM_BATT_AMP`` amperes while
armed and in the air (a tenth of it armed on the ground) from ``BATT_CAPACITY`` mAh, as
ArduCopter's current-based monitor counts it; below ``BATT_LOW_MAH`` (ArduCopter: 0 =
disabled) for ``BATT_LOW_TIMER`` s the low-battery failsafe fires once, with the action of
``BATT_FS_LOW_ACT``. The GPS reports a 3D fix with 1.2 m horizontal accuracy until a control
request degrades it (fix type, accuracy, or the EKF's position solution lost).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

# ArduCopter's BATT_FS_LOW_ACT values (Copter::handle_battery_failsafe): the action's name and
# the mode this simulator enters. SmartRTL and DO_LAND_START are not simulated: their
# fallbacks are taken. 5 (Terminate) disarms.
BATT_FS_ACTIONS: dict[int, tuple[str, str]] = {
    1: ("Land", "LAND"),
    2: ("RTL", "RTL"),
    3: ("SmartRTL or RTL", "RTL"),
    4: ("SmartRTL or Land", "LAND"),
    5: ("Terminate", "DISARM"),
    6: ("Auto DO_LAND_START or RTL", "RTL"),
    7: ("Brake or Land", "BRAKE"),
}
GROUND_DRAW = 0.1  # armed on the ground: motors spinning at idle
GOOD_EPH_M = 1.2  # horizontal accuracy of a good 3D fix
VOLTS_FULL, VOLTS_EMPTY = 12.6, 10.5  # a 3S pack, linear in the charge for the report


def batt_fs_action(value: float) -> tuple[str, str] | None:
    """BATT_FS_LOW_ACT's action (name, mode), or None when it does nothing."""
    return BATT_FS_ACTIONS.get(int(value))


@dataclass
class Battery:
    """Charge used so far, and whether (and since when) it is below the low threshold."""

    used_mah: float = 0.0
    low_since: float | None = None
    failsafe: bool = False  # the low threshold was crossed (for BATT_LOW_TIMER s)
    failsafe_acted: bool = False  # its action was taken, once

    def drain(self, dt: float, amps: float, armed: bool, airborne: bool) -> None:
        if armed:
            self.used_mah += amps * (1.0 if airborne else GROUND_DRAW) * dt * 1000.0 / 3600.0

    def remaining_pct(self, capacity_mah: float) -> int:
        if capacity_mah <= 0:
            return -1  # MAVLink: unknown
        return max(0, min(100, round(100.0 * (1.0 - self.used_mah / capacity_mah))))

    def set_remaining(self, pct: float, capacity_mah: float) -> None:
        """A control request: the charge left, in percent of the capacity."""
        self.used_mah = capacity_mah * (1.0 - pct / 100.0)
        if pct > 0 and self.low_since is not None:
            self.low_since = None

    def volts(self, capacity_mah: float) -> float:
        frac = 1.0 if capacity_mah <= 0 else max(0.0, 1.0 - self.used_mah / capacity_mah)
        return VOLTS_EMPTY + (VOLTS_FULL - VOLTS_EMPTY) * frac

    def low(self, now: float, capacity_mah: float, low_mah: float, timer_s: float) -> bool:
        """Whether the low-battery failsafe fires now: below BATT_LOW_MAH for BATT_LOW_TIMER s, once."""
        if self.failsafe or low_mah <= 0:
            return False
        if capacity_mah - self.used_mah > low_mah:
            self.low_since = None
            return False
        if self.low_since is None:
            self.low_since = now
        if now - self.low_since >= timer_s:
            self.failsafe = True
        return self.failsafe


@dataclass
class GpsQuality:
    """The GPS as reported: fix type, horizontal accuracy, and whether the EKF lost its position."""

    fix_type: int = 3
    eph_m: float = GOOD_EPH_M
    ekf_position_lost: bool = False


# ArduCopter's FENCE_ACTION values: the mode this simulator enters on a breach (None: report only).
FENCE_ACTIONS: dict[int, str | None] = {0: None, 1: "RTL", 2: "LAND", 3: "RTL", 4: "BRAKE", 5: "LAND"}


def fence_breach(enable: float, ftype: float, alt_max_m: float, radius_m: float,
                 x: float, y: float, height_m: float, home: tuple[float, float]) -> str | None:
    """Which fence the vehicle is outside of ("altitude", "circle"), or None."""
    if not enable:
        return None
    kinds = int(ftype)
    if kinds & 1 and height_m > alt_max_m:
        return "altitude"
    if kinds & 2 and math.hypot(x - home[0], y - home[1]) > radius_m:
        return "circle"
    return None
