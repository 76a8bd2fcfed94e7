"""Range-limited radios and budgeted heartbeats: bytes on the air, detection against hops, bursts.

Figures for docs/performance.md ("Radio: range, bursts and budgeted heartbeats"). Each part
is seeded virtual time (the swarm of launcher/virtual.py, with the air of launcher/radio.py):

    .venv/bin/python benchmarks/bench_radio.py bytes           # B/UAV/s, full vs budgeted, N = 10, 30, 100, 300
    .venv/bin/python benchmarks/bench_radio.py onehop          # p99 detection, budgeted, one hop, 10 % loss
    .venv/bin/python benchmarks/bench_radio.py hops            # p99 detection against hop count (ladder, 1-4 hops)
    .venv/bin/python benchmarks/bench_radio.py bursts          # false losses, 20 % burst vs independent loss
    .venv/bin/python benchmarks/bench_radio.py channel         # a 250 kbit/s channel, 30 UAVs: full vs budgeted
    .venv/bin/python benchmarks/bench_radio.py big [N] [S]     # wall time of N UAVs x S s, range-limited, budgeted

Options: ``--seeds K`` runs per cell (default 6), ``--workers W`` (default 2).
"""
from __future__ import annotations

import argparse
import logging
import math
import sys
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from launcher.scenario import scenario_from_dict  # noqa: E402
from launcher.summary import detection_bound_s, summarize  # noqa: E402
from launcher.virtual import VirtualSwarm  # noqa: E402

T = 0.5
BUDGET = 1250  # bytes per period: under 25 % of the full table at N = 100 (5238 B)
K = 5  # rotation: 23 others per period cover 99 in 5 periods
BIG_BUDGET = 4200  # the 300-UAV run: 78 others per period, every entry within 4 periods


def protocol(mode: str, n: int, **kw) -> dict:
    return {"heartbeat_period_s": T, "control_period_s": 0.1, "cruise_speed_mps": 10.0, "avoidance_enabled": False,
            "max_swarm_size": max(256, n), "heartbeat_mode": mode, "heartbeat_budget_bytes": BUDGET,
            "relay_every_periods": K, **kw}


