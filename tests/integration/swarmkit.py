"""Helpers for tests that run real uav-sitl and uav-agent processes on loopback."""
from __future__ import annotations

import json
import random
import socket
import time
from pathlib import Path


def port_is_free(port: int, kind: int = socket.SOCK_STREAM) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_port_block(n: int, step: int = 10, kind: int = socket.SOCK_STREAM) -> int:
    """A base port b with b, b+step, ... all free (other test runs share this machine)."""
    for _ in range(200):
        base = random.randrange(20000, 60000 - n * step)
        if all(port_is_free(base + i * step, kind) for i in range(n)):
            return base
    raise RuntimeError("no free port block")


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def query(port: int, op: str = "status", timeout: float = 1.0) -> dict | None:
    """One request to an agent's JSON status socket; None if it does not answer."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(timeout)
        try:
            s.sendto(json.dumps({"op": op}).encode(), ("127.0.0.1", port))
            return json.loads(s.recvfrom(65536)[0])
        except (OSError, ValueError):
            return None


def poll(pred, timeout: float, what: str, procs=(), every: float = 0.1):
    """Wait for pred() to be truthy; fail at once if one of ``procs`` died."""
    deadline = time.monotonic() + timeout
    while True:
        for p in procs:
            if p.poll() is not None:
                raise AssertionError(f"{what}: process {p.args[:3]} exited with {p.returncode}")
        value = pred()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not reached in {timeout} s")
        time.sleep(every)


def protocol_events(path: Path) -> list[dict]:
    """The protocol events of an agent's JSON log."""
    out = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if rec.get("src") == "protocol":
            out.append(rec)
    return out
