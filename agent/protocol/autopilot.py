"""The core's assumption about the autopilot: how a GUIDED copter approaches a position target.

Avoidance needs the velocity the vehicle is about to fly towards a point, to test it against
its neighbours. The core does not ask the simulator for it: a real autopilot flies the
vehicle, so this is a model of ArduCopter's position controller (WPNAV-like limits), kept
here so that editing ``uav-sitl`` never changes how a real vehicle avoids others.

The model: the target is approached at the commanded horizontal speed, capped by the
airframe, and slowed by the braking distance v² = 2·a·d so the vehicle stops on the point;
the climb or descent rate follows the height error, capped, and brakes the same way.
"""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class GuidedCopter:
    """Performance envelope the core assumes (ArduCopter defaults: WPNAV_SPEED 10 m/s, WPNAV_ACCEL 2.5 m/s²,
    WPNAV_SPEED_UP 2.5 m/s, WPNAV_SPEED_DN 1.5 m/s)."""

    max_speed_mps: float = 10.0
    max_accel_mps2: float = 2.5
    max_climb_mps: float = 2.5
    max_descent_mps: float = 1.5
    max_vaccel_mps2: float = 2.5

    def approach_velocity(
        self, here: tuple[float, float, float], goal: tuple[float, float, float], speed: float | None
    ) -> tuple[float, float, float]:
        """The velocity the position controller asks for on its way from ``here`` to ``goal``."""
        cap = self.max_speed_mps if speed is None else min(speed, self.max_speed_mps)
        dx, dy = goal[0] - here[0], goal[1] - here[1]
        dist = math.hypot(dx, dy)
        if dist < 1e-6:
            vx = vy = 0.0
        else:
            v = min(cap, math.sqrt(2.0 * self.max_accel_mps2 * dist), dist * 2.0)
            vx, vy = dx / dist * v, dy / dist * v
        dz = goal[2] - here[2]
        vz = _clamp(dz * 1.0, -self.max_descent_mps, self.max_climb_mps)
        vz = math.copysign(min(abs(vz), math.sqrt(2.0 * self.max_vaccel_mps2 * abs(dz))), dz)
        hs = math.hypot(vx, vy)
        if hs > self.max_speed_mps:
            vx, vy = vx / hs * self.max_speed_mps, vy / hs * self.max_speed_mps
        return vx, vy, _clamp(vz, -self.max_descent_mps, self.max_climb_mps)


def _clamp(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v
