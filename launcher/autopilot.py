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

The failsafe counts from the instant the agent stops, not from its last 1 Hz heartbeat to
the vehicle: up to a second early, which only makes the landing start sooner.
"""
from __future__ import annotations

from dataclasses import dataclass

from agent.protocol.contingency import FS_GCS_TIMEOUT_S, GUID_TIMEOUT_S, land_descent_mps
from sitl import model


@dataclass
class VirtualAutopilot:
    """One vehicle's view of its agent: when it last heard a setpoint, whether the agent still talks."""

    last_setpoint_t: float = 0.0
    silent_since: float | None = None
    failsafe: bool = False
    disarmed: bool = False
    pilot_mode: str | None = None  # a mode the pilot switched to; None: GUIDED, the agent flies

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
