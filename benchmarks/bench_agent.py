"""CPU and memory of one uav-agent process with N simulated peers, uvloop vs asyncio.

    .venv/bin/python benchmarks/bench_agent.py                 # N = 10 and 100, both loops
    .venv/bin/python benchmarks/bench_agent.py --n 100 --measure-s 30
    .venv/bin/python benchmarks/bench_agent.py --n 100 --measure-s 40 --repeat 3   # median of 3, interleaved

For each (N, event loop) one real uav-agent process flies one vehicle of a real uav-sitl
process (MAVLink over TCP: telemetry in, setpoints out) while a sender process broadcasts
heartbeats of N peers every T = 0.5 s on loopback, built with the core's own encoder
(agent.heartbeat.encode). With ``--relay full`` (default) every peer sends its whole fused
table, as the protocol does (N entries each, split over datagrams by the budget); with
``--relay own`` only its own entry (a lower bound).

CPU% is the agent's time on a CPU over the wall-clock window (/proc/PID/schedstat, in ns;
utime+stime from /proc/PID/stat, in 10 ms ticks, where schedstat is missing), after a
warm-up that starts once the vehicle is flying (take-off is not the steady state); RSS is
VmRSS at the end of the window and VmHWM (peak); wake/s the agent's voluntary context
switches a second (each costs it more than the work it wakes for). With ``--repeat K`` every
(N, loop) runs K times, the runs interleaved so a slow minute of the machine does not land
on one configuration, and the table gives the median CPU with its range and the largest
RSS. Loopback only, bounded in time, stops by itself.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

BIN = Path(sys.executable).parent
PERIOD_S = 0.5

MISSION = """
duration_s = 86400
[mission]
altitude_m = 20.0
[protocol]
heartbeat_period_s = {period}
max_swarm_size = 256
[[targets]]
id = 0
priority = 1
points = [[10, 0]]
[[uavs]]
id = 1
home = [0, 0]
target = 0
"""


def sender(n: int, port: int, period: float, relay: str, seconds: float) -> None:
    """Broadcast heartbeats of n peers (IDs 1000..) every period, for at most ``seconds``."""
    from agent.protocol import heartbeat as hb

    entries = hb.empty_entries(n)
    entries["uav"] = [1000 + i for i in range(n)]
    entries["valency"] = n
    entries["total"] = n + 1
    entries["mode"] = int(hb.Mode.ON_TARGET)
    entries["replacement"] = hb.NONE_ID
    entries["target"] = hb.NONE_ID
    entries["want"] = hb.NONE_ID
    for i in range(n):  # a grid well away from the agent's own target
        entries["f"][i] = (400 + 40 * (i % 10), 400 + 40 * (i // 10), 20.0, 0, 0, 0, 0)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
    s.bind(("127.0.0.1", 0))
    dest = ("127.255.255.255", port)
    seqs = [0] * n
    end = time.monotonic() + seconds
    next_t = time.monotonic()
    # peers are not synchronised: peer i sends at phase i/n of the period
    while time.monotonic() < end:
        for i in range(n):
            time.sleep(max(0.0, next_t + period * i / n - time.monotonic()))
            now_us = int(time.time() * 1e6)
            entries["gps_us"] = now_us
            others = entries[:0] if relay == "own" else (entries[:i] if i == n - 1 else
                                                        np.concatenate((entries[:i], entries[i + 1:])))
            for dg in hb.encode(1000 + i, seqs[i], now_us, entries[i:i + 1], others):
                s.sendto(dg, dest)
                seqs[i] += 1
        next_t += period


def _free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _free_udp() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpu_s(pid: int) -> float:
    try:
        return int(Path(f"/proc/{pid}/schedstat").read_text().split()[0]) / 1e9
    except (OSError, ValueError, IndexError):
        pass
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _proc_status(pid: int) -> dict[str, str]:
    """/proc/PID/status as field: value."""
    kv = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        k, _, v = line.partition(":")
        kv[k] = v.strip()
    return kv


def _sleeps(pid: int) -> int:
    """How many times the process has gone to sleep and woken (voluntary context switches)."""
    return int(_proc_status(pid).get("voluntary_ctxt_switches", 0))


def _mem_mb(pid: int) -> tuple[float, float]:
    kv = _proc_status(pid)
    return int(kv["VmRSS"].split()[0]) / 1024, int(kv["VmHWM"].split()[0]) / 1024


def _status(port: int) -> dict | None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(1.0)
        try:
            s.sendto(b'{"op":"status"}', ("127.0.0.1", port))
            return json.loads(s.recvfrom(65536)[0])
        except OSError:
            return None


def run_one(n: int, loop: str, vehicle_port: int, tmp: Path, args) -> dict:
    mission = tmp / "mission.toml"
    mission.write_text(MISSION.format(period=PERIOD_S))
    hb_port, status_port = _free_udp(), _free_udp()
    agent = subprocess.Popen(
        [str(BIN / "uav-agent"), "--id", "1", "--mavlink", f"tcp:127.0.0.1:{vehicle_port}", "--mission", str(mission),
         "--peers", f"127.255.255.255:{hb_port}", "--bind", "127.0.0.1", "--status", f"127.0.0.1:{status_port}",
         "--loop", loop, "--clock-wait", "0", "--log-level", "warning", "--log-file", str(tmp / f"agent-{n}-{loop}.log")],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    send = subprocess.Popen(
        [sys.executable, __file__, "--sender", str(n), str(hb_port), args.relay,
         str(args.warmup_s + args.measure_s + 130)],  # stopped when the run ends
        stdout=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 120
        while ((_status(status_port) or {}).get("vehicle") or {}).get("phase") != "flying":
            if time.monotonic() > deadline or agent.poll() is not None:
                raise RuntimeError(f"the vehicle is not flying; see {tmp}/agent-{n}-{loop}.log")
            time.sleep(0.5)
        time.sleep(args.warmup_s)
        st0 = _status(status_port) or {}
        c0, v0, w0 = _cpu_s(agent.pid), _sleeps(agent.pid), time.monotonic()
        time.sleep(args.measure_s)
        if agent.poll() is not None:
            raise RuntimeError(f"uav-agent exited with {agent.returncode}; see {tmp}/agent-{n}-{loop}.log")
        c1, v1, w1 = _cpu_s(agent.pid), _sleeps(agent.pid), time.monotonic()
        rss, hwm = _mem_mb(agent.pid)
        st1 = _status(status_port) or {}
    finally:
        send.terminate()
        agent.send_signal(signal.SIGTERM)
        agent.wait(10)
        send.wait(10)
    tin0 = (st0.get("transport") or {}).get("datagrams_in", 0)
    tin1 = (st1.get("transport") or {}).get("datagrams_in", 0)
    return {
        "n": n, "loop": loop, "cpu_pct": 100.0 * (c1 - c0) / (w1 - w0), "rss_mb": rss, "peak_rss_mb": hwm,
        "wakeups_per_s": (v1 - v0) / (w1 - w0),
        "datagrams_per_s": (tin1 - tin0) / (w1 - w0), "peers": len(st1.get("peers", [])),
        "phase": (st1.get("vehicle") or {}).get("phase"),
        "kernel_drops": (st1.get("transport") or {}).get("kernel_drops", 0) - (st0.get("transport") or {}).get("kernel_drops", 0),
    }


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--sender":
        sender(int(sys.argv[2]), int(sys.argv[3]), PERIOD_S, sys.argv[4], float(sys.argv[5]))
        return 0
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", default="10,100", help="peer counts (default 10,100)")
    p.add_argument("--loops", default="uvloop,asyncio")
    p.add_argument("--warmup-s", type=float, default=10.0, help="from when the vehicle is flying")
    p.add_argument("--measure-s", type=float, default=20.0)
    p.add_argument("--relay", choices=("full", "own"), default="full")
    p.add_argument("--repeat", type=int, default=1, help="runs per (N, loop), interleaved (default 1)")
    args = p.parse_args()
    ns = [int(v) for v in args.n.split(",")]
    loops = args.loops.split(",")
    runs = [(n, lp) for _ in range(max(1, args.repeat)) for n in ns for lp in loops]
    for _ in range(200):
        base = random.randrange(20000, 60000 - 10 * len(runs))
        if all(_free(base + 10 * i) for i in range(len(runs))):
            break
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        sitl = subprocess.Popen(
            [str(BIN / "uav-sitl"), "--count", str(len(runs)), "--homes", ";".join("0,0" for _ in runs),
             "--boot-delay", "1", "--base-port", str(base), "--no-udp", "--control", "off"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )
        try:
            deadline = time.monotonic() + 30
            while _free(base + 10 * (len(runs) - 1)):
                if time.monotonic() > deadline or sitl.poll() is not None:
                    print("uav-sitl did not start", file=sys.stderr)
                    return 1
                time.sleep(0.1)
            results = [run_one(n, lp, base + 10 * i, tmp, args) for i, (n, lp) in enumerate(runs)]
        finally:
            sitl.terminate()
            sitl.wait(10)
    print(f"uav-agent, T = {PERIOD_S} s, relay = {args.relay}, warm-up {args.warmup_s:g} s, window {args.measure_s:g} s"
          + (f", median of {args.repeat} runs [range]" if args.repeat > 1 else ""))
    print(f"{'N':>4} {'loop':<8} {'CPU % core':>16} {'RSS MB':>7} {'peak MB':>8} {'wake/s':>7} {'dgram/s':>8} {'peers':>6} {'drops':>6} {'vehicle':<8}")
    for n in ns:
        for lp in loops:
            rs = [r for r in results if r["n"] == n and r["loop"] == lp]
            cpus = sorted(r["cpu_pct"] for r in rs)
            cpu = f"{statistics.median(cpus):.2f}" + (f" [{cpus[0]:.2f}-{cpus[-1]:.2f}]" if len(cpus) > 1 else "")
            last = rs[-1]
            print(f"{n:>4} {lp:<8} {cpu:>16} {max(r['rss_mb'] for r in rs):>7.1f} {max(r['peak_rss_mb'] for r in rs):>8.1f} "
                  f"{statistics.median(r['wakeups_per_s'] for r in rs):>7.2f} {statistics.median(r['datagrams_per_s'] for r in rs):>8.0f} {last['peers']:>6} "
                  f"{sum(r['kernel_drops'] for r in rs):>6} {last['phase'] or '-':<8}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
