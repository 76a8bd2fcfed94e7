"""Recovery of a reconnected or newly inserted UAV (§4.4, Recovery Algorithm).

The UAV sets itself unassigned even if it remembers its last target, fuses what it hears
and broadcasts for a settle time, then takes the nearest free target, high priority
first, through the same auto-replacement logic (as the lowest tier of all).
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class Recovery:
    settle_s: float
    active: bool = False
    started_at: float = 0.0
    reason: str = ""

    def start(self, now: float, reason: str) -> dict:
        self.active, self.started_at, self.reason = True, now, reason
        return {"reason": reason}

    def ready(self, now: float) -> bool:
        """Enough heartbeats fused since (re)joining to know which targets are free."""
        return self.active and now - self.started_at >= self.settle_s

    def finish(self) -> None:
        self.active = False
