"""What the autopilot does by itself when its companion computer falls silent.

These are ArduCopter's documented defaults and the failsafe the agent configures
(``FS_GCS_ENABLE = 5``: land). They are facts about the vehicle, not protocol choices, so
they live in one pure module: the virtual-time swarm flies a silent UAV's vehicle by them,
and the core may bound a silent peer's contingency path by the same numbers.
"""
from __future__ import annotations

GUID_TIMEOUT_S = 3.0  # GUID_TIMEOUT: a velocity target is flown this long after the last one, then the copter brakes
FS_GCS_TIMEOUT_S = 5.0  # FS_GCS_TIMEOUT: no GCS heartbeat for this long starts the GCS failsafe
FS_GCS_ACTION = "land"  # FS_GCS_ENABLE = 5: land where the vehicle is
LAND_SPEED_HIGH_MPS = 1.5  # LAND_SPEED_HIGH (0: WPNAV_SPEED_DN, 150 cm/s): descent above LAND_ALT_LOW
LAND_SPEED_MPS = 0.5  # LAND_SPEED 50 cm/s: the final descent
LAND_ALT_LOW_M = 10.0  # LAND_ALT_LOW 1000 cm: below this the final descent speed applies
# LAND holds the point where it starts, so a copter still moving when it is switched lands
# past that point: the core asks for LAND only over home and at most this fast horizontally.
LAND_SWITCH_MAX_SPEED_MPS = 0.5
# The low-battery failsafe (docs/agent.md, "Vehicle failsafe"): BATT_FS_LOW_ACT = 1, land where
# the vehicle is (the path the swarm can predict, as for the GCS failsafe), once the charge
# left is below BATT_LOW_PCT of the capacity for BATT_LOW_TIMER s. Below the protocol's
# default battery_reserve_pct (20): a UAV stops contending before its autopilot lands it.
BATT_FS_LOW_ACT_LAND = 1
BATT_LOW_PCT = 15.0
BATT_LOW_TIMER_S = 10.0


def land_descent_mps(height_m: float) -> float:
    """ArduCopter LAND's descent rate at a height above ground: fast high up, slow near it."""
    return LAND_SPEED_HIGH_MPS if height_m > LAND_ALT_LOW_M else LAND_SPEED_MPS


def land_time_s(height_m: float) -> float:
    """How long LAND takes from ``height_m`` to the ground (acceleration neglected): a bound a
    silent UAV's contingency is out of the air by, after the failsafe started."""
    high = max(0.0, height_m - LAND_ALT_LOW_M)
    return high / LAND_SPEED_HIGH_MPS + min(height_m, LAND_ALT_LOW_M) / LAND_SPEED_MPS
