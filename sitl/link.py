"""A vehicle's MAVLink link: TCP and UDP endpoints, injected faults, and its .tlog.

All of a vehicle's endpoints share one fault setting, as if they went through the same
radio: messages are lost one by one with probability ``loss``, queued for ``latency_s``
(wall seconds, first in first out), or dropped entirely while ``cut``. Faults act in
both directions, so a cut link stops telemetry and commands alike.
"""
from __future__ import annotations

import asyncio
import logging
import random
import struct
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Generic, TypeVar, cast

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl.vehicle import Vehicle

log = logging.getLogger("sitl.link")
UDP_PAYLOAD_MAX = 1400  # keep datagrams under a typical MTU
TCP_BACKLOG_MAX = 512 * 1024  # a client that stops reading loses telemetry rather than our memory
UDP_PEERS_MAX = 8
_Item = TypeVar("_Item")


@dataclass
class Faults:
    latency_s: float = 0.0
    loss: float = 0.0
    cut: bool = False

    @property
    def any(self) -> bool:
        return self.cut or self.loss > 0.0 or self.latency_s > 0.0

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


class TlogWriter:
    """pymavlink's .tlog: each packet prefixed by its 8-byte big-endian UTC µs timestamp."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._file = open(path, "wb")  # noqa: SIM115 - kept open for the run, closed in close()

    def write(self, t_us: int, packet: bytes) -> None:
        self._file.write(struct.pack(">Q", t_us) + packet)

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        self._file.close()


class DelayLine(Generic[_Item]):
    """First-in first-out queue that releases each item ``latency`` seconds after it entered."""

    def __init__(self, loop: asyncio.AbstractEventLoop, release: Callable[[_Item], None]) -> None:
        self._loop = loop
        self._release = release
        self._queue: deque[tuple[float, _Item]] = deque()
        self._timer: asyncio.TimerHandle | None = None

    def push(self, item: _Item, latency: float) -> None:
        self._queue.append((self._loop.time() + latency, item))
        if self._timer is None:
            self._timer = self._loop.call_at(self._queue[0][0], self._drain)

    def _drain(self) -> None:
        self._timer = None
        now = self._loop.time()
        while self._queue and self._queue[0][0] <= now:
            self._release(self._queue.popleft()[1])
        if self._queue:
            self._timer = self._loop.call_at(self._queue[0][0], self._drain)

    def clear(self) -> None:
        self._queue.clear()
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None


class VehicleLink:
    """Moves bytes between one vehicle and its clients, through the fault model."""

    def __init__(self, vehicle: Vehicle, loop: asyncio.AbstractEventLoop, rng: random.Random,
                 gps_us: Callable[[], int], sim_now: Callable[[], float], tlog: TlogWriter | None = None) -> None:
        self.vehicle = vehicle
        self.loop = loop
        self.rng = rng
        self.gps_us = gps_us
        self.sim_now = sim_now
        self.tlog = tlog
        self.faults = Faults()
        self.tcp_clients: set[asyncio.Transport] = set()
        self.udp: asyncio.DatagramTransport | None = None
        self.udp_peers: list[tuple[str, int]] = []
        self.udp_heard_at: float | None = None
        self.parsers: dict[object, mavlink.MAVLink] = {}
        self.garbled_bytes = 0
        self.signing_key: bytes | None = None  # MAVLink 2 signing: commands must carry a good signature
        self.signature_rejected = 0
        self._rejected_logged_at = -1e9  # wall-clock seconds: one log line a second at most
        self._streams: dict = {}  # signing timestamps per (link, system, component), shared by every client
        self.rx_messages = 0
        self.tx_messages = 0
        self.dropped = 0
        self.tcp_port: int | None = None
        self.udp_local: tuple[str, int] | None = None
        self._out_delay = DelayLine(loop, self._deliver)
        self._in_delay = DelayLine(loop, self._accept)

    # ----------------------------------------------------------------- faults

    def set_faults(self, latency_s: float | None = None, loss: float | None = None, cut: bool | None = None,
                   restore: bool = False) -> Faults:
        """Change the faults in force; ``restore`` clears all of them first."""
        if restore:
            self.faults = Faults()
            self._out_delay.clear()
            self._in_delay.clear()
        if latency_s is not None:
            self.faults.latency_s = float(latency_s)
        if loss is not None:
            self.faults.loss = float(loss)
        if cut is not None:
            self.faults.cut = bool(cut)
        return self.faults

    def _passes(self) -> bool:
        f = self.faults
        if f.cut:
            return False
        return not (f.loss > 0.0 and self.rng.random() < f.loss)

    # ----------------------------------------------------------------- outgoing

    def flush(self) -> None:
        """Pack what the vehicle queued and send it through the faults to every client."""
        outbox = self.vehicle.outbox
        if not outbox:
            return
        mav = self.vehicle.mav
        packets = []
        t_us = self.gps_us() if self.tlog else 0
        for msg in outbox:
            try:
                packet = msg.pack(mav)
            except (struct.error, ValueError, TypeError) as exc:  # a field out of range: skip the message
                log.error("vehicle %d: cannot pack %s: %s", self.vehicle.sysid, msg.get_type(), exc)
                continue
            mav.seq = (mav.seq + 1) % 256
            if self.tlog:
                self.tlog.write(t_us, packet)
            if not self.faults.any or self._passes():
                packets.append(packet)
            else:
                self.dropped += 1
        outbox.clear()
        self.tx_messages += len(packets)
        if not packets:
            return
        if self.faults.latency_s > 0.0:
            self._out_delay.push(packets, self.faults.latency_s)
        else:
            self._deliver(packets)

    def _deliver(self, packets: list[bytes]) -> None:
        if self.faults.cut:
            return
        if self.tcp_clients:
            data = b"".join(packets)
            for transport in list(self.tcp_clients):
                if transport.get_write_buffer_size() < TCP_BACKLOG_MAX:
                    transport.write(data)
        if self.udp is not None and self.udp_peers:
            for datagram in _datagrams(packets):
                for peer in self.udp_peers:
                    self.udp.sendto(datagram, peer)

    # ----------------------------------------------------------------- incoming

    def receive(self, key: object, data: bytes) -> None:
        """Bytes from one client (a TCP connection or a UDP address): decode, fault, deliver."""
        parser = self.parsers.get(key)
        if parser is None:
            parser = self.parsers[key] = _parser(self.signing_key, self._streams)
        try:
            messages = parser.parse_buffer(data) or []
        except Exception as exc:
            log.warning("vehicle %d: undecodable input (%s), parser reset", self.vehicle.sysid, exc)
            self.garbled_bytes += len(data)
            self.parsers[key] = _parser(self.signing_key, self._streams)
            return
        for msg in messages:
            if msg.get_type() == "BAD_DATA":
                if self.signing_key is not None and getattr(msg, "reason", "") == "Invalid signature":
                    self._reject(key)
                else:
                    self.garbled_bytes += len(msg.data)
            elif self.signing_key is not None and not msg.get_signed():
                self._reject(key)  # unsigned, or an unknown message ID, which pymavlink passes unchecked
            elif self.faults.any:
                if not self._passes():
                    self.dropped += 1
                elif self.faults.latency_s > 0.0:
                    self._in_delay.push(msg, self.faults.latency_s)
                else:
                    self._accept(msg)
            else:
                self._accept(msg)


    def _reject(self, source: object) -> None:
        """A frame without a good signature: counted, and logged at most once a second, so an
        attack on the vehicle port shows in the log without flooding it."""
        self.signature_rejected += 1
        now = time.monotonic()
        if now - self._rejected_logged_at >= 1.0:
            self._rejected_logged_at = now
            log.warning("vehicle %d: frame without a good signature refused (from %s; %d so far)",
                        self.vehicle.sysid, source, self.signature_rejected)
    def _accept(self, msg: mavlink.MAVLink_message) -> None:
        if self.faults.cut:
            return
        self.rx_messages += 1
        if self.tlog:
            self.tlog.write(self.gps_us(), bytes(msg.get_msgbuf()))
        try:
            self.vehicle.handle(msg, self.sim_now())
        except Exception:
            log.exception("vehicle %d: error handling %s", self.vehicle.sysid, msg.get_type())
        self.flush()

    def forget(self, key: object) -> None:
        self.parsers.pop(key, None)

    def note_udp_peer(self, addr: tuple[str, int]) -> None:
        """Reply to whoever sent, as ArduPilot's UDP ports do."""
        self.udp_heard_at = self.loop.time()
        if addr not in self.udp_peers:
            if len(self.udp_peers) >= UDP_PEERS_MAX:
                self.udp_peers.pop(1 if len(self.udp_peers) > 1 else 0)
            self.udp_peers.append(addr)

    def client_connected(self) -> bool:
        recent_udp = self.udp_heard_at is not None and self.loop.time() - self.udp_heard_at < 5.0
        return bool(self.tcp_clients) or recent_udp

    def status(self) -> dict[str, object]:
        return {
            **self.vehicle.status(),
            "faults": self.faults.to_dict(),
            "garbled_bytes": self.garbled_bytes,
            "signing": self.signing_key is not None,
            "signature_rejected": self.signature_rejected,
            "rx_messages": self.rx_messages,
            "tx_messages": self.tx_messages,
            "dropped": self.dropped,
            "client_connected": self.client_connected(),
            "tcp_clients": len(self.tcp_clients),
            "tcp_port": self.tcp_port,
            "udp_local": list(self.udp_local) if self.udp_local else None,
            "udp_peers": [list(p) for p in self.udp_peers],
        }


