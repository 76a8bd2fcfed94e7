"""A real swarm at scale: ``uav-launch`` with one agent process per UAV, one ``uav-sitl`` and the medium.

Runs a scenario in real mode (default ``configs/swarm-100.toml``: 100 agents, a cut, a
replacement and a recovery) and reports, from /proc while it runs:

- CPU of the whole swarm (every process under uav-launch, and each kind apart: agents,
  sitl, medium, launcher), in cores over the scenario;
- RSS: the sum and the largest agent's, at the last sample;
- start-up: from the command to the scenario's time 0 (every vehicle armed, run.json);
- kernel drops: the host's UDP receive-buffer errors during the run (/proc/net/snmp:
  ``RcvbufErrors``; host-wide, so other work on the machine counts too);
- detection p50/p99/max of the summary's losses, and its violations.

    .venv/bin/python benchmarks/bench_real_swarm.py [configs/swarm-100.toml] [--out RUN]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
TICK = os.sysconf("SC_CLK_TCK")
PAGE = os.sysconf("SC_PAGE_SIZE")


def udp_rcvbuf_errors() -> int:
    lines = [ln.split() for ln in Path("/proc/net/snmp").read_text().splitlines() if ln.startswith("Udp:")]
    head, vals = lines[0], lines[1]
    return int(vals[head.index("RcvbufErrors")])


def children_of(pid: int) -> list[int]:
    """Every descendant of ``pid`` (by /proc's parent links)."""
    parent: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                parent[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
    out, frontier = [], [pid]
    while frontier:
        p = frontier.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        out += kids
        frontier += kids
    return out


def sample(pid: int) -> tuple[float, int, str] | None:
    """CPU seconds so far, RSS bytes and the kind of one process, or None once it is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return None
    cpu = (int(stat[11]) + int(stat[12])) / TICK
    rss = int(stat[21]) * PAGE
    kind = ("agent" if "uav-agent" in cmd else "sitl" if "uav-sitl" in cmd else "medium" if "launcher.medium" in cmd
            else "launcher" if "uav-launch" in cmd else "other")
    return cpu, rss, kind


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default=str(ROOT / "configs" / "swarm-100.toml"))
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    out = a.out or Path(tempfile.mkdtemp(prefix="real-swarm-")) / "run"
    drops0 = udp_rcvbuf_errors()
    wall0 = time.time()
    proc = subprocess.Popen([str(BIN / "uav-launch"), a.scenario, "--out", str(out), "--no-plots"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    cpu: dict[int, tuple[float, str]] = {}
    rss: dict[int, tuple[int, str]] = {}
    history: list[tuple[float, dict[int, float]]] = []  # (wall time, CPU s per process so far)
    while proc.poll() is None:
        live = {}
        for pid in [proc.pid, *children_of(proc.pid)]:
            s = sample(pid)
            if s is not None:
                cpu[pid] = (s[0], s[2])
                live[pid] = (s[1], s[2])
        if live:
            rss = live
        history.append((time.time(), {p: c for p, (c, _) in cpu.items()}))
        time.sleep(1.0)
    wall = time.time() - wall0
    err = proc.stderr.read().decode() if proc.stderr else ""
    if proc.returncode != 0:
        print(err[-3000:], file=sys.stderr)
        return 1
    drops = udp_rcvbuf_errors() - drops0
    summary = json.loads((out / "summary.json").read_text())
    run = json.loads((out / "run.json").read_text())
    startup = run["t0_unix"] - wall0
    flown = wall - startup
    since = next((h for t, h in history if t >= run["t0_unix"]), {})  # the first sample after time 0
    by_kind: dict[str, float] = {}
    for p, (c, kind) in cpu.items():
        by_kind[kind] = by_kind.get(kind, 0.0) + c - since.get(p, 0.0)
    lat = [t - L["cut_at_s"] for L in summary["losses"] for t in L["detected_at_s"].values()]
    agents_rss = [r for r, k in rss.values() if k == "agent"]
    n = len(summary["uavs"])
    print(f"{summary['scenario']}: {n} agents, wall {wall:.0f} s (start-up {startup:.1f} s, then {flown:.0f} s)")
    print("CPU after time 0, cores: " + ", ".join(f"{k} {v / flown:.2f}" for k, v in sorted(by_kind.items()))
          + f"; all {sum(by_kind.values()) / flown:.2f} (per agent {by_kind.get('agent', 0) / flown / n * 100:.2f} % of a core)")
    if agents_rss:
        print(f"RSS: all {sum(r for r, _ in rss.values()) / 2**20:.0f} MB, agents {np.mean(agents_rss) / 2**20:.1f} MB mean, "
              f"{max(agents_rss) / 2**20:.1f} MB max")
    print(f"kernel UDP receive-buffer drops during the run (host-wide): {drops}")
    if lat:
        print(f"detection: {len(lat)} observers, p50 {np.median(lat):.2f} s, p99 {np.percentile(lat, 99):.2f} s, "
              f"max {max(lat):.2f} s (Δ + T + 0.5 s = {summary['params']['lost_after_s'] + summary['params']['heartbeat_period_s'] + 0.5:.2f} s)")
    for L in summary["losses"]:
        print(f"replacement {L['replacement']}, recovery {L['recovery']}")
    print(f"bandwidth {summary.get('bandwidth')}")
    print(f"violations: {summary['violations'] or 'none'}; run directory {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
