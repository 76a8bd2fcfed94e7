"""Heartbeat transport: real UDP sockets for broadcast, multicast or a unicast peer list.

The transport moves opaque datagrams. It never decodes a heartbeat (the core does); it only
drops what is certainly not for the core and counts it:

* our own datagrams coming back (broadcast and multicast loop back to the sender),
* datagrams larger than the heartbeat budget,
* datagrams from a sender outside the accepted set (in unicast mode: the peer hosts).

Addressing modes (``--peers``):

``A.B.C.255:PORT`` or ``255.255.255.255:PORT``
    broadcast. A receive socket bound to ``(broadcast address, PORT)`` with SO_REUSEPORT, so
    several agents on one host share the port; a separate send socket with SO_BROADCAST bound
    to ``(bind host, ephemeral port)``, whose address identifies our own datagrams.
``224.0.0.0/4:PORT`` (e.g. ``239.1.2.3:47000``)
    multicast. The receive socket joins the group on the bind host's interface; the send
    socket sends on that interface with loopback enabled and TTL 1.
``HOST:PORT,HOST:PORT,...``
    unicast list (a static peer list or a radio-medium relay). One socket bound to
    ``--bind HOST:PORT`` both receives and sends; a datagram is sent to every peer except
    ourselves.

Receiving is event-driven (a callback per datagram, from the event loop) or, with
``polled=True``, left to the owner: ``drain()`` reads everything queued in the kernel
since the last call and returns the accepted datagrams (``drain_batches()`` the same in
bounded lists). The daemon polls on the ticks that fuse, because the core decides only in
ticks: no wake-up per datagram. The receive buffer then holds what arrives between two
fusions; it is grown to RECEIVE_BUFFER_BYTES, and overflows are counted (``kernel_drops``).
On Linux a polled read takes a whole batch with one recvmmsg call (``agent.recvmmsg``),
elsewhere, or where the system refuses that call, one recvfrom per datagram; the same
datagrams are dropped and counted either way.
"""
from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import os
import socket
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, TypeVar

from agent.transport import recvmmsg
from agent.transport.addresses import Address, PeerSpec

MAX_UDP_PAYLOAD = 65507
# A swarm of 100 relaying full tables delivers ~800 datagrams per 0.5 s period; the kernel
# default (~208 KiB) overflows on bursts, so ask for more (capped by net.core.rmem_max).
RECEIVE_BUFFER_BYTES = 4 * 1024 * 1024
_T = TypeVar("_T")


MAX_DRAIN_DATAGRAMS = 4096  # read per drain() at most: a flood must not stall the tick
READ_BATCH = 128  # datagrams per batch of drain()
MAX_BATCH_READ = 1024  # larger batches are read one recvfrom at a time
MAX_SENDERS_COUNTED = 4096  # distinct sender addresses kept for the counters


def _grow_receive_buffer(sock: socket.socket) -> None:
    # SO_RCVBUFFORCE passes net.core.rmem_max where the process may (CAP_NET_ADMIN)
    for opt in (getattr(socket, "SO_RCVBUFFORCE", None), socket.SO_RCVBUF):
        if opt is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, RECEIVE_BUFFER_BYTES)
            return
        except OSError:
            continue


@dataclass
class TransportCounters:
    datagrams_in: int = 0
    datagrams_out: int = 0
    bytes_in: int = 0
    bytes_out: int = 0
    own_ignored: int = 0
    dropped_oversize: int = 0
    dropped_unknown_sender: int = 0
    dropped_malformed: int = 0  # raised by the consumer (the core rejected it with an exception)
    send_errors: int = 0
    receive_errors: int = 0
    receive_calls: int = 0  # polled reads: system calls made (one recvmmsg reads a batch)
    kernel_drops: int = 0  # receive-queue overflows of our sockets (/proc/net/udp), -1 if unknown
    senders: set[Address] = field(default_factory=set)

    def as_dict(self) -> dict[str, Any]:
        return {
            "datagrams_in": self.datagrams_in,
            "datagrams_out": self.datagrams_out,
            "bytes_in": self.bytes_in,
            "bytes_out": self.bytes_out,
            "own_ignored": self.own_ignored,
            "dropped_oversize": self.dropped_oversize,
            "dropped_unknown_sender": self.dropped_unknown_sender,
            "dropped_malformed": self.dropped_malformed,
            "dropped": self.dropped_oversize + self.dropped_unknown_sender + self.dropped_malformed,
            "send_errors": self.send_errors,
            "receive_errors": self.receive_errors,
            "receive_calls": self.receive_calls,
            "kernel_drops": self.kernel_drops,
            "sender_addresses": len(self.senders),
        }


