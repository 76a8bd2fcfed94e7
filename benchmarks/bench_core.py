"""Protocol core benchmarks: datagram decode+validate+fuse, and virtual-time swarm speed.

    .venv/bin/python benchmarks/bench_core.py            # all
    .venv/bin/python benchmarks/bench_core.py fuse       # one datagram, µs
    .venv/bin/python benchmarks/bench_core.py batch      # per datagram, one control period's batch, µs
    .venv/bin/python benchmarks/bench_core.py swarm      # paper-case1 and 100 UAVs x 600 s, wall s

Figures and the machine they were taken on are in docs/protocol.md.
"""
from __future__ import annotations

import statistics
import struct
import sys
import time
from collections.abc import Iterable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from agent.protocol import heartbeat as hb  # noqa: E402
from agent.protocol.core import Agent  # noqa: E402
from agent.protocol.mission import Mission  # noqa: E402
from launcher.scenario import load_scenario, scenario_from_dict  # noqa: E402
from launcher.virtual import VirtualSwarm  # noqa: E402


def full_datagram(n_entries: int, sender: int = 1, gps_us: int = 10**15) -> bytes:
    e = hb.empty_entries(n_entries)
    e["uav"] = np.arange(sender, sender + n_entries)
    e["gps_us"] = gps_us + np.arange(n_entries)
    e["target"] = e["want"] = e["replacement"] = hb.NONE_ID
    e["f"] = 1.0
    [data] = hb.encode(sender, 0, gps_us, e[:1], e[1:], tagger=lambda b: b"\0" * hb.TAG_LEN)
    return data


def paper_agent(uav: int, listed: Iterable[int] = (), **protocol) -> Agent:
    """An agent on paper-case1's mission and protocol, with protocol fields changed as given.

    Only the mission's UAV IDs are admitted (senders and entries), so the UAVs a benchmark
    sends about (``listed``) and the agent itself are added to the mission's ``[[uavs]]``;
    otherwise every entry would be refused and the benchmark would time the refusal.
    """
    mf = load_scenario(ROOT / "configs" / "paper-case1.toml").mission_file
    extra = [u for u in [uav, *listed] if u not in {v.id for v in mf.uavs}]
    if extra:
        template = mf.uavs[-1]
        mf = mf.model_copy(update={"uavs": [*mf.uavs, *(template.model_copy(update={"id": u, "target": None}) for u in extra)]})
    return Agent(uav, Mission.from_file(mf), mf.protocol.model_copy(update=protocol))


def now_after(gps_us: int) -> float:
    """The receiver's time just after a datagram stamped ``gps_us`` was sent: fresh, as in flight
    (an entry an hour, or 60 periods, old never creates a row)."""
    return gps_us / 1e6 + 0.01


def bench_fuse(repeat: int = 20000) -> dict[str, float]:
    """µs per datagram for decode + validate + fuse into a table that already knows the UAVs.

    'just received': each datagram is made (a fresh GPS time patched into a template) right
    before it is fused and timed alone, so it is in the cache as one recvfrom() leaves it.
    'pre-built': 20 000 distinct datagrams (28 MB) made first, then fused in blocks of
    1000, so most come from main memory.
    """
    n = hb.max_entries(1400)
    out = {}
    agent = paper_agent(9999, range(1, 1 + n))
    template = bytearray(full_datagram(n))
    gps_at = [hb.HEADER_LEN + k * hb.ENTRY_LEN + 36 for k in range(n)]  # the entries' gps_us fields
    agent.receive(now_after(10**15), [bytes(template)])
    times = []
    for k in range(1, repeat + 1):
        for off in gps_at:
            struct.pack_into("<Q", template, off, 10**15 + k * 1000)
        data = bytes(template)
        now = now_after(10**15 + k * 1000)
        t0 = time.perf_counter_ns()
        agent.receive(now, [data])
        times.append(time.perf_counter_ns() - t0)
    _fused_all(agent, repeat + 1, n)
    out["just received"] = statistics.median(times) / 1000
    agent = paper_agent(9999, range(1, 1 + n))
    datas = [full_datagram(n, gps_us=10**15 + k * 1000) for k in range(repeat)]
    agent.receive(now_after(10**15), datas[:1])
    samples = []
    for chunk in range(0, repeat, 1000):
        now = now_after(10**15 + (chunk + 999) * 1000)
        start = time.perf_counter()
        for d in datas[chunk : chunk + 1000]:
            agent.receive(now, [d])
        samples.append((time.perf_counter() - start) / 1000 * 1e6)
    _fused_all(agent, repeat + 1, n)
    out["pre-built"] = statistics.median(samples)
    return out


