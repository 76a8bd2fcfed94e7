"""Heartbeat addressing: ``HOST:PORT`` endpoints and the ``--peers`` modes (broadcast, multicast, unicast)."""
from __future__ import annotations

import ipaddress
from dataclasses import dataclass

from agent.errors import AgentError

Address = tuple[str, int]

DEFAULT_PEERS = "127.255.255.255:47000"


class EndpointError(AgentError, ValueError):
    """A malformed HOST:PORT or peer specification; the message names the problem."""


def parse_hostport(text: str, *, default_port: int | None = None, what: str = "address") -> Address:
    """``HOST:PORT`` (or ``HOST`` when a default port is given) to ``(ip, port)``.

    Only numeric IPv4 addresses and ``localhost`` are accepted: the agent never resolves
    names at run time.
    """
    text = text.strip()
    if not text:
        raise EndpointError(f"{what}: empty")
    host, sep, port_s = text.rpartition(":")
    if not sep:
        host, port_s = text, ""
    if not port_s:
        if default_port is None:
            raise EndpointError(f"{what} {text!r}: expected HOST:PORT")
        port = default_port
    else:
        try:
            port = int(port_s)
        except ValueError:
            raise EndpointError(f"{what} {text!r}: port {port_s!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise EndpointError(f"{what} {text!r}: port {port} out of range 0..65535")
    if host in ("", "*"):
        host = "0.0.0.0"
    elif host == "localhost":
        host = "127.0.0.1"
    try:
        ipaddress.IPv4Address(host)
    except ValueError:
        raise EndpointError(f"{what} {text!r}: {host!r} is not an IPv4 address") from None
    return host, port


@dataclass(frozen=True)
class PeerSpec:
    mode: str  # "broadcast" | "multicast" | "unicast"
    addresses: tuple[Address, ...]

    @property
    def port(self) -> int:
        return self.addresses[0][1]

    def __str__(self) -> str:
        return ",".join(f"{h}:{p}" for h, p in self.addresses)


def parse_peers(text: str) -> PeerSpec:
    """Classify ``--peers``: one broadcast address, one multicast group, or a unicast list."""
    parts = [p for p in (s.strip() for s in text.split(",")) if p]
    if not parts:
        raise EndpointError("peers: empty")
    addrs = tuple(parse_hostport(p, what="peer") for p in parts)
    for h, p in addrs:
        if p == 0:
            raise EndpointError(f"peer {h}:{p}: port 0 is not a destination")
        if h == "0.0.0.0":
            raise EndpointError(f"peer {h}:{p}: 0.0.0.0 is not a destination")
    if len(addrs) == 1:
        ip = ipaddress.IPv4Address(addrs[0][0])
        if ip.is_multicast:
            return PeerSpec("multicast", addrs)
        if _is_broadcast(ip):
            return PeerSpec("broadcast", addrs)
    for h, p in addrs:
        ip = ipaddress.IPv4Address(h)
        if ip.is_multicast or (len(addrs) > 1 and _is_broadcast(ip)):
            raise EndpointError(f"peer {h}:{p}: a broadcast or multicast address must be the only peer")
    return PeerSpec("unicast", addrs)


def _is_broadcast(ip: ipaddress.IPv4Address) -> bool:
    """255.255.255.255 or the last address of a /8../30 subnet ending in .255 (A.B.C.255, A.255.255.255)."""
    return int(ip) & 0xFF == 0xFF
