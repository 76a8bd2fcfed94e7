"""The fused heartbeat table: Algorithm 1 and eq. (1)-(3) of §4.1.

For every UAV the table keeps the one entry with the newest GPS time among all the entries
heard (each row of A_i has a single 1: the freshest source). A UAV's own entry is never
taken from others. At equal GPS time a LOST mark is merged in, so a suspicion about the
same last-known state travels (Table 2, task 2) while any fresher entry clears it.

GPS time orders entries and nothing else: clocks of different UAVs disagree (ArduCopter
SITL instances by up to a second). How long a row has gone without news is timed with the
receiver's own clock: ``fresh_us`` holds, per row, our local time when its GPS time last
increased, and detection ages rows by it. Entries stamped more than the allowed clock skew
in our future are refused and counted (``rejected_future``).

The table trusts only what it can check, keyed or not (docs/security.md): given the
mission's UAV list, entries about any other ID are dropped and counted
(``rejected_unlisted``), so phantoms cannot fill it; a listed UAV's row is never evicted.
Entries with a number beyond ``MAX_ABS`` (a position or speed no UAV has) are dropped and
counted (``rejected_absurd``), and an entry stamped more than the stale bound in our past
never creates a row (``rejected_stale``). Newest-wins keeps a stale relayed copy from
reviving an old claim: only a strictly newer entry replaces a row, and one of equal time
can only add LOST.
"""
from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray

from agent.protocol.heartbeat import ENTRY_DTYPE, NONE_ID, Status
from agent.protocol.heartbeat import count_nonzero as _count

_LOST = np.uint8(int(Status.LOST))
_VOID = np.dtype(("V", ENTRY_DTYPE.itemsize))
_NO_SLOTS = np.empty(0, np.intp)
_NO_FLAGS = np.empty(0, bool)
# No entry number (position m, speed m/s, cost) may be larger: 1000 km is no mission's scale,
# and a phantom at 1e38 m would only poison the arithmetic of those who fuse it.
MAX_ABS = 1e6


