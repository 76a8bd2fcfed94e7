"""Byte transports to the autopilot: UDP, TCP and serial, on the asyncio event loop.

A link moves bytes only. It hands what it receives to ``on_bytes`` and reports a
connection that ended (TCP closed, serial device gone) to ``on_closed``; a UDP link never
closes, so its loss is noticed by the driver's HEARTBEAT timeout instead.
"""
from __future__ import annotations

import asyncio
import contextlib
import os
import socket
from collections.abc import Callable
from typing import Any, cast

from agent.vehicle.connection import ConnectionSpec
from mavkit.net import connected_to_itself

BytesHandler = Callable[[bytes], None]
ClosedHandler = Callable[[str], None]


class Link:
    """What the driver needs of a transport."""

    datagram = False  # whether every read holds whole MAVLink frames

    def __init__(self, on_bytes: BytesHandler, on_closed: ClosedHandler) -> None:
        self.on_bytes = on_bytes
        self.on_closed = on_closed

    async def open(self) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def send(self, data: bytes) -> bool:  # pragma: no cover - interface
        raise NotImplementedError

    def close(self) -> None:  # pragma: no cover - interface
        raise NotImplementedError


class _UdpProto(asyncio.DatagramProtocol):
    def __init__(self, link: UdpLink) -> None:
        self.link = link

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        self.link.received(data, addr)

    def error_received(self, exc: Exception) -> None:
        pass  # ICMP port unreachable while the vehicle is down: the heartbeat watchdog handles it


class UdpLink(Link):
    """udpin: listen and answer the last sender; udpout: send to a fixed address; udpbcast:
    send to a broadcast address until the vehicle is heard, then to the vehicle (as
    pymavlink's udpbcast, so a companion computer finds an autopilot whose address it does
    not know)."""

    datagram = True

    def __init__(self, spec: ConnectionSpec, on_bytes: BytesHandler, on_closed: ClosedHandler) -> None:
        super().__init__(on_bytes, on_closed)
        self.spec = spec
        self.remote: tuple[str, int] | None = (spec.host, spec.port) if spec.kind in ("udpout", "udpbcast") else None
        self._locked = spec.kind != "udpbcast"  # a broadcast link locks onto the first sender it hears
        self.transport: asyncio.DatagramTransport | None = None

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        if self.spec.kind == "udpin":
            self.transport, _ = await loop.create_datagram_endpoint(
                lambda: _UdpProto(self), local_addr=(self.spec.host, self.spec.port), reuse_port=True
            )
        else:
            self.transport, _ = await loop.create_datagram_endpoint(
                lambda: _UdpProto(self), local_addr=("0.0.0.0", 0), allow_broadcast=self.spec.kind == "udpbcast"
            )

    def received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        if self.spec.kind == "udpin" or not self._locked:
            self.remote = (addr[0], addr[1])
            self._locked = self.spec.kind != "udpin"
        self.on_bytes(data)

    def send(self, data: bytes) -> bool:
        if self.transport is None or self.remote is None:
            return False
        try:
            self.transport.sendto(data, self.remote)
        except OSError:
            return False
        return True

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()
            self.transport = None


class _StreamProto(asyncio.Protocol):
    def __init__(self, link: TcpLink) -> None:
        self.link = link
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        stream = cast(asyncio.Transport, transport)  # uvloop's transports do not subclass asyncio's
        self.transport = stream
        self.link.connected(stream)

    def data_received(self, data: bytes) -> None:
        self.link.on_bytes(data)

    def connection_lost(self, exc: Exception | None) -> None:
        self.link.lost(self, "connection closed" if exc is None else str(exc))