def grid(n: int, spacing: float = 60.0) -> list[tuple[float, float]]:
    side = math.ceil(math.sqrt(n))
    return [(spacing * (i % side), spacing * (i // side)) for i in range(n)]


def swarm_dict(name: str, pts: list[tuple[float, float]], proto: dict, radio: dict, duration: float, seed: int,
               events: list[dict] | None = None) -> dict:
    return {
        "name": name, "duration_s": duration, "seed": seed, "mission": {"altitude_m": 30.0},
        "protocol": proto, "radio": {"latency_s": 0.02, "jitter_s": 0.01, **radio},
        "targets": [{"id": i, "priority": 1 if i == 0 else 3, "points": [list(p)]} for i, p in enumerate(pts)],
        "uavs": [{"id": i + 1, "home": list(p), "target": i} for i, p in enumerate(pts)],
        "events": events or [],
    }


def run(d: dict) -> tuple[dict, list[dict]]:
    logging.getLogger("launcher.scenario").setLevel(logging.ERROR)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scn = scenario_from_dict(d)
    sw = VirtualSwarm(scn)
    rec = sw.run()
    return summarize(scn, "virtual", sw.seed, rec.events, rec.telemetry, bandwidth=sw.radio_summary()), rec.events


# -- bytes -------------------------------------------------------------------------------
def one_bytes(job: tuple[str, int]) -> tuple[str, int, float, float]:
    """Bytes per UAV per second at steady state: N cores on a grid, every datagram delivered to
    everyone (one hop), over PERIODS periods after the tables filled; the virtual swarm's radio
    path without its flight, which at N = 300 in full mode would take an hour."""
    from agent.protocol.core import Agent, VehicleSample
    from agent.protocol.mission import Mission

    mode, n = job
    scn = scenario_from_dict(swarm_dict(f"bytes-{mode}-{n}", grid(n), protocol(mode, n), {}, 30.0, 1))
    cfg, mission = scn.mission_file.protocol, Mission.from_file(scn.mission_file)
    agents = [Agent(u.id, mission, cfg) for u in scn.mission_file.uavs]
    t = 1_700_000_000.0
    per_uav: list[int] = []
    for k in range(2 + PERIODS):
        now = t + k * T
        sent = []
        for a, (x, y) in zip(agents, grid(n), strict=True):
            a.update_vehicle(now, VehicleSample(x, y, 30.0))
            sent.append(a.tick(now).datagrams)
        if k >= 2:
            per_uav += [sum(len(d) for d in dgs) for dgs in sent]
        flat = [d for dgs in sent for d in dgs]
        for a in agents:
            a.receive(now + 0.05, flat)
    per_s = np.array(per_uav) / T
    return mode, n, float(per_s.mean()), float(np.percentile(per_s, 99))


PERIODS = 8


def bench_bytes(workers: int) -> None:
    jobs = [(m, n) for n in (10, 30, 100, 300) for m in ("full", "budgeted")]
    with ProcessPoolExecutor(workers) as pool:
        got = {(m, n): (mean, p99) for m, n, mean, p99 in pool.map(one_bytes, jobs)}
    print(f"bytes per UAV per second (mean / p99 over UAV-periods), T = {T} s, unkeyed, budget {BUDGET} B/period, k = {K}")
    print("| N | full table | budgeted | budgeted / full |")
    print("|---|---|---|---|")
    for n in (10, 30, 100, 300):
        f, b = got[("full", n)], got[("budgeted", n)]
        print(f"| {n} | {f[0]:.0f} / {f[1]:.0f} | {b[0]:.0f} / {b[1]:.0f} | {b[0] / f[0]:.0%} |")


# -- detection ---------------------------------------------------------------------------
def detections(s: dict) -> list[tuple[int, float]]:
    """(hops, latency s) of every observer of every cut."""
    out = []
    for L in s["losses"]:
        for obs, t in L["detected_at_s"].items():
            out.append((L.get("hops", {}).get(obs, 1), t - L["cut_at_s"]))
    return out


def one_onehop(seed: int) -> list[tuple[int, float]]:
    n = 10
    events = [{"at_s": 30.0 + 20 * i, "action": "cut", "uav": i + 1} for i in range(3)]
    s, _ = run(swarm_dict("onehop", grid(n, 80.0), protocol("budgeted", n, heartbeat_budget_bytes=400,
                                                               relay_every_periods=2), {"loss": 0.1}, 100.0, seed, events))
    return detections(s)


def ladder(n_cols: int = 5) -> list[tuple[float, float]]:
    return [(300.0 * c, 250.0 * r) for r in range(2) for c in range(n_cols)]


def one_hops(job: tuple[str, float, int]) -> tuple[str, float, list[tuple[int, float]], int]:
    mode, loss, seed = job
    events = [{"at_s": 30.0, "action": "cut", "uav": 1}]
    proto = protocol(mode, 10, heartbeat_budget_bytes=400, relay_every_periods=2)
    s, ev = run(swarm_dict("hops", ladder(), proto, {"loss": loss, "range": {"range_m": 400.0}}, 45.0, seed, events))
    false = sum(1 for e in ev if e["kind"] == "lost" and e["subject"] != 1 and e["uav"] != 1)
    return mode, loss, detections(s), false


def p99(xs: list[float]) -> float:
    return float(np.percentile(xs, 99)) if xs else math.nan


def bench_onehop(seeds: int, workers: int) -> None:
    with ProcessPoolExecutor(workers) as pool:
        lat = [t for got in pool.map(one_onehop, range(seeds)) for _, t in got]
    delta = 4 * T
    print(f"budgeted (400 B/period, k = 2), 10 UAVs in one hop, 10 % loss, {seeds} runs x 3 cuts: "
          f"{len(lat)} detections, p50 {np.median(lat):.2f} s, p99 {p99(lat):.2f} s, max {max(lat):.2f} s "
          f"(Δ + 2T = {delta + 2 * T:.2f} s)")


def bench_hops(seeds: int, workers: int) -> None:
    from agent.protocol.config import ProtocolConfig
    from launcher.scenario import RadioSpec

    jobs = [(m, loss, s) for m in ("full", "budgeted") for loss in (0.0, 0.1) for s in range(seeds)]
    cells: dict[tuple[str, float, int], list[float]] = {}
    false: dict[tuple[str, float], int] = {}
    with ProcessPoolExecutor(workers) as pool:
        for mode, loss, got, f in pool.map(one_hops, jobs):
            false[(mode, loss)] = false.get((mode, loss), 0) + f
            for h, t in got:
                cells.setdefault((mode, loss, h), []).append(t)
    print(f"detection latency against hop count: 10-UAV ladder, range 400 m, T = {T} s, Δ = 4T, {seeds} runs per cell "
          "(budgeted: 400 B/period, k = 2)")
    print("| mode | loss | 1 hop | 2 hops | 3 hops | 4 hops | false losses |")
    print("|---|---|---|---|---|---|---|")
    for mode in ("full", "budgeted"):
        cfg = ProtocolConfig(**protocol(mode, 10, heartbeat_budget_bytes=400, relay_every_periods=2))
        radio = RadioSpec.model_validate({"latency_s": 0.02, "jitter_s": 0.01})
        for loss in (0.0, 0.1):
            row = [f"p99 {p99(cells.get((mode, loss, h), [])):.2f} (≤ {detection_bound_s(cfg, radio, h):.2f})" for h in (1, 2, 3, 4)]
            print(f"| {mode} | {loss:.0%} | " + " | ".join(row) + f" | {false[(mode, loss)]} |")


# -- bursts ------------------------------------------------------------------------------
def one_bursts(job: tuple[str, str, int, float]) -> tuple[str, str, int, float]:
    mode, kind, seed, duration = job
    radio = {"loss": 0.2} if kind == "independent" else {"burst": {"mean_good_s": 4.0, "mean_bad_s": 1.0}}
    n = 10
    _, ev = run(swarm_dict("bursts", grid(n, 80.0), protocol(mode, n, heartbeat_budget_bytes=400, relay_every_periods=2),
                           radio, duration, seed))
    return mode, kind, sum(1 for e in ev if e["kind"] == "lost"), n * (n - 1) * duration


def bench_bursts(seeds: int, workers: int, duration: float = 300.0) -> None:
    from benchmarks.false_loss import poisson_interval

    jobs = [(m, k, s, duration) for m in ("full", "budgeted") for k in ("independent", "burst") for s in range(seeds)]
    cells: dict[tuple[str, str], list[float]] = {}
    with ProcessPoolExecutor(workers) as pool:
        for mode, kind, count, exposure in pool.map(one_bursts, jobs):
            c = cells.setdefault((mode, kind), [0, 0.0])
            c[0] += count
            c[1] += exposure
    print(f"false losses per 10^6 UAV-seconds, 10 UAVs in one hop, T = {T} s, Δ = 4T, {seeds} runs x {duration:.0f} s; "
          "burst: Gilbert-Elliott, 4 s good / 1 s bad (all lost) on average, 20 % in all")
    print("| mode | 20 % independent | 20 % in bursts |")
    print("|---|---|---|")
    for mode in ("full", "budgeted"):
        row = []
        for kind in ("independent", "burst"):
            k, e = cells[(mode, kind)]
            lo, hi = poisson_interval(int(k), e)
            row.append(f"{k / e * 1e6:.3g} [{lo * 1e6:.3g}–{hi * 1e6:.3g}] ({int(k)})")
        print(f"| {mode} | " + " | ".join(row) + " |")


# -- channel -----------------------------------------------------------------------------
def one_channel(job: tuple[str, int]) -> tuple[str, int, dict, int]:
    mode, seed = job
    n = 30
    radio = {"capacity": {"bytes_per_s": 31250, "max_queue_s": 0.45}}  # 250 kbit/s, everyone in range
    events = [{"at_s": 40.0, "action": "cut", "uav": 1}]
    s, ev = run(swarm_dict("channel", grid(n, 60.0), protocol(mode, n, heartbeat_budget_bytes=400, relay_every_periods=4),
                           radio, 80.0, seed, events))
    false = sum(1 for e in ev if e["kind"] == "lost" and e["subject"] != 1 and e["uav"] != 1)
    return mode, seed, s["bandwidth"], false


def bench_channel(seeds: int, workers: int) -> None:
    jobs = [(m, s) for m in ("full", "budgeted") for s in range(seeds)]
    with ProcessPoolExecutor(workers) as pool:
        got = list(pool.map(one_channel, jobs))
    print(f"a 250 kbit/s channel (31 250 B/s) shared by 30 UAVs in one hop, queue 0.45 s, 80 s, {seeds} runs per mode "
          "(budgeted: 400 B/period, k = 4)")
    print("| mode | B/UAV/s | utilisation | channel_full drops | queued | false losses |")
    print("|---|---|---|---|---|---|")
    for mode in ("full", "budgeted"):
        rows = [(bw, f) for m, _, bw, f in got if m == mode]
        print(f"| {mode} | {np.mean([b['bytes_per_uav_s_mean'] for b, _ in rows]):.0f} | "
              f"{np.mean([b['utilisation']['mean'] for b, _ in rows]):.2f} | "
              f"{sum(b['counters']['channel_full'] for b, _ in rows)} | {sum(b['counters']['queued'] for b, _ in rows)} | "
              f"{sum(f for _, f in rows)} |")


# -- big ---------------------------------------------------------------------------------
def bench_big(n: int, duration: float) -> None:
    pts = grid(n, 100.0)  # a square of side 100·⌈√N⌉ m
    events = [{"at_s": duration / 3, "action": "cut", "uav": 1}, {"at_s": 2 * duration / 3, "action": "restore", "uav": 1}]
    # many hops: Δ = 8T, and a budget whose rotation (78 others per period, k = 4 for 300) stays within it
    proto = protocol("budgeted", n, heartbeat_budget_bytes=BIG_BUDGET, relay_every_periods=4, lost_after_periods=8)
    d = swarm_dict(f"big-{n}", pts, proto, {"range": {"range_m": 600.0}}, duration, 0, events)
    t0 = time.perf_counter()
    s, ev = run(d)
    wall = time.perf_counter() - t0
    bw = s["bandwidth"]
    lost = s["losses"][0]
    hops = lost.get("hops", {})
    print(f"{n} UAVs x {duration:.0f} s, range 600 m over a {100 * math.ceil(math.sqrt(n))} m square, budgeted "
          f"({BIG_BUDGET} B/period, k = 4, Δ = 8T): wall {wall:.1f} s; {bw['bytes_per_uav_s_mean']:.0f} B/UAV/s; "
          f"UAV 1 detected by {len(lost['detected_at_s'])} of {n - 1} (up to {max(hops.values(), default=0)} hops); "
          f"lost events {sum(1 for e in ev if e['kind'] == 'lost')}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=["bytes", "onehop", "hops", "bursts", "channel", "big"])
    ap.add_argument("args", nargs="*", type=float)
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args(argv)
    if a.what == "bytes":
        bench_bytes(a.workers)
    elif a.what == "onehop":
        bench_onehop(a.seeds, a.workers)
    elif a.what == "hops":
        bench_hops(a.seeds, a.workers)
    elif a.what == "bursts":
        bench_bursts(a.seeds, a.workers)
    elif a.what == "channel":
        bench_channel(a.seeds, a.workers)
    else:
        bench_big(int(a.args[0]) if a.args else 300, a.args[1] if len(a.args) > 1 else 600.0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
