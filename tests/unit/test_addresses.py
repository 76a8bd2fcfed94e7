"""Parsing of --peers and HOST:PORT: the address rules, without a socket."""
from __future__ import annotations

import socket

import pytest

from agent.transport.addresses import EndpointError, parse_hostport, parse_peers, resolve_peers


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
        ("bad_name!:47000", "not an IPv4 address or a host name"),
        ("-medium:47000", "not an IPv4 address or a host name"),
        ("10.0.0.300:47000", "not an IPv4 address or a host name"),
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


def test_host_names_are_peers_resolved_once_at_start() -> None:
    """A Compose service name (docker-compose.yml's --peers=medium:47100): accepted when parsed,
    unicast until looked up, then the looked-up address, classified again."""
    spec = parse_peers("medium:47100,uav-515.swarm:47000,127.0.0.1:47001")
    assert spec.mode == "unicast" and spec.names == ("medium", "uav-515.swarm")
    table = {"medium": "10.89.0.2", "uav-515.swarm": "10.89.0.7"}
    resolved = resolve_peers(spec, table.__getitem__)
    assert resolved.addresses == (("10.89.0.2", 47100), ("10.89.0.7", 47000), ("127.0.0.1", 47001))
    assert resolved.names == ()
    assert resolve_peers(parse_peers("swarm-bcast:47000"), lambda _h: "10.89.0.255").mode == "broadcast"


def test_a_name_without_an_address_is_named_in_the_error() -> None:
    def nowhere(host: str) -> str:
        raise socket.gaierror(-2, "Name or service not known")

    with pytest.raises(EndpointError, match=r"'medium' does not resolve \(Name or service not known\)"):
        resolve_peers(parse_peers("medium:47100"), nowhere)


def test_the_agent_waits_for_a_peer_name_to_appear() -> None:
    """The medium's container may register its name a moment after ours starts."""
    from agent.cli import resolve_named_peers

    answers: list[str | None] = [None, None, "10.89.0.2"]

    def late(host: str) -> str:
        ip = answers.pop(0)
        if ip is None:
            raise socket.gaierror(-2, "Name or service not known")
        return ip

    heard: list[str] = []
    spec = resolve_named_peers(parse_peers("medium:47100"), wait_s=5, resolve=late, waiting=lambda e: heard.append(str(e)))
    assert spec.addresses == (("10.89.0.2", 47100),)
    assert len(heard) == 1 and "'medium' does not resolve" in heard[0]  # told once, not per try

    def never(host: str) -> str:
        raise socket.gaierror(-2, "Name or service not known")

    with pytest.raises(EndpointError, match="does not resolve"):
        resolve_named_peers(parse_peers("medium:47100"), wait_s=0.6, resolve=never)


def test_numeric_peers_are_not_looked_up() -> None:
    from agent.cli import resolve_named_peers

    spec = parse_peers("127.0.0.1:47100")
    assert resolve_named_peers(spec, resolve=lambda h: pytest.fail(f"looked up {h}")) is spec


def test_the_system_resolver_answers_for_a_name() -> None:
    """The real lookup (getaddrinfo, /etc/hosts here), on a name every system has."""
    from agent.transport.addresses import PeerSpec

    assert resolve_peers(PeerSpec("unicast", (("localhost", 47000),))).addresses == (("127.0.0.1", 47000),)
