"""Whether a UAV is fit to take a vacated target: its fix, its EKF and its battery.

Each UAV's entry carries its vehicle's own report (wire version 2): battery remaining, GPS
fix type, horizontal accuracy and the EKF_BAD bit. A UAV with a bad fix (no 3D fix, a bad
EKF, or an accuracy worse than ``max_position_error_m``) does not contend: the contention
compares distances it cannot trust, and it would fly a replacement on a position it does
not know. A UAV whose battery cannot take it to the target and hold there ``min_hold_s``
above ``battery_reserve_pct`` does not contend for that target either. Everyone judges a
UAV by the same wire values and the same configuration, so everyone agrees who is out: an
unfit UAV gates nobody's tier check or distance check (it would starve the target).
Unknown values (a vehicle that does not report them) count as fit, as before version 2.
"""
from __future__ import annotations

import math

from agent.protocol.config import ProtocolConfig
from agent.protocol.heartbeat import BATTERY_UNKNOWN, H_ACC_UNKNOWN, Status

FIX_3D = 3


def fix_ok(fix: int, h_acc_dm: int, status: int, cfg: ProtocolConfig) -> bool:
    """A 3D fix (or better), a good EKF, and a known accuracy within ``max_position_error_m``."""
    if fix < FIX_3D or status & Status.EKF_BAD:
        return False
    return h_acc_dm == H_ACC_UNKNOWN or h_acc_dm / 10.0 <= cfg.max_position_error_m


def reach_m(battery_pct: int, cfg: ProtocolConfig) -> float:
    """How far the UAV can fly to a target and still hold it ``min_hold_s`` above the reserve,
    at cruise speed and with the battery spent linearly over ``endurance_s``; inf if unknown."""
    if battery_pct == BATTERY_UNKNOWN:
        return math.inf
    left_s = (battery_pct - cfg.battery_reserve_pct) / 100.0 * cfg.endurance_s - cfg.min_hold_s
    return max(left_s, -1.0) * cfg.cruise_speed_mps
