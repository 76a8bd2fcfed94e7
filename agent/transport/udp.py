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

Receiving is left to the owner: ``drain_batches()`` reads what the kernel queued since the
last call and hands the accepted datagrams over in bounded lists. The daemon reads on the
ticks that fuse, because the core decides only in ticks: no wake-up per datagram. The
receive buffer then holds what arrives between two fusions; it is grown to
RECEIVE_BUFFER_BYTES, and overflows are counted (``kernel_drops``). On Linux a read takes a
whole batch with one recvmmsg call (``agent.transport.recvmmsg``), elsewhere, or where the
system refuses that call, one recvfrom per datagram. Either way a batch goes through the
same admission rules (``UdpTransport._admit``), so the same datagrams are dropped and counted.
"""
from __future__ import annotations

import contextlib
import ipaddress
import os
import socket
import struct
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any, TypeVar

from agent.transport import recvmmsg
from agent.transport.addresses import Address, PeerSpec

MAX_UDP_PAYLOAD = 65507
# A swarm of 100 relaying full tables delivers ~800 datagrams per 0.5 s period; the kernel
# default (~208 KiB) overflows on bursts, so ask for more (capped by net.core.rmem_max).
RECEIVE_BUFFER_BYTES = 4 * 1024 * 1024
_T = TypeVar("_T")
_D = TypeVar("_D", bytes, memoryview)


MAX_DRAIN_DATAGRAMS = 4096  # read per drain at most: a flood must not stall the tick
READ_BATCH = 128  # datagrams the batch reader holds at least
MAX_BATCH_READ = 1024  # larger batches are read one recvfrom at a time
_NAME_PAD = bytes(recvmmsg.SOCKADDR_IN_LEN - 8)  # sin_zero, after family, port and address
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
    send_errors: int = 0
    receive_errors: int = 0
    receive_calls: int = 0  # reads: system calls made (one recvmmsg reads a batch)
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
            "dropped": self.dropped_oversize + self.dropped_unknown_sender,
            "send_errors": self.send_errors,
            "receive_errors": self.receive_errors,
            "receive_calls": self.receive_calls,
            "kernel_drops": self.kernel_drops,
            "sender_addresses": len(self.senders),
        }


class UdpTransport:
    """Sends heartbeat datagrams to the peers; ``drain_batches()`` hands the accepted ones over."""

    def __init__(
        self,
        peers: PeerSpec,
        *,
        bind: Address | None = None,
        max_datagram_bytes: int = 1400,
        accept_from: list[str] | None = None,
        multicast_ttl: int = 1,
    ) -> None:
        self.peers = peers
        self.bind_host, self.bind_port = bind if bind is not None else ("0.0.0.0", 0)
        self.max_datagram_bytes = max_datagram_bytes
        self.multicast_ttl = multicast_ttl
        self.counters = TransportCounters()
        self.sending = True
        self._accept_nets = [ipaddress.IPv4Network(a, strict=False) for a in (accept_from or [])]
        self._peer_hosts = {h for h, _ in peers.addresses}
        # whether a sender's host is checked: against --accept-from, or the unicast peers
        self._vets_senders = bool(self._accept_nets) or peers.mode == "unicast"
        self._rx_sock: socket.socket | None = None
        self._tx_sock: socket.socket | None = None
        self._own_port: int | None = None
        self._own_hosts: set[str] = set()
        self._own_names: set[bytes] = set()  # our send address as the kernel writes a sender's
        self._batch_reads = recvmmsg.available()
        self._reader: recvmmsg.BatchReader | None = None
        self._senders_seen: set[tuple[bytes]] = set()
        self._vetted: set[tuple[bytes]] = set()  # sender names whose host was found accepted
        self.on_error: Callable[[str, Exception], None] | None = None

    # -- set-up ------------------------------------------------------------------------

    async def start(self) -> None:
        mode = self.peers.mode
        if mode == "unicast":
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind((self.bind_host, self.bind_port))
            _grow_receive_buffer(sock)
            sock.setblocking(False)
            self._rx_sock = self._tx_sock = sock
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
            try:
                if mode == "broadcast":
                    tx.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
                else:
                    tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, self.multicast_ttl)
                    tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
                    if self.bind_host != "0.0.0.0":
                        tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(self.bind_host))
                tx.bind((self.bind_host, self.bind_port if self.bind_port != port else 0))
                tx.setblocking(False)
            except BaseException:
                rx.close()
                tx.close()
                raise
            self._rx_sock, self._tx_sock = rx, tx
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
        for sock in self._sockets():
            sock.close()
        self._rx_sock = self._tx_sock = None

    def drain_batches(self, size: int, limit: int = MAX_DRAIN_DATAGRAMS) -> Iterator[list[bytes] | list[memoryview]]:
        """Read what the kernel has queued (at most ``limit`` datagrams) and hand the accepted
        ones over, in order, in lists of what each ``size`` datagrams read accepted. Refused
        ones are counted as they are read.

        Each list is read only when the owner asks for the next, and its datagrams may be
        views into a buffer that the next read reuses: the owner fuses (or copies) a list
        before it asks for the next. So only one list of datagrams is alive at a time,
        whatever queued since the last drain.
        """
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

    def _read_batch(self, sock: socket.socket, most: int, bufsize: int) -> tuple[int, list[bytes] | list[memoryview]]:
        """Read up to ``most`` datagrams: how many were read and the accepted ones."""
        if self._batch_reads and most <= MAX_BATCH_READ:
            try:
                return self._read_many(sock, most, bufsize)
            except recvmmsg.Unsupported:
                self._batch_reads = False  # from now on one recvfrom per datagram
        return self._read_each(sock, most, bufsize)

    def _read_each(self, sock: socket.socket, most: int, bufsize: int) -> tuple[int, list[bytes]]:
        """One recvfrom per datagram, up to ``most``, then ``_admit``'s rules on them as a batch
        (their senders written as recvmmsg writes them)."""
        datagrams: list[bytes] = []
        names: list[bytes] = []
        errors = 0
        while len(datagrams) < most and errors < most:
            self.counters.receive_calls += 1
            try:
                data, addr = sock.recvfrom(bufsize)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. an ICMP error queued on the socket: counted, not fatal
                self.counters.receive_errors += 1
                errors += 1
                continue
            datagrams.append(data)
            names.append(recvmmsg.sockaddr_in(addr[0], addr[1]) + _NAME_PAD)
        return len(datagrams), self._kept(datagrams, [len(d) for d in datagrams], b"".join(names))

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
        lengths = reader.lengths(got)
        return got, self._kept(reader.datagrams(lengths), lengths, reader.names(got))

    def _kept(self, datagrams: list[_D], lengths: list[int], names: bytes) -> list[_D]:
        """The datagrams of a batch that ``_admit`` accepts, in order."""
        if not datagrams:
            return datagrams
        refused = self._admit(lengths, names)
        return [d for i, d in enumerate(datagrams) if i not in refused] if refused else datagrams

    def _admit(self, lengths: list[int], names: bytes) -> set[int]:
        """The admission rules, for a batch of datagrams read together (their lengths, and
        their senders as struct sockaddr_in, SOCKADDR_IN_LEN bytes each): the positions of
        those refused. Every datagram is counted, refused or accepted, and refused for the
        first rule it breaks: our own (``own_ignored``), over the budget
        (``dropped_oversize``), from a host outside the accepted set (``dropped_unknown_sender``).

        Refusals are rare (our own echoes: one in N), so they are searched for in the batch as
        a whole, by sender name and longest length: a clean batch takes no Python step per
        datagram (where senders are vetted, one per sender not yet found accepted).
        """
        c, refused = self.counters, set[int]()
        c.own_ignored += _mark(refused, names, self._own_names)
        if max(lengths) > self.max_datagram_bytes:
            oversize = {i for i, n in enumerate(lengths) if n > self.max_datagram_bytes} - refused
            c.dropped_oversize += len(oversize)
            refused |= oversize
        senders = recvmmsg.distinct_senders(names)
        if self._vets_senders:
            strangers = [key for (key,) in senders - self._vetted if not self._vet(key)]
            if strangers:
                c.dropped_unknown_sender += _mark(refused, names, strangers)
        if refused:
            kept = [i for i in range(len(lengths)) if i not in refused]
            lengths = [lengths[i] for i in kept]
            size = recvmmsg.SOCKADDR_IN_LEN
            senders = recvmmsg.distinct_senders(b"".join([names[i * size : (i + 1) * size] for i in kept]))
        c.datagrams_in += len(lengths)
        c.bytes_in += sum(lengths)
        self._count_senders(senders)
        return refused

    def _vet(self, name: bytes) -> bool:
        """Whether a sender (a struct sockaddr_in) is on an accepted host; accepted ones are
        remembered, up to MAX_SENDERS_COUNTED of them."""
        ok = self._accepted_sender(recvmmsg.sender(name, 0)[0])
        if ok and len(self._vetted) < MAX_SENDERS_COUNTED:
            self._vetted.add((name,))
        return ok

    def _count_senders(self, senders: set[tuple[bytes]]) -> None:
        if len(self.counters.senders) >= MAX_SENDERS_COUNTED:
            return
        for key in senders - self._senders_seen:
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
            try:  # straight to the non-blocking socket: a full buffer loses this one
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
        """Whether a sender's host is accepted: in --accept-from, else a unicast peer host."""
        if self._accept_nets:
            ip = ipaddress.IPv4Address(host)
            return any(ip in n for n in self._accept_nets)
        return host in self._peer_hosts


def _mark(refused: set[int], names: bytes, needles: Iterable[bytes]) -> int:
    """Add to ``refused`` the datagrams whose sender name (SOCKADDR_IN_LEN bytes each in
    ``names``) starts with one of ``needles``; how many were added (not refused before)."""
    size, before = recvmmsg.SOCKADDR_IN_LEN, len(refused)
    for needle in needles:
        at = names.find(needle)
        while at >= 0:
            if at % size == 0:
                refused.add(at // size)
            at = names.find(needle, at + 1)
    return len(refused) - before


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
