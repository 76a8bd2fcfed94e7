"""BatchReader: recvmmsg over a real loopback socket."""
from __future__ import annotations

import socket
from collections.abc import Iterator

import pytest

from agent.transport import recvmmsg

pytestmark = [
    pytest.mark.integration,
    pytest.mark.skipif(not recvmmsg.available(), reason="no recvmmsg here"),
    pytest.mark.allow_skip("recvmmsg is Linux-only"),
]


@pytest.fixture
def pair() -> Iterator[tuple[socket.socket, list[socket.socket]]]:
    """A non-blocking receiver on 127.0.0.1 and two senders on different loopback hosts."""
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    tx = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    tx[0].bind(("127.0.0.1", 0))
    tx[1].bind(("127.0.0.2", 0))
    yield rx, tx
    for s in (rx, *tx):
        s.close()


def test_one_call_reads_what_is_queued_as_recvfrom_would(pair: tuple[socket.socket, list[socket.socket]]) -> None:
    rx, tx = pair
    sent = [(tx[i % 2], bytes([65 + i]) * (10 * i + 1)) for i in range(6)]
    for s, data in sent:
        s.sendto(data, rx.getsockname())
    reader = recvmmsg.BatchReader(capacity=8, size=40)  # datagrams over 40 bytes are cut, as recvfrom(40) cuts them
    assert reader.read(rx, 8) == 6
    lengths = reader.lengths(6)
    assert lengths == [min(len(d), 40) for _, d in sent]
    assert [bytes(v) for v in reader.datagrams(lengths)] == [d[:40] for _, d in sent]
    names = reader.names(6)
    assert [recvmmsg.sender(names, i) for i in range(6)] == [s.getsockname() for s, _ in sent]
    assert recvmmsg.distinct_senders(names) == {(recvmmsg.sockaddr_in(*s.getsockname()) + bytes(8),) for s in tx}
    assert reader.read(rx, 8) == 0  # nothing left: no error, nothing read


def test_a_read_takes_at_most_what_it_is_asked_and_the_rest_waits(pair: tuple[socket.socket, list[socket.socket]]) -> None:
    rx, tx = pair
    for i in range(11):
        tx[0].sendto(b"%d" % i, rx.getsockname())
    reader = recvmmsg.BatchReader(capacity=4, size=16)
    got = []
    for want in (3, 4, 4, 4):  # the last asks for more than is left
        n = reader.read(rx, want)
        got += [bytes(v) for v in reader.datagrams(reader.lengths(n))]
    assert got == [b"%d" % i for i in range(11)]