def _parser(signing_key: bytes | None = None, streams: dict | None = None) -> mavlink.MAVLink:
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True  # bad bytes come back as BAD_DATA, which we count
    if signing_key is not None:
        from mavkit.signing import enable_mavlink_signing
        enable_mavlink_signing(parser, signing_key, sign_outgoing=False)
        if streams is not None:  # a replay over a new connection meets the same timestamps
            parser.signing.stream_timestamps = streams
    return parser


def _datagrams(packets: list[bytes]) -> list[bytes]:
    """Group whole packets into datagrams of at most UDP_PAYLOAD_MAX bytes."""
    out: list[bytes] = []
    batch: list[bytes] = []
    size = 0
    for packet in packets:
        if batch and size + len(packet) > UDP_PAYLOAD_MAX:
            out.append(b"".join(batch))
            batch, size = [], 0
        batch.append(packet)
        size += len(packet)
    if batch:
        out.append(b"".join(batch))
    return out


class TcpClient(asyncio.Protocol):
    """One TCP client of a vehicle."""

    def __init__(self, link: VehicleLink) -> None:
        self.link = link
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        # a stream server hands its protocol a stream transport (uvloop's is no asyncio.Transport subclass)
        self.transport = cast(asyncio.Transport, transport)
        self.link.tcp_clients.add(self.transport)
        banner = self.link.vehicle.banner()
        if banner:
            self.transport.write(banner)  # ArduPilot SITL's console text on its first MAVLink port
        log.info("vehicle %d: TCP client %s connected", self.link.vehicle.sysid, transport.get_extra_info("peername"))

    def data_received(self, data: bytes) -> None:
        self.link.receive(self, data)

    def connection_lost(self, exc: Exception | None) -> None:
        if self.transport is not None:
            self.link.tcp_clients.discard(self.transport)
        self.link.forget(self)
        log.info("vehicle %d: TCP client disconnected", self.link.vehicle.sysid)


class UdpEndpoint(asyncio.DatagramProtocol):
    """The vehicle's UDP socket: streams to the configured peer, answers whoever writes."""

    def __init__(self, link: VehicleLink) -> None:
        self.link = link

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        addr = (addr[0], addr[1])
        self.link.note_udp_peer(addr)
        self.link.receive(addr, data)

    def error_received(self, exc: Exception) -> None:
        pass  # nobody listening on the stream port yet: normal for a UDP telemetry stream
