"""Point-mass multicopter model shared by the MAVLink SITL and the virtual-time swarm.

Frame: local ENU about the mission origin, metres: x east, y north, z up (height above
the origin). ``step`` is pure: it returns a new state and never mutates its inputs, so the
virtual-time swarm and ``uav-sitl`` fly exactly the same vehicle.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum


@dataclass(frozen=True)
class Limits:
    """Performance envelope of the airframe (ArduCopter-like defaults)."""

    max_speed_mps: float = 10.0  # horizontal, like WPNAV_SPEED 1000 cm/s
    max_accel_mps2: float = 2.5  # horizontal, like WPNAV_ACCEL 250 cm/s/s
    max_climb_mps: float = 2.5  # like WPNAV_SPEED_UP 250 cm/s
    max_descent_mps: float = 1.5  # like WPNAV_SPEED_DN 150 cm/s
    max_vaccel_mps2: float = 2.5


class CommandKind(StrEnum):
    NONE = "none"  # hold current velocity decaying to zero (brake)
    POSITION = "position"  # fly to (x, y, z) at up to `speed`
    VELOCITY = "velocity"  # track (vx, vy, vz)


@dataclass(frozen=True)
class Command:
    kind: CommandKind = CommandKind.NONE
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    vz: float = 0.0
    speed: float | None = None  # horizontal speed cap for POSITION; None = Limits.max_speed_mps


@dataclass(frozen=True)
class State:
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    vz: float = 0.0

    @property
    def on_ground(self) -> bool:
        return self.z <= 0.0 and self.vz <= 0.0


def hold() -> Command:
    return Command()


def goto(x: float, y: float, z: float, speed: float | None = None) -> Command:
    return Command(CommandKind.POSITION, x=x, y=y, z=z, speed=speed)


def velocity(vx: float, vy: float, vz: float) -> Command:
    return Command(CommandKind.VELOCITY, vx=vx, vy=vy, vz=vz)


def _clamp(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


def _approach(current: float, goal: float, max_delta: float) -> float:
    return goal if abs(goal - current) <= max_delta else current + math.copysign(max_delta, goal - current)


def desired_velocity(state: State, cmd: Command, limits: Limits) -> tuple[float, float, float]:
    """Velocity the autopilot's position controller asks for, before acceleration limits.

    A position target is approached at the commanded speed and slowed with the braking
    distance v² = 2·a·d, so the vehicle stops on the point instead of orbiting it.
    """
    if cmd.kind is CommandKind.VELOCITY:
        vx, vy = cmd.vx, cmd.vy
        vz = cmd.vz
    elif cmd.kind is CommandKind.POSITION:
        cap = limits.max_speed_mps if cmd.speed is None else min(cmd.speed, limits.max_speed_mps)
        dx, dy = cmd.x - state.x, cmd.y - state.y
        dist = math.hypot(dx, dy)
        if dist < 1e-6:
            vx = vy = 0.0
        else:
            speed = min(cap, math.sqrt(2.0 * limits.max_accel_mps2 * dist), dist * 2.0)
            vx, vy = dx / dist * speed, dy / dist * speed
        dz = cmd.z - state.z
        vz = _clamp(dz * 1.0, -limits.max_descent_mps, limits.max_climb_mps)
        vz = math.copysign(min(abs(vz), math.sqrt(2.0 * limits.max_vaccel_mps2 * abs(dz))), dz)
    else:
        vx = vy = vz = 0.0
    hs = math.hypot(vx, vy)
    if hs > limits.max_speed_mps:
        vx, vy = vx / hs * limits.max_speed_mps, vy / hs * limits.max_speed_mps
    vz = _clamp(vz, -limits.max_descent_mps, limits.max_climb_mps)
    return vx, vy, vz


def step(state: State, cmd: Command, dt: float, limits: Limits = Limits()) -> State:
    """Advance the vehicle by ``dt`` seconds under ``cmd``, within its acceleration limits."""
    if dt <= 0.0:
        return state
    want_x, want_y, want_z = desired_velocity(state, cmd, limits)
    dvx, dvy = want_x - state.vx, want_y - state.vy
    dv = math.hypot(dvx, dvy)
    max_dv = limits.max_accel_mps2 * dt
    if dv > max_dv:
        dvx, dvy = dvx / dv * max_dv, dvy / dv * max_dv
    vx, vy = state.vx + dvx, state.vy + dvy
    vz = _approach(state.vz, want_z, limits.max_vaccel_mps2 * dt)
    x = state.x + 0.5 * (state.vx + vx) * dt
    y = state.y + 0.5 * (state.vy + vy) * dt
    z = state.z + 0.5 * (state.vz + vz) * dt
    if z <= 0.0:  # ground contact: no sinking, no sliding
        z = 0.0
        vz = max(vz, 0.0)
        if vz == 0.0:
            vx = vy = 0.0
    return State(x, y, z, vx, vy, vz)


GPS_EPOCH_UNIX_S = 1_700_000_000.0  # simulated clocks start here (2023-11-14), a fixed, reproducible UTC instant


def gps_time_us(sim_time_s: float, epoch_unix_s: float = GPS_EPOCH_UNIX_S) -> int:
    """UTC microseconds of a simulation instant: what GPS_RAW_INT/SYSTEM_TIME report."""
    return round((epoch_unix_s + sim_time_s) * 1e6)
