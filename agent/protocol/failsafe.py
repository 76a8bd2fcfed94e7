"""The vehicle failsafe parameters the agent sets at start-up, each with its reason.

The autopilot's own failsafes fly paths nobody in the swarm commanded; these values keep
those paths on what the protocol already plans for (docs/agent.md, "Vehicle failsafe"):

* every failsafe the agent configures lands where the vehicle is (the GCS failsafe's
  FS_GCS_ENABLE = 5, the low-battery failsafe's BATT_FS_LOW_ACT = 1, the fence's
  FENCE_ACTION = 2), the path a keep-out bounds (keepout.py (c), handsoff.py);
* a return (a pilot's or ground station's RTL, or ``--safe-state rtl``) climbs to the UAV's
  own blind-return slot above the safe layer (``KeepOutParams.slot_altitude_m`` of its
  rank): the altitude a cut-off UAV of that rank flies home at, which no other UAV uses;
* the fence is a cylinder about the vehicle's home that holds the whole mission (homes,
  target waypoints, obstacles, plus room for avoidance: at least 100 m) and reaches
  a layer above the highest slot.

Pure: the mission and the configuration in, (name, value, why) out; the vehicle state
sets, reads back and refuses to fly on a rejection, as for the GCS failsafe.
"""
from __future__ import annotations

import math
from typing import NamedTuple

from agent.protocol.config import ProtocolConfig
from agent.protocol.contingency import BATT_FS_LOW_ACT_LAND, BATT_LOW_PCT
from agent.protocol.mission import Mission

FENCE_TYPE_ALT_CIRCLE = 3  # bit 0: maximum altitude, bit 1: circle about home
FENCE_ACTION_LAND = 2  # "always land"
BATT_LOW_OF_CAPACITY = "BATT_LOW_MAH"  # set from the vehicle's BATT_CAPACITY, read first


class FailsafeParam(NamedTuple):
    name: str
    value: float  # in the parameter's own unit (cm for RTL_ALT, m for the fence, mAh set later)
    why: str


def _up(metres: float) -> float:
    """Rounded up to a decimetre: the bound never shrinks below what it must hold."""
    return math.ceil(metres * 10.0 - 1e-9) / 10.0


def slot_altitude_m(mission: Mission, cfg: ProtocolConfig, uav: int) -> float:
    """The blind-return altitude of ``uav``'s rank among the mission's UAV IDs (keepout.KeepOutParams)."""
    rank = sorted(mission.homes).index(uav) if uav in mission.homes else len(mission.homes)
    return cfg.safe_altitude_m + (1 + rank) * 1.5 * cfg.layer_separation_m


FENCE_ROOM_M = 100.0  # beyond the mission's farthest point, at the least: room for avoidance between many UAVs


def fence_radius_m(mission: Mission, cfg: ProtocolConfig, uav: int) -> float:
    """The farthest point of the mission from ``uav``'s home, plus the larger of three contact
    distances and FENCE_ROOM_M. Avoidance pushes UAVs out of each other's way, several at a
    time in a small mission: a fence one contact distance out landed a UAV pushed past it
    (three UAVs homed 8 m apart: a 24.5 m fence)."""
    hx, hy = mission.homes.get(uav, (0.0, 0.0))
    points = [*mission.homes.values(), *(p for t in mission.targets.values() for p in t.waypoints)]
    far = max((math.hypot(x - hx, y - hy) for x, y in points), default=0.0)
    far = max([far, *(math.hypot(x - hx, y - hy) + r for x, y, r in mission.obstacles)])
    return far + max(FENCE_ROOM_M, 3 * 2 * (cfg.safety_radius_m + cfg.avoidance_margin_m))


def failsafe_params(mission: Mission, cfg: ProtocolConfig, uav: int) -> list[FailsafeParam]:
    """What the agent sets beside the GCS failsafe, in the order it sets them."""
    highest_slot = cfg.safe_altitude_m + max(1, len(mission.homes)) * 1.5 * cfg.layer_separation_m  # the last rank's
    top = max(highest_slot, mission.altitude_m) + cfg.layer_separation_m
    return [
        FailsafeParam("RTL_ALT", round(slot_altitude_m(mission, cfg, uav) * 100),
                      "a return climbs to this UAV's own blind-return slot above the safe layer, which no other UAV uses"),
        FailsafeParam("FENCE_ENABLE", 1, "a vehicle that leaves the mission's volume is stopped by its autopilot"),
        FailsafeParam("FENCE_TYPE", FENCE_TYPE_ALT_CIRCLE, "a maximum altitude and a circle about home"),
        FailsafeParam("FENCE_ALT_MAX", _up(top), "a layer above the highest blind-return slot"),
        FailsafeParam("FENCE_RADIUS", _up(fence_radius_m(mission, cfg, uav)),
                      "the farthest home, waypoint or obstacle edge from home, plus room for avoidance (at least 100 m)"),
        FailsafeParam("FENCE_ACTION", FENCE_ACTION_LAND, "a breach lands where the vehicle is: the path a keep-out bounds"),
        FailsafeParam("BATT_FS_LOW_ACT", BATT_FS_LOW_ACT_LAND, "a low battery lands where the vehicle is, not a return across the layers"),
        FailsafeParam(BATT_LOW_OF_CAPACITY, BATT_LOW_PCT,
                      f"{BATT_LOW_PCT:g} % of BATT_CAPACITY, below the protocol's reserve: the UAV stops contending first"),
    ]
