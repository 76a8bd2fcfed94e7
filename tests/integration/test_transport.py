"""UdpTransport over real loopback sockets: broadcast, multicast and unicast."""
from __future__ import annotations

import asyncio
import random
import select
import socket
from collections.abc import Callable

import pytest
from conftest import free_udp_port

from agent.transport import recvmmsg
from agent.transport.addresses import Address, parse_peers
from agent.transport.udp import UdpTransport

pytestmark = pytest.mark.integration

WAIT_S = 10.0
NO_RECVMMSG = pytest.mark.allow_skip("recvmmsg is Linux-only; the recvfrom path runs everywhere")


async def wait_for(pred: Callable[[], object], timeout: float = WAIT_S) -> None:
    """Poll ``pred`` every 10 ms of the running loop until it holds."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while not pred():
        if loop.time() > deadline:
            raise AssertionError("condition not met in time")
        await asyncio.sleep(0.01)


class Sink:
    """An event-driven transport's consumer that keeps what it was handed."""

    def __init__(self) -> None:
        self.got: list[tuple[bytes, Address]] = []

    def __call__(self, data: bytes, addr: Address) -> None:
        self.got.append((data, addr))

    @property
    def payloads(self) -> list[bytes]:
        return [d for d, _ in self.got]


@pytest.fixture(params=["recvmmsg", "recvfrom"])
def reads(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """How a polled transport reads: batches with recvmmsg (Linux), or one recvfrom per
    datagram, as where recvmmsg is missing. Both must apply the same rules."""
    if request.param == "recvfrom":
        monkeypatch.setattr(recvmmsg, "available", lambda: False)
    elif not recvmmsg.available():
        request.node.add_marker(NO_RECVMMSG)
        pytest.skip("no recvmmsg here")
    return request.param


async def readable(t: UdpTransport) -> None:
    """Until a datagram waits in the transport's receive socket (select in a thread, not a sleep)."""
    sock = t._rx_sock
    assert sock is not None
    ready, _, _ = await asyncio.to_thread(select.select, [sock], [], [], WAIT_S)
    assert ready, "nothing arrived"


def received(t: UdpTransport, sink: Sink) -> list[bytes]:
    """What a transport handed over since the last call: drained (polled) or called back."""
    if t.polled:
        return t.drain()
    out = sink.payloads
    sink.got.clear()
    return out


# -- broadcast ----------------------------------------------------------------------------


async def test_broadcast_shared_port_and_own_datagrams_ignored() -> None:
    port = free_udp_port()
    peers = parse_peers(f"127.255.255.255:{port}")
    sinks = [Sink() for _ in range(3)]
    ts = [UdpTransport(peers, s, bind=("127.0.0.1", 0)) for s in sinks]
    for t in ts:
        await t.start()  # SO_REUSEPORT: all three share the port
    try:
        for i, t in enumerate(ts):
            t.send(f"hb-{i}".encode())
        await wait_for(lambda: all(len(s.got) == 2 for s in sinks) and all(t.counters.own_ignored == 1 for t in ts))
        for i, s in enumerate(sinks):
            assert sorted(s.payloads) == sorted(f"hb-{j}".encode() for j in range(3) if j != i)
            # the sender address is the other transport's send socket
            assert {a for _, a in s.got} == {ts[j].local_address for j in range(3) if j != i}
        assert ts[0].counters.datagrams_out == 1
        assert ts[0].counters.datagrams_in == 2
    finally:
        for t in ts:
            t.close()


@pytest.mark.parametrize("polled", [False, True], ids=["event", "polled"])
async def test_oversize_dropped_and_counted(polled: bool, reads: str) -> None:
    port = free_udp_port()
    peers = parse_peers(f"127.255.255.255:{port}")
    sink = Sink()
    t = UdpTransport(peers, sink, bind=("127.0.0.1", 0), max_datagram_bytes=200, polled=polled)
    await t.start()
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
    try:
        raw.sendto(b"x" * 201, ("127.255.255.255", port))
        raw.sendto(b"w" * 5000, ("127.255.255.255", port))  # the polled read cuts it: still oversize
        raw.sendto(b"y" * 200, ("127.255.255.255", port))
        got: list[bytes] = []
        await wait_for(lambda: got.extend(t.drain()) or (t.counters.dropped_oversize == 2
                       and len(sink.got) + len(got) == 1))
        assert (got if polled else sink.payloads) == [b"y" * 200]
        assert t.counters.bytes_in == 200
        # sending oversize is refused too, not truncated
        t.send(b"z" * 201)
        assert t.counters.datagrams_out == 0 and t.counters.send_errors == 1
    finally:
        raw.close()
        t.close()


async def test_consumer_exception_counted_not_raised() -> None:
    port = free_udp_port()
    peers = parse_peers(f"127.255.255.255:{port}")
    seen: list[bytes] = []

    def picky(data: bytes, addr) -> None:
        if data.startswith(b"bad"):
            raise ValueError("malformed heartbeat")
        seen.append(data)

    t = UdpTransport(peers, picky, bind=("127.0.0.1", 0))
    await t.start()
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
    try:
        for payload in (b"bad1", b"good", b"bad2", bytes(random.randrange(256) for _ in range(64))):
            raw.sendto(payload, ("127.255.255.255", port))
        await wait_for(lambda: t.counters.datagrams_in == 4)
        assert t.counters.dropped_malformed == 2
        assert b"good" in seen
    finally:
        raw.close()
        t.close()


# -- multicast ----------------------------------------------------------------------------


async def test_multicast_on_loopback() -> None:
    port = free_udp_port()
    group = f"239.{random.randrange(1, 254)}.{random.randrange(1, 254)}.{random.randrange(1, 254)}"
    peers = parse_peers(f"{group}:{port}")
    a, b = Sink(), Sink()
    ta = UdpTransport(peers, a, bind=("127.0.0.1", 0))
    tb = UdpTransport(peers, b, bind=("127.0.0.1", 0))
    await ta.start()
    await tb.start()
    try:
        ta.send(b"from-a")
        tb.send(b"from-b")
        await wait_for(lambda: a.payloads == [b"from-b"] and b.payloads == [b"from-a"])
        await wait_for(lambda: ta.counters.own_ignored == 1 and tb.counters.own_ignored == 1)
    finally:
        ta.close()
        tb.close()


# -- unicast ------------------------------------------------------------------------------


@pytest.mark.parametrize("polled", [False, True], ids=["event", "polled"])
async def test_unicast_list_skips_self_and_rejects_unknown_senders(polled: bool, reads: str) -> None:
    pa, pb = free_udp_port(), free_udp_port()
    peers = parse_peers(f"127.0.0.1:{pa},127.0.0.1:{pb}")
    a, b = Sink(), Sink()
    ta = UdpTransport(peers, a, bind=("127.0.0.1", pa))
    tb = UdpTransport(peers, b, bind=("127.0.0.1", pb), polled=polled)
    await ta.start()
    await tb.start()
    got: list[bytes] = []
    try:
        ta.send(b"hello-b")
        await wait_for(lambda: got.extend(received(tb, b)) or b"hello-b" in got)
        assert ta.counters.datagrams_out == 1  # not sent to itself
        assert a.got == []
        # a sender on a host outside the peer list is dropped
        stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        stranger.bind(("127.0.0.2", 0))
        try:
            stranger.sendto(b"who", ("127.0.0.1", pb))
            ta.send(b"again")
            await wait_for(lambda: got.extend(received(tb, b)) or b"again" in got)
            assert tb.counters.dropped_unknown_sender == 1
            assert got == [b"hello-b", b"again"]
        finally:
            stranger.close()
    finally:
        ta.close()
        tb.close()


@pytest.mark.parametrize("polled", [False, True], ids=["event", "polled"])
async def test_accept_from_networks(polled: bool, reads: str) -> None:
    port = free_udp_port()
    peers = parse_peers(f"127.255.255.255:{port}")
    sink = Sink()
    t = UdpTransport(peers, sink, bind=("127.0.0.1", 0), accept_from=["127.0.0.3/32"], polled=polled)
    await t.start()
    s1 = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s1.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
    s1.bind(("127.0.0.3", 0))
    s2 = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s2.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
    s2.bind(("127.0.0.4", 0))
    got: list[bytes] = []
    try:
        s2.sendto(b"no", ("127.255.255.255", port))
        s1.sendto(b"yes", ("127.255.255.255", port))
        await wait_for(lambda: got.extend(received(t, sink)) or (got == [b"yes"] and t.counters.dropped_unknown_sender == 1))
    finally:
        s1.close()
        s2.close()
        t.close()


async def test_close_stops_sending() -> None:
    port = free_udp_port()
    t = UdpTransport(parse_peers(f"127.255.255.255:{port}"), Sink(), bind=("127.0.0.1", 0))
    await t.start()
    t.close()
    t.send(b"late")
    assert t.counters.datagrams_out == 0


@pytest.mark.parametrize("peers_of", [
    lambda port, other: f"127.255.255.255:{port}",
    lambda port, other: f"239.77.1.{random.randint(1, 250)}:{port}",
    lambda port, other: f"127.0.0.1:{port},127.0.0.1:{other}",
])
async def test_polled_transport_delivers_only_when_drained(peers_of, reads: str) -> None:
    port, other = free_udp_port(), free_udp_port()
    peers = parse_peers(peers_of(port, other))
    unicast = peers.mode == "unicast"
    sink, sender_sink = Sink(), Sink()
    polled = UdpTransport(peers, sink, bind=("127.0.0.1", port if unicast else 0), polled=True)
    sender = UdpTransport(peers, sender_sink, bind=("127.0.0.1", other if unicast else 0))
    await polled.start()
    await sender.start()
    try:
        for i in range(50):
            sender.send(f"hb-{i}".encode())
        polled.send(b"from-polled")
        await wait_for(lambda: len(sender_sink.got) == 1)  # polled sending works as before
        await readable(polled)
        for _ in range(20):  # loop iterations in which an event-driven reader would have run
            await asyncio.sleep(0)
        assert sink.got == []  # nothing is read behind the owner's back
        first = polled.drain(limit=20)  # at most 20 read, own echoes among them
        assert len(first) == 20 - polled.counters.own_ignored
        read_before = 20
        batches = []
        for batch in polled.drain_batches(8, limit=24):  # 24 more read, in lists of what each 8 reads kept
            batches.append([bytes(d) for d in batch])  # a list is valid until the next is read
            assert polled.counters.datagrams_in + polled.counters.own_ignored == read_before + 8 * len(batches)
        assert len(batches) == 3 and all(1 <= len(b) <= 8 for b in batches)
        got = first + [d for b in batches for d in b] + polled.drain()
        # own datagrams looping back are read and ignored, the rest arrive in order
        assert got == [f"hb-{i}".encode() for i in range(50)]
        assert sink.got == []  # polled: returned, not called back
        assert polled.drain() == []
        assert polled.counters.datagrams_in == 50
        assert polled.counters.senders == {sender.local_address}  # not our own address
        calls = polled.counters.receive_calls  # 50 heartbeats and our echo, read in batches or one by one
        assert calls < 15 if reads == "recvmmsg" else calls >= 50
    finally:
        polled.close()
        sender.close()
    assert polled.drain() == []  # closed: nothing to read, no error


@NO_RECVMMSG
async def test_polled_transport_reads_one_at_a_time_where_recvmmsg_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    """A seccomp filter or an old kernel can refuse recvmmsg itself: nothing is lost."""
    if not recvmmsg.available():
        pytest.skip("no recvmmsg here")
    refusals = []

    def refuse(self, sock, most):
        refusals.append(most)
        raise recvmmsg.Unsupported(1, "recvmmsg: EPERM")

    monkeypatch.setattr(recvmmsg.BatchReader, "read", refuse)
    port = free_udp_port()
    t = UdpTransport(parse_peers(f"127.255.255.255:{port}"), Sink(), bind=("127.0.0.1", 0), polled=True)
    await t.start()
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
    got: list[bytes] = []
    try:
        for i in range(5):
            raw.sendto(b"hb-%d" % i, ("127.255.255.255", port))
        await wait_for(lambda: got.extend(t.drain()) or len(got) == 5)
        assert got == [b"hb-%d" % i for i in range(5)]
        assert len(refusals) == 1  # asked once, then not again
    finally:
        raw.close()
        t.close()
