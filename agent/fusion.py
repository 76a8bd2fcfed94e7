"""The fused heartbeat table: Algorithm 1 and eq. (1)-(3) of §4.1.

For every UAV the table keeps the one entry with the newest GPS time among all the entries
heard (each row of A_i has a single 1: the freshest source). A UAV's own entry is never
taken from others. At equal GPS time a LOST mark is merged in, so a suspicion about the
same last-known state travels (Table 2, task 2) while any fresher entry clears it.
"""
from __future__ import annotations

import numpy as np

from agent.heartbeat import ENTRY_DTYPE, NONE_ID, Status

_LOST = np.uint8(int(Status.LOST))


class HeartbeatTable:
    """Fixed-capacity table of the newest entry per UAV, indexed through a 16-bit ID lookup."""

    def __init__(self, own_id: int, capacity: int) -> None:
        self.own_id = own_id
        self.capacity = capacity
        self.rows = np.zeros(capacity, dtype=ENTRY_DTYPE)
        self._slot = np.full(0x10000, -1, dtype=np.int32)
        self.n = 0
        self.version = 0  # bumped on every change, so readers can cache what they derive
        self.rejected_full = 0  # entries about new UAVs dropped because the table is full
        # newest echo of our own entry relayed back to us, and whether it carried LOST
        self.echo_gps_us = 0
        self.echo_lost = False

    @property
    def view(self) -> np.ndarray:
        return self.rows[: self.n]

    def slot_of(self, uav: int) -> int:
        return int(self._slot[uav])

    def get(self, uav: int) -> np.void | None:
        s = self._slot[uav]
        return self.rows[s] if s >= 0 else None

    def _allocate(self, ids: np.ndarray) -> np.ndarray:
        """Slots for IDs, making room for unseen ones while capacity lasts (-1 when full)."""
        slots = self._slot[ids]
        missing = slots < 0
        if missing.any():
            for uav in np.unique(ids[missing]):
                if self.n >= self.capacity:
                    self.rejected_full += int((ids == uav).sum())
                    continue
                self._slot[uav] = self.n
                self.rows[self.n]["uav"] = uav
                self.rows[self.n]["target"] = NONE_ID
                self.rows[self.n]["want"] = NONE_ID
                self.rows[self.n]["replacement"] = NONE_ID
                self.n += 1
            slots = self._slot[ids]
        return slots

    def merge(self, entries: np.ndarray, max_gps_us: int) -> tuple[np.ndarray, np.ndarray]:
        """Fuse entries in; return (slots that changed, their LOST bit before the merge).

        Entries stamped later than ``max_gps_us`` (clock skew or forgery) are ignored.
        """
        ids = entries["uav"]
        gps = entries["gps_us"]
        own = ids == self.own_id
        if own.any():
            self._note_echo(entries[own])
        keep = ~own & (gps <= max_gps_us)
        if not keep.all():
            entries, ids, gps = entries[keep], ids[keep], gps[keep]
        if len(entries) == 0:
            return np.empty(0, np.int32), np.empty(0, bool)
        if len(entries) > 1 and len(np.unique(ids)) != len(ids):
            entries = _newest_per_uav(entries)
            ids, gps = entries["uav"], entries["gps_us"]
        slots = self._allocate(ids)
        ok = slots >= 0
        if not ok.all():
            entries, slots, gps = entries[ok], slots[ok], gps[ok]
        cur = self.rows["gps_us"][slots]
        newer = gps > cur
        same = (gps == cur) & ((entries["status"] & _LOST) != 0)
        same &= (self.rows["status"][slots] & _LOST) == 0
        changed = np.concatenate([slots[newer], slots[same]])
        was_lost = (self.rows["status"][changed] & _LOST) != 0
        if newer.any():
            self.rows[slots[newer]] = entries[newer]
        if same.any():
            self.rows["status"][slots[same]] |= _LOST
        if len(changed):
            self.version += 1
        return changed, was_lost

    def _note_echo(self, mine: np.ndarray) -> None:
        """Remember how the swarm last relayed us: a LOST echo means our heartbeats do not get through."""
        g = mine["gps_us"]
        i = int(np.argmax(g))
        newest = int(g[i])
        lost = bool(((mine["status"][g == newest]) & _LOST).any())
        if newest > self.echo_gps_us:
            self.echo_gps_us, self.echo_lost = newest, lost
        elif newest == self.echo_gps_us and lost:
            self.echo_lost = True

    def mark_lost(self, slots: np.ndarray) -> None:
        self.rows["status"][slots] |= _LOST
        self.version += 1

    def oldest_alive_gps_us(self) -> int | None:
        """GPS time of the stalest entry not yet lost: nothing can time out before it + Δ."""
        view = self.view
        alive = (view["status"] & _LOST) == 0
        return int(view["gps_us"][alive].min()) if alive.any() else None

    def lost_mask(self) -> np.ndarray:
        return (self.view["status"] & _LOST) != 0


def _newest_per_uav(entries: np.ndarray) -> np.ndarray:
    """One entry per UAV: the newest GPS time, LOST-marked among equals (batch form of Algorithm 1)."""
    lost = (entries["status"] & _LOST) != 0
    order = np.lexsort((lost, entries["gps_us"], entries["uav"]))
    ids = entries["uav"][order]
    last = np.ones(len(ids), bool)
    last[:-1] = ids[1:] != ids[:-1]
    return entries[order[last]]
