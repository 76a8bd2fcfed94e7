"""Heartbeat authentication and replay protection: pure, no files or clocks (docs/security.md).

Nothing from outside the swarm may change its state, so every heartbeat datagram carries a
tag over its header and entries: HMAC-SHA256 keyed by the 32-byte swarm key, truncated to
``heartbeat.TAG_LEN`` (16) bytes. The header's key ID byte names the key, so a swarm can
roll over to a new key while the old one is still accepted.

* :class:`Tagger` is the Agent's ``tagger``: the tag with the signing key; its ``key_id``
  goes into the header.
* :class:`Verifier` is the Agent's ``verifier``: ``verifier(datagram, now)`` returns None
  for an authentic, fresh datagram, else the reason it is refused ('unsigned',
  'unknown_key', 'bad_tag', 'own', 'replay', 'future', 'peers_full'). The tag is checked first;
  only a datagram with a good tag may create or move a sender's replay window.

* :class:`OwnSends` tells our own datagrams and relayed entries from a twin's (another
  agent with our ID).

Control requests (the status socket's rtl, stop, release) are signed and checked by
``mavkit.control_auth``, shared with the sitl and the medium, which must not import the agent.

Key files are read by ``agent.keys`` (through ``mavkit.keyfile``); MAVLink signing of the vehicle link is ``mavkit.signing``.
"""
from __future__ import annotations

import hmac
import struct
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

from agent.protocol import heartbeat as hb

KEY_LEN = 32
US = 1_000_000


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
    def single(cls, key: bytes, key_id: int = 0) -> SwarmKeys:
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

    __slots__ = ("floor", "newest_us", "seen")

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
    def for_config(cls, keys: SwarmKeys, cfg: Any, own_id: int | None = None) -> Verifier:
        """Window sized from a ProtocolConfig: one per swarm member, ages from T, Δ and the skew bound."""
        per_burst = -(-cfg.max_swarm_size // max(1, hb.max_entries(cfg.datagram_budget_bytes) - 1))
        return cls(
            keys,
            max_senders=cfg.max_swarm_size,
            future_s=cfg.max_clock_skew_s,
            max_age_s=cfg.lost_after_s + cfg.max_clock_skew_s,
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


class OwnSends:
    """What this UAV sent under its own ID, to tell its own datagrams and entries from a twin's.

    A datagram carrying our ID comes back to us as a loop-back of our own broadcast, as a
    replay, or from another agent started with the same ID (a twin; unkeyed, also a
    forgery). We remember, for ``horizon_s``, every (sent_us, seq) we sent with the bytes
    of our own entry in it, and every own-entry stamp. A datagram whose pair we sent with
    the same own entry is ours; one stamped before what we remember (our previous process,
    an old replay) cannot be told and counts as ours; anything else in the remembered span
    is a twin. The same for a copy of our entry relayed by a peer, on its stamp alone. The
    horizon covers a round trip and the replay bound (2 (Δ + skew) + T), so our own
    relayed echoes never look foreign.
    """

    def __init__(self, horizon_s: float) -> None:
        self.horizon_us = int(horizon_s * US)
        self.first_us: int | None = None
        self._pairs: dict[tuple[int, int], bytes] = {}
        self._stamps: dict[int, int] = {}  # own entry stamp -> when (sent_us) we last sent it

    def sent(self, sent_us: int, datagrams: list[bytes]) -> None:
        """Our heartbeat's datagrams (own entry first in each) just went out."""
        if self.first_us is None:
            self.first_us = sent_us
        for dg in datagrams:
            (seq,) = _SEQ.unpack_from(dg, _SEQ_AT)
            self._pairs[(sent_us, seq)] = bytes(dg[hb.HEADER_LEN : hb.HEADER_LEN + hb.ENTRY_LEN])
        own_stamp = int(_STAMP.unpack_from(datagrams[0], hb.HEADER_LEN + _STAMP_AT)[0]) if datagrams else None
        if own_stamp is not None:
            self._stamps[own_stamp] = sent_us
        self._prune(sent_us)

    def _prune(self, now_us: int) -> None:
        cut = now_us - self.horizon_us
        if self._pairs and next(iter(self._pairs))[0] < cut:
            self._pairs = {p: e for p, e in self._pairs.items() if p[0] >= cut}
            self._stamps = {s: t for s, t in self._stamps.items() if t >= cut}

    def _floor(self, now_us: int) -> int | None:
        """Stamps from here on are judged; None when we have sent nothing yet."""
        return None if self.first_us is None else max(self.first_us, now_us - self.horizon_us)

    def foreign_datagram(self, dg: hb.Datagram, now_us: int) -> bool:
        """Whether a datagram with our sender ID is not one of ours (a twin)."""
        floor = self._floor(now_us)
        h = dg.header
        if floor is None:
            return True  # we have sent nothing: someone else speaks with our ID
        if h.sent_us < floor:
            return False  # older than what we remember: a replay, not evidence
        own = self._pairs.get((h.sent_us, h.seq))
        return own is None or own != bytes(dg.data[hb.HEADER_LEN : hb.HEADER_LEN + hb.ENTRY_LEN])

    def foreign_stamp(self, gps_us: int, now_us: int) -> bool:
        """Whether a relayed copy of our entry, stamped ``gps_us``, is not one we sent."""
        floor = self._floor(now_us)
        return floor is not None and gps_us >= floor and gps_us not in self._stamps


_SEQ = struct.Struct("<I")
_SEQ_AT = 10  # magic, version, flags, key ID, reserved, sender, count come first (heartbeat.HEADER)
_STAMP = struct.Struct("<Q")
_STAMP_AT = 36  # the entry's gps_us field (heartbeat.ENTRY_DTYPE)
