"""The virtual swarm's autopilot when the companion computer falls silent.

In real mode ArduCopter does this by itself; in virtual time the swarm must fly the same
contingency, or a frozen or crashed agent would leave its vehicle doing something no real
vehicle does. The rules, with the constants the agent configures (agent.protocol.contingency):

- a position target is held (GUIDED keeps it for ever);
- a velocity target is flown until GUID_TIMEOUT after the last setpoint, then the copter
  brakes and hovers;
- FS_GCS_TIMEOUT after the agent went silent the GCS failsafe lands the vehicle where it is
  (FS_GCS_ENABLE = 5), at LAND_SPEED_HIGH above LAND_ALT_LOW and LAND_SPEED below, and
  disarms on the ground.

A pilot's mode switch (the scenario's ``rc-mode``) takes the vehicle from its agent: the
hold modes (LOITER, POSHOLD, ALT_HOLD, STABILIZE, BRAKE: without stick input they all hold)
brake and hover, LAND descends where it is; no setpoint is flown until GUIDED is back.

The vehicle's health follows ``uav-sitl``'s defaults: the battery drains over
ENDURANCE_S of flight (10 000 mAh at 20 A), and its low-battery failsafe lands the vehicle
once less than BATT_LOW_PCT is left for BATT_LOW_TIMER s (the failsafe the agent configures,
agent.protocol.contingency); the scenario's ``battery`` event sets the charge left, and
``gps-degrade`` the fix type, accuracy and EKF health the vehicle reports.

The failsafe counts from the instant the agent stops, not from its last 1 Hz heartbeat to
the vehicle: up to a second early, which only makes the landing start sooner.
"""
from __future__ import annotations

from dataclasses import dataclass

from agent.protocol.contingency import (
    BATT_LOW_PCT,
    BATT_LOW_TIMER_S,
    FS_GCS_TIMEOUT_S,
    GUID_TIMEOUT_S,
    land_descent_mps,
)
from sitl import model

ENDURANCE_S = 1800.0  # uav-sitl's defaults: BATT_CAPACITY 10 000 mAh at SIM_BATT_AMP 20 A
GOOD_H_ACC_M = 1.2  # uav-sitl's good 3D fix


@dataclass
class VirtualAutopilot:
    """One vehicle's view of its agent: when it last heard a setpoint, whether the agent still talks."""

    last_setpoint_t: float = 0.0
    silent_since: float | None = None
    failsafe: bool = False
    disarmed: bool = False
    pilot_mode: str | None = None  # a mode the pilot switched to; None: GUIDED, the agent flies
    battery_pct: float = 100.0
    battery_low_since: float | None = None
    battery_failsafe: bool = False
    fix_type: int = 3
    h_acc_m: float = GOOD_H_ACC_M
    ekf_ok: bool = True

    def drain(self, t: float, dt: float, airborne: bool) -> str | None:
        """The battery over a physics step; the mode the low-battery failsafe enters, once, or None."""
        if airborne and not self.disarmed:
            self.battery_pct = max(0.0, self.battery_pct - 100.0 * dt / ENDURANCE_S)
        if self.battery_failsafe or self.battery_pct >= BATT_LOW_PCT:
            self.battery_low_since = None
            return None
        if self.battery_low_since is None:
            self.battery_low_since = t
        if t - self.battery_low_since < BATT_LOW_TIMER_S - 1e-9 or not airborne:
            return None
        self.battery_failsafe = True
        self.pilot_mode = "LAND"
        return "LAND"

    def pilot_switch(self, mode: str) -> None:
        """The pilot's RC mode switch: GUIDED hands the vehicle back to the agent."""
        self.pilot_mode = None if mode == "GUIDED" else mode

    def setpoint(self, t: float) -> None:
        """The agent sent a setpoint at ``t`` (scenario s)."""
        self.last_setpoint_t = t

    def agent_stopped(self, t: float) -> None:
        """The agent froze or died at ``t``: its heartbeats and setpoints stop."""
        if self.silent_since is None:
            self.silent_since = t

    def agent_back(self, restarted: bool) -> None:
        """The agent runs again. A vehicle still in the air is taken back (the driver re-sets
        GUIDED after the failsafe's mode change). One the failsafe has landed and disarmed stays
        down for a thawed agent; a restarted agent goes through bring-up, arming and take-off."""
        self.silent_since = None
        self.failsafe = False
        if restarted:
            self.disarmed = False

    def accepts_setpoints(self) -> bool:
        """A disarmed vehicle (landed by the failsafe) flies no setpoint until the agent restarts."""
        return not self.disarmed and self.pilot_mode is None

    def command(self, t: float, last: model.Command, state: model.State) -> model.Command:
        """What the vehicle flies during the physics step starting at ``t``."""
        if self.disarmed:
            return model.hold()
        if self.pilot_mode == "LAND":
            if state.on_ground:
                self.disarmed = True
                return model.hold()
            return model.velocity(0.0, 0.0, -land_descent_mps(state.z))
        if self.pilot_mode is not None:
            return model.hold()
        if self.silent_since is None:
            return last
        if t - self.silent_since >= FS_GCS_TIMEOUT_S - 1e-9:
            self.failsafe = True
        if self.failsafe:
            if state.on_ground:
                self.disarmed = True
                return model.hold()
            return model.velocity(0.0, 0.0, -land_descent_mps(state.z))
        if last.kind is model.CommandKind.VELOCITY and t - self.last_setpoint_t >= GUID_TIMEOUT_S - 1e-9:
            return model.hold()  # GUID_TIMEOUT: brake and hover
        return last
