"""uav-health, the containers' healthcheck, against a real sitl's control interface and real
UDP sockets: ok only on an ok reply; silence, a refusal and garbage are unhealthy (exit 1),
a bad target is a usage error (exit 2)."""
from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.conftest import free_udp_port
from tests.sitl.sitl_helpers import start_sitl

pytestmark = pytest.mark.integration
HEALTH = str(Path(sys.executable).parent / "uav-health")


def health(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([HEALTH, *args], capture_output=True, text=True, timeout=30)


@pytest.fixture
def udp_responder() -> Iterator[tuple[int, list[bytes]]]:
    """A UDP socket that answers each datagram with the next reply of the list the test fills."""
    replies: list[bytes] = []
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.2)
    stop = threading.Event()

    def serve() -> None:
        while not stop.is_set():
            try:
                data, addr = sock.recvfrom(65536)
            except TimeoutError:
                continue
            if json.loads(data) == {"op": "ping"} and replies:
                sock.sendto(replies.pop(0), addr)

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    yield sock.getsockname()[1], replies
    stop.set()
    t.join(2)
    sock.close()


def test_a_running_sitl_is_healthy_and_a_stopped_one_is_not(tmp_path: Path) -> None:
    sitl = start_sitl(tmp_path)
    target = f"tcp:127.0.0.1:{sitl.control_port}"
    try:
        r = health(target)
        assert r.returncode == 0, r.stderr
    finally:
        sitl.stop()
    r = health(target, "--timeout", "1")
    assert r.returncode == 1 and "no reply" in r.stderr


def test_udp_replies_decide(udp_responder: tuple[int, list[bytes]]) -> None:
    port, replies = udp_responder
    replies += [json.dumps({"ok": True}).encode(), json.dumps({"ok": False, "error": "x"}).encode(), b"\xff garbage"]
    assert health(f"udp:127.0.0.1:{port}").returncode == 0
    r = health(f"127.0.0.1:{port}")  # bare HOST:PORT is UDP
    assert r.returncode == 1 and "not ok" in r.stderr
    r = health(f"127.0.0.1:{port}")
    assert r.returncode == 1 and "not JSON" in r.stderr
    r = health(f"127.0.0.1:{port}", "--timeout", "0.5")  # no more replies: silence
    assert r.returncode == 1 and "no reply" in r.stderr


def test_nothing_listening_is_unhealthy() -> None:
    r = health(f"udp:127.0.0.1:{free_udp_port()}", "--timeout", "1")
    assert r.returncode == 1 and "no reply" in r.stderr


@pytest.mark.parametrize("target", ["127.0.0.1", "udp:127.0.0.1:x", "tcp:127.0.0.1:70000", "udp::47001"])
def test_a_bad_target_is_a_usage_error(target: str) -> None:
    r = health(target)
    assert r.returncode == 2 and ("HOST:PORT" in r.stderr or "port" in r.stderr)


@pytest.mark.parametrize("timeout", ["0", "-1", "nan"])
def test_a_bad_timeout_is_a_usage_error(timeout: str) -> None:
    r = health("udp:127.0.0.1:47001", "--timeout", timeout)
    assert r.returncode == 2 and "--timeout" in r.stderr
