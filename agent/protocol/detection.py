"""Loss detection (Table 2, §4.2) and self cut-off.

Task 1: a UAV q is suspected when its row has not got newer for Δ by our own clock
(fusion.HeartbeatTable.fresh_us; GPS time only orders entries, clocks may disagree); the
suspicion is written into q's entry (Status.LOST) and so travels in every heartbeat.
Task 2: a LOST mark received about the same or a newer state of q joins the lost set.
Fresh information about q (a newer GPS time) replaces the marked entry and clears it.

A UAV also watches itself (``SelfWatch``): it is cut off when it has heard nobody for Δ,
or when the own entries that peers it hears directly echo back have not got newer for Δ
by its clock (its heartbeats do not get through, though it hears others). Only what direct senders echo
counts, each sender on its own, and the LOST bits others relay about us never do: one
observer's false timeout must not ground a healthy holder. A claim that we are lost is
answered with a fresh heartbeat instead (``LostClaims``), at most one extra per T/2.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from agent.protocol.fusion import HeartbeatTable
from agent.protocol.heartbeat import Status

_LOST = int(Status.LOST)


def suspect_stale(table: HeartbeatTable, now_us: int, lost_after_us: int) -> NDArray[np.uint16]:
    """Task 1: mark every not-yet-lost UAV whose row has not got newer for Δ (our clock); return their IDs."""
    view = table.view
    stale = (now_us - table.fresh_us[: table.n] > lost_after_us) & ((view["status"] & _LOST) == 0)
    if not stale.any():
        return np.empty(0, np.uint16)
    slots = np.nonzero(stale)[0]
    table.mark_lost(slots)
    ids: NDArray[np.uint16] = view["uav"][slots].copy()
    return ids


def own_echoes(entries: NDArray[np.void], own_id: int, senders: list[int],
               counts: Callable[[], list[int]] | None) -> list[tuple[int, int, bool]]:
    """(sender, GPS time µs, marked LOST) of every copy of our own entry in datagrams from
    ``senders`` (``counts()`` entries each, end to end). Empty, after one comparison, when
    nobody echoed us."""
    at = np.flatnonzero(entries["uav"] == own_id)
    if not len(at):
        return []
    if len(senders) == 1:
        owner = [senders[0]] * len(at)
    else:
        assert counts is not None, "the entries of several senders come with their counts"
        owner = np.repeat(np.array(senders), counts())[at].tolist()
    gps = entries["gps_us"][at].tolist()
    lost = ((entries["status"][at] & _LOST) != 0).tolist()
    return list(zip(owner, gps, lost, strict=True))


@dataclass
class SelfWatch:
    """Whether this UAV is connected to the swarm: it hears peers, and they hear it.

    Times are our own clock (the ``now`` of the core); an echo is the GPS time of our own
    entry as a directly heard sender relayed it back, and that time is ours too, so no
    clock disagreement enters the cut-off rule. The echo is kept per sender, as the newest
    that sender sent: a relay's stale or LOST-marked copy never overrides it.

    The echo is aged like any row of the table (fusion.fresh_us): by the time it last got
    newer, not by its stamp. An echo makes a round trip, 2·latency + T old when it comes
    back; aged by its stamp, a latency above (Δ − T)/2 would cut everyone off although
    every heartbeat gets through. Aged by arrival, it behaves as the peers' detection of
    us does, which tolerates latency up to Δ − T. The first echo needs that round trip, so
    the echo rule starts 2Δ + T after we both hear and send (latency < Δ is what detection
    assumes anyway).
    """

    lost_after_s: float
    period_s: float = 0.0  # T
    last_heard_s: float | None = None  # last datagram from any peer
    first_heard_s: float | None = None
    first_sent_s: float | None = None  # first own heartbeat: no echo can be asked for before
    echoes: dict[int, float] = field(default_factory=dict)  # sender -> our entry's time it last echoed
    newest_echo_s: float | None = None
    echo_fresh_s: float | None = None  # when (our clock) the newest echo last got newer

    def heard(self, now: float) -> None:
        if self.first_heard_s is None:
            self.first_heard_s = now
        self.last_heard_s = now

    def sent(self, now: float) -> None:
        if self.first_sent_s is None:
            self.first_sent_s = now

    def echoed(self, now: float, sender: int, own_s: float) -> None:
        """A datagram from ``sender`` carried our own entry stamped ``own_s``."""
        if own_s > self.echoes.get(sender, -np.inf):
            self.echoes[sender] = own_s
            if self.newest_echo_s is None or own_s > self.newest_echo_s:
                self.newest_echo_s, self.echo_fresh_s = own_s, now

    def settled(self, now: float) -> bool:
        """Heard the swarm for Δ: every live UAV has had time to be heard, so an unheld target is truly free."""
        return self.first_heard_s is not None and now - self.first_heard_s >= self.lost_after_s

    def cut_off_reason(self, now: float) -> str | None:
        """"silence" (heard nobody for Δ), "no_echo" (the own entries direct senders echo
        have not got newer for Δ, or none came 2Δ + T after we both heard and sent), or
        None when connected. A UAV that never heard anyone is alone, not cut off.
        """
        if self.last_heard_s is None:
            return None
        if now - self.last_heard_s > self.lost_after_s:
            return "silence"
        if self.echo_fresh_s is not None:
            return "no_echo" if now - self.echo_fresh_s > self.lost_after_s else None
        if self.first_sent_s is None:
            return None
        since = max(self.first_heard_s or now, self.first_sent_s)
        return "no_echo" if now - since > 2 * self.lost_after_s + self.period_s else None

    def cut_off(self, now: float) -> bool:
        return self.cut_off_reason(now) is not None


@dataclass
class LostClaims:
    """Answers to peers that hold us lost: a fresh heartbeat, at most one extra per ``min_gap_s``.

    A claim (an entry about us marked LOST) means that peer's newest entry of ours is older
    than Δ; a fresh one clears its suspicion (Table 2, task 2), so it is worth sending at
    once rather than at the next period. Claims arrive with every heartbeat of every peer
    that holds us lost; the gap keeps a flood of them from becoming a flood of heartbeats.
    """

    min_gap_s: float
    pending: bool = False
    last_answer_s: float | None = None

    def claim(self, now: float) -> bool:
        """A claim arrived; True if it will be answered, False if an answer is already due or recent."""
        if self.pending or (self.last_answer_s is not None and now - self.last_answer_s < self.min_gap_s):
            return False
        self.pending = True
        return True

    def due(self, now: float) -> bool:
        """Whether to send the answer now (once): the caller sends a heartbeat."""
        if not self.pending:
            return False
        self.pending = False
        self.last_answer_s = now
        return True
