"""The bounded flood benchmark against real keyed processes, cut to 10^5 datagrams in 5 s.

``benchmarks/bench_security.py --flood N`` starts uav-sitl and three keyed uav-agent
processes, records real heartbeats and floods one agent with forged, replayed and malformed
datagrams; it exits 0 only when none was accepted, nothing changed and nobody was held
lost. The full run (10^6) and its figures are in docs/performance.md (Security).
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.integration, pytest.mark.slow(30)]
ROOT = Path(__file__).resolve().parents[2]


def test_a_bounded_flood_changes_nothing() -> None:
    done = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_security.py"), "--flood", "100000", "--rate", "20000"],
                          capture_output=True, text=True, timeout=150)
    assert done.returncode == 0, done.stdout + done.stderr
    assert ": 0 accepted" in done.stdout and "targets unchanged, events none" in done.stdout, done.stdout
