"""Parsing of --peers and HOST:PORT: the address rules, without a socket."""
from __future__ import annotations

import pytest

from agent.transport.addresses import EndpointError, parse_hostport, parse_peers


def test_parse_peers_modes() -> None:
    assert parse_peers("127.255.255.255:47000").mode == "broadcast"
    assert parse_peers("255.255.255.255:47000").mode == "broadcast"
    assert parse_peers("239.1.2.3:47000").mode == "multicast"
    spec = parse_peers("127.0.0.1:47100, 127.0.0.1:47101")
    assert spec.mode == "unicast"
    assert spec.addresses == (("127.0.0.1", 47100), ("127.0.0.1", 47101))
    assert parse_peers("localhost:5").addresses == (("127.0.0.1", 5),)


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("", "empty"),
        ("127.0.0.1", "HOST:PORT"),
        ("127.0.0.1:abc", "not a number"),
        ("127.0.0.1:70000", "out of range"),
        ("example.org:47000", "not an IPv4 address"),
        ("239.1.2.3:47000,127.0.0.1:47001", "only peer"),
        ("0.0.0.0:47000", "not a destination"),
    ],
)
def test_parse_peers_errors(text: str, fragment: str) -> None:
    with pytest.raises(EndpointError, match=fragment):
        parse_peers(text)


def test_parse_hostport_default_port() -> None:
    assert parse_hostport("127.0.0.1", default_port=9) == ("127.0.0.1", 9)
    assert parse_hostport(":9") == ("0.0.0.0", 9)
