"""UdpTransport over real loopback sockets: broadcast, multicast and unicast, read with drain_batches."""
from __future__ import annotations

import asyncio
import random
import select
import socket
from collections.abc import Callable

import pytest
from conftest import free_udp_port

from agent.transport import recvmmsg
from agent.transport.addresses import parse_peers
from agent.transport.udp import MAX_DRAIN_DATAGRAMS, READ_BATCH, UdpTransport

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


@pytest.fixture(params=["recvmmsg", "recvfrom"])
def reads(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """How a transport reads: batches with recvmmsg (Linux), or one recvfrom per datagram,
    as where recvmmsg is missing. Both must apply the same rules."""
    if request.param == "recvfrom":
        monkeypatch.setattr(recvmmsg, "available", lambda: False)
    elif not recvmmsg.available():
        request.node.add_marker(NO_RECVMMSG)
        pytest.skip("no recvmmsg here")
    return request.param


def drained(t: UdpTransport, size: int = READ_BATCH, limit: int = MAX_DRAIN_DATAGRAMS) -> list[bytes]:
    """What ``drain_batches`` hands over, copied (a batch's views are valid until the next read)."""
    return [bytes(d) for batch in t.drain_batches(size, limit) for d in batch]


async def drain_until(ts: dict[UdpTransport, list[bytes]], done: Callable[[], object], size: int = READ_BATCH) -> None:
    """Drain each transport into its list until ``done()`` holds."""

    def step() -> object:
        for t, got in ts.items():
            got.extend(drained(t, size))
        return done()

    await wait_for(step)


async def readable(t: UdpTransport) -> None:
    """Until a datagram waits in the transport's receive socket (select in a thread, not a sleep)."""
    sock = t._rx_sock
    assert sock is not None
    ready, _, _ = await asyncio.to_thread(select.select, [sock], [], [], WAIT_S)
    assert ready, "nothing arrived"


def read(t: UdpTransport) -> int:
    """Datagrams read so far, accepted or refused."""
    c = t.counters
    return c.datagrams_in + c.own_ignored + c.dropped_oversize + c.dropped_unknown_sender


def broadcaster(host: str = "127.0.0.1") -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
    s.bind((host, 0))
    return s


# -- broadcast ----------------------------------------------------------------------------


async def test_broadcast_shared_port_and_own_datagrams_ignored(reads: str) -> None:
    port = free_udp_port()
    peers = parse_peers(f"127.255.255.255:{port}")
    ts = [UdpTransport(peers, bind=("127.0.0.1", 0)) for _ in range(3)]
    for t in ts:
        await t.start()  # SO_REUSEPORT: all three share the port
    got: list[list[bytes]] = [[] for _ in ts]
    try:
        for i, t in enumerate(ts):
            t.send(f"hb-{i}".encode())
        await drain_until(dict(zip(ts, got, strict=True)), lambda: all(read(t) == 3 for t in ts))
        for i, (g, t) in enumerate(zip(got, ts, strict=True)):
            assert sorted(g) == sorted(f"hb-{j}".encode() for j in range(3) if j != i)
            assert t.counters.own_ignored == 1  # our own, looped back, read and ignored
            # the senders counted are the other transports' send sockets, not our own
            assert t.counters.senders == {ts[j].local_address for j in range(3) if j != i}
        assert ts[0].counters.datagrams_out == 1
        assert ts[0].counters.datagrams_in == 2
        assert ts[0].counters.bytes_in == 2 * len(b"hb-0")
    finally:
        for t in ts:
            t.close()


async def test_oversize_dropped_and_counted(reads: str) -> None:
    port = free_udp_port()
    peers = parse_peers(f"127.255.255.255:{port}")
    t = UdpTransport(peers, bind=("127.0.0.1", 0), max_datagram_bytes=200)
    await t.start()
    raw = broadcaster()
    try:
        raw.sendto(b"x" * 201, ("127.255.255.255", port))
        raw.sendto(b"w" * 5000, ("127.255.255.255", port))  # the read cuts it: still oversize
        raw.sendto(b"y" * 200, ("127.255.255.255", port))
        got: list[bytes] = []
        await drain_until({t: got}, lambda: read(t) == 3)
        assert got == [b"y" * 200]
        assert t.counters.dropped_oversize == 2
        assert t.counters.datagrams_in == 1 and t.counters.bytes_in == 200
        assert t.counters.as_dict()["dropped"] == 2
        # sending oversize is refused too, not truncated
        t.send(b"z" * 201)
        assert t.counters.datagrams_out == 0 and t.counters.send_errors == 1
    finally:
        raw.close()
        t.close()


# -- multicast ----------------------------------------------------------------------------


async def test_multicast_on_loopback(reads: str) -> None:
    port = free_udp_port()
    group = f"239.{random.randrange(1, 254)}.{random.randrange(1, 254)}.{random.randrange(1, 254)}"
    peers = parse_peers(f"{group}:{port}")
    ta = UdpTransport(peers, bind=("127.0.0.1", 0))
    tb = UdpTransport(peers, bind=("127.0.0.1", 0))
    await ta.start()
    await tb.start()
    a: list[bytes] = []
    b: list[bytes] = []
    try:
        ta.send(b"from-a")
        tb.send(b"from-b")
        await drain_until({ta: a, tb: b}, lambda: read(ta) == 2 and read(tb) == 2)
        assert a == [b"from-b"] and b == [b"from-a"]
        assert ta.counters.own_ignored == 1 and tb.counters.own_ignored == 1
        assert ta.counters.senders == {tb.local_address} and tb.counters.senders == {ta.local_address}
    finally:
        ta.close()
        tb.close()


# -- unicast ------------------------------------------------------------------------------


async def test_unicast_list_skips_self_and_rejects_unknown_senders(reads: str) -> None:
    pa, pb = free_udp_port(), free_udp_port()
    peers = parse_peers(f"127.0.0.1:{pa},127.0.0.1:{pb}")
    ta = UdpTransport(peers, bind=("127.0.0.1", pa))
    tb = UdpTransport(peers, bind=("127.0.0.1", pb))
    await ta.start()
    await tb.start()
    got: list[bytes] = []
    try:
        ta.send(b"hello-b")
        await drain_until({tb: got}, lambda: b"hello-b" in got)
        assert ta.counters.datagrams_out == 1  # not sent to itself
        assert drained(ta) == [] and read(ta) == 0
        # a sender on a host outside the peer list is dropped
        stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        stranger.bind(("127.0.0.2", 0))
        try:
            stranger.sendto(b"who", ("127.0.0.1", pb))
            ta.send(b"again")
            await drain_until({tb: got}, lambda: b"again" in got)
            assert tb.counters.dropped_unknown_sender == 1
            assert got == [b"hello-b", b"again"]
            assert tb.counters.senders == {ta.local_address}
        finally:
            stranger.close()
    finally:
        ta.close()
        tb.close()


async def test_accept_from_networks(reads: str) -> None:
    port = free_udp_port()
    peers = parse_peers(f"127.255.255.255:{port}")
    t = UdpTransport(peers, bind=("127.0.0.1", 0), accept_from=["127.0.0.3/32"])
    await t.start()
    s1, s2 = broadcaster("127.0.0.3"), broadcaster("127.0.0.4")
    got: list[bytes] = []
    try:
        s2.sendto(b"no", ("127.255.255.255", port))
        s1.sendto(b"yes", ("127.255.255.255", port))
        t.send(b"own")  # our own echo: ignored as ours, not as a stranger
        await drain_until({t: got}, lambda: read(t) == 3)
        assert got == [b"yes"]
        assert t.counters.dropped_unknown_sender == 1 and t.counters.own_ignored == 1
        assert t.counters.senders == {s1.getsockname()}
    finally:
        s1.close()
        s2.close()
        t.close()


# -- both read paths ----------------------------------------------------------------------


@NO_RECVMMSG
async def test_both_read_paths_give_the_same_verdicts_and_counters(monkeypatch: pytest.MonkeyPatch) -> None:
    """The same datagrams, read by recvmmsg batches and by recvfrom calls, through one rule set."""
    if not recvmmsg.available():
        pytest.skip("no recvmmsg here")
    port = free_udp_port()
    peers = parse_peers(f"127.255.255.255:{port}")

    def transport() -> UdpTransport:
        return UdpTransport(peers, bind=("127.0.0.1", 0), max_datagram_bytes=200, accept_from=["127.0.0.1/32", "127.0.0.3/32"])

    batched = transport()
    monkeypatch.setattr(recvmmsg, "available", lambda: False)
    each = transport()
    assert batched._batch_reads and not each._batch_reads
    ts = (batched, each)
    for t in ts:
        await t.start()  # one port: both receive every datagram
    ok, stranger = broadcaster("127.0.0.3"), broadcaster("127.0.0.4")
    sent = [
        (ok, b"ok-1"),
        (ok, b"x" * 201),  # oversize
        (stranger, b"no"),  # unknown sender
        (stranger, b"y" * 300),  # oversize first: the first rule broken is counted
        (ok, b"ok-2"),
        (ok, b"z" * 5000),  # cut by the read, still oversize
        *[(ok, b"ok-%d" % i) for i in range(3, 12)],
    ]
    got: tuple[list[bytes], list[bytes]] = ([], [])
    try:
        for t in ts:
            t.send(b"hb")  # an own echo for each, and an accepted datagram (127.0.0.1) for the other
        for s, data in sent:
            s.sendto(data, ("127.255.255.255", port))
        total = 2 + len(sent)
        # batches of 4 split the refusals among them
        await drain_until(dict(zip(ts, got, strict=True)), lambda: all(read(t) == total for t in ts), size=4)
        # the other's heartbeat first (ours, beside it, is ignored), then what the raw sockets sent
        assert got[0] == got[1] == [b"hb", b"ok-1", b"ok-2", *[b"ok-%d" % i for i in range(3, 12)]]
        counts = [{k: v for k, v in t.counters.as_dict().items() if k != "receive_calls"} for t in ts]
        assert counts[0] == counts[1]
        expected = {"datagrams_in": 12, "own_ignored": 1, "dropped_oversize": 3, "dropped_unknown_sender": 1,
                    "dropped": 4, "datagrams_out": 1, "sender_addresses": 2, "receive_errors": 0}
        assert {k: counts[0][k] for k in expected} == expected
        assert batched.counters.receive_calls < each.counters.receive_calls
    finally:
        ok.close()
        stranger.close()
        for t in ts:
            t.close()


# -- reading when asked -------------------------------------------------------------------


@pytest.mark.parametrize("peers_of", [
    lambda port, other: f"127.255.255.255:{port}",
    lambda port, other: f"239.77.1.{random.randint(1, 250)}:{port}",
    lambda port, other: f"127.0.0.1:{port},127.0.0.1:{other}",
], ids=["broadcast", "multicast", "unicast"])
async def test_datagrams_are_read_only_when_drained(peers_of: Callable[[int, int], str], reads: str) -> None:
    port, other = free_udp_port(), free_udp_port()
    peers = parse_peers(peers_of(port, other))
    unicast = peers.mode == "unicast"
    t = UdpTransport(peers, bind=("127.0.0.1", port if unicast else 0))
    sender = UdpTransport(peers, bind=("127.0.0.1", other if unicast else 0))
    await t.start()
    await sender.start()
    try:
        for i in range(50):
            sender.send(f"hb-{i}".encode())
        t.send(b"from-t")
        await wait_for(lambda: drained(sender) == [b"from-t"])
        await readable(t)
        for _ in range(20):  # loop iterations in which an event-driven reader would have run
            await asyncio.sleep(0)
        assert read(t) == 0 and t.counters.receive_calls == 0  # nothing is read behind the owner's back
        first = drained(t, limit=20)  # at most 20 read, own echoes among them
        assert read(t) == 20 and len(first) == 20 - t.counters.own_ignored
        batches = []
        for batch in t.drain_batches(8, limit=24):  # 24 more read, in lists of what each 8 reads kept
            batches.append([bytes(d) for d in batch])  # a list is valid until the next is read
            assert read(t) == 20 + 8 * len(batches)
        assert len(batches) == 3 and all(1 <= len(b) <= 8 for b in batches)
        got = first + [d for b in batches for d in b] + drained(t)
        # own datagrams looping back (broadcast, multicast) are read and ignored, the rest arrive in order
        assert got == [f"hb-{i}".encode() for i in range(50)]
        assert t.counters.own_ignored == (0 if unicast else 1)
        assert drained(t) == []
        assert t.counters.datagrams_in == 50
        assert t.counters.senders == {sender.local_address}  # not our own address
        calls = t.counters.receive_calls  # 50 heartbeats and our echo, read in batches or one by one
        assert calls < 15 if reads == "recvmmsg" else calls >= 50
    finally:
        t.close()
        sender.close()


async def test_close_stops_sending_and_reading(reads: str) -> None:
    port = free_udp_port()
    t = UdpTransport(parse_peers(f"127.255.255.255:{port}"), bind=("127.0.0.1", 0))
    await t.start()
    t.send(b"echo")
    await readable(t)
    t.close()
    t.send(b"late")
    assert t.counters.datagrams_out == 1
    assert drained(t) == [] and read(t) == 0  # closed: nothing to read, no error
    assert t.local_address is None


@NO_RECVMMSG
async def test_reads_one_at_a_time_where_recvmmsg_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    """A seccomp filter or an old kernel can refuse recvmmsg itself: nothing is lost."""
    if not recvmmsg.available():
        pytest.skip("no recvmmsg here")
    refusals = []

    def refuse(self: recvmmsg.BatchReader, sock: socket.socket, most: int) -> int:
        refusals.append(most)
        raise recvmmsg.Unsupported(1, "recvmmsg: EPERM")

    monkeypatch.setattr(recvmmsg.BatchReader, "read", refuse)
    port = free_udp_port()
    t = UdpTransport(parse_peers(f"127.255.255.255:{port}"), bind=("127.0.0.1", 0))
    await t.start()
    raw = broadcaster()
    got: list[bytes] = []
    try:
        for i in range(5):
            raw.sendto(b"hb-%d" % i, ("127.255.255.255", port))
        await drain_until({t: got}, lambda: len(got) == 5)
        assert got == [b"hb-%d" % i for i in range(5)]
        assert len(refusals) == 1  # asked once, then not again
    finally:
        raw.close()
        t.close()
