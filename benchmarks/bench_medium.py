"""CPU of the radio medium relaying a 100-UAV swarm's heartbeats, with and without sendmmsg.

A real ``python -m launcher.medium`` process with N agents (loopback sockets that only
receive); one sender offers the full table's load, N × ⌈N / 26⌉ datagrams of 1400 bytes
per period T = 0.5 s (N = 100: 800 datagrams a second, 79 200 deliveries), for ``--seconds``.
The medium's CPU is read from /proc before and after.

    .venv/bin/python benchmarks/bench_medium.py [--n 100] [--seconds 20]
"""
from __future__ import annotations

import argparse
import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from agent.protocol import heartbeat as hb  # noqa: E402
from launcher.procs import free_port  # noqa: E402
from sitl.control import request_sync  # noqa: E402

TICK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(stat[11]) + int(stat[12])) / TICK


def one(n: int, seconds: float, batch: bool) -> dict:
    taken: set[int] = set()
    listen, control = free_port(taken=taken), free_port(taken=taken)
    socks = []
    for _ in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        socks.append(s)
    argv = [sys.executable, "-m", "launcher.medium", "--listen", f"127.0.0.1:{listen}", "--control", f"127.0.0.1:{control}",
            "--latency", "0.02", "--jitter", "0.01", "--seed", "1"]
    argv += [a for i, s in enumerate(socks) for a in ("--agent", f"{i + 1}=127.0.0.1:{s.getsockname()[1]}")]
    if not batch:
        argv.append("--no-sendmmsg")
    proc = subprocess.Popen(argv, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 20
        while True:
            try:
                request_sync("127.0.0.1", control, {"op": "ping"})
                break
            except OSError:
                assert time.monotonic() < deadline, "medium did not start"
                time.sleep(0.05)
        per = math.ceil(n / (hb.max_entries(1400) - 1))
        rate = n * per / 0.5
        body = bytes(1400 - hb.HEADER_LEN)
        grams = [hb.HEADER.pack(hb.MAGIC, hb.VERSION, 0, 0, 0, u, 0, 0, 0) + body for u in range(1, n + 1)]
        out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        c0, t0 = cpu_s(proc.pid), time.monotonic()
        k = 0
        while (now := time.monotonic()) < t0 + seconds:
            due = int((now - t0) * rate)
            while k < due:
                out.sendto(grams[k % n], ("127.0.0.1", listen))
                k += 1
            time.sleep(0.002)
        time.sleep(0.2)  # the last deliveries
        wall = time.monotonic() - t0
        cpu = cpu_s(proc.pid) - c0
        st = request_sync("127.0.0.1", control, {"op": "status"})["counters"]
        return {"rate_in": k / wall, "deliveries_per_s": st.get("delivered", 0) / wall, "cpu_cores": cpu / wall,
                "us_per_delivery": cpu / max(1, st.get("delivered", 0)) * 1e6, "sendmmsg_calls": st.get("sendmmsg_calls", 0)}
    finally:
        proc.terminate()
        proc.wait(10)
        for s in socks:
            s.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--seconds", type=float, default=20.0)
    a = ap.parse_args(argv)
    for batch in (False, True):
        r = one(a.n, a.seconds, batch)
        print(f"{'sendmmsg' if batch else 'call_later + sendto'}: N = {a.n}, {r['rate_in']:.0f} datagrams/s in, "
              f"{r['deliveries_per_s']:.0f} deliveries/s, medium CPU {r['cpu_cores']:.2f} cores "
              f"({r['us_per_delivery']:.1f} µs per delivery, {r['sendmmsg_calls']} sendmmsg calls)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
