"""Socket helpers shared by the simulator and the agent (standard library only)."""
from __future__ import annotations

import socket


def connected_to_itself(sock: socket.socket) -> bool:
    """Whether a TCP socket is connected to itself.

    Polling a local port before its server listens can end so: when the kernel picks that
    same port as the ephemeral one, the connect is a simultaneous open with itself, and the
    socket then hears its own bytes. Callers treat it as a refused connection.
    """
    try:
        return sock.getsockname() == sock.getpeername()
    except OSError:
        return False