def _fused_all(agent: Agent, datagrams: int, rows: int) -> None:
    """The benchmark timed fusion: every datagram fused, every UAV a row, nothing refused."""
    c = agent.status()["counters"]
    assert c["datagrams_fused"] == datagrams and agent.table.n == rows, c
    refused = {k: v for k, v in c.items() if k.startswith(("dropped_", "refused_"))}
    assert not refused, refused


def bench_batch(n_peers: int = 100, periods: int = 40, per_period: int = 5) -> float:
    """µs per datagram when one control period's datagrams fuse as one batch (the daemon's way).

    n_peers peers each relay their whole table (n_peers entries, split by the budget) every
    period; a period's datagrams are cut into ``per_period`` batches (T = 0.5 s, 0.1 s ticks).
    """
    agent = paper_agent(1, range(1000, 1000 + n_peers), max_swarm_size=256)
    e = hb.empty_entries(n_peers)
    e["uav"] = np.arange(1000, 1000 + n_peers)
    e["target"] = e["want"] = e["replacement"] = hb.NONE_ID
    batches = []
    for k in range(periods):
        t_us = 10**15 + k * 500_000
        e["gps_us"] = t_us
        dgs = [d for i in range(n_peers) for d in hb.encode(1000 + i, 0, t_us, e[i : i + 1], np.concatenate((e[:i], e[i + 1 :])))]
        step = -(-len(dgs) // per_period)
        batches += [(t_us / 1e6 + 0.01, dgs[j : j + step]) for j in range(0, len(dgs), step)]
    agent.receive(*batches[0])
    t0 = time.perf_counter()
    for now, b in batches[1:]:
        agent.receive(now, b)
    dt = time.perf_counter() - t0
    _fused_all(agent, sum(len(b) for _, b in batches), n_peers)
    return dt / sum(len(b) for _, b in batches[1:]) * 1e6


def big_swarm(n: int = 100, duration_s: float = 600.0) -> dict:
    side = int(np.ceil(np.sqrt(n)))
    pts = [(60.0 * (i % side), 60.0 * (i // side)) for i in range(n)]
    return {
        "name": f"grid-{n}",
        "duration_s": duration_s,
        "protocol": {"max_swarm_size": max(256, n), "avoidance_enabled": True},
        "targets": [{"id": i, "priority": 1 if i % 5 == 0 else 3, "points": [list(p)]} for i, p in enumerate(pts)],
        "uavs": [{"id": i + 1, "home": list(p), "target": i} for i, p in enumerate(pts)],
        "events": [{"at_s": 200.0, "action": "cut", "uav": 1}, {"at_s": 400.0, "action": "restore", "uav": 1}],
    }


def bench_swarm() -> dict[str, float]:
    out = {}
    walls = []
    for _ in range(5):  # a virtual machine's neighbours shift single runs by ±10 %: the median of five
        t0 = time.perf_counter()
        VirtualSwarm(load_scenario(ROOT / "configs" / "paper-case1.toml")).run()
        walls.append(time.perf_counter() - t0)
    out["paper-case1 (10 UAVs, 600 s) wall s, median of 5"] = statistics.median(walls)
    t0 = time.perf_counter()
    VirtualSwarm(scenario_from_dict(big_swarm())).run()
    out["100 UAVs, 600 s wall s"] = time.perf_counter() - t0
    return out


def main(argv: list[str]) -> None:
    what = argv[1:] or ["fuse", "batch", "swarm"]
    if "fuse" in what:
        for k, v in bench_fuse().items():
            print(f"decode+validate+fuse, {hb.max_entries(1400)}-entry datagram, {k}: {v:.2f} µs")
    if "batch" in what:
        print(f"decode+validate+fuse in batches of one control period (100 peers, full tables): {bench_batch():.2f} µs per datagram")
    if "swarm" in what:
        for k, v in bench_swarm().items():
            print(f"{k}: {v:.2f}")


if __name__ == "__main__":
    main(sys.argv)
