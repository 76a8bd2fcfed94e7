"""MAVLink connection strings, as pymavlink spells them.

``udp:HOST:PORT`` / ``udpin:HOST:PORT`` (listen), ``udpout:HOST:PORT`` (send to),
``udpbcast:BROADCAST:PORT`` (send to a broadcast address until the vehicle answers, then to
it), ``tcp:HOST:PORT`` (connect), ``tcpin:HOST:PORT`` (listen), and serial ``DEVICE,BAUD``
(or ``DEVICE:BAUD``, ``serial:DEVICE,BAUD``).

MAVSDK's URLs name the same links, so a user who copies one from MAVSDK or MAVROS gets the
link it names rather than a host called ``//127.0.0.1``: ``udp://[HOST]:PORT`` and
``udpin://`` (listen), ``udpout://HOST:PORT``, ``tcp://HOST:PORT`` and ``tcpout://``
(connect), ``tcpin://[HOST]:PORT`` (listen), ``serial:///dev/ttyUSB0:57600``.
"""
from __future__ import annotations

from dataclasses import dataclass

from agent.errors import AgentError

_BAUDS = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 921600, 1000000, 1500000)
_NETWORK_PREFIXES = ("udp", "udpin", "udpout", "udpbcast", "tcp", "tcpin")
# MAVSDK's URL schemes and the pymavlink prefix of the same link
_URL_SCHEMES = {"udp": "udpin", "udpin": "udpin", "udpout": "udpout", "tcp": "tcp", "tcpout": "tcp", "tcpin": "tcpin"}
_FORMS = ("udp:HOST:PORT, udpin:, udpout:, udpbcast:, tcp:, tcpin:, DEVICE,BAUD, "
          "or MAVSDK's udp://[HOST]:PORT, udpout://, tcp://HOST:PORT, tcpin://, serial:///dev/DEVICE:BAUD")


class ConnectionStringError(AgentError, ValueError):
    """A malformed MAVLink connection string; the message names the problem."""


@dataclass(frozen=True)
class ConnectionSpec:
    """Where the vehicle is: a socket (``kind`` udpin, udpout, udpbcast, tcp, tcpin) or a serial device."""

    kind: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 57600

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"{self.device},{self.baud}"
        return f"{self.kind}:{self.host}:{self.port}"


def parse_connection(text: str) -> ConnectionSpec:
    """Parse a pymavlink-style connection string; raises ConnectionStringError."""
    s = text.strip()
    if not s:
        raise ConnectionStringError("empty connection string")
    scheme, sep, rest = s.partition("://")
    if sep:
        return _parse_url(text, scheme.lower(), rest)
    prefix, sep, rest = s.partition(":")
    if sep and prefix in _NETWORK_PREFIXES:
        return _parse_network(s, prefix, rest)
    if prefix == "serial" and sep:
        s = rest
    spec = _parse_serial(text, s)
    if spec is None:
        raise ConnectionStringError(f"{text!r}: not a connection string ({_FORMS})")
    return spec


def _parse_url(text: str, scheme: str, rest: str) -> ConnectionSpec:
    """A MAVSDK-style URL, read as the pymavlink link it names."""
    if scheme == "serial":
        spec = _parse_serial(text, rest)
        if spec is None:
            raise ConnectionStringError(f"{text!r}: expected serial:///dev/DEVICE:BAUD")
        return spec
    prefix = _URL_SCHEMES.get(scheme)
    if prefix is None:
        raise ConnectionStringError(f"{text!r}: unknown scheme {scheme + '://'!r} (one of {_FORMS})")
    return _parse_network(text, prefix, rest)


def _parse_network(s: str, prefix: str, rest: str) -> ConnectionSpec:
    host, sep, port_s = rest.rpartition(":")
    if not sep or not port_s:
        raise ConnectionStringError(f"{s!r}: expected {prefix}:HOST:PORT")
    try:
        port = int(port_s)
    except ValueError:
        raise ConnectionStringError(f"{s!r}: port {port_s!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise ConnectionStringError(f"{s!r}: port {port} out of range 0..65535")
    host = host or "0.0.0.0"
    if host == "localhost":
        host = "127.0.0.1"
    kind = "udpin" if prefix == "udp" else prefix
    if kind in ("udpout", "udpbcast", "tcp") and (host == "0.0.0.0" or port == 0):
        raise ConnectionStringError(f"{s!r}: {kind} needs a destination HOST:PORT")
    return ConnectionSpec(kind, host=host, port=port)


def _parse_serial(text: str, s: str) -> ConnectionSpec | None:
    for delim in (",", ":"):
        dev, sep, baud_s = s.rpartition(delim)
        if sep and dev.startswith("/"):
            return ConnectionSpec("serial", device=dev, baud=_parse_baud(text, baud_s))
    if s.startswith("/"):
        return ConnectionSpec("serial", device=s, baud=57600)
    return None


def _parse_baud(text: str, baud_s: str) -> int:
    try:
        baud = int(baud_s)
    except ValueError:
        raise ConnectionStringError(f"{text!r}: baud rate {baud_s!r} is not a number") from None
    if baud not in _BAUDS:
        raise ConnectionStringError(f"{text!r}: unsupported baud rate {baud} (one of {', '.join(map(str, _BAUDS))})")
    return baud
