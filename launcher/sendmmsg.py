"""sendmmsg(2): one datagram to many receivers in one system call.

The radio medium sends every heartbeat on to each receiver in range: at N = 100 with the
full table, about 79 000 sendto calls a second, most of a core in Python and system-call
overhead. Python's socket module has no sendmmsg, so this calls the C library's through
ctypes, with every message's iovec pointing at the one payload. Linux only: elsewhere
``available()`` is False and the medium sends one by one.
"""
from __future__ import annotations

import ctypes
import errno
import socket
import struct
import sys

from agent.transport.recvmmsg import SOCKADDR_IN_LEN
from agent.transport.recvmmsg import _IoVec as IoVec
from agent.transport.recvmmsg import _MMsgHdr as MMsgHdr

_FAMILY = struct.Struct("=H")


def _libc_sendmmsg():
    if not sys.platform.startswith("linux"):
        return None
    try:
        fn = ctypes.CDLL(None, use_errno=True).sendmmsg
    except (OSError, AttributeError):  # pragma: no cover - a C library without it
        return None
    fn.restype = ctypes.c_int
    fn.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_uint, ctypes.c_int]
    return fn


_sendmmsg = _libc_sendmmsg()


def available() -> bool:
    return _sendmmsg is not None


def sockaddr_in(host: str, port: int) -> bytes:
    """The struct sockaddr_in of a numeric IPv4 address, as the kernel takes it."""
    return _FAMILY.pack(socket.AF_INET) + struct.pack("!H", port) + socket.inet_aton(host) + bytes(8)


class BatchSender:
    """Sends one payload to up to ``capacity`` addresses (struct sockaddr_in each) per call."""

    def __init__(self, capacity: int = 512) -> None:
        if _sendmmsg is None:
            raise OSError(errno.ENOSYS, "sendmmsg is not available here")
        self.capacity = capacity
        self._iov = IoVec()
        self._names = ctypes.create_string_buffer(capacity * SOCKADDR_IN_LEN)
        self._msgs = (MMsgHdr * capacity)()
        names = ctypes.addressof(self._names)
        for i in range(capacity):
            hdr = self._msgs[i].msg_hdr
            hdr.msg_iov, hdr.msg_iovlen = ctypes.pointer(self._iov), 1
            hdr.msg_name, hdr.msg_namelen = names + i * SOCKADDR_IN_LEN, SOCKADDR_IN_LEN
        self._at = ctypes.addressof(self._msgs)
        self._step = ctypes.sizeof(MMsgHdr)

    def send(self, fd: int, data: bytes, addrs: list[bytes]) -> tuple[int, int]:
        """(sent, failed) for ``data`` to each address; stops early, the rest unsent and not
        counted as failed, when the socket's buffer is full (EAGAIN): the caller sends those."""
        sent = failed = 0
        payload = ctypes.create_string_buffer(data, len(data))
        self._iov.iov_base, self._iov.iov_len = ctypes.addressof(payload), len(data)
        for start in range(0, len(addrs), self.capacity):
            chunk = addrs[start:start + self.capacity]
            ctypes.memmove(self._names, b"".join(chunk), len(chunk) * SOCKADDR_IN_LEN)
            i = 0
            while i < len(chunk):
                got = _sendmmsg(fd, self._at + i * self._step, len(chunk) - i, socket.MSG_DONTWAIT)
                if got > 0:
                    i += got
                    sent += got
                    continue
                err = ctypes.get_errno()
                if err == errno.EINTR:
                    continue
                if err in (errno.EAGAIN, errno.EWOULDBLOCK):
                    return sent, failed
                failed += 1  # this message cannot go (an unreachable address): the next may
                i += 1
        return sent, failed
