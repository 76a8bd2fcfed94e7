"""The radio medium as a real process relaying real UDP datagrams between three sockets.

Each socket plays an agent: it sends heartbeat-shaped datagrams (a valid header with its
UAV ID) to the medium and receives what the medium relays. Faults are set through the
control interface, as uav-fault and the launcher set them.
"""
from __future__ import annotations

import socket
import subprocess
import sys
import time
from typing import Any

import pytest

from agent.protocol import heartbeat as hb
from launcher.procs import free_port
from sitl.control import request_sync

pytestmark = pytest.mark.integration
IDS = (1, 2, 3)


def datagram(sender: int, seq: int) -> bytes:
    return hb.HEADER.pack(hb.MAGIC, hb.VERSION, 0, 0, 0, sender, 0, seq, 0) + b"\0" * 8


@pytest.fixture
def medium():
    taken: set[int] = set()
    listen, control = free_port(taken=taken), free_port(taken=taken)
    socks = {}
    for u in IDS:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.settimeout(0.05)
        socks[u] = s
    argv = [sys.executable, "-m", "launcher.medium", "--listen", f"127.0.0.1:{listen}", "--control", f"127.0.0.1:{control}",
            "--seed", "1"] + [a for u, s in socks.items() for a in ("--agent", f"{u}=127.0.0.1:{s.getsockname()[1]}")]
    proc = subprocess.Popen(argv, stderr=subprocess.PIPE)

    def ctl(req: dict[str, Any]) -> dict[str, Any]:
        return request_sync("127.0.0.1", control, req)

    deadline = time.monotonic() + 20
    while True:
        try:
            ctl({"op": "ping"})
            break
        except OSError:
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "medium did not start"
            time.sleep(0.05)
    yield {"ctl": ctl, "socks": socks, "to": ("127.0.0.1", listen), "control": control}
    proc.terminate()
    assert proc.wait(10) == 0
    for s in socks.values():
        s.close()


def exchange(m: dict, sender: int, wait_s: float = 1.0) -> dict[int, float]:
    """Send one datagram from ``sender``; which others got it, and after how long.

    Waits ``wait_s``, or less once every other agent has it (nothing more can arrive)."""
    for s in m["socks"].values():  # drain
        try:
            while True:
                s.recv(4096)
        except OSError:
            pass
    seq = int(time.monotonic() * 1000) & 0xFFFFFFFF
    data = datagram(sender, seq)
    t0 = time.monotonic()
    m["socks"][sender].sendto(data, m["to"])
    got: dict[int, float] = {}
    deadline = t0 + wait_s
    while time.monotonic() < deadline and len(got) < len(m["socks"]) - 1:
        for u, s in m["socks"].items():
            try:
                if s.recv(4096) == data:
                    got[u] = time.monotonic() - t0
            except OSError:
                pass
    return got


def test_relays_to_every_other_agent(medium) -> None:
    got = exchange(medium, 1, 0.5)
    assert set(got) == {2, 3}


def test_latency_applied(medium) -> None:
    medium["ctl"]({"op": "latency", "latency_s": 0.3, "jitter_s": 0.0})
    got = exchange(medium, 2, 1.5)
    assert set(got) == {1, 3}
    assert all(0.29 <= d < 1.2 for d in got.values()), got
    medium["ctl"]({"op": "latency", "latency_s": 0.4, "uav": 3})
    got = exchange(medium, 1, 1.5)
    assert got[3] >= 0.39 and 0.29 <= got[2] < got[3], got


def test_cut_blocks_both_directions(medium) -> None:
    reply = medium["ctl"]({"op": "cut", "uav": 2})
    assert reply["ok"] and reply["radio"]["cut"] == [2]
    assert exchange(medium, 2, 0.4) == {}
    assert set(exchange(medium, 1, 0.4)) == {3}
    medium["ctl"]({"op": "restore", "uav": 2})
    assert set(exchange(medium, 1, 0.4)) == {2, 3}


def test_partition_and_heal(medium) -> None:
    assert medium["ctl"]({"op": "partition", "groups": [[1], [2, 3]]})["ok"]
    assert exchange(medium, 1, 0.4) == {}
    assert set(exchange(medium, 2, 0.4)) == {3}
    medium["ctl"]({"op": "heal"})
    assert set(exchange(medium, 2, 0.4)) == {1, 3}


def test_loss_drops_everything_at_one(medium) -> None:
    medium["ctl"]({"op": "loss", "loss": 1.0, "uav": 3})
    assert set(exchange(medium, 1, 0.4)) == {2}


def test_garbage_and_unknown_senders_dropped_and_counted(medium) -> None:
    s = medium["socks"][1]
    s.sendto(b"not a heartbeat", medium["to"])
    s.sendto(datagram(99, 1), medium["to"])
    deadline = time.monotonic() + 5
    while medium["ctl"]({"op": "status"})["counters"]["garbage"] < 2 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert medium["ctl"]({"op": "status"})["counters"]["garbage"] == 2
    assert exchange(medium, 1, 0.3) and set(exchange(medium, 1, 0.4)) == {2, 3}


def test_control_errors(medium) -> None:
    ctl = medium["ctl"]
    assert "unknown UAV 9" in ctl({"op": "cut", "uav": 9})["error"]
    assert not ctl({"op": "loss", "loss": 2})["ok"]
    assert not ctl({"op": "partition", "groups": [[1, 2]]})["ok"]
    assert not ctl({"op": "partition", "groups": [[1, 2], [2, 3]]})["ok"]
    assert not ctl({"op": "explode"})["ok"]
    with socket.create_connection(("127.0.0.1", medium["control"])) as raw:
        raw.sendall(b"{not json\n")
        assert b"invalid JSON" in raw.recv(4096)
    assert ctl({"op": "ping"})["ok"]


def test_bad_arguments_exit_2() -> None:
    for argv in (["--agent", "x"], ["--agent", "1=127.0.0.1:5", "--loss", "3"], ["--agent", "1=127.0.0.1:5", "--listen", "nope"], []):
        r = subprocess.run([sys.executable, "-m", "launcher.medium", *argv], capture_output=True, text=True, timeout=30)
        assert r.returncode == 2, (argv, r.stderr)
        assert "error" in r.stderr
