"""The medium applies the scenario's range to real datagrams, from the positions the sitl reports.

A stand-in for the sitl's control interface answers ``status`` with vehicle positions the test
sets (the same JSON-lines server and reply shape as uav-sitl's); the medium polls it, and a
UAV moved into range starts to receive.
"""
from __future__ import annotations

import asyncio
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from launcher.procs import free_port
from sitl.control import request_sync, serve_json_lines
from tests.integration.test_medium import exchange

pytestmark = pytest.mark.integration
IDS = (1, 2, 3)
SCENARIO = """
name = "air"
duration_s = 60
[radio]
latency_s = 0.0
jitter_s = 0.0
[radio.range]
range_m = 100.0
[[targets]]
id = 0
priority = 1
points = [[0, 0]]
""" + "".join(f"[[uavs]]\nid = {u}\nhome = [0, {10 * u}]\n" for u in IDS)


class FakeSitl:
    """Vehicle positions as the sitl's ``status`` reports them, served on a loopback port."""

    def __init__(self) -> None:
        self.pos = {1: (0.0, 0.0), 2: (50.0, 0.0), 3: (500.0, 0.0)}
        self.port = free_port()
        self.loop = asyncio.new_event_loop()
        ready = threading.Event()

        def run() -> None:
            asyncio.set_event_loop(self.loop)
            self.server = self.loop.run_until_complete(serve_json_lines(self.handle, "127.0.0.1", self.port))
            ready.set()
            self.loop.run_forever()

        self.thread = threading.Thread(target=run, daemon=True)
        self.thread.start()
        assert ready.wait(10)

    def handle(self, req: Any) -> dict[str, Any]:
        return {"ok": True, "time_unix_us": int(time.time() * 1e6), "vehicles": [
            {"sysid": u, "local": {"x": x, "y": y, "z": 30.0}} for u, (x, y) in self.pos.items()]}

    def close(self) -> None:
        self.loop.call_soon_threadsafe(self.server.close)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)


@pytest.fixture
def air_medium(tmp_path: Path):
    sitl = FakeSitl()
    scenario = tmp_path / "scenario.toml"
    scenario.write_text(SCENARIO)
    taken: set[int] = {sitl.port}
    listen, control = free_port(taken=taken), free_port(taken=taken)
    socks = {}
    for u in IDS:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.settimeout(0.05)
        socks[u] = s
    argv = [sys.executable, "-m", "launcher.medium", "--listen", f"127.0.0.1:{listen}", "--control", f"127.0.0.1:{control}",
            "--seed", "1", "--scenario", str(scenario), "--sitl-control", f"127.0.0.1:{sitl.port}",
            "--stats-file", str(tmp_path / "medium.json")]
    argv += [a for u, s in socks.items() for a in ("--agent", f"{u}=127.0.0.1:{s.getsockname()[1]}")]
    proc = subprocess.Popen(argv, stderr=subprocess.PIPE)

    def ctl(req: dict[str, Any]) -> dict[str, Any]:
        return request_sync("127.0.0.1", control, req)

    m = {"ctl": ctl, "socks": socks, "to": ("127.0.0.1", listen), "sitl": sitl}
    _wait(lambda: ctl({"op": "status"})["counters"].get("sitl_polls", 0) >= 1, proc)
    yield m
    proc.terminate()
    assert proc.wait(10) == 0
    for s in socks.values():
        s.close()
    sitl.close()


def _wait(pred, proc: subprocess.Popen | None = None, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            if pred():
                return
        except OSError:
            assert proc is None or proc.poll() is None, proc.stderr.read().decode() if proc and proc.stderr else ""
        assert time.monotonic() < deadline, "medium never polled the sitl"
        time.sleep(0.05)


def test_range_follows_the_positions_the_sitl_reports(air_medium) -> None:
    m = air_medium
    assert set(exchange(m, 1, 1.0)) == {2}  # 3 is 500 m away: out of the 100 m range
    status = m["ctl"]({"op": "status"})
    assert status["radio"]["air"]["counters"]["out_of_range"] >= 1
    assert status["bandwidth"]["bytes_total"] > 0
    m["sitl"].pos[3] = (80.0, 0.0)  # flies in: 80 m from 1, 30 m from 2
    polls = status["counters"]["sitl_polls"]
    _wait(lambda: m["ctl"]({"op": "status"})["counters"]["sitl_polls"] >= polls + 2)
    assert set(exchange(m, 1, 2.0)) == {2, 3}


def test_one_sendmmsg_reaches_every_receiver() -> None:
    from launcher.sendmmsg import BatchSender, available, sockaddr_in

    if not available():
        pytest.skip("no sendmmsg on this system")
    socks = []
    for _ in range(5):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.settimeout(2.0)
        socks.append(s)
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        batch = BatchSender(capacity=2)  # five addresses over three calls
        data = b"UH" + bytes(range(200))
        assert batch.send(out.fileno(), data, [sockaddr_in(*s.getsockname()) for s in socks]) == (5, 0)
        assert [s.recvfrom(4096)[0] for s in socks] == [data] * 5
    finally:
        out.close()
        for s in socks:
            s.close()
