"""What a wake-up costs on this machine: the same small piece of agent work, run back to back
and run after sleeping.

    .venv/bin/python benchmarks/bench_wakeup.py

The work is one tick's worth of fusion at N = 10 (four relayed 11-entry datagrams through
``Agent.receive``), the same at N = 100 (160 datagrams: 40 peers' 100-entry tables,
as one 0.2 s tick receives them) and, separately, five different numpy calls on a
10-element array.
Each is timed (process CPU time) once right after a sleep of the given length, many times,
and the median printed. Back to back, the work finds its code and data in the caches;
after a sleep, the caches (and TLBs) hold what other processes and the host ran meanwhile,
and the same work costs several times more. An agent sleeps between its ticks, so the
"after 200 ms" column, not the first, is what its CPU figure is made of.
"""
from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from agent.protocol import heartbeat as hb  # noqa: E402
from benchmarks.bench_core import paper_agent  # noqa: E402

SLEEPS_S = (0.0, 0.001, 0.01, 0.05, 0.2)
REPEAT = 25


def _batch(t_us: int, peers: int, n: int) -> list[bytes]:
    e = hb.empty_entries(n)
    e["uav"] = np.arange(1000, 1000 + n)
    e["target"] = e["want"] = e["replacement"] = hb.NONE_ID
    e["gps_us"] = t_us
    out = []
    for i in range(peers):
        e["gps_us"] = t_us + 1000 * i  # each peer relays what it heard a little later
        out += hb.encode(1000 + i, 0, t_us, e[i : i + 1], np.concatenate((e[:i], e[i + 1 :])))
    return out


def _cost(prepare, run, sleep_s: float) -> float:
    """Median µs of process CPU time of ``run(prepare())`` right after sleeping ``sleep_s``.

    ``prepare`` runs untimed, before the sleep. Back to back (``sleep_s`` 0) one untimed run
    comes first, so the timed one finds the caches warm.
    """
    times = []
    for _ in range(REPEAT):
        if sleep_s:
            arg = prepare()
            time.sleep(sleep_s)
        else:
            run(prepare())
            arg = prepare()
        t0 = time.process_time_ns()
        run(arg)
        times.append(time.process_time_ns() - t0)
    return statistics.median(times) / 1e3


def main() -> None:
    agent = paper_agent(9999, max_swarm_size=256)
    clock = [1.7e9]

    def datagrams(peers: int, n: int):
        def prepare() -> tuple[float, list[bytes]]:
            clock[0] += 0.2
            return clock[0], _batch(int(clock[0] * 1e6), peers, n)
        return prepare

    def fuse(arg: tuple[float, list[bytes]]) -> None:
        agent.receive(*arg)

    a = np.zeros(10, np.float32)

    def numpy_calls(_) -> None:
        np.isfinite(a).all()
        a * 2
        a.sum()
        np.nonzero(a)
        a.astype(np.float64)

    works = (
        ("fuse 4 datagrams (N = 10 tick), µs", datagrams(4, 11), fuse),
        ("fuse 160 datagrams (N = 100), µs", datagrams(40, 100), fuse),
        ("5 different numpy calls, µs", lambda: None, numpy_calls),
    )
    print(f"{'work':<36}" + "".join(f"{'back to back' if s == 0 else f'after {s * 1e3:g} ms':>15}" for s in SLEEPS_S))
    for name, prepare, run in works:
        print(f"{name:<36}" + "".join(f"{_cost(prepare, run, s):>15.1f}" for s in SLEEPS_S))


if __name__ == "__main__":
    main()
