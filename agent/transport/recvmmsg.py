"""recvmmsg(2) for a UDP socket: many datagrams in one system call, into one reused buffer.

Python's socket module has no recvmmsg, so this calls the C library's through ctypes. At
N = 100 peers relaying full tables the daemon reads about 800 datagrams a second, and a
recvfrom per datagram costs about twice the kernel's own work on it (docs/agent.md,
Performance). Linux only: elsewhere ``available()`` is False and the transport reads with
recvfrom.

The datagrams of one read are views into the reader's buffer: valid until its next read.
"""
from __future__ import annotations

import ctypes
import errno
import socket
import struct
import sys

SOCKADDR_IN_LEN = 16  # struct sockaddr_in: family, port (network order), IPv4 address, zero pad
_SENDER = struct.Struct("!2xH4s8x")  # port and address of one sockaddr_in
_SOCKADDR = struct.Struct(f"{SOCKADDR_IN_LEN}s")


class _IoVec(ctypes.Structure):
    _fields_ = [("iov_base", ctypes.c_void_p), ("iov_len", ctypes.c_size_t)]


class _MsgHdr(ctypes.Structure):
    _fields_ = [
        ("msg_name", ctypes.c_void_p),
        ("msg_namelen", ctypes.c_uint32),
        ("msg_iov", ctypes.POINTER(_IoVec)),
        ("msg_iovlen", ctypes.c_size_t),
        ("msg_control", ctypes.c_void_p),
        ("msg_controllen", ctypes.c_size_t),
        ("msg_flags", ctypes.c_int),
    ]


class _MMsgHdr(ctypes.Structure):
    _fields_ = [("msg_hdr", _MsgHdr), ("msg_len", ctypes.c_uint)]


# msg_len of every mmsghdr in the array, read in one pass
_LENGTHS = struct.Struct(f"={_MMsgHdr.msg_len.offset}xI{ctypes.sizeof(_MMsgHdr) - _MMsgHdr.msg_len.offset - 4}x")
# errors that say the call itself is refused (an old kernel, a seccomp filter): read otherwise
_UNSUPPORTED = {errno.ENOSYS, errno.EPERM, errno.EACCES, errno.EINVAL, errno.EOPNOTSUPP}


def _libc_recvmmsg():
    if not sys.platform.startswith("linux"):
        return None
    try:
        fn = ctypes.CDLL(None, use_errno=True).recvmmsg
    except (OSError, AttributeError):  # pragma: no cover - a C library without it
        return None
    fn.restype = ctypes.c_int
    fn.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_uint, ctypes.c_int, ctypes.c_void_p]
    return fn


_recvmmsg = _libc_recvmmsg()


def available() -> bool:
    return _recvmmsg is not None


class Unsupported(OSError):
    """The system refuses recvmmsg itself (not an error of the socket)."""


class BatchReader:
    """Reads up to ``capacity`` datagrams of up to ``size`` bytes each (longer ones are cut
    to ``size``, as recvfrom(size) cuts them) with one recvmmsg call."""

    def __init__(self, capacity: int, size: int) -> None:
        if _recvmmsg is None:
            raise Unsupported(errno.ENOSYS, "recvmmsg is not available here")
        self.capacity, self.size = capacity, size
        self._buf = ctypes.create_string_buffer(capacity * size)
        self._names = ctypes.create_string_buffer(capacity * SOCKADDR_IN_LEN)
        self._iov = (_IoVec * capacity)()
        self._msgs = (_MMsgHdr * capacity)()
        base, names = ctypes.addressof(self._buf), ctypes.addressof(self._names)
        for i in range(capacity):
            self._iov[i].iov_base, self._iov[i].iov_len = base + i * size, size
            hdr = self._msgs[i].msg_hdr
            hdr.msg_iov, hdr.msg_iovlen = ctypes.pointer(self._iov[i]), 1
            hdr.msg_name, hdr.msg_namelen = names + i * SOCKADDR_IN_LEN, SOCKADDR_IN_LEN
        self._msgs_at = ctypes.addressof(self._msgs)
        self._view = memoryview(self._buf).cast("B")
        self._msgs_view = memoryview(self._msgs).cast("B")
        self._names_view = memoryview(self._names).cast("B")

    def read(self, sock: socket.socket, most: int) -> int:
        """How many datagrams were read (0: none queued). A socket error (such as an ICMP
        error queued on it) raises OSError, and the next read goes on past it."""
        while True:
            got = _recvmmsg(sock.fileno(), self._msgs_at, min(most, self.capacity), socket.MSG_DONTWAIT, None)
            if got >= 0:
                return got
            err = ctypes.get_errno()
            if err in (errno.EAGAIN, errno.EWOULDBLOCK):
                return 0
            if err != errno.EINTR:
                raise (Unsupported if err in _UNSUPPORTED else OSError)(err, f"recvmmsg: {errno.errorcode.get(err, err)}")

    def lengths(self, count: int) -> list[int]:
        """The byte length of each of the last read's datagrams (``size`` when it was cut)."""
        return [n for (n,) in _LENGTHS.iter_unpack(self._msgs_view[: count * _LENGTHS.size])]

    def datagrams(self, lengths: list[int]) -> list[memoryview]:
        view, size = self._view, self.size
        return [view[o : o + n] for o, n in zip(range(0, len(lengths) * size, size), lengths, strict=True)]

    def names(self, count: int) -> bytes:
        """The sender of each datagram, a struct sockaddr_in each (SOCKADDR_IN_LEN bytes)."""
        return self._names_view[: count * SOCKADDR_IN_LEN].tobytes()


def sockaddr_in(host: str, port: int) -> bytes:
    """The first 8 bytes of the struct sockaddr_in the kernel writes for (host, port)."""
    return struct.pack("=H", socket.AF_INET) + struct.pack("!H", port) + socket.inet_aton(host)


def sender(names: bytes, i: int) -> tuple[str, int]:
    """(host, port) of datagram ``i``, as recvfrom gives it."""
    port, addr = _SENDER.unpack_from(names, i * SOCKADDR_IN_LEN)
    return socket.inet_ntoa(addr), port


def distinct_senders(names: bytes) -> set[tuple[bytes]]:
    """The distinct struct sockaddr_in in ``names``, each as a 1-tuple (made in C, not one
    Python step per datagram); ``sender(key[0], 0)`` is its (host, port)."""
    return set(_SOCKADDR.iter_unpack(names))
