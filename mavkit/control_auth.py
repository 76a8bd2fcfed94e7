"""Signed control requests: tags and a replay window for every control socket of the swarm.

One format for the agent's status socket, the sitl's and the medium's control sockets, and
their clients (``uav-launch``, ``uav-fault``), so that one swarm key signs every request
that changes state. It lives here, not in the agent, because the sitl must not import the
agent, and not in the protocol core, which imports only ``agent.protocol`` and
``mavkit.geo``: the shells (agent daemon, sitl, medium) call it.

A signed request is the JSON object itself with four more fields::

    t       the sender's UNIX time (s), within ``window_s`` of the receiver's clock
    nonce   fresh per request (e.g. ``os.urandom(12).hex()``); accepted once
    key_id  which of the swarm's keys made the tag
    tag     hex of HMAC-SHA256(key, CONTROL_DOMAIN || canonical JSON of every other field)[:16]

The domain string keeps a control tag from ever passing as a heartbeat's. Pure: the caller
gives the time, so tests decide it.
"""
from __future__ import annotations

import hmac
import ipaddress
import json
import math
import os
import time
from collections import OrderedDict
from collections.abc import Mapping
from typing import Any, Protocol

CONTROL_DOMAIN = b"uav-swarm control v1\0"
CONTROL_WINDOW_S = 30.0
TAG_LEN = 16
SIGNED_FIELDS = ("t", "nonce", "key_id", "tag")


class SigningKeys(Protocol):
    """What signing needs from a key set (``agent.protocol.auth.SwarmKeys`` is one)."""

    @property
    def signing_id(self) -> int: ...

    @property
    def signing_key(self) -> bytes: ...


class SimpleKeys:
    """A key set from a key file's parsed contents (``mavkit.keyfile.load_keys``): the first signs."""

    def __init__(self, signing_id: int, accepted: Mapping[int, bytes]) -> None:
        if signing_id not in accepted:
            raise ValueError("the signing key must be among the accepted keys")
        self.signing_id = signing_id
        self.accepted = dict(accepted)

    @property
    def signing_key(self) -> bytes:
        return self.accepted[self.signing_id]

    def __repr__(self) -> str:  # never show key material
        return f"SimpleKeys(signing_id={self.signing_id}, ids={sorted(self.accepted)})"


def _body(req: Mapping[str, Any]) -> bytes:
    fields = {k: v for k, v in req.items() if k != "tag"}
    return CONTROL_DOMAIN + json.dumps(fields, sort_keys=True, separators=(",", ":")).encode()


def _tag(key: bytes, req: Mapping[str, Any]) -> bytes:
    return hmac.digest(key, _body(req), "sha256")[:TAG_LEN]


def sign_request(keys: SigningKeys, req: Mapping[str, Any], now: float, nonce: str) -> dict[str, Any]:
    """``req`` with a time, a nonce (never reused), the key ID and a tag over all of them."""
    out = {**req, "t": round(now, 6), "nonce": nonce, "key_id": keys.signing_id}
    out["tag"] = _tag(keys.signing_key, out).hex()
    return out


def signed_now(keys: SigningKeys | None, req: Mapping[str, Any]) -> dict[str, Any]:
    """A request as a client sends it: signed with the wall clock and a fresh nonce when
    there is a key, unchanged otherwise (a keyless swarm's sockets are loopback only)."""
    if keys is None:
        return dict(req)
    return sign_request(keys, req, time.time(), os.urandom(12).hex())


def unsigned(req: Mapping[str, Any]) -> dict[str, Any]:
    """The request without its signature fields: what the handler of a verified request reads."""
    return {k: v for k, v in req.items() if k not in SIGNED_FIELDS}


class RequestVerifier:
    """``check(request, now) -> None | reason`` for state-changing control requests.

    The tag covers every field; the time must lie within ``window_s`` of ``now`` (either
    side, for clock disagreement), and a nonce is accepted once: it is remembered for twice
    the window, after which the time alone refuses it. Reasons: 'unsigned', 'unknown_key',
    'bad_tag', 'stale', 'replay'. The nonce memory is bounded (``max_nonces``); when full,
    requests are refused ('busy') rather than forgetting a nonce still in its window.
    ``accepted`` is every key by ID (``SwarmKeys.accepted``).
    """

    def __init__(self, accepted: Mapping[int, bytes], window_s: float = CONTROL_WINDOW_S, max_nonces: int = 4096) -> None:
        self.accepted = dict(accepted)
        self.window_s = window_s
        self.max_nonces = max_nonces
        self._seen: OrderedDict[str, float] = OrderedDict()

    def check(self, req: Mapping[str, Any], now: float) -> str | None:
        tag, kid, t, nonce = req.get("tag"), req.get("key_id"), req.get("t"), req.get("nonce")
        if not isinstance(tag, str) or not isinstance(nonce, str) or not isinstance(t, (int, float)) or isinstance(t, bool):
            return "unsigned"
        key = self.accepted.get(kid) if isinstance(kid, int) and not isinstance(kid, bool) else None
        if key is None:
            return "unknown_key"
        try:
            given = bytes.fromhex(tag)
        except ValueError:
            return "bad_tag"
        if not hmac.compare_digest(_tag(key, req), given):
            return "bad_tag"
        if not math.isfinite(t) or abs(now - t) > self.window_s:
            return "stale"
        while self._seen and next(iter(self._seen.values())) < now - 2 * self.window_s:
            self._seen.popitem(last=False)
        if nonce in self._seen:
            return "replay"
        if len(self._seen) >= self.max_nonces:
            return "busy"
        self._seen[nonce] = now
        return None


class ControlGate:
    """The check a control server runs before a state-changing request: the verifier's
    verdict (every request passes without a key), with refusals counted by reason.

    ``read_only`` ops (status, ping) are never checked: reading stays open on loopback.
    """

    def __init__(self, accepted: Mapping[int, bytes] | None, read_only: tuple[str, ...] = ("status", "ping")) -> None:
        self.verifier = RequestVerifier(accepted) if accepted else None
        self.read_only = read_only
        self.refused: dict[str, int] = {}

    @property
    def signed(self) -> bool:
        return self.verifier is not None

    def refusal(self, req: Mapping[str, Any], now: float | None = None) -> str | None:
        """Why ``req`` is refused, or None; counted as ``refused_<reason>``."""
        if self.verifier is None or req.get("op") in self.read_only:
            return None
        reason = self.verifier.check(req, time.time() if now is None else now)
        if reason is not None:
            self.refused[f"refused_{reason}"] = self.refused.get(f"refused_{reason}", 0) + 1
        return reason

    def status(self) -> dict[str, Any]:
        return {"signed": self.signed, **self.refused}


LOOPBACK_NAMES = ("localhost",)


def is_loopback(host: str) -> bool:
    """Whether a bind address is loopback only (127.0.0.0/8, ::1, localhost); '' and 0.0.0.0 are every interface."""
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
