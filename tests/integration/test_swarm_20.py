"""Twenty real agent processes: uav-launch configs/swarm-20.toml (the test version of swarm-100).

Twenty uav-agent processes, one uav-sitl with twenty vehicles and the radio medium. UAV 1
(high-priority T0) is cut at 20 s and restored at 50 s; the run lasts 80 s, about 100 s of
wall time. All nineteen others must detect the loss within Δ + T, a neighbour must take T0,
UAV 1 must recover at a free target, and the medium's bandwidth figures reach the summary.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from agent.protocol import heartbeat as hb

pytestmark = [pytest.mark.integration, pytest.mark.slow(120)]  # an 80 s scenario in real time, 20 agents: 100 s measured
BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def summary(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("swarm20") / "run"
    r = subprocess.run([str(BIN / "uav-launch"), str(ROOT / "configs" / "swarm-20.toml"), "--out", str(out), "--no-plots"],
                       capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return json.loads((out / "summary.json").read_text())


def test_every_agent_detects_the_loss_and_it_is_replaced_and_recovered(summary: dict) -> None:
    assert summary["mode"] == "real" and summary["violations"] == []
    (loss,) = summary["losses"]
    assert loss["uav"] == 1 and loss["target"] == 0
    assert set(loss["detected_at_s"]) == {str(u) for u in range(2, 21)}
    bound = summary["params"]["lost_after_s"] + summary["params"]["heartbeat_period_s"]
    assert all(0 <= t - 20 <= bound for t in loss["detected_at_s"].values())
    assert loss["replacement"] is not None and loss["replacement"]["arrived_at_s"] < 50
    assert loss["recovery"] is not None and loss["recovery"]["arrived_at_s"] <= 80
    assert summary["min_separation_m"] >= 30.0


def test_the_medium_reports_the_swarm_bandwidth(summary: dict) -> None:
    bw = summary["bandwidth"]
    # 20 UAVs, full table, keyed, T = 0.5 s: one datagram of header + tag + 20 entries per period
    # (wire v1: 2076 B/s each, measured 2045: the medium's clock starts at the first datagram,
    # before everyone sends; wire v2: 2236 B/s, measured 2238.5)
    expected = (hb.HEADER_LEN + hb.TAG_LEN + 20 * hb.ENTRY_LEN) / 0.5
    assert 0.85 * expected <= bw["bytes_per_uav_s_mean"] <= 1.05 * expected
    assert bw["bytes_total"] > 0
