"""Four real uav-agent processes flying four vehicles of one real uav-sitl process.

Heartbeats go over loopback broadcast (127.255.255.255, SO_REUSEPORT shared port); each
agent drives its vehicle over MAVLink/TCP. One agent is stopped with SIGSTOP: the others
must report it lost within Δ + T (plus scheduling slack), and the nearest low-priority UAV
must take its high-priority target; after SIGCONT it recovers to the target left free.
"""
from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import pytest

from tests.integration.swarmkit import poll, protocol_events, query, run_swarm

pytestmark = pytest.mark.integration

HB_PERIOD_S = 0.5
LOST_AFTER_PERIODS = 4
DELTA_S = HB_PERIOD_S * LOST_AFTER_PERIODS
IDS = [514, 515, 516, 517]
HOMES = [(0.0, 0.0), (6.0, 0.0), (12.0, 0.0), (18.0, 0.0)]
# T0 is high priority (1) and held by 514; 515 on T1 (20 m away) is the nearest low-priority UAV to it.
TARGETS = [(0, 1, (25, 0)), (1, 3, (25, 20)), (2, 3, (-25, 20)), (3, 3, (-25, -20))]

MISSION = f"""
name = "agent-swarm-test"
duration_s = 3600

[origin]
lat = 1.2966
lon = 103.7764
alt = 0.0

[mission]
altitude_m = 15.0

[protocol]
heartbeat_period_s = {HB_PERIOD_S}
lost_after_periods = {LOST_AFTER_PERIODS}
control_period_s = 0.1
safe_altitude_m = 25.0
safety_radius_m = 4.0
cruise_speed_mps = 10.0
conflict_time_interval_s = 1.0
""" + "".join(
    f"""
[[targets]]
id = {tid}
priority = {prio}
points = [[{x}, {y}]]
"""
    for tid, prio, (x, y) in TARGETS
) + "".join(
    f"""
[[uavs]]
id = {uid}
home = [{hx}, {hy}]
target = {i}
"""
    for i, (uid, (hx, hy)) in enumerate(zip(IDS, HOMES, strict=True))
)


@pytest.fixture
def swarm(tmp_path: Path):
    mission = tmp_path / "mission.toml"
    mission.write_text(MISSION)
    with run_swarm(tmp_path, mission, IDS, HOMES, agent_stderr=subprocess.PIPE) as sw:
        yield sw


@pytest.mark.slow(50)
def test_four_agents_detect_loss_replace_and_recover(swarm) -> None:
    agents, status, logs = swarm["agents"], swarm["status"], swarm["logs"]
    procs = list(agents.values())

    def all_on_target():
        st = {uid: query(port) for uid, port in status.items()}
        if any(s is None for s in st.values()):
            return None
        ok = all(s["mode"] == "ON_TARGET" and s["target"] == i and s["vehicle"]["phase"] == "flying"
                 for i, s in enumerate(st[u] for u in IDS))
        ok = ok and all(set(s["peers"]) >= set(IDS) - {uid} for uid, s in st.items())
        return st if ok else None

    st = poll(all_on_target, 120, "all four agents on their targets", procs)
    for uid in IDS:
        s = st[uid]
        assert s["vehicle"]["armed"] and s["vehicle"]["mode"] == "GUIDED"
        assert s["vehicle"]["position"][2] > 12.0
        assert s["clock"]["source"] == "gps"
        assert s["transport"]["datagrams_in"] > 0 and s["transport"]["own_ignored"] > 0
        assert s["lost"] == []

    # cut 514 off: its process stops, so its heartbeats stop
    victim = agents[514]
    t_cut = time.time()
    victim.send_signal(signal.SIGSTOP)
    others = [u for u in IDS if u != 514]

    def lost_events(u):
        return [e for e in protocol_events(logs[u]) if e["event"] == "lost" and e.get("subject") == 514]

    poll(lambda: all(lost_events(u) for u in others), 30, "514 lost at every other agent", [agents[u] for u in others])
    for u in others:
        assert 514 in query(status[u])["lost"]
        lost = lost_events(u)
        latency = lost[0]["t"] - t_cut  # GPS time of the event; SITL GPS time is UTC
        # Δ + T, plus slack for process scheduling on a loaded 2-core machine
        assert DELTA_S - HB_PERIOD_S - 0.5 <= latency <= DELTA_S + HB_PERIOD_S + 2.0, (u, latency)

    # the nearest low-priority UAV (515, on T1 at 30 m) takes the high-priority T0
    poll(lambda: (query(status[515]) or {}).get("target") == 0, 60, "515 (on T1, 20 m away) takes T0", [agents[u] for u in others])
    taken = [e for e in protocol_events(logs[515]) if e["event"] == "target_taken"]
    assert taken and taken[-1]["target"] == 0 and "cost" in taken[-1]
    for u in (516, 517):
        assert query(status[u])["target"] == IDS.index(u)  # the farther ones stay put

    # 514 comes back: it must end up on a free target (T1, left by 515), nobody on the same one
    victim.send_signal(signal.SIGCONT)

    def recovered():
        st = {uid: query(port) for uid, port in status.items()}
        if any(s is None for s in st.values()):
            return None
        targets = [s["target"] for s in st.values()]
        if st[514]["target"] != 1 or len(set(targets)) != 4:
            return None
        if not all(514 not in s["lost"] for u, s in st.items() if u != 514):
            return None
        return st

    st = poll(recovered, 90, "514 recovers to the free target T1", procs)
    assert st[515]["target"] == 0
    kinds = [e["event"] for e in protocol_events(logs[514])]
    assert "recovery_started" in kinds
    # every protocol log line carries the Event's fields verbatim
    for e in protocol_events(logs[515]):
        assert {"event", "t", "kind", "uav"} <= e.keys() and e["event"] == e["kind"] and e["uav"] == 515
    # the core's clock never ran backwards, not even when 514 read the telemetry queued while stopped
    for uid in IDS:
        ts = [e["t"] for e in protocol_events(logs[uid])]
        assert ts == sorted(ts), uid

    # clean shutdown: SIGTERM -> safe state, exit 0
    for p in procs:
        p.send_signal(signal.SIGTERM)
    for uid, p in agents.items():
        assert p.wait(10) == 0, (uid, p.stderr.read().decode()[-2000:])
    stopped = [json.loads(line) for line in logs[515].read_text().splitlines() if '"agent_stopped"' in line]
    assert stopped and stopped[-1]["result"] == "LOITER"
