"""UAVs flown by someone else: a pilot, a ground station or the autopilot's own failsafe.

A UAV whose vehicle is in a mode its agent did not command announces ``Mode.HANDS_OFF``
and holds no target: the protocol replaces it like a lost holder. Unlike a lost UAV it is
heard every period, so its position is fresh, but nobody can predict where the pilot or
the failsafe takes it next. Its keep-out is therefore a disc about its last reported
position that grows with the entry's age: how far it can get from there, at its reported
speed and accelerating at the airframe's limit, before its next heartbeat arrives. Its
z-range reaches from the ground (a LAND) to a climb at the climb rate over the same time:
once landed it blocks no layer, and a replacer moves in.

A replacer reaches such a keep-out's edge and holds its standoff there (keepout.py's
``standoff_goal``), as for a silent holder; the target is its own from then on. The disc
is kept while the UAV is hands off, and is gone with its next entry that is not.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from agent.protocol.keepout import ACCEL_MPS2, PAD_Z_M, KeepOut, KeepOutParams


@dataclass(frozen=True, slots=True)
class HandsOff:
    """A live UAV's newest entry, announcing it is hands off."""

    uav: int
    x: float
    y: float
    z: float
    vx: float
    vy: float
    age_s: float  # since the entry was stamped (its GPS time against our clock), at least 0


def keepout(u: HandsOff, p: KeepOutParams) -> KeepOut:
    """The disc a hands-off UAV's centre may be in until its next heartbeat: age + T of flight
    from its reported state, accelerating all the way, plus the position pad."""
    t = max(u.age_s, 0.0) + p.heartbeat_period_s
    v = math.hypot(u.vx, u.vy)
    r = p.margin_m + v * t + ACCEL_MPS2 * t * t / 2
    top = u.z + p.climb_rate_mps * t + PAD_Z_M  # landed, it leaves the layers free until it climbs again
    return KeepOut(u.uav, u.x, u.y, r, 0.0, top)


def keepouts(uavs: Sequence[HandsOff], p: KeepOutParams) -> list[KeepOut]:
    """Every hands-off UAV's disc, in ID order (the same list on every UAV that heard the same)."""
    return [keepout(u, p) for u in sorted(uavs, key=lambda u: u.uav)]
