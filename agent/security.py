"""Heartbeat authentication, replay protection and MAVLink 2 signing (docs/security.md).

Nothing from outside the swarm may change its state, so every heartbeat datagram carries a
tag over its header and entries: HMAC-SHA256 keyed by the 32-byte swarm key, truncated to
``heartbeat.TAG_LEN`` (16) bytes. The header's key ID byte names the key, so a swarm can
roll over to a new key while the old one is still accepted.

* :func:`load_key_file` reads and checks a key file (permissions, format, length) and
  returns :class:`SwarmKeys`; every problem is a :class:`KeyFileError` with a one-line
  message that never contains key material.
* :class:`Tagger` is the Agent's ``tagger``: the tag with the signing key; its ``key_id``
  goes into the header.
* :class:`Verifier` is the Agent's ``verifier``: ``verifier(datagram, now)`` returns None
  for an authentic, fresh datagram, else the reason it is refused ('unsigned',
  'unknown_key', 'bad_tag', 'own', 'replay', 'future', 'peers_full'). The tag is checked first;
  only a datagram with a good tag may create or move a sender's replay window.
* :func:`enable_mavlink_signing` turns on MAVLink 2 signing on a pymavlink ``MAVLink``
  object, with a signature check that verifies before it touches the stream timestamps.

Key file format: either exactly 32 raw bytes (key ID 0), or text with one key per line,
``ID HEX`` (ID 0..255, HEX 64 hex digits) or a lone ``HEX`` (ID 0) when the file holds a
single key; blank lines and ``#`` comments are ignored. The first key signs; every key in
the file (at most two) is accepted. The file must not be accessible to group or others.
"""
from __future__ import annotations

import hashlib
import hmac
import os
import re
import stat
import time
import types
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from agent import heartbeat as hb

KEY_LEN = 32
MAX_KEYS = 2
MAX_KEY_FILE_BYTES = 4096
US = 1_000_000

_HEX_KEY = re.compile(rb"[0-9a-fA-F]{64}")
_HEX_ONLY = re.compile(rb"[0-9a-fA-F]*")
_TEXT_BYTES = bytes(range(0x20, 0x7F)) + b"\t\r\n"


class KeyFileError(ValueError):
    """A key file that cannot be used; the message names the file and the problem, never the key."""


@dataclass(frozen=True)
class SwarmKeys:
    """The swarm's keys: ``signing`` (ID, key) plus every accepted key by ID (signing one included)."""

    signing_id: int
    accepted: dict[int, bytes]

    def __post_init__(self) -> None:
        if self.signing_id not in self.accepted:
            raise ValueError("the signing key must be among the accepted keys")
        for kid, key in self.accepted.items():
            if not 0 <= kid <= 255 or len(key) != KEY_LEN:
                raise ValueError("key IDs are 0..255 and keys are 32 bytes")

    @classmethod
    def single(cls, key: bytes, key_id: int = 0) -> "SwarmKeys":
        return cls(key_id, {key_id: bytes(key)})

    @property
    def signing_key(self) -> bytes:
        return self.accepted[self.signing_id]

    @property
    def ids(self) -> list[int]:
        return sorted(self.accepted)

    def __repr__(self) -> str:  # never show key material
        return f"SwarmKeys(signing_id={self.signing_id}, ids={self.ids})"

    __str__ = __repr__


