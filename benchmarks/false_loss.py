"""False losses under radio loss, by slack and loss rate, in false losses per 10⁶ UAV-seconds.

Nobody is cut, frozen or partitioned here, so every ``lost`` event is a false loss. Each cell
of the table is a set of seeded virtual-time runs: 10 UAVs hovering on their targets for
``--duration`` seconds, independent loss on every link, and a latency chosen so that Δ
leaves ``n`` heartbeats of slack: n = ⌊(Δ − latency − jitter − control period) / T⌋
(``ProtocolConfig.slack_heartbeats``). The rate is

    false losses / (UAV-seconds observed)  × 10⁶,

where one UAV-second is one observer watching one peer for one second (an observer of N − 1
peers contributes N − 1 per second), and the 95 % interval is the exact Poisson one.

Two runs with different ``--seed`` must agree within their intervals: that is how the
table in docs/protocol.md was checked.

    .venv/bin/python benchmarks/false_loss.py [--seed 0] [--runs 6] [--duration 300] [--workers 2]
"""
from __future__ import annotations

import argparse
import math
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from launcher.scenario import scenario_from_dict  # noqa: E402
from launcher.virtual import VirtualSwarm  # noqa: E402

N_UAVS = 10
PERIOD_S = 0.5
CONTROL_S = 0.1
JITTER_S = 0.01
SLACKS = (1, 2, 3)
LOSSES = (0.05, 0.15, 0.25, 0.35)


def latency_for(slack: int) -> float:
    """The latency that leaves exactly ``slack`` heartbeats in Δ = 4T (mid-way in its band)."""
    delta = 4 * PERIOD_S
    return max(0.0, delta - JITTER_S - CONTROL_S - (slack + 0.5) * PERIOD_S)


def scenario(slack: int, loss: float, seed: int, duration_s: float) -> dict:
    pts = [(80.0 * (i % 5), 80.0 * (i // 5)) for i in range(N_UAVS)]
    return {
        "name": f"false-loss-n{slack}-p{loss}", "duration_s": duration_s, "seed": seed,
        "mission": {"altitude_m": 20.0},
        "protocol": {"heartbeat_period_s": PERIOD_S, "control_period_s": CONTROL_S, "avoidance_enabled": False},
        "radio": {"latency_s": latency_for(slack), "jitter_s": JITTER_S, "loss": loss},
        "targets": [{"id": i, "priority": 1 if i == 0 else 3, "points": [list(p)]} for i, p in enumerate(pts)],
        "uavs": [{"id": i + 1, "home": list(p), "target": i} for i, p in enumerate(pts)],
    }


def one_run(args: tuple[int, float, int, float]) -> tuple[int, float, int, float]:
    slack, loss, seed, duration_s = args
    import logging
    import warnings

    logging.getLogger("launcher.scenario").setLevel(logging.ERROR)  # slack below 3 is the point here
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scn = scenario_from_dict(scenario(slack, loss, seed, duration_s))
    events = VirtualSwarm(scn).run().events
    false = sum(1 for e in events if e.get("kind") == "lost")
    observed = N_UAVS * (N_UAVS - 1) * duration_s
    return slack, loss, false, observed


def _poisson_cdf(k: int, mu: float) -> float:
    """P(X ≤ k) for X ~ Poisson(mu), summed in log space."""
    if mu <= 0:
        return 1.0
    term = -mu
    total = math.exp(term)
    for i in range(1, k + 1):
        term += math.log(mu) - math.log(i)
        total += math.exp(term)
    return min(1.0, total)


def _solve(f, lo: float, hi: float) -> float:
    """The root of a decreasing ``f`` in [lo, hi], by bisection."""
    for _ in range(100):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if f(mid) > 0 else (lo, mid)
    return (lo + hi) / 2


def poisson_interval(k: int, exposure: float) -> tuple[float, float]:
    """Exact (Garwood) 95 % interval of a Poisson rate with ``k`` events over ``exposure``."""
    if k > 5000:  # the normal approximation is exact enough there, and the sums get long
        half = 1.96 * math.sqrt(k)
        return (k - half) / exposure, (k + half) / exposure
    top = k + 10 * math.sqrt(k + 1) + 10
    lo = 0.0 if k == 0 else _solve(lambda mu: 0.025 - (1 - _poisson_cdf(k - 1, mu)), 0.0, top)
    hi = _solve(lambda mu: _poisson_cdf(k, mu) - 0.025, 0.0, top)
    return lo / exposure, hi / exposure


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--runs", type=int, default=6, help="runs per cell")
    ap.add_argument("--duration", type=float, default=300.0, help="scenario seconds per run")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args(argv)
    jobs = [(n, p, a.seed * 1000 + r, a.duration) for n in SLACKS for p in LOSSES for r in range(a.runs)]
    cells: dict[tuple[int, float], list[float]] = {}
    with ProcessPoolExecutor(a.workers) as pool:
        for n, p, k, exposure in pool.map(one_run, jobs):
            c = cells.setdefault((n, p), [0, 0.0])
            c[0] += k
            c[1] += exposure
    print(f"false losses per 10^6 UAV-seconds (95 % interval); seed {a.seed}, {a.runs} runs × {a.duration:.0f} s per cell")
    print("| n | " + " | ".join(f"{p:.0%} loss" for p in LOSSES) + " |")
    print("|---|" + "---|" * len(LOSSES))
    for n in SLACKS:
        row = []
        for p in LOSSES:
            count, seconds = cells[(n, p)]
            lo, hi = poisson_interval(int(count), seconds)
            row.append(f"{count / seconds * 1e6:.3g} [{lo * 1e6:.3g}–{hi * 1e6:.3g}] ({int(count)})")
        print(f"| {n} | " + " | ".join(row) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
