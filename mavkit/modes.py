"""ArduCopter's flight modes: the ``custom_mode`` numbers of its HEARTBEAT and DO_SET_MODE."""
from __future__ import annotations

from enum import IntEnum


class CopterMode(IntEnum):
    """ArduCopter custom modes (ArduCopter/mode.h)."""

    STABILIZE = 0
    ACRO = 1
    ALT_HOLD = 2
    AUTO = 3
    GUIDED = 4
    LOITER = 5
    RTL = 6
    CIRCLE = 7
    LAND = 9
    DRIFT = 11
    SPORT = 13
    FLIP = 14
    AUTOTUNE = 15
    POSHOLD = 16
    BRAKE = 17
    THROW = 18
    AVOID_ADSB = 19
    GUIDED_NOGPS = 20
    SMART_RTL = 21
    FLOWHOLD = 22
    FOLLOW = 23
    ZIGZAG = 24
    SYSTEMID = 25
    AUTOROTATE = 26
    AUTO_RTL = 27


def mode_name(number: int) -> str | int:
    """The mode's name, or the number itself when ArduCopter has no such mode."""
    try:
        return CopterMode(number).name
    except ValueError:
        return number
