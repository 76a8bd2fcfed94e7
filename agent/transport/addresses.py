"""Heartbeat addressing: ``HOST:PORT`` endpoints and the ``--peers`` modes (broadcast, multicast, unicast)."""
from __future__ import annotations

import ipaddress
import re
import socket
from collections.abc import Callable
from dataclasses import dataclass

from agent.errors import AgentError

Address = tuple[str, int]

DEFAULT_PEERS = "127.255.255.255:47000"


class EndpointError(AgentError, ValueError):
    """A malformed HOST:PORT or peer specification; the message names the problem."""


def parse_hostport(text: str, *, default_port: int | None = None, what: str = "address", names: bool = False) -> Address:
    """``HOST:PORT`` (or ``HOST`` when a default port is given) to ``(ip, port)``.

    Numeric IPv4 addresses and ``localhost``; with ``names``, also a host name (RFC 1123), kept
    as written for ``resolve_peers`` to look up once at start: a Compose service name, say.
    Nothing is resolved here, so parsing stays free of the network.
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
        if names and is_host_name(host):
            return host, port
        raise EndpointError(f"{what} {text!r}: {host!r} is not an IPv4 address{' or a host name' if names else ''}") from None
    return host, port


_LABEL = re.compile(r"(?!-)[A-Za-z0-9-]{1,63}(?<!-)")


def is_host_name(host: str) -> bool:
    """RFC 1123 host name syntax (letters, digits, hyphens, dot-separated labels), not all digits."""
    labels = host.rstrip(".").split(".")
    return len(host) <= 253 and all(_LABEL.fullmatch(label) for label in labels) and not labels[-1].isdigit()


@dataclass(frozen=True)
class PeerSpec:
    mode: str  # "broadcast" | "multicast" | "unicast"
    addresses: tuple[Address, ...]

    @property
    def port(self) -> int:
        return self.addresses[0][1]

    def __str__(self) -> str:
        return ",".join(f"{h}:{p}" for h, p in self.addresses)

    @property
    def names(self) -> tuple[str, ...]:
        """The host names among the peers, which ``resolve_peers`` turns into addresses."""
        return tuple(h for h, _ in self.addresses if not _is_ipv4(h))


def parse_peers(text: str) -> PeerSpec:
    """Classify ``--peers``: one broadcast address, one multicast group, or a unicast list.

    Host names are accepted and left for ``resolve_peers``; until then they count as unicast."""
    parts = [p for p in (s.strip() for s in text.split(",")) if p]
    if not parts:
        raise EndpointError("peers: empty")
    return classify(tuple(parse_hostport(p, what="peer", names=True) for p in parts))


Resolver = Callable[[str], str]


def lookup_ipv4(host: str) -> str:
    """The first IPv4 address of a host name (the system resolver: /etc/hosts, DNS, a
    container network's service names). OSError when it has none."""
    return str(socket.getaddrinfo(host, None, socket.AF_INET, socket.SOCK_DGRAM)[0][4][0])


def resolve_peers(spec: PeerSpec, resolve: Resolver = lookup_ipv4) -> PeerSpec:
    """The peers with every host name looked up, classified again on the addresses.

    Once, at start: the transport vets unicast senders against these addresses, and a
    resolver is not asked per datagram. EndpointError names the host that has no address."""
    out: list[Address] = []
    for h, p in spec.addresses:
        ip = h
        if not _is_ipv4(h):
            try:
                ip = resolve(h)
            except OSError as exc:
                raise EndpointError(f"peer {h}:{p}: {h!r} does not resolve ({exc.strerror or exc})") from None
        out.append((ip, p))
    return classify(tuple(out))


def classify(addrs: tuple[Address, ...]) -> PeerSpec:
    """The mode of a list of peers; names (not yet resolved) are unicast destinations."""
    for h, p in addrs:
        if p == 0:
            raise EndpointError(f"peer {h}:{p}: port 0 is not a destination")
        if h == "0.0.0.0":
            raise EndpointError(f"peer {h}:{p}: 0.0.0.0 is not a destination")
    numeric = [(h, p, ipaddress.IPv4Address(h)) for h, p in addrs if _is_ipv4(h)]
    if len(addrs) == 1 and numeric:
        ip = numeric[0][2]
        if ip.is_multicast:
            return PeerSpec("multicast", addrs)
        if _is_broadcast(ip):
            return PeerSpec("broadcast", addrs)
    for h, p, ip in numeric:
        if ip.is_multicast or (len(addrs) > 1 and _is_broadcast(ip)):
            raise EndpointError(f"peer {h}:{p}: a broadcast or multicast address must be the only peer")
    return PeerSpec("unicast", addrs)


def _is_ipv4(host: str) -> bool:
    try:
        ipaddress.IPv4Address(host)
    except ValueError:
        return False
    return True


def _is_broadcast(ip: ipaddress.IPv4Address) -> bool:
    """255.255.255.255 or the last address of a /8../30 subnet ending in .255 (A.B.C.255, A.255.255.255)."""
    return int(ip) & 0xFF == 0xFF
