"""Loss detection (Table 2, §4.2) and self cut-off.

Task 1: a UAV q is suspected when the newest information about q is older than Δ; the
suspicion is written into q's entry (Status.LOST) and so travels in every heartbeat.
Task 2: a LOST mark received about the same or a newer state of q joins the lost set.
Fresh information about q (a newer GPS time) replaces the marked entry and clears it.

A UAV also watches itself: if it has heard nobody for Δ, or the swarm relays its own
entry back marked LOST (its heartbeats do not get through), it is cut off.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.protocol.fusion import HeartbeatTable
from agent.protocol.heartbeat import Status

_LOST = int(Status.LOST)


def suspect_stale(table: HeartbeatTable, now_us: int, lost_after_us: int) -> np.ndarray:
    """Task 1: mark every not-yet-lost UAV whose newest information is older than Δ; return their IDs."""
    view = table.view
    stale = (now_us - view["gps_us"].astype(np.int64) > lost_after_us) & ((view["status"] & _LOST) == 0)
    if not stale.any():
        return np.empty(0, np.uint16)
    slots = np.nonzero(stale)[0]
    table.mark_lost(slots)
    return view["uav"][slots].copy()


@dataclass
class SelfWatch:
    """Whether this UAV is connected to the swarm, from what it hears and how it is echoed."""

    lost_after_s: float
    last_heard_s: float | None = None  # last datagram from any peer (local GPS clock)
    first_heard_s: float | None = None

    def heard(self, now: float) -> None:
        if self.first_heard_s is None:
            self.first_heard_s = now
        self.last_heard_s = now

    def settled(self, now: float) -> bool:
        """Heard the swarm for Δ: every live UAV has had time to be heard, so an unheld target is truly free."""
        return self.first_heard_s is not None and now - self.first_heard_s >= self.lost_after_s

    def cut_off(self, now: float, echo_lost: bool) -> bool:
        if self.last_heard_s is None:
            return False  # alone since start: nothing to be cut off from
        return echo_lost or now - self.last_heard_s > self.lost_after_s
