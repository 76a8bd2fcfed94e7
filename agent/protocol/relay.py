"""Budgeted heartbeats: which of the fused table's entries a UAV relays this period.

The paper's heartbeat carries the whole fused table every T: 22 + 50·N bytes per UAV and
period, which a shared radio channel stops carrying at a few tens of UAVs. In budgeted
mode (``ProtocolConfig.heartbeat_mode = "budgeted"``) the own entry still goes out every
T, and the others are chosen here, within ``heartbeat_budget_bytes`` per period:

1. entries **due by rotation**: not relayed for k periods (``relay_every_periods``), so
   every entry is relayed at least every k periods while the budget holds them all;
2. entries with **news**: a change a receiver cannot predict from what we last relayed of
   that UAV. Every live entry gets newer every T, so a newer time alone is no news; news
   is a new mode, status (a ``LOST`` mark, a cut-off), target, want, replaced UAV or cost
   (the contention fields), a UAV never relayed before, or a position further than
   ``dead_reckoning_error_m`` from the track dead-reckoned from the last relayed position
   and velocity;
3. the rest, longest unrelayed first, while room is left.

Within each class the entry relayed longest ago goes first, and among equals each relay
keeps an order of its own (from its ID), so the relays of one UAV's entry take turns in
different periods: its echoes keep coming every period or two. Pure and deterministic: the
schedule counts periods, it reads no clock. Encoding stays ``heartbeat.encode``'s.
"""
from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from agent.protocol import heartbeat as hb
from agent.protocol.config import ProtocolConfig

_NEVER = -(1 << 40)  # the period a UAV was last relayed in, before it ever was
_IDS = 1 << 16


def entries_within(budget_bytes: int, datagram_bytes: int, with_tag: bool) -> int:
    """How many others' entries fit a period's byte budget beside the own entry in every datagram."""
    per = hb.max_entries(datagram_bytes, with_tag) - 1  # others per datagram
    frame = hb.HEADER_LEN + (hb.TAG_LEN if with_tag else 0) + hb.ENTRY_LEN  # header, tag and own entry
    if per <= 0:
        return 0
    m = 0
    while True:  # datagrams needed grow with m: find the largest m that fits
        nxt = m + 1
        if max(1, math.ceil(nxt / per)) * frame + nxt * hb.ENTRY_LEN > budget_bytes:
            return m
        m = nxt


class RelaySchedule:
    """What we last relayed of each UAV, and the choice of this period's relayed entries."""

    def __init__(self, config: ProtocolConfig, own_id: int = 0) -> None:
        self.k = config.relay_every_periods
        self._salt = np.uint32((own_id * 0x9E3779B1) & 0xFFFFFFFF)  # this relay's own order among equals
        self.error_m = config.dead_reckoning_error_m
        self.budget_bytes = config.heartbeat_budget_bytes
        self.datagram_bytes = config.datagram_budget_bytes
        self.period = 0
        self.overdue = 0  # entries due by rotation that did not fit the budget (the bound of k broken)
        self._slot = np.full(_IDS, -1, dtype=np.int16)  # UAV ID -> row of the arrays below
        n = config.max_swarm_size + 1
        self._told = hb.empty_entries(n)  # the entry we last relayed of each UAV
        self._told_at = np.full(n, _NEVER, dtype=np.int64)  # when we last relayed it, for any reason
        self._turn_at = np.full(n, _NEVER, dtype=np.int64)  # its last turn of the rotation (not news)
        self._used = 0

    def select(self, view: NDArray[np.void], with_tag: bool) -> NDArray[np.intp]:
        """Indices into ``view`` (the fused table without our own row) to relay this period,
        best first; remembers them as relayed."""
        room = entries_within(self.budget_bytes, self.datagram_bytes, with_tag)
        self.period += 1
        if not len(view) or room <= 0:
            return np.empty(0, dtype=np.intp)
        slots = self._slots(view["uav"])
        turned = self._turn_at[slots]
        age = self.period - turned
        due = (age >= self.k) & (turned != _NEVER)  # a UAV never relayed is news, not overdue
        rank = np.where(due, 0, np.where(self._news(view, slots), 1, 2))
        # by class, then longest since its turn, then an order of this relay's own: relays that
        # started together would otherwise relay each UAV in the same period, and its echoes
        # (detection.SelfWatch) would all come k periods apart
        spread = (view["uav"].astype(np.uint32) * np.uint32(0x85EBCA6B)) ^ self._salt
        order = np.lexsort((spread, -age, rank))
        chosen = order[:room]
        self.overdue += int(np.count_nonzero(due)) - int(np.count_nonzero(due[chosen]))
        self._told[slots[chosen]] = view[chosen]
        self._told_at[slots[chosen]] = self.period
        # news sent to everyone at once must not line the rotation up across relays: a relayed
        # piece of news keeps its rotation turn, unless it is the UAV's first relay (its phase)
        turn = chosen[(rank[chosen] != 1) | (turned[chosen] == _NEVER)]
        self._turn_at[slots[turn]] = self.period
        return chosen

    def _slots(self, ids: NDArray[np.uint16]) -> NDArray[np.intp]:
        """Each UAV's row, given one the first time it is seen (rows beyond the table's bound are shared
        by the last one: the table itself never holds more than max_swarm_size)."""
        slots = self._slot[ids].astype(np.intp)
        for i in np.flatnonzero(slots < 0).tolist():
            row = min(self._used, len(self._told_at) - 1)
            self._used += 1
            self._slot[ids[i]] = row
            slots[i] = row
        return slots

    def _news(self, view: NDArray[np.void], slots: NDArray[np.intp]) -> NDArray[np.bool_]:
        """Entries that say something a receiver cannot predict from what we last relayed."""
        told = self._told[slots]
        never = self._told_at[slots] == _NEVER
        newer = view["gps_us"] > told["gps_us"]
        changed = np.zeros(len(view), dtype=bool)
        for name in ("mode", "status", "target", "want", "replacement"):
            changed |= view[name] != told[name]
        f, g = view["f"], told["f"]
        changed |= f[:, hb.COST] != g[:, hb.COST]
        dt = (view["gps_us"].astype(np.int64) - told["gps_us"].astype(np.int64)) / 1e6
        predicted = g[:, hb.X:hb.Z + 1] + g[:, hb.VX:hb.VZ + 1] * dt[:, None]
        off = np.sqrt(((f[:, hb.X:hb.Z + 1] - predicted) ** 2).sum(axis=1)) > self.error_m
        news: NDArray[np.bool_] = never | changed | (newer & off)
        return news
