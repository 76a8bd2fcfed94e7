"""Recovery of a reconnected or newly inserted UAV (§4.4, Recovery Algorithm).

The UAV sets itself unassigned even if it remembers its last target, fuses what it hears
and broadcasts for a settle time, then takes the nearest free target, high priority
first, through the same auto-replacement logic (as the lowest tier of all).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass
class Recovery:
    settle_s: float
    active: bool = False
    started_at: float = 0.0
    reason: str = ""

    def start(self, now: float, reason: str) -> dict[str, Any]:
        self.active, self.started_at, self.reason = True, now, reason
        return {"reason": reason}

    def ready(self, now: float) -> bool:
        """Enough heartbeats fused since (re)joining to know which targets are free."""
        return self.active and now - self.started_at >= self.settle_s

    def finish(self) -> None:
        self.active = False


@dataclass
class StartGate:
    """The mission-file target is provisional until the agent has heard the swarm for Δ.

    An inserted or restarted UAV that took its ``[[uavs]]`` target at once would claim it
    at cost 0, and the live holder would yield to a UAV still on the ground (the
    uniqueness rule). So the own heartbeat announces no target until the agent is settled;
    then it keeps the mission-file target only when the whole swarm is starting together:
    its own vehicle is on the ground and every peer was on the ground (mode GROUND) when
    first heard. Otherwise it starts unassigned and runs recovery.

    Why "when first heard" and not "at the moment of deciding": UAVs do not settle on the
    same tick (a lost heartbeat delays one by T), and one that settled first is already
    climbing when a slower one decides. Every UAV of a starting swarm stays on the ground
    for Δ after it first hears anyone, so each is first heard on the ground by the others;
    a UAV joining a flying swarm first hears airborne peers.
    """

    provisional: int | None
    pending: bool = True
    saw_airborne: bool = False
    airborne_at_start: bool | None = None  # the own vehicle at the first sample: a restarted agent finds it flying
    begun_s: float | None = None  # first tick, for a UAV that hears nobody

    def first_heard(self, modes: list[int], ground: int) -> None:
        """Peers just heard for the first time, in these modes."""
        if any(m != ground for m in modes):
            self.saw_airborne = True

    def due(self, now: float, settled: bool, heard_anyone: bool, wait_s: float) -> bool:
        """Time to decide: settled, or alone for ``wait_s`` (nobody to start with)."""
        if self.begun_s is None:
            self.begun_s = now
        return self.pending and (settled or (not heard_anyone and now - self.begun_s >= wait_s))

    def first_sample(self, airborne: bool) -> None:
        """The own vehicle's first report. Its state then, not at the decision, is what counts:
        a vehicle driver may arm and take off while the gate waits to settle (a real
        autopilot's bring-up), and that UAV still started with the swarm."""
        if self.airborne_at_start is None:
            self.airborne_at_start = airborne

    def decide(self) -> int | None:
        """The target to start on: the mission file's when the swarm starts together, else None."""
        self.pending = False
        return self.provisional if not (self.airborne_at_start or self.saw_airborne) else None
