"""Heartbeat record (Table 1) and its wire format.

A datagram is a fixed header followed by fixed-size little-endian entries, one per UAV,
the sender's own entry first, and optionally an authentication tag. Entries are a numpy
structured dtype so a whole datagram decodes, validates and fuses without a Python loop.

Layout (docs/protocol.md has the byte table)::

    header  magic "UH" | version u8 | flags u8 | key_id u8 | reserved u8 |
            sender u16 | count u16 | seq u32 | sent_us u64              (22 bytes)
    entry   uav u16 | valency u16 | total u16 | mode u8 | status u8 |
            x y z vx vy vz cost f32×7 | gps_us u64 |
            replacement u16 | target u16 | want u16 |
            battery u8 | fix u8 | h_acc_dm u16                          (54 bytes)

Version 2 added the vehicle's health to the entry: battery remaining (%, 255 unknown), the
GPS fix type (MAVLink GPS_FIX_TYPE), the horizontal position accuracy (dm, 0xFFFF unknown)
and the EKF_BAD status bit. Version 1 datagrams are refused (``unknown_version``).
    tag     16 bytes, present when flags & FLAG_TAG
"""
from __future__ import annotations

import math
import struct
from collections.abc import Callable
from enum import IntEnum, IntFlag
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from agent.protocol.errors import ProtocolError

MAGIC = b"UH"
VERSION = 2
BATTERY_UNKNOWN = 0xFF
H_ACC_UNKNOWN = 0xFFFF
FLAG_TAG = 0x01
TAG_LEN = 16
NONE_ID = 0xFFFF  # "no UAV" / "no target" in the 16-bit ID fields

try:  # numpy 2's C count_nonzero: np.count_nonzero wraps it in Python, most of its cost on short arrays
    from numpy._core.multiarray import count_nonzero as count_nonzero  # re-exported: fusion counts with it too
except ImportError:  # pragma: no cover - numpy 1.x
    count_nonzero = np.count_nonzero

HEADER = struct.Struct("<2sBBBBHHIQ")
HEADER_LEN = HEADER.size
_HEADER_AND_FIRST_ID = struct.Struct("<2sBBBBHHIQH")  # the header and the first entry's UAV ID

ENTRY_DTYPE = np.dtype(
    [
        ("uav", "<u2"),
        ("valency", "<u2"),
        ("total", "<u2"),
        ("mode", "u1"),
        ("status", "u1"),
        ("f", "<f4", (7,)),  # x, y, z, vx, vy, vz, cost: contiguous so one isfinite covers all
        ("gps_us", "<u8"),
        ("replacement", "<u2"),
        ("target", "<u2"),
        ("want", "<u2"),
        ("battery", "u1"),  # remaining %, BATTERY_UNKNOWN when the vehicle does not say
        ("fix", "u1"),  # GPS fix type: 3 = 3D
        ("h_acc_dm", "<u2"),  # horizontal position accuracy, decimetres; H_ACC_UNKNOWN
    ]
)
ENTRY_LEN = ENTRY_DTYPE.itemsize
X, Y, Z, VX, VY, VZ, COST = range(7)


class Mode(IntEnum):
    """What the UAV is doing (the 'UAV mode' field)."""

    GROUND = 0
    TRANSIT = 1  # flying to its own target
    ON_TARGET = 2  # hovering, patrolling or orbiting its target
    CONTENDING = 3  # flying (or waiting) toward a vacated target
    SAFE_HOLD = 4  # cut off: holding at the safe altitude
    RTL = 5
    UNASSIGNED = 6  # connected, seeking a free target (recovery)
    HANDS_OFF = 7  # flown by someone else (a pilot, a ground station, the autopilot's failsafe): no target, no part


class Status(IntFlag):
    """The 'UAV status' field: bits about the entry's subject."""

    NONE = 0
    LOST = 0x01  # the relayer holds this UAV lost (Table 2 suspicion, travelling)
    CUT_OFF = 0x02  # the UAV knows it is cut off from the swarm
    LINK_STALE = 0x04  # the UAV's own vehicle link is down; its state is not fresh
    EKF_BAD = 0x08  # the vehicle's EKF has no good absolute position (its own report)


