"""MAVLink system IDs of a scenario's UAVs: one rule for the sitl, the launcher and ``uav-fault``."""
from __future__ import annotations


def sysid_map(uavs: list[int]) -> dict[int, int]:
    """MAVLink system ID of each UAV's vehicle in the sitl.

    A system ID is one byte, UAV IDs need not be: UAV IDs are used as they are when all fit
    in 1..255, else the 1-based position in the scenario's UAV list. The launcher and
    ``uav-fault`` both use this one rule.
    """
    if all(1 <= u <= 255 for u in uavs):
        return {u: u for u in uavs}
    return {u: i + 1 for i, u in enumerate(uavs)}
