"""The daemon's receive path over a real loopback socket: queued in the kernel, read per tick."""
from __future__ import annotations

import asyncio
import itertools
import socket
from pathlib import Path

import pytest
from conftest import free_udp_port

from agent import daemon as daemon_mod
from agent.cli import parse_options
from agent.daemon import Daemon
from agent.transport.udp import MAX_DRAIN_DATAGRAMS
from agent.vehicle.driver import VehicleReport
from tests.unit.wire import signed

ROOT = Path(__file__).resolve().parents[2]




def _daemon(port: int) -> Daemon:
    """A daemon of UAV 1 on the quick mission, heartbeats on loopback broadcast ``port``, clock set."""
    _, opts = parse_options(["--id", "1", "--mavlink", "tcp:127.0.0.1:5760", "--mission", str(ROOT / "configs" / "quick.toml"),
                             "--peers", f"127.255.255.255:{port}", "--bind", "127.0.0.1"])
    d = Daemon(opts)
    d.clock.use_system_time()
    return d


async def test_a_flood_is_read_at_most_one_drain_bound_per_flush() -> None:
    port = free_udp_port()
    d = _daemon(port)
    await d.transport.start()
    sent = MAX_DRAIN_DATAGRAMS + 2 * daemon_mod.MAX_BATCH_DATAGRAMS
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
            for _ in range(sent):
                s.sendto(b"not a heartbeat", ("127.255.255.255", port))
        batches = []
        fuse = d.core.receive
        d.core.receive = lambda now, datas: (batches.append(len(datas)), fuse(now, datas))
        await asyncio.sleep(0.02)
        d.status()  # a query: reads nothing
        assert d.core.counters["datagrams_in"] == 0 and not batches
        d._flush_datagrams(d.clock.now())
        # a flood is read up to one drain bound and fused in bounded batches
        assert d.core.counters["datagrams_in"] == MAX_DRAIN_DATAGRAMS
        assert sum(batches) == MAX_DRAIN_DATAGRAMS and max(batches) <= daemon_mod.MAX_BATCH_DATAGRAMS
        d._flush_datagrams(d.clock.now())
        assert d.core.counters["datagrams_in"] + d.transport.refresh_kernel_drops() == sent
        assert d.core.counters["dropped_truncated"] == d.core.counters["datagrams_in"]
    finally:
        d.transport.close()


async def test_heartbeats_are_fused_when_the_core_says_so_and_at_once_when_a_timeout_is_due() -> None:
    port = free_udp_port()
    d = _daemon(port)
    await d.transport.start()
    delta = d.cfg.lost_after_s
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
            send = lambda data: s.sendto(data, ("127.255.255.255", port))  # noqa: E731
            # UAV 2's heartbeat, read and fused on the first tick
            send(signed(None, sender=2, gps_s=d.clock.now())[0])
            await asyncio.sleep(0.02)
            now = d.clock.now()
            assert d.core.fusion_due(now)
            d._flush_datagrams(now)
            d.core.tick(now)
            assert d.core.counters["datagrams_in"] == 1
            # rows age on the receiver's clock: UAV 2's is made to look fused 0.13 s before it would be stale
            t = d.core.table
            t.fresh_us[t._slot[2]] = int((now - delta + 0.13) * 1e6)
            t.version += 1
            # its next heartbeat waits in the socket; the next tick is not due to fuse
            send(signed(None, sender=2, gps_s=d.clock.now())[0])
            assert not d.core.fusion_due(d.clock.now())
            d.status()  # a status poll reads nothing either
            assert d.core.counters["datagrams_in"] == 1
            await asyncio.sleep(0.14)  # the fused entry is now older than Δ
            assert d.clock.now() < d.core.deadlines().fusion and d.core.fusion_due(d.clock.now())
            d._tick()  # the timeout falls due: it reads first, and UAV 2 is not lost
            assert d.core.counters["datagrams_in"] == 2
            assert 2 not in d.core.lost()
    finally:
        d.transport.close()


async def test_ticks_lock_onto_position_reports_and_keep_time_without_them() -> None:
    d = _daemon(free_udp_port())
    loop = asyncio.get_running_loop()
    period = d.cfg.control_period_s
    ticks: list[float] = []
    d._tick = lambda: ticks.append(loop.time())  # the timing alone, not what a tick does
    task = asyncio.create_task(d._tick_loop())
    try:
        await asyncio.sleep(3.6 * daemon_mod.TICK_LATE * period)  # no vehicle: ticks on the timer
        silent = len(ticks)
        reports = []
        for _ in range(8):  # reports at the control rate, at a phase of their own
            await asyncio.sleep(period)
            reports.append(loop.time())
            d._on_sample(VehicleReport(0.0, 0.0, 10.0, 0.0, 0.0, 0.0, True))
            await asyncio.sleep(0)
    finally:
        task.cancel()
    gaps = [b - a for a, b in itertools.pairwise(ticks[:silent])]
    assert len(gaps) >= 2 and all(abs(g - daemon_mod.TICK_LATE * period) < 0.05 for g in gaps)
    locked = ticks[silent + 2:]  # after the first report or two the ticks follow them
    assert len(locked) >= 5
    assert all(min(abs(t - r) for r in reports) < 0.01 for t in locked)


async def test_a_failing_tick_ends_the_tick_loop_with_its_error_and_ticks_stop() -> None:
    d = _daemon(free_udp_port())
    calls = []

    def tick() -> None:
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("boom")

    d._tick = tick
    task = asyncio.create_task(d._tick_loop())
    with pytest.raises(RuntimeError, match="boom"):
        await asyncio.wait_for(task, 5 * daemon_mod.TICK_LATE * d.cfg.control_period_s)
    d._on_sample(VehicleReport(0.0, 0.0, 10.0, 0.0, 0.0, 0.0, True))  # a report after the failure runs no tick
    await asyncio.sleep(2 * daemon_mod.TICK_LATE * d.cfg.control_period_s)
    assert len(calls) == 2
