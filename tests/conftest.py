"""Helpers shared by the whole suite."""
from __future__ import annotations

import socket


def free_udp_port() -> int:
    """A loopback UDP port nobody holds right now (the kernel's pick)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