class TcpLink(Link):
    """tcp: connect out; tcpin: listen and take the newest connection."""

    def __init__(self, spec: ConnectionSpec, on_bytes: BytesHandler, on_closed: ClosedHandler) -> None:
        super().__init__(on_bytes, on_closed)
        self.spec = spec
        self.transport: asyncio.Transport | None = None
        self.server: asyncio.AbstractServer | None = None

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        if self.spec.kind == "tcp":
            transport, _ = await loop.create_connection(lambda: _StreamProto(self), self.spec.host, self.spec.port)
            if connected_to_itself(transport.get_extra_info("socket")):
                self.transport = None
                transport.abort()
                raise ConnectionRefusedError(f"{self.spec.host}:{self.spec.port}: nothing listens there (the connection reached itself)")
        elif self.server is None:
            self.server = await loop.create_server(
                lambda: _StreamProto(self), self.spec.host, self.spec.port, reuse_address=True
            )

    def connected(self, transport: asyncio.Transport) -> None:
        if self.transport is not None and self.transport is not transport:
            self.transport.close()  # tcpin: the newest client replaces the old one
        self.transport = transport
        sock = transport.get_extra_info("socket")
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def lost(self, proto: _StreamProto, reason: str) -> None:
        if proto.transport is not self.transport:
            return  # a connection already replaced (tcpin) or refused: the link is not its
        self.transport = None
        self.on_closed(reason)

    def send(self, data: bytes) -> bool:
        if self.transport is None or self.transport.is_closing():
            return False
        self.transport.write(data)
        return True

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()
            self.transport = None
        if self.server is not None:
            self.server.close()
            self.server = None


class SerialLink(Link):
    """A tty in raw mode, read with the event loop's reader callback (non-blocking fd)."""

    def __init__(self, spec: ConnectionSpec, on_bytes: BytesHandler, on_closed: ClosedHandler) -> None:
        super().__init__(on_bytes, on_closed)
        self.spec = spec
        self.fd: int | None = None

    async def open(self) -> None:
        fd = os.open(self.spec.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            if os.isatty(fd):
                _set_raw(fd, self.spec.baud)
        except BaseException:
            os.close(fd)
            raise
        self.fd = fd
        asyncio.get_running_loop().add_reader(fd, self._readable)

    def _readable(self) -> None:
        assert self.fd is not None
        try:
            data = os.read(self.fd, 4096)
        except BlockingIOError:
            return
        except OSError as exc:
            self._fail(str(exc))
            return
        if not data:
            self._fail("device closed")
            return
        self.on_bytes(data)

    def _fail(self, reason: str) -> None:
        self.close()
        self.on_closed(reason)

    def send(self, data: bytes) -> bool:
        if self.fd is None:
            return False
        try:
            os.write(self.fd, data)
        except BlockingIOError:
            return False  # output buffer full: drop, the next setpoint follows shortly
        except OSError as exc:
            self._fail(str(exc))
            return False
        return True

    def close(self) -> None:
        if self.fd is not None:
            with contextlib.suppress(RuntimeError):
                asyncio.get_running_loop().remove_reader(self.fd)
            os.close(self.fd)
            self.fd = None


def _set_raw(fd: int, baud: int) -> None:
    """Raw mode at ``baud``, ignoring modem lines: MAVLink is binary and radios have no carrier detect."""
    import termios
    import tty

    tty.setraw(fd)
    attrs = termios.tcgetattr(fd)
    speed = getattr(termios, f"B{baud}", None)
    if speed is not None:
        attrs[4] = attrs[5] = speed
    attrs[2] |= termios.CLOCAL | termios.CREAD
    termios.tcsetattr(fd, termios.TCSANOW, attrs)


def make_link(spec: ConnectionSpec, on_bytes: BytesHandler, on_closed: ClosedHandler) -> Link:
    """The transport for ``spec``, not yet open."""
    if spec.kind in ("udpin", "udpout", "udpbcast"):
        return UdpLink(spec, on_bytes, on_closed)
    if spec.kind in ("tcp", "tcpin"):
        return TcpLink(spec, on_bytes, on_closed)
    return SerialLink(spec, on_bytes, on_closed)