class _Proto(asyncio.DatagramProtocol):
    def __init__(self, owner: UdpTransport) -> None:
        self.owner = owner

    def datagram_received(self, data: bytes, addr: tuple[Any, ...]) -> None:
        self.owner._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        # ICMP errors (e.g. port unreachable for a unicast peer that is down): counted, not fatal.
        self.owner.counters.receive_errors += 1


class UdpTransport:
    """Sends heartbeat datagrams to the peers and hands accepted ones over.

    Event-driven, ``on_datagram(data, (host, port))`` is called synchronously from the event
    loop; if it raises, the datagram is counted as malformed and the transport keeps running.
    Polled, ``drain()`` returns them and ``on_datagram`` is not used (it may be None).
    """

    def __init__(
        self,
        peers: PeerSpec,
        on_datagram: Callable[[bytes, Address], None] | None,
        *,
        bind: Address | None = None,
        max_datagram_bytes: int = 1400,
        accept_from: list[str] | None = None,
        multicast_ttl: int = 1,
        polled: bool = False,
    ) -> None:
        self.peers = peers
        self.on_datagram = on_datagram
        self.bind_host, self.bind_port = bind if bind is not None else ("0.0.0.0", 0)
        self.max_datagram_bytes = max_datagram_bytes
        self.multicast_ttl = multicast_ttl
        self.counters = TransportCounters()
        self.sending = True
        self._accept_nets = [ipaddress.IPv4Network(a, strict=False) for a in (accept_from or [])]
        self._peer_hosts = {h for h, _ in peers.addresses}
        # whether a sender's host is checked: against --accept-from, or the unicast peers
        self._vets_senders = bool(self._accept_nets) or peers.mode == "unicast"
        self.polled = polled
        self._rx: asyncio.DatagramTransport | None = None
        self._tx: asyncio.DatagramTransport | None = None
        self._rx_sock: socket.socket | None = None
        self._tx_sock: socket.socket | None = None
        self._own_port: int | None = None
        self._own_hosts: set[str] = set()
        self._own_names: set[bytes] = set()  # our send address as the kernel writes a sender's
        self._batch_reads = recvmmsg.available()
        self._reader: recvmmsg.BatchReader | None = None
        self._senders_seen: set[tuple[bytes]] = set()
        self.on_error: Callable[[str, Exception], None] | None = None

    # -- set-up ------------------------------------------------------------------------

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        mode = self.peers.mode
        if mode == "unicast":
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind((self.bind_host, self.bind_port))
            _grow_receive_buffer(sock)
            sock.setblocking(False)
            self._rx_sock = self._tx_sock = sock
            if not self.polled:
                self._rx, _ = await loop.create_datagram_endpoint(lambda: _Proto(self), sock=sock)
                self._tx = self._rx
        else:
            group, port = self.peers.addresses[0]
            rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            if mode == "broadcast":
                rx.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
            # Bound to the group/broadcast address: only datagrams to it are received.
            rx.bind((group, port))
            if mode == "multicast":
                iface = self.bind_host if self.bind_host != "0.0.0.0" else "0.0.0.0"
                mreq = struct.pack("4s4s", socket.inet_aton(group), socket.inet_aton(iface))
                rx.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
            _grow_receive_buffer(rx)
            rx.setblocking(False)

            tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            if mode == "broadcast":
                tx.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
            else:
                tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, self.multicast_ttl)
                tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
                if self.bind_host != "0.0.0.0":
                    tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(self.bind_host))
            tx.bind((self.bind_host, self.bind_port if self.bind_port != port else 0))
            tx.setblocking(False)
            self._rx_sock, self._tx_sock = rx, tx
            if not self.polled:
                try:
                    self._rx, _ = await loop.create_datagram_endpoint(lambda: _Proto(self), sock=rx)
                    self._tx, _ = await loop.create_datagram_endpoint(lambda: _Proto(self), sock=tx)
                except BaseException:
                    rx.close()
                    tx.close()
                    self._rx_sock = self._tx_sock = None
                    raise
        host, port = self._tx_sock.getsockname()[:2]
        self._own_port = port
        self._own_hosts = {host} if host != "0.0.0.0" else _local_ipv4_addresses()
        self._own_names = {recvmmsg.sockaddr_in(h, port) for h in self._own_hosts}

    @property
    def local_address(self) -> Address | None:
        """Address our datagrams are sent from."""
        if self._tx_sock is None:
            return None
        host, port = self._tx_sock.getsockname()[:2]
        return (host, port)

    @property
    def receive_address(self) -> Address | None:
        if self._rx_sock is None:
            return None
        host, port = self._rx_sock.getsockname()[:2]
        return (host, port)

    def refresh_kernel_drops(self) -> int:
        """Datagrams the kernel dropped because our receive queue was full (Linux /proc/net/udp)."""
        inodes = set()
        for sock in self._sockets():
            with contextlib.suppress(OSError):
                inodes.add(str(os.fstat(sock.fileno()).st_ino))
        total = 0
        try:
            with open("/proc/net/udp", encoding="ascii") as f:
                next(f)
                for line in f:
                    cols = line.split()
                    if len(cols) >= 13 and cols[9] in inodes:
                        total += int(cols[12])
        except (OSError, ValueError, StopIteration):
            total = -1
        self.counters.kernel_drops = total
        return total

    def _sockets(self) -> list[socket.socket]:
        """The open sockets, each once (unicast mode receives and sends on one)."""
        return _distinct(self._rx_sock, self._tx_sock)

    def close(self) -> None:
        self.sending = False
        # an event-driven endpoint closes its socket; a polled one is ours to close
        for closable in _distinct(self._rx, self._tx) if not self.polled else self._sockets():
            closable.close()
        self._rx = self._tx = None
        self._rx_sock = self._tx_sock = None

    def drain(self, limit: int = MAX_DRAIN_DATAGRAMS) -> list[bytes]:
        """Polled mode: read what the kernel has queued (at most ``limit`` datagrams) and
        return the accepted ones, in order. Rejected ones are counted as they are read."""
        return [bytes(d) for batch in self.drain_batches(READ_BATCH, limit) for d in batch]

    def drain_batches(self, size: int, limit: int = MAX_DRAIN_DATAGRAMS) -> Iterator[list[bytes | memoryview]]:
        """``drain``, handed over in lists of what each ``size`` datagrams read accepted.

        Each list is read only when the owner asks for the next, and its datagrams may be
        views into a buffer that the next read reuses: the owner fuses (or copies) a list
        before it asks for the next. So only one list of datagrams is alive at a time,
        whatever queued since the last drain.
        """
        if not self.polled:
            return
        # one byte over the limit is enough to see a datagram is oversize (the kernel cuts
        # the rest), and a read buffer of 64 KiB per datagram is most of a read's own cost
        bufsize = min(self.max_datagram_bytes + 1, MAX_UDP_PAYLOAD)
        left = limit
        for sock in self._sockets():
            while left > 0:
                most = min(size, left)
                read, kept = self._read_batch(sock, most, bufsize)
                left -= read
                if kept:
                    yield kept
                if read < most:
                    break  # the socket is empty

    def _read_batch(self, sock: socket.socket, most: int, bufsize: int) -> tuple[int, list]:
        """Read up to ``most`` datagrams: how many were read and the accepted ones."""
        if self._batch_reads and most <= MAX_BATCH_READ:
            try:
                return self._read_many(sock, most, bufsize)
            except recvmmsg.Unsupported:
                self._batch_reads = False  # from now on one recvfrom per datagram
        return self._read_each(sock, most, bufsize)

    def _read_each(self, sock: socket.socket, most: int, bufsize: int) -> tuple[int, list[bytes]]:
        kept: list[bytes] = []
        read, errors = 0, 0
        while read < most and errors < most:
            self.counters.receive_calls += 1
            try:
                data, addr = sock.recvfrom(bufsize)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. an ICMP error queued on the socket: counted, not fatal
                self.counters.receive_errors += 1
                errors += 1
                continue
            read += 1
            if self._admit(data, addr):
                kept.append(data)
        return read, kept

    def _read_many(self, sock: socket.socket, most: int, bufsize: int) -> tuple[int, list[memoryview]]:
        """One recvmmsg call, ``_admit``'s rules applied to the whole batch at once."""
        reader = self._reader
        if reader is None or reader.capacity < most or reader.size != bufsize:
            reader = self._reader = recvmmsg.BatchReader(max(most, READ_BATCH), bufsize)
        got = 0
        for _ in range(most):  # each call reports and clears one queued socket error
            self.counters.receive_calls += 1
            try:
                got = reader.read(sock, most)
                break
            except recvmmsg.Unsupported:
                raise
            except OSError:
                self.counters.receive_errors += 1
        if not got:
            return 0, []
        lengths, names = reader.lengths(got), reader.names(got)
        refused = self._refused(lengths, names)
        kept = reader.datagrams(lengths)
        if refused:
            keep = [i for i in range(got) if i not in refused]
            kept, lengths = [kept[i] for i in keep], [lengths[i] for i in keep]
            names = b"".join([names[i * recvmmsg.SOCKADDR_IN_LEN : (i + 1) * recvmmsg.SOCKADDR_IN_LEN] for i in keep])
        self.counters.datagrams_in += len(kept)
        self.counters.bytes_in += sum(lengths)
        self._count_senders(names)
        return got, kept

    def _refused(self, lengths: list[int], names: bytes) -> set[int]:
        """Which datagrams of a batch ``_admit`` would refuse, counted: searched for in the
        batch's bytes, as they are rare (our own echoes: one in N)."""
        c, refused = self.counters, set()
        for own in self._own_names:
            at = names.find(own)
            while at >= 0:
                if at % recvmmsg.SOCKADDR_IN_LEN == 0:
                    refused.add(at // recvmmsg.SOCKADDR_IN_LEN)
                    c.own_ignored += 1
                at = names.find(own, at + 1)
        if max(lengths) > self.max_datagram_bytes:
            for i, n in enumerate(lengths):
                if n > self.max_datagram_bytes and i not in refused:
                    refused.add(i)
                    c.dropped_oversize += 1
        if self._vets_senders:
            for i in range(len(lengths)):
                if i not in refused and not self._accepted_sender(recvmmsg.sender(names, i)[0]):
                    refused.add(i)
                    c.dropped_unknown_sender += 1
        return refused

    def _count_senders(self, names: bytes) -> None:
        if len(self.counters.senders) >= MAX_SENDERS_COUNTED:
            return
        for key in recvmmsg.distinct_senders(names) - self._senders_seen:
            self._senders_seen.add(key)
            if len(self.counters.senders) < MAX_SENDERS_COUNTED:
                self.counters.senders.add(recvmmsg.sender(key[0], 0))

    # -- data path ---------------------------------------------------------------------

    def send(self, data: bytes) -> None:
        """Send one datagram to the peers. Oversize datagrams are refused and counted."""
        if not self.sending or self._tx_sock is None:
            return
        if len(data) > self.max_datagram_bytes or len(data) > MAX_UDP_PAYLOAD:
            self.counters.send_errors += 1
            return
        own = self.local_address
        for addr in self.peers.addresses:
            if self.peers.mode == "unicast" and own is not None and self._is_own(addr):
                continue
            try:
                if self._tx is not None:
                    self._tx.sendto(data, addr)
                else:  # polled: straight to the non-blocking socket; a full buffer loses this one
                    self._tx_sock.sendto(data, addr)
            except OSError as exc:
                self.counters.send_errors += 1
                if self.on_error:
                    self.on_error("send", exc)
                continue
            self.counters.datagrams_out += 1
            self.counters.bytes_out += len(data)

    def _is_own(self, addr: Address) -> bool:
        return addr[1] == self._own_port and addr[0] in self._own_hosts

    def _accepted_sender(self, host: str) -> bool:
        if not self._vets_senders:
            return True
        if self._accept_nets:
            ip = ipaddress.IPv4Address(host)
            return any(ip in n for n in self._accept_nets)
        return host in self._peer_hosts

    def _admit(self, data: bytes, addr: tuple[Any, ...]) -> bool:
        """Whether a datagram read from the socket goes to the core; counts it either way."""
        c = self.counters
        if self._is_own(addr):
            c.own_ignored += 1
            return False
        n = len(data)
        if n > self.max_datagram_bytes:
            c.dropped_oversize += 1
            return False
        try:
            ok = self._accepted_sender(addr[0])
        except ValueError:
            ok = False
        if not ok:
            c.dropped_unknown_sender += 1
            return False
        c.datagrams_in += 1
        c.bytes_in += n
        if len(c.senders) < MAX_SENDERS_COUNTED:
            c.senders.add((addr[0], addr[1]))  # an IPv4 address, whatever the event loop handed over
        return True

    def _on_datagram(self, data: bytes, addr: tuple[Any, ...]) -> None:
        # only an event-driven transport, which has a consumer, installs the protocol calling this
        assert self.on_datagram is not None
        if not self._admit(data, addr):
            return
        try:
            self.on_datagram(data, (addr[0], addr[1]))
        except Exception:
            self.counters.dropped_malformed += 1


def _distinct(*items: _T | None) -> list[_T]:
    """The items that are not None, each object once, in order."""
    return list({id(x): x for x in items if x is not None}.values())


def _local_ipv4_addresses() -> set[str]:
    addrs = {"127.0.0.1"}
    try:
        for info in socket.getaddrinfo(socket.gethostname(), None, socket.AF_INET):
            addrs.add(str(info[4][0]))
    except OSError:
        pass
    return addrs
