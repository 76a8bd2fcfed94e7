"""The core's typed vocabulary: its flight phase, the events it reports and the setpoints it emits.

The values are the strings the run files and logs have always carried (events.jsonl,
the agent's log lines, the status socket): an enum member compares and serializes as its
string, so readers of those files need no change.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import Enum, StrEnum
from typing import Any


class EventKind(StrEnum):
    """Every kind of protocol event the core reports."""

    LOST = "lost"  # a UAV joined our lost set (via: timeout | heartbeat)
    CLEARED = "cleared"  # fresh information about a lost UAV came
    SUSPECTED = "suspected"  # Table 2 task 1: our own timeout suspicion
    SELF_CUT_OFF = "self_cut_off"
    RECONNECTED = "reconnected"
    RESUMED = "resumed"  # ticks stopped for more than Δ (a paused agent): the target is given up
    START_TARGET = "start_target"  # the provisional mission-file target kept, or none (start unassigned)
    RECOVERY_STARTED = "recovery_started"
    RECOVERY_DONE = "recovery_done"
    TARGET_TAKEN = "target_taken"
    CLAIM_YIELDED = "claim_yielded"  # the uniqueness rule: two holders of one target, we yield
    CONTENTION_ENTERED = "contention_entered"
    CONTENTION_WON = "contention_won"
    CONTENTION_WITHDRAWN = "contention_withdrawn"
    CONTENTION_ABANDONED = "contention_abandoned"  # a free target of higher priority appeared
    CONFLICT_WAIT = "conflict_wait"
    RTL = "rtl"  # mission end or an operator's request: home and land
    VEHICLE_LINK_UP = "vehicle_link_up"
    VEHICLE_LINK_DOWN = "vehicle_link_down"
    DUPLICATE_ID = "duplicate_id"  # another agent sends with our ID: we claim nothing new until released
    DUPLICATE_ID_RELEASED = "duplicate_id_released"  # an operator released the claims
    HANDS_OFF = "hands_off"  # the vehicle is in a mode we did not command: we stop commanding, our target is vacated
    HANDS_ON = "hands_on"  # handed back (GUIDED by the operator's hand, or a signed release): recovery runs


@dataclass(frozen=True, slots=True)
class Event:
    """One protocol event: when (GPS s), what, which UAV reports it, and what it is about."""

    t: float
    kind: EventKind
    uav: int
    fields: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        """The event as one line of events.jsonl (``kind`` as its plain string)."""
        return {"t": round(self.t, 6), "kind": self.kind.value, "uav": self.uav, **self.fields}


class SetpointKind(StrEnum):
    """What a setpoint asks of the vehicle."""

    GOTO = "goto"  # fly to the position
    VELOCITY = "velocity"  # fly this velocity (avoidance)
    LAND = "land"  # land here, then disarm


class FlightPhase(Enum):
    """What the core has the vehicle do, the state its setpoints follow.

    MISSION covers the protocol proper (transit, on target, contending, unassigned: the
    heartbeat's ``Mode`` tells those apart). A cut-off UAV holds at the safe altitude
    until it hears the swarm again. Mission end (or an operator's RTL) is final: the UAV
    flies home on its layer, then lands there, whatever else happens.
    """

    MISSION = "mission"
    SAFE_HOLD = "safe_hold"
    RETURNING = "returning"
    LANDING = "landing"

    @property
    def homebound(self) -> bool:
        """Returning or landing: nothing but the way home matters any more."""
        return self in (FlightPhase.RETURNING, FlightPhase.LANDING)