def read_key_file(path: str | os.PathLike[str]) -> bytes:
    """The bytes of a key file after the checks every key file gets (regular file, mode, size)."""
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY)
    except FileNotFoundError:
        raise KeyFileError(f"{p}: cannot read: no such file") from None
    except IsADirectoryError:
        raise KeyFileError(f"{p}: is a directory, not a key file") from None
    except OSError as exc:
        raise KeyFileError(f"{p}: cannot open: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise KeyFileError(f"{p}: not a regular file")
        if st.st_mode & 0o077:
            raise KeyFileError(
                f"{p}: accessible to group or others (mode {stat.S_IMODE(st.st_mode):04o}); run chmod 600 {p}"
            )
        if st.st_size > MAX_KEY_FILE_BYTES:
            raise KeyFileError(f"{p}: {st.st_size} bytes is too large for a key file")
        data = b""
        while len(data) <= MAX_KEY_FILE_BYTES:
            chunk = os.read(fd, MAX_KEY_FILE_BYTES + 1 - len(data))
            if not chunk:
                break
            data += chunk
    except OSError as exc:
        raise KeyFileError(f"{p}: cannot read: {exc.strerror or exc}") from None
    finally:
        os.close(fd)
    if len(data) > MAX_KEY_FILE_BYTES:
        raise KeyFileError(f"{p}: too large for a key file")
    if not data:
        raise KeyFileError(f"{p}: file is empty")
    return data


def parse_keys(data: bytes, where: str = "key file") -> SwarmKeys:
    """Parse key file contents (format in the module docstring)."""
    if len(data) == KEY_LEN and not _HEX_ONLY.fullmatch(data):
        return _checked(where, [(0, data, 0)])
    if data.translate(None, _TEXT_BYTES):
        raise KeyFileError(f"{where}: neither 32 raw bytes ({len(data)} bytes) nor a text key file")
    text = data.decode("ascii")
    found: list[tuple[int, bytes, int]] = []
    lines = [(n, line.split("#", 1)[0].split()) for n, line in enumerate(text.splitlines(), 1)]
    lines = [(n, words) for n, words in lines if words]
    if not lines:
        raise KeyFileError(f"{where}: no key in the file")
    for n, words in lines:
        if len(words) == 1 and len(lines) == 1:
            kid_s, hex_s = "0", words[0]
        elif len(words) == 2:
            kid_s, hex_s = words
        else:
            raise KeyFileError(f"{where}: line {n}: expected 'ID HEX' (key ID 0..255, 64 hex digits)")
        if not kid_s.isdigit() or not 0 <= int(kid_s) <= 255:
            raise KeyFileError(f"{where}: line {n}: key ID must be an integer 0..255")
        raw = hex_s.encode()
        if not _HEX_ONLY.fullmatch(raw):
            raise KeyFileError(f"{where}: line {n}: key is not hexadecimal")
        if not _HEX_KEY.fullmatch(raw):
            nbytes = len(raw) / 2
            shown = int(nbytes) if nbytes.is_integer() else nbytes
            raise KeyFileError(f"{where}: line {n}: wrong key length: {shown} bytes, expected {KEY_LEN} (64 hex digits)")
        found.append((int(kid_s), bytes.fromhex(hex_s), n))
    return _checked(where, found)


def _checked(where: str, found: list[tuple[int, bytes, int]]) -> SwarmKeys:
    if len(found) > MAX_KEYS:
        raise KeyFileError(f"{where}: {len(found)} keys; at most {MAX_KEYS} (the current and the previous)")
    accepted: dict[int, bytes] = {}
    for kid, key, n in found:
        if kid in accepted:
            raise KeyFileError(f"{where}: line {n}: key ID {kid} appears twice")
        if len(key) != KEY_LEN:
            raise KeyFileError(f"{where}: wrong key length: {len(key)} bytes, expected {KEY_LEN}")
        if not any(key):
            raise KeyFileError(f"{where}: line {n}: the all-zero key is not a key")
        if key in accepted.values():
            raise KeyFileError(f"{where}: line {n}: the same key appears under two IDs")
        accepted[kid] = key
    return SwarmKeys(found[0][0], accepted)


def load_key_file(path: str | os.PathLike[str]) -> SwarmKeys:
    """Read, check and parse a swarm key file; KeyFileError on any problem."""
    return parse_keys(read_key_file(path), str(path))


def load_single_key(path: str | os.PathLike[str]) -> bytes:
    """A file holding exactly one 32-byte key (the MAVLink signing key), same format and checks."""
    keys = load_key_file(path)
    if len(keys.accepted) != 1:
        raise KeyFileError(f"{path}: holds {len(keys.accepted)} keys; a MAVLink signing key file holds one")
    return keys.signing_key


def generate_key_file(path: str | os.PathLike[str], key_id: int = 0) -> None:
    """Write a fresh random key as ``ID HEX`` with mode 0600 (refuses to overwrite)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(f"{key_id} {os.urandom(KEY_LEN).hex()}\n")


# -- heartbeat tags ----------------------------------------------------------------------


def compute_tag(key: bytes, signed: bytes) -> bytes:
    """HMAC-SHA256 over header + entries, truncated to TAG_LEN bytes."""
    return hmac.digest(key, signed, "sha256")[: hb.TAG_LEN]


class Tagger:
    """``tagger(header_and_entries) -> tag`` with the signing key; ``key_id`` names it in the header."""

    def __init__(self, keys: SwarmKeys) -> None:
        self.keys = keys

    @property
    def key_id(self) -> int:
        return self.keys.signing_id

    def __call__(self, signed: bytes) -> bytes:
        return hmac.digest(self.keys.signing_key, signed, "sha256")[: hb.TAG_LEN]

    def __repr__(self) -> str:
        return f"Tagger(key_id={self.key_id})"


class _Window:
    """One verified sender's replay window over (sent_us, seq)."""

    __slots__ = ("newest_us", "floor", "seen")

    def __init__(self) -> None:
        self.newest_us = 0
        self.floor: tuple[int, int] = (-1, -1)  # everything at or below was seen or given up on
        self.seen: set[tuple[int, int]] = set()


class Verifier:
    """``verifier(datagram, now) -> None | reason``: the tag first, then freshness.

    Freshness, per sender, on the pair (sent_us, seq), which grows with every datagram a
    sender emits (one table split over several datagrams shares sent_us with consecutive
    seq; a restarted sender resets seq but its clock has moved on):

    * sent_us more than ``future_s`` past the receiver's now: 'future';
    * sent_us more than ``max_age_s`` before now: 'replay' (too old to be worth anything,
      and what guards a receiver that has no window for the sender yet);
    * sent_us more than ``reorder_s`` behind the newest accepted from the sender, at or
      below the window's floor, or a pair already accepted: 'replay'.

    A window is created and moved only after the tag verified. There is at most one
    window per sender and at most ``max_senders`` windows; when full, the least recently
    accepted sender is forgotten only if it has been silent longer than ``max_age_s`` (then
    its old datagrams are refused by age anyway), otherwise the new sender is refused
    ('peers_full'). Each window remembers at most ``per_sender`` pairs.
    """

    def __init__(
        self,
        keys: SwarmKeys,
        *,
        max_senders: int = 256,
        future_s: float = 2.0,
        max_age_s: float = 4.0,
        reorder_s: float = 1.0,
        per_sender: int = 64,
        own_id: int | None = None,
    ) -> None:
        if max_senders < 1 or per_sender < 2 or future_s < 0 or max_age_s <= 0 or reorder_s < 0:
            raise ValueError("bad replay window parameters")
        self.keys = keys
        self.max_senders = max_senders
        self.future_us = int(future_s * US)
        self.max_age_us = int(max_age_s * US)
        self.reorder_us = int(reorder_s * US)
        self.per_sender = per_sender
        self.own_id = own_id  # a datagram "from us" is a replay of ours or a member's mistake: no window for it
        self._windows: OrderedDict[int, _Window] = OrderedDict()
        self.evicted = 0

    @classmethod
    def for_config(cls, keys: SwarmKeys, cfg: Any, own_id: int | None = None) -> "Verifier":
        """Window sized from a ProtocolConfig: one per swarm member, ages from T, Δ and the skew bound."""
        per_burst = -(-cfg.max_swarm_size // max(1, hb.max_entries(cfg.datagram_budget_bytes) - 1))
        return cls(
            keys,
            max_senders=cfg.max_swarm_size,
            future_s=cfg.max_future_skew_s,
            max_age_s=cfg.lost_after_s + cfg.max_future_skew_s,
            reorder_s=cfg.heartbeat_period_s,
            per_sender=max(64, 4 * per_burst),
            own_id=own_id,
        )

    def __call__(self, dg: hb.Datagram, now: float) -> str | None:
        h = dg.header
        if not h.flags & hb.FLAG_TAG or len(dg.tag) != hb.TAG_LEN:
            return "unsigned"
        key = self.keys.accepted.get(h.key_id)
        if key is None:
            return "unknown_key"
        if not hmac.compare_digest(hmac.digest(key, dg.signed, "sha256")[: hb.TAG_LEN], dg.tag):
            return "bad_tag"
        if h.sender == self.own_id:
            return "own"
        return self._fresh(h.sender, h.sent_us, h.seq, int(now * US))

    def _fresh(self, sender: int, t: int, seq: int, now_us: int) -> str | None:
        if t > now_us + self.future_us:
            return "future"
        if t < now_us - self.max_age_us:
            return "replay"
        pair = (t, seq)
        windows = self._windows
        w = windows.get(sender)
        if w is None:
            if len(windows) >= self.max_senders:
                oldest = next(iter(windows.values()))
                if oldest.newest_us >= now_us - self.max_age_us:
                    return "peers_full"
                windows.popitem(last=False)
                self.evicted += 1
            w = windows[sender] = _Window()
        else:
            if t < w.newest_us - self.reorder_us or pair <= w.floor or pair in w.seen:
                return "replay"
            windows.move_to_end(sender)
        w.seen.add(pair)
        if t > w.newest_us:
            w.newest_us = t
        if len(w.seen) > self.per_sender:
            self._prune(w)
        return None

    def _prune(self, w: _Window) -> None:
        """Forget pairs behind the time window; if still too many, raise the floor past the oldest half."""
        cut = w.newest_us - self.reorder_us
        keep = sorted(p for p in w.seen if p[0] >= cut)
        if len(keep) > self.per_sender // 2:
            drop = len(keep) - self.per_sender // 2
            w.floor = max(w.floor, keep[drop - 1])
            keep = keep[drop:]
        w.seen = set(keep)

    def forget(self, sender: int) -> None:
        self._windows.pop(sender, None)

    @property
    def senders(self) -> int:
        return len(self._windows)

    def status(self) -> dict[str, Any]:
        return {
            "key_ids": self.keys.ids,
            "signing_key_id": self.keys.signing_id,
            "senders": len(self._windows),
            "max_senders": self.max_senders,
            "evicted": self.evicted,
        }


def make_tagger(keys: SwarmKeys) -> Tagger:
    return Tagger(keys)


# -- MAVLink 2 signing -------------------------------------------------------------------

MAVLINK_EPOCH_UNIX_S = 1420070400  # 2015-01-01T00:00:00Z
MAVLINK_NEW_STREAM_SLACK = 60 * 100_000  # a new stream may start at most one minute behind us (10 µs units)
MAVLINK_SIGNATURE_LEN = 13  # link ID (1) + timestamp (6) + signature (6)


def mavlink_timestamp(unix_s: float | None = None) -> int:
    """MAVLink 2 signing time: 10 µs units since 2015-01-01 UTC, 48 bits."""
    t = time.time() if unix_s is None else unix_s
    return max(0, int((t - MAVLINK_EPOCH_UNIX_S) * 100_000)) & 0xFFFFFFFFFFFF


def mavlink_signature(key: bytes, frame_without_signature: bytes) -> bytes:
    """The 6-byte signature: SHA-256(key || header..crc || link_id || timestamp), first 48 bits."""
    return hashlib.sha256(key + frame_without_signature).digest()[:6]


def _clocked_signing_class(base: type) -> type:
    class ClockedSigning(base):  # type: ignore[misc, valid-type]
        """pymavlink's signing state whose timestamp never falls behind the wall clock."""

        def __init__(self, clock: Callable[[], float]) -> None:
            self._clock = clock
            self._ts = 0
            super().__init__()

        @property
        def timestamp(self) -> int:
            now = mavlink_timestamp(self._clock())
            return now if now > self._ts else self._ts

        @timestamp.setter
        def timestamp(self, value: int) -> None:
            self._ts = int(value)

    return ClockedSigning


def _check_signature(self: Any, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
    """Signature check that verifies first and only then moves the stream's timestamp."""
    signing = self.signing
    if len(msgbuf) < MAVLINK_SIGNATURE_LEN + 12:
        return False
    link_id = msgbuf[-13]
    timestamp = int.from_bytes(msgbuf[-12:-6], "little")
    expected = mavlink_signature(signing.secret_key, bytes(msgbuf[:-6]))
    if not hmac.compare_digest(expected, bytes(msgbuf[-6:])):
        signing.rejected_forged = getattr(signing, "rejected_forged", 0) + 1
        return False
    stream = (link_id, src_system, src_component)
    last = signing.stream_timestamps.get(stream)
    if last is not None:
        if timestamp <= last:
            signing.rejected_replay = getattr(signing, "rejected_replay", 0) + 1
            return False
    elif timestamp + MAVLINK_NEW_STREAM_SLACK < signing.timestamp:
        signing.rejected_replay = getattr(signing, "rejected_replay", 0) + 1
        return False
    if stream not in signing.stream_timestamps and len(signing.stream_timestamps) >= 256:
        signing.stream_timestamps.pop(next(iter(signing.stream_timestamps)))  # bounded: oldest stream goes
    signing.stream_timestamps[stream] = timestamp
    signing.timestamp = max(signing.timestamp, timestamp)
    return True


def _refuse_unsigned(mav: Any, msg_id: int) -> bool:
    return False


def enable_mavlink_signing(
    mav: Any,
    key: bytes,
    *,
    link_id: int = 0,
    sign_outgoing: bool = True,
    clock: Callable[[], float] = time.time,
) -> None:
    """MAVLink 2 signing on a pymavlink ``MAVLink`` object: sign what it sends, verify what it parses.

    Unsigned and badly signed frames are refused (pymavlink turns them into BAD_DATA with
    ``robust_parsing``, and counts them in ``mav.signing.reject_count``/``badsig_count``).
    Timestamps follow the wall clock (``clock``, Unix seconds) and never run backwards.
    """
    if len(key) != KEY_LEN:
        raise ValueError("a MAVLink signing key is 32 bytes")
    signing = _clocked_signing_class(type(mav.signing))(clock)
    signing.secret_key = bytes(key)
    signing.link_id = link_id & 0xFF
    signing.sign_outgoing = sign_outgoing
    signing.allow_unsigned_callback = _refuse_unsigned  # refuses, but lets pymavlink count it
    mav.signing = signing
    mav.check_signature = types.MethodType(_check_signature, mav)


def mavlink_signing_status(mav: Any) -> dict[str, int] | None:
    s = mav.signing
    if s.secret_key is None:
        return None
    return {
        "good": s.goodsig_count,
        "bad": s.badsig_count,
        "unsigned": max(0, s.reject_count - s.badsig_count),
        "forged": getattr(s, "rejected_forged", 0),
        "replayed": getattr(s, "rejected_replay", 0),
    }
