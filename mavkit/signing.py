"""MAVLink 2 signing on a pymavlink ``MAVLink`` object, for the agent's vehicle link and the sitl.

:func:`enable_mavlink_signing` signs what the object sends and verifies what it parses,
with a signature check that verifies before it touches the stream timestamps.
"""
from __future__ import annotations

import hashlib
import hmac
import time
import types
from collections.abc import Callable
from typing import Any

KEY_LEN = 32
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
    class ClockedSigning(base):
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