class HeartbeatDecodeError(ProtocolError, ValueError):
    """Any reason an untrusted datagram is refused. ``reason`` is a short counter key."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


class Header(NamedTuple):
    version: int
    flags: int
    key_id: int
    sender: int
    count: int  # type: ignore[assignment]  # the wire field's name; shadows tuple.count, which nothing calls
    seq: int
    sent_us: int


class Datagram(NamedTuple):
    """A decoded, validated datagram. ``entries`` is read-only and may be shared."""

    header: Header
    entries: NDArray[np.void]
    data: bytes | memoryview  # the datagram as received (a view into its batch's read buffer)
    end: int  # where the entries end and the tag begins
    body: memoryview  # the entries' bytes, for joining batches without copies

    @property
    def signed(self) -> memoryview:
        """The bytes the tag covers (header + entries)."""
        return memoryview(self.data)[: self.end]

    @property
    def tag(self) -> bytes:
        return bytes(self.data[self.end :])


def max_entries(budget_bytes: int, with_tag: bool = True) -> int:
    """How many entries fit in one datagram of ``budget_bytes``."""
    room = budget_bytes - HEADER_LEN - (TAG_LEN if with_tag else 0)
    return max(1, room // ENTRY_LEN)


def empty_entries(n: int = 0) -> NDArray[np.void]:
    return np.zeros(n, dtype=ENTRY_DTYPE)


def encode(
    sender: int,
    seq: int,
    sent_us: int,
    own: NDArray[np.void],
    others: NDArray[np.void],
    budget_bytes: int = 1400,
    tagger: Callable[[bytes], bytes] | None = None,
    key_id: int = 0,
) -> list[bytes]:
    """Split the table over as many datagrams as the budget needs, own entry first in each.

    ``tagger(bytes) -> bytes`` (TAG_LEN bytes) authenticates each datagram when given.
    Sequence numbers increase by one per datagram.
    """
    per = max_entries(budget_bytes, with_tag=True) - 1  # room left beside the own entry
    own_bytes = own.tobytes()
    chunks = [others[i : i + per] for i in range(0, len(others), per)] or [others[:0]]
    flags = FLAG_TAG if tagger is not None else 0
    out = []
    for k, chunk in enumerate(chunks):
        head = HEADER.pack(MAGIC, VERSION, flags, key_id, 0, sender, 1 + len(chunk), (seq + k) & 0xFFFFFFFF, sent_us)
        body = head + own_bytes + chunk.tobytes()
        out.append(body + tagger(body) if tagger is not None else body)
    return out


def _header(data: bytes | memoryview, budget_bytes: int) -> tuple[Header, int]:
    """Check the framing of untrusted bytes: the header and the end of the entries."""
    n = len(data)
    if n > budget_bytes:
        raise HeartbeatDecodeError("oversize", f"{n} > {budget_bytes} bytes")
    if n < HEADER_LEN + ENTRY_LEN:
        raise HeartbeatDecodeError("truncated", f"{n} bytes")
    magic, version, flags, key_id, _res, sender, count, seq, sent_us = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise HeartbeatDecodeError("malformed", "bad magic")
    if version != VERSION:
        raise HeartbeatDecodeError("unknown_version", str(version))
    if flags & ~FLAG_TAG:
        raise HeartbeatDecodeError("malformed", f"unknown flags {flags:#x}")
    end = HEADER_LEN + count * ENTRY_LEN
    if count == 0 or end + (TAG_LEN if flags & FLAG_TAG else 0) != n:
        raise HeartbeatDecodeError("malformed", f"count {count} does not match {n} bytes")
    if sender == NONE_ID:
        raise HeartbeatDecodeError("malformed", "reserved sender ID")
    return Header(version, flags, key_id, sender, count, seq, sent_us), end


def _check_entries(entries: NDArray[np.void], sender: int) -> None:
    f = entries["f"]
    if count_nonzero(np.isfinite(f)) != f.size:
        raise HeartbeatDecodeError("malformed", "non-finite number")
    id_list = entries["uav"].tolist()
    if id_list[0] != sender:
        raise HeartbeatDecodeError("malformed", "first entry is not the sender's")
    ids = set(id_list)
    if len(ids) != len(id_list) or NONE_ID in ids:
        raise HeartbeatDecodeError("malformed", "reserved or repeated UAV ID")


def _datagram(header: Header, end: int, data: bytes | memoryview, entries: NDArray[np.void] | None = None) -> Datagram:
    """The Datagram of framed bytes; its entries are checked here unless given already checked."""
    if entries is None:
        entries = np.frombuffer(data, dtype=ENTRY_DTYPE, count=header.count, offset=HEADER_LEN)
        _check_entries(entries, header.sender)
    return Datagram(header, entries, data, end, memoryview(data)[HEADER_LEN:end])


def decode(data: bytes, budget_bytes: int = 1400) -> Datagram:
    """Parse and validate untrusted bytes; raise HeartbeatDecodeError and nothing else."""
    header, end = _header(data, budget_bytes)
    return _datagram(header, end, data)


class Batch(NamedTuple):
    """What ``decode_many`` makes of a batch: who sent the good datagrams, all their entries,
    the refusals. Datagram objects, which only a tag check needs, are made on demand."""

    senders: list[int]  # one per good datagram, in order
    counts: list[int]  # its number of entries
    entries: NDArray[np.void]  # the good datagrams' entries end to end, in order
    refused: list[str]  # one reason per refused datagram
    framed: list[tuple[bytes | memoryview, int]]  # the good datagrams and where their entries end

    def datagrams(self) -> list[Datagram]:
        out, at = [], 0
        for (data, end), count in zip(self.framed, self.counts, strict=True):
            header, _ = _header(data, len(data))
            out.append(_datagram(header, end, data, self.entries[at : at + count]))
            at += count
        return out


def decode_many(datas: list[bytes | memoryview], budget_bytes: int = 1400) -> Batch:
    """Decode a batch: the same verdicts as ``decode`` on each, with the entry checks run once.

    The entry checks run over the whole batch; only when they find a fault are the
    datagrams checked one by one, to refuse just the faulty ones. Nothing is made per
    datagram but its sender and count: batches of a hundred peers' tables are the daemon's
    every fusion.
    """
    senders: list[int] = []
    counts: list[int] = []
    framed: list[tuple[bytes | memoryview, int]] = []
    reasons: list[str] = []
    led = True  # every datagram's first entry is its sender's
    unpack, least = _HEADER_AND_FIRST_ID.unpack_from, HEADER_LEN + ENTRY_LEN
    for data in datas:
        # the framing checks of _header, inlined for the common good datagram; anything
        # else goes through _header itself, which names the reason
        n = len(data)
        if least <= n <= budget_bytes:
            magic, version, flags, _key, _res, sender, count, _seq, _sent, first = unpack(data)
            end = HEADER_LEN + count * ENTRY_LEN
            if (magic == MAGIC and version == VERSION and count and sender != NONE_ID
                    and end + (TAG_LEN if flags == FLAG_TAG else 0 if flags == 0 else n) == n):
                senders.append(sender)
                counts.append(count)
                framed.append((data, end))
                led = led and first == sender
                continue
        try:
            header, end = _header(data, budget_bytes)
        except HeartbeatDecodeError as err:
            reasons.append(err.reason)
            continue
        senders.append(header.sender)
        counts.append(header.count)
        framed.append((data, end))
        led = False  # checked one by one below, if at all
    if not framed:
        return Batch([], [], empty_entries(), reasons, [])
    big = np.frombuffer(b"".join([memoryview(d)[HEADER_LEN:end] for d, end in framed]), ENTRY_DTYPE)
    if led and _batch_clean(big, counts):
        return Batch(senders, counts, big, reasons, framed)
    good = _decode_each(framed, reasons)
    return Batch([dg.header.sender for dg in good], [dg.header.count for dg in good],
                 np.frombuffer(b"".join([dg.body for dg in good]), ENTRY_DTYPE), reasons,
                 [(dg.data, dg.end) for dg in good])


# datagram i's entries carry i << 16 beside their UAV ID, so one sort finds a repeat in any
_DATAGRAM_KEYS = np.arange(4096, dtype=np.uint32) << np.uint32(16)


def _datagram_keys(n: int) -> NDArray[np.unsignedinteger]:
    if n <= len(_DATAGRAM_KEYS):
        return _DATAGRAM_KEYS[:n]
    return np.arange(n, dtype=np.uint64) << np.uint64(16)


def _batch_clean(big: NDArray[np.void], counts: list[int]) -> bool:
    """All entries finite, no reserved ID, no ID twice in one datagram (each first entry
    was checked against its sender while framing). Each numpy call here costs more than the
    data it reads, so there are few: a batch is a hundred peers' tables, twice a period."""
    # one reduction instead of a test per number: a float64 sum of float32s cannot
    # overflow, so it is finite exactly when every number is
    if not math.isfinite(np.add.reduce(big["f"], axis=None, dtype=np.float64)):
        return False
    ids = big["uav"]
    if ids.max() == NONE_ID:  # the reserved ID is the largest there is
        return False
    key = np.repeat(_datagram_keys(len(counts)), counts)
    key |= ids
    key.sort()
    return not count_nonzero(key[1:] == key[:-1])


def _decode_each(framed: list[tuple[bytes | memoryview, int]], reasons: list[str]) -> list[Datagram]:
    out = []
    for data, end in framed:
        try:
            header, _ = _header(data, len(data))
            out.append(_datagram(header, end, data))
        except HeartbeatDecodeError as err:
            reasons.append(err.reason)
    return out
