"""CPU cost of ``uav-sitl``: N vehicles at a given physics rate with default telemetry.

Starts ``python -m sitl`` as a subprocess, listens on every vehicle's UDP stream port
and connects a TCP client to every vehicle, drains what arrives, and (unless --idle)
flies every vehicle: GUIDED, arm, take off, then a position target 5 km away, so the
physics runs for all of them during the measurement. It then reads the server's CPU
time from /proc over a fixed wall interval and prints the share of one core and the CPU
per vehicle.

    .venv/bin/python benchmarks/bench_sitl.py --count 100 --rate 50 --seconds 10 [--idle]
"""
from __future__ import annotations

import argparse
import contextlib
import os
import random
import selectors
import socket
import subprocess
import sys
import time
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavkit.net import connected_to_itself
from sitl.control import request_sync

REPO = Path(__file__).resolve().parents[1]
TICKS = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    """utime + stime of a running process, from /proc/<pid>/stat."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS


def open_udp(ports: list[int]) -> list[socket.socket]:
    socks = []
    for port in ports:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", port))
        s.setblocking(False)
        socks.append(s)
    return socks


def connect_tcp(ports: list[int], deadline: float) -> list[socket.socket]:
    socks = []
    for port in ports:
        while True:
            try:
                s = socket.create_connection(("127.0.0.1", port), timeout=1)
                if connected_to_itself(s):  # reached itself before the server was up
                    s.close()
                    raise ConnectionRefusedError(port)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
        s.setblocking(False)
        socks.append(s)
    return socks


def drain(socks: list[socket.socket], seconds: float) -> int:
    """Read everything that arrives for ``seconds``; returns the bytes received."""
    sel = selectors.DefaultSelector()
    for s in socks:
        sel.register(s, selectors.EVENT_READ)
    total, end = 0, time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        for key, _ in sel.select(timeout=min(left, 0.1)):
            with contextlib.suppress(BlockingIOError):
                total += len(key.fileobj.recv(65536))  # type: ignore[union-attr]
    sel.close()
    return total


def fly_all(socks: list[socket.socket], step: str) -> None:
    """Send every vehicle (system IDs 1..N, one TCP socket each) the next step of a flight."""
    for sysid, s in enumerate(socks, start=1):
        mav = mavlink.MAVLink(None, srcSystem=250, srcComponent=190)
        if step == "takeoff":
            msgs = [mav.command_long_encode(sysid, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0),
                    mav.command_long_encode(sysid, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0),
                    mav.command_long_encode(sysid, 1, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 30)]
        else:
            msgs = [mav.set_position_target_local_ned_encode(
                0, sysid, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b110111111000, 5000, 0, -30, 0, 0, 0, 0, 0, 0, 0, 0)]
        s.setblocking(True)
        s.sendall(b"".join(m.pack(mav) for m in msgs))
        s.setblocking(False)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=100)
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--warmup", type=float, default=3.0)
    ap.add_argument("--idle", action="store_true", help="leave the vehicles on the ground")
    args = ap.parse_args()
    base = random.Random().randrange(20000, 40000)
    tcp_ports = [base + 10 * i for i in range(args.count)]
    udp_ports = [base + 5 + 10 * i for i in range(args.count)]
    socks = open_udp(udp_ports)
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl", "--count", str(args.count), "--rate", str(args.rate),
         "--base-port", str(base), "--out-base-port", str(base + 5), "--control", f"127.0.0.1:{base - 3}",
         "--boot-delay", "1", "--log-level", "WARNING"], cwd=REPO)
    try:
        tcp = connect_tcp(tcp_ports, time.monotonic() + 20)
        socks += tcp
        drain(socks, 1.5)  # boot delay
        if not args.idle:
            fly_all(tcp, "takeoff")
            drain(socks, 2.0)
            fly_all(tcp, "goto")
        drain(socks, args.warmup)
        cpu0, wall0 = cpu_seconds(proc.pid), time.monotonic()
        received = drain(socks, args.seconds)
        cpu1, wall1 = cpu_seconds(proc.pid), time.monotonic()
        status = request_sync("127.0.0.1", base - 3, {"op": "status"})["vehicles"]
        moving = sum(1 for v in status if v["armed"] and abs(v["velocity"]["vy"]) > 1.0)
    finally:
        proc.send_signal(2)
        proc.wait(timeout=20)
        for s in socks:
            s.close()
    share = (cpu1 - cpu0) / (wall1 - wall0)
    print(f"vehicles={args.count} rate={args.rate:g}Hz flying={'no' if args.idle else 'yes'} "
          f"interval={wall1 - wall0:.1f}s")
    print(f"server CPU: {100 * share:.1f}% of one core, {1e6 * share / args.count:.0f} us CPU per vehicle "
          f"per second, {received / (wall1 - wall0) / 1024:.0f} KiB/s telemetry received")
    print(f"vehicles armed and flying at the end: {moving}/{args.count}")
    print("within one core" if share < 1.0 else "OVER one core")
    return 0 if share < 1.0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