class HeartbeatTable:
    """Fixed-capacity table of the newest entry per UAV, indexed through a 16-bit ID lookup.

    Row ``capacity`` is a spare that receives the relayed copies of our own entry, so the
    hot path needs no special case; it is never part of ``view`` and decides nothing (the
    cut-off rule reads the echo per direct sender, detection.SelfWatch). Row ``capacity + 1`` is where
    every unseen ID points: its GPS time is the largest there is, so no entry is newer than
    it, and "all entries newer" also says "no unseen UAV" without a second test. Row
    ``capacity + 2`` is where every unlisted ID points (when ``listed`` is given): as old a
    time as the unseen row, so the hot path needs no test for it either; the slow path drops
    and counts those entries.
    """

    def __init__(self, own_id: int, capacity: int, listed: Iterable[int] | None = None) -> None:
        self.own_id = own_id
        self.capacity = capacity
        self.rows = np.zeros(capacity + 3, dtype=ENTRY_DTYPE)
        self._gps = self.rows["gps_us"]  # persistent field views: indexing them is plain numpy
        self._status = self.rows["status"]
        self.f = self.rows["f"]  # x, y, z, vx, vy, vz, cost per row (float32 view)
        self.uav = self.rows["uav"]
        self.gps = self._gps
        self.status = self._status
        self._row_scratch = np.zeros(capacity + 3, dtype=np.uint64)  # per-row maxima of a batch, kept zeroed
        self._raw = self.rows.view(_VOID)  # whole-entry copies through a void view skip per-field work
        self._echo = capacity
        self._unseen = capacity + 1
        self._unlisted = capacity + 2
        self._gps[self._unseen] = self._gps[self._unlisted] = np.iinfo(np.uint64).max
        # intp slots: numpy gathers and scatters with native indices without a conversion pass
        self._slot = np.full(0x10000, self._unseen if listed is None else self._unlisted, dtype=np.intp)
        if listed is not None:
            self._slot[np.fromiter(listed, dtype=np.intp)] = self._unseen
        self._slot[own_id] = self._echo
        self.rows[self._echo]["uav"] = own_id
        self.n = 0
        self.version = 0  # bumped on every change, so readers can cache what they derive
        self.any_lost = False  # True whenever some row (or the echo) may carry LOST: the merge's fast path is off
        self.rejected_full = 0  # entries about new UAVs dropped because the table is full
        self.rejected_future = 0  # entries stamped later than the merge's limit (clock skew or forgery)
        self.rejected_unlisted = 0  # entries about IDs the mission does not list
        self.rejected_absurd = 0  # entries with a number beyond MAX_ABS
        self.rejected_stale = 0  # entries too old to create a row
        # local time (µs) at which each row's GPS time last increased: detection ages rows by it
        self.fresh_us = np.zeros(capacity + 3, dtype=np.int64)
        self._now_us: int | None = None
        self._min_new_us = 0

    @property
    def view(self) -> NDArray[np.void]:
        return self.rows[: self.n]

    @property
    def echo_gps_us(self) -> int:
        """GPS time of the newest copy of our own entry that came back to us."""
        return int(self._gps[self._echo])

    def get(self, uav: int) -> np.void | None:
        s = self._slot[uav]
        return self.rows[s] if 0 <= s < self._echo else None

    def _allocate(self, ids: NDArray[np.uint16], slots: NDArray[np.intp]) -> NDArray[np.intp]:
        """Slots for IDs, making room for unseen ones while capacity lasts (still unseen when full)."""
        for uav in np.unique(ids[slots == self._unseen]):
            if self.n >= self.capacity:
                self.rejected_full += int((ids == uav).sum())
                continue
            self._slot[uav] = self.n
            row = self.rows[self.n]
            row["uav"] = uav
            row["target"] = row["want"] = row["replacement"] = NONE_ID
            self.n += 1
        allocated: NDArray[np.intp] = self._slot[ids]
        return allocated

    def counters(self) -> dict[str, int]:
        """Every bound's refusals, for the status."""
        return {"refused_full_entries": self.rejected_full, "refused_unlisted_entries": self.rejected_unlisted,
                "refused_absurd_entries": self.rejected_absurd, "refused_stale_entries": self.rejected_stale}

    def merge(self, entries: NDArray[np.void], max_gps_us: int, unique: bool = False,
              now_us: int | None = None, min_new_gps_us: int = 0) -> tuple[NDArray[np.intp], NDArray[np.bool_]]:
        """Fuse entries in; return (slots whose LOST bit flipped, their LOST bit now).

        ``unique`` promises one entry per UAV (a single decoded datagram), which skips the
        batch reduction. Entries stamped later than ``max_gps_us`` (clock skew or forgery)
        are refused and counted. ``now_us`` is the receiver's clock: every row that gets a
        newer GPS time records it in ``fresh_us`` (without it, the entry's own GPS time is
        recorded, which ages rows by GPS time as if all clocks agreed). An entry stamped
        before ``min_new_gps_us`` never creates a row.
        """
        self._now_us = now_us
        self._min_new_us = max(0, min_new_gps_us)
        if len(entries) and np.abs(entries["f"]).max() > MAX_ABS:  # one reduction: the numbers were checked finite
            entries = self._sane(entries)
            if not len(entries):
                return _NO_SLOTS, _NO_FLAGS
        if not unique and len(entries) > 1:
            ids = entries["uav"]
            # a big batch is relayed tables, full of repeats: reduce it without looking
            if len(ids) > 256 or len(set(ids.tolist())) != len(ids):
                slots = self._slot.take(ids)
                known = not _count(np.greater_equal(slots, self._unseen))  # unseen or unlisted
                if known and not self.any_lost and not _count(entries["status"]):
                    self._merge_quiet_batch(entries, slots, max_gps_us)
                    return _NO_SLOTS, _NO_FLAGS
                # future-stamped entries go first, as one datagram at a time would ignore
                # them: a forged one must not win the reduction over a UAV's fresh entry
                timely = entries["gps_us"] <= np.uint64(max_gps_us)
                if not timely.all():
                    self.rejected_future += int(len(timely) - _count(timely))
                    entries, slots = entries.view(_VOID)[timely].view(ENTRY_DTYPE), slots[timely]
                entries = self._newest_per_uav(entries, slots if known else None)
        # on these short arrays the calls, not the data, are the cost: the common case
        # (a fresh datagram, no LOST bit anywhere) is kept to the fewest numpy calls
        slots = self._slot.take(entries["uav"])
        gps = entries["gps_us"]
        newer = np.greater(gps, self._gps[slots])
        quiet = not self.any_lost and not _count(entries["status"])
        limit = np.uint64(max_gps_us)
        late = _count(np.greater(gps, limit))
        if quiet and _count(newer) == len(slots) and not late:
            self._raw[slots] = entries.view(_VOID)
            self._fresh(slots, gps)
            self.version += 1
            return _NO_SLOTS, _NO_FLAGS
        self.rejected_future += int(late)  # a Python int already (the C count_nonzero); the stubs say numpy's
        if _count(np.greater_equal(slots, self._unseen)):  # unseen or unlisted
            entries, slots = self._admit(entries, max_gps_us)
            gps = entries["gps_us"]
            newer = np.greater(gps, self._gps[slots])
        newer &= np.less_equal(gps, limit)
        if quiet:  # only newer entries matter and nothing flips
            if not _count(newer):
                return _NO_SLOTS, _NO_FLAGS
            self._raw[slots[newer]] = entries.view(_VOID)[newer]
            self._fresh(slots[newer], gps[newer])
            self.version += 1
            return _NO_SLOTS, _NO_FLAGS
        return self._merge_lost(entries, slots, gps, newer)

    def _merge_quiet_batch(self, entries: NDArray[np.void], slots: NDArray[np.intp], max_gps_us: int) -> None:
        """The merge of a batch with no LOST bit in it or in the table, every UAV in it with
        a row (``slots``).

        Only strictly newer, timely entries can change a row then, so they are picked out
        first and the reduction runs on those alone. Fewer numpy calls than reducing the
        whole batch and merging the winners, which matters more than the data they read:
        the daemon runs this twice per heartbeat period, after a sleep, with cold caches.
        """
        gps = entries["gps_us"]
        timely = np.less_equal(gps, np.uint64(max_gps_us))
        self.rejected_future += int(len(gps) - _count(timely))
        fresh = np.flatnonzero(np.greater(gps, self._gps[slots]) & timely)
        if not len(fresh):
            return
        keep = fresh[_newest_positions(gps[fresh], entries["status"][fresh], slots[fresh], self._row_scratch)]
        self._raw[slots[keep]] = entries.view(_VOID)[keep]
        self._fresh(slots[keep], gps[keep])
        self.version += 1

    def _sane(self, entries: NDArray[np.void]) -> NDArray[np.void]:
        """The entries whose every number is within MAX_ABS; the others counted."""
        ok = (np.abs(entries["f"]) <= MAX_ABS).all(axis=1)
        self.rejected_absurd += int(len(ok) - _count(ok))
        kept: NDArray[np.void] = entries.view(_VOID)[ok].view(ENTRY_DTYPE)
        return kept

    def _admit(self, entries: NDArray[np.void], max_gps_us: int) -> tuple[NDArray[np.void], NDArray[np.intp]]:
        """Give unseen listed UAVs rows; a future-stamped or stale entry never claims one, an
        unlisted ID never has one, and a full table drops them.

        The future-stamped entries are left out here and were counted by the caller."""
        entries = entries.view(_VOID)[entries["gps_us"] <= max_gps_us].view(ENTRY_DTYPE)
        ids = entries["uav"]
        slots = self._slot[ids]
        listed = slots != self._unlisted
        if not listed.all():
            self.rejected_unlisted += int(len(listed) - _count(listed))
            entries, ids, slots = entries.view(_VOID)[listed].view(ENTRY_DTYPE), ids[listed], slots[listed]
        stale = (slots == self._unseen) & (entries["gps_us"] < np.uint64(self._min_new_us))
        if stale.any():
            self.rejected_stale += int(_count(stale))
            entries, ids, slots = entries.view(_VOID)[~stale].view(ENTRY_DTYPE), ids[~stale], slots[~stale]
        slots = self._allocate(ids, slots)
        ok = slots != self._unseen
        admitted: NDArray[np.void] = entries.view(_VOID)[ok].view(ENTRY_DTYPE)
        return admitted, slots[ok]

    def _merge_lost(self, entries: NDArray[np.void], slots: NDArray[np.intp], gps: NDArray[np.uint64],
                    newer: NDArray[np.bool_]) -> tuple[NDArray[np.intp], NDArray[np.bool_]]:
        """The merge where LOST bits are about: they travel at equal time and flip."""
        status_in = entries["status"] & _LOST
        if status_in.any():
            self.any_lost = True
        was = self._status[slots] & _LOST
        cur = self._gps[slots]
        diff = status_in != was
        if diff.any():
            # a newer entry brings its own LOST bit; an equal-time one can only add LOST
            same = (gps == cur) & (status_in > was)
            flip = (newer | same) & diff
            flip[slots == self._echo] = False
        else:
            same = None
            flip = None
        if newer.any():
            self._raw[slots[newer]] = entries.view(_VOID)[newer]
            self._fresh(slots[newer], gps[newer])
        elif same is None or not same.any():
            return _NO_SLOTS, _NO_FLAGS
        if same is not None:
            self._status[slots[same]] |= _LOST
        self.version += 1
        if flip is None:
            return _NO_SLOTS, _NO_FLAGS
        return slots[flip], status_in[flip] != 0

    def _newest_per_uav(self, entries: NDArray[np.void], slots: NDArray[np.intp] | None) -> NDArray[np.void]:
        """The batch reduction, keyed by row (``slots``) where every UAV has one, else by ID."""
        if slots is not None:
            keep = _newest_positions(entries["gps_us"], entries["status"], slots, self._row_scratch)
        else:  # rare (UAVs joining): a scratch per call, given back at once, rather than half a MB kept
            keep = _newest_positions(entries["gps_us"], entries["status"], entries["uav"].astype(np.intp),
                                     np.zeros(0x10000, dtype=np.uint64))
        newest: NDArray[np.void] = entries.view(_VOID)[keep].view(ENTRY_DTYPE)
        return newest

    def _fresh(self, slots: NDArray[np.intp], gps: NDArray[np.uint64]) -> None:
        """Rows ``slots`` just got newer GPS times ``gps``: note when, by our clock."""
        self.fresh_us[slots] = gps.astype(np.int64) if self._now_us is None else self._now_us

    def mark_lost(self, slots: NDArray[np.intp]) -> None:
        self._status[slots] |= _LOST
        self.any_lost = True
        self.version += 1

    def oldest_alive_fresh_us(self) -> int | None:
        """Local time the stalest live row last got newer: nothing can time out before it + Δ."""
        if not self.any_lost:  # nobody is lost: every row is alive (the common tick)
            return int(self.fresh_us[: self.n].min()) if self.n else None
        alive = (self._status[: self.n] & _LOST) == 0
        # recomputed here, where the mask is at hand anyway; the echo row counts too
        self.any_lost = not alive.all() or bool(self._status[self._echo] & _LOST)
        return int(self.fresh_us[: self.n][alive].min()) if alive.any() else None

    def lost_mask(self) -> NDArray[np.bool_]:
        lost: NDArray[np.bool_] = (self.view["status"] & _LOST) != 0
        return lost


def _newest_positions(gps: NDArray[np.uint64], status: NDArray[np.uint8], index: NDArray[np.intp],
                      scratch: NDArray[np.uint64]) -> NDArray[np.intp]:
    """Positions of one entry per UAV: the newest GPS time, LOST-marked among equals (batch
    form of Algorithm 1), from the entries' ``gps`` and ``status``.

    ``index`` names each entry's UAV (one value per UAV, below ``len(scratch)``). Entries
    with the same UAV, time and LOST bit are relayed copies of one original, so any of them
    will do. Linear time and no sort: a scatter-max of (time, LOST) per UAV finds the
    winners, and a scatter of their positions keeps one winner per UAV. ``scratch`` serves
    both and is left zeroed.
    """
    key = gps * np.uint64(2) + (status & _LOST).astype(np.uint64)
    np.maximum.at(scratch, index, key)
    win = np.nonzero(key == scratch[index])[0]
    win_index = index[win]
    pick = scratch.view(np.intp)
    pick[win_index] = win  # positions now, where the maxima were: the scratch is zeroed below
    keep: NDArray[np.intp] = win[pick[win_index] == win]
    scratch[index] = 0
    return keep
