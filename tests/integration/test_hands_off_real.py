"""Hands off with real processes: a pilot's RC switch to LOITER on the priority-1 holder, and
its battery failsafe while the would-be replacer's GPS is degraded.

Three uav-agent processes fly three vehicles of one uav-sitl (which reports each mode change
at once, as ArduCopter does). Once all hover on their targets, the sitl's control interface
switches 514's vehicle to LOITER, as the safety pilot's RC switch would. The agent must keep
its hands off (the vehicle stays in LOITER, no fallback to GUIDED), announce HANDS_OFF, and
exactly one UAV (515, the nearest on a lower-priority target) must take T0, holding at the
edge of the hovering vehicle's keep-out: at least 30 m between any two vehicles throughout.
A release on 514's control socket then hands the vehicle back: GUIDED again, and 514
recovers to the target 515 left free.

The second test degrades 515's GPS (8 m accuracy) and drops 514's battery below the low
threshold: the autopilot's failsafe lands 514 (hands off, LAND), and 516, farther but fit,
is the one replacer; 515 enters no contention.
"""
from __future__ import annotations

import contextlib
import itertools
import math
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from sitl.control import request_sync
from tests.integration.swarmkit import free_port_block, poll, protocol_events, query, run_swarm

pytestmark = [pytest.mark.integration, pytest.mark.slow(75)]

IDS = [514, 515, 516]
HOMES = [(0.0, 0.0), (45.0, 0.0), (-45.0, 0.0)]
TARGETS = [(0, 1, (0, 70)), (1, 3, (60, 70)), (2, 3, (-75, 70))]  # 515 on T1 is 60 m from T0, 516 75 m
SEPARATION_M = 30.0

MISSION = """
name = "hands-off-test"
duration_s = 3600

[origin]
lat = 1.2966
lon = 103.7764
alt = 0.0

[mission]
altitude_m = 15.0

[protocol]
heartbeat_period_s = 0.5
lost_after_periods = 4
control_period_s = 0.1
safe_altitude_m = 30.0
cruise_speed_mps = 8.0
conflict_time_interval_s = 1.0
""" + "".join(f"""
[[targets]]
id = {tid}
priority = {prio}
points = [[{x}, {y}]]
""" for tid, prio, (x, y) in TARGETS) + "".join(f"""
[[uavs]]
id = {uid}
home = [{hx}, {hy}]
target = {i}
""" for i, (uid, (hx, hy)) in enumerate(zip(IDS, HOMES, strict=True)))


class Separation:
    """The least horizontal distance between two vehicles on one layer, from the sitl's status."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.least = math.inf
        self.where: tuple[int, int] | None = None

    def sample(self) -> dict:
        st = request_sync("127.0.0.1", self.port, {"op": "status"})
        local = {v["sysid"]: v["local"] for v in st["vehicles"]}
        for (a, pa), (b, pb) in itertools.combinations(local.items(), 2):
            if min(pa["z"], pb["z"]) < 5.0 or abs(pa["z"] - pb["z"]) >= 10.0:
                continue  # on the ground (taking off from homes 45 m apart), or on another layer
            d = math.hypot(pa["x"] - pb["x"], pa["y"] - pb["y"])
            if d < self.least:
                self.least, self.where = d, (a, b)
        return st


@contextlib.contextmanager
def flying(tmp_path: Path, sitl_params: tuple[str, ...] = ()) -> Iterator[tuple[dict, Separation, int]]:
    """The three UAVs on their targets: the swarm, the separation meter and the sitl's control port."""
    mission = tmp_path / "mission.toml"
    mission.write_text(MISSION)
    control = free_port_block(1)
    params = [a for p in sitl_params for a in ("--param", p)]
    with run_swarm(tmp_path, mission, IDS, HOMES,
                   sitl_args=["--control", f"127.0.0.1:{control}", "--mode-heartbeat", *params]) as sw:
        status = sw["status"]
        sw["procs"] = [*sw["agents"].values(), sw["sitl"]]

        def all_on_target():
            st = {uid: query(port) for uid, port in status.items()}
            ok = all(s is not None and s["mode"] == "ON_TARGET" and s["target"] == i for i, s in enumerate(st[u] for u in IDS))
            return st if ok else None

        try:
            poll(all_on_target, 120, "all three agents on their targets", sw["procs"])
        except AssertionError as exc:
            st = {u: query(p) for u, p in status.items()}
            raise AssertionError(f"{exc}: {[(u, s and (s['mode'], s['target'], s['vehicle']['phase'], s['vehicle']['last_error'])) for u, s in st.items()]}") from None
        yield sw, Separation(control), control


def watching(sep: Separation, pred):
    """``pred`` for poll, sampling the separation on every look."""
    def check():
        sep.sample()
        return pred()
    return check


def test_a_pilot_switch_to_loiter_is_hands_off_and_replaced_once(tmp_path: Path) -> None:
    with flying(tmp_path) as (sw, sep, control):
        status, logs, procs = sw["status"], sw["logs"], sw["procs"]

        def watched(pred):
            return watching(sep, pred)

        t_switch = time.time()
        reply = request_sync("127.0.0.1", control, {"op": "rc_mode", "uav": 1, "mode": "LOITER"})
        assert reply["ok"] and reply["modes"] == {"1": "LOITER"}
        poll(watched(lambda: (query(status[514]) or {}).get("mode") == "HANDS_OFF"), 10, "514 announces HANDS_OFF", procs)
        poll(watched(lambda: (query(status[515]) or {}).get("target") == 0), 40, "515 takes T0", procs)
        end = time.monotonic() + 8.0  # the pilot keeps it: nobody else claims T0, 514 stays in LOITER
        while time.monotonic() < end:
            st = sep.sample()
            assert {v["sysid"]: v["mode"] for v in st["vehicles"]}[1] == "LOITER"
            time.sleep(0.1)
        s514 = query(status[514])
        assert s514["target"] is None and s514["vehicle"]["hands_off"]["mode"] == "LOITER"
        assert s514["vehicle"]["mode_fallbacks"] == 0 and s514["vehicle"]["hands_off_events"] == 1
        assert (query(status[516]) or {}).get("target") == 2
        takers = {u: [e for e in protocol_events(logs[u]) if e["event"] == "target_taken" and e["target"] == 0
                      and e["t"] >= t_switch] for u in IDS}
        assert {u for u, ev in takers.items() if ev} == {515} and len(takers[515]) == 1
        assert [e["mode"] for e in protocol_events(logs[514]) if e["event"] == "hands_off"] == ["LOITER"]

        # the operator hands it back: GUIDED, and 514 takes the target left free
        assert query(status[514], op="release") == {"ok": True}
        poll(watched(lambda: (query(status[514]) or {}).get("target") == 1), 40, "514 recovers to T1", procs)
        st = sep.sample()
        assert {v["sysid"]: v["mode"] for v in st["vehicles"]}[1] == "GUIDED"
        assert [e["by"] for e in protocol_events(logs[514]) if e["event"] == "hands_on"] == ["operator"]
        print(f"least separation {sep.least:.1f} m between {sep.where}")
        assert sep.least >= SEPARATION_M, (sep.least, sep.where)


def test_a_battery_failsafe_on_the_holder_is_replaced_by_the_fit_uav_not_the_degraded_one(tmp_path: Path) -> None:
    # BATT_LOW_MAH and BATT_FS_LOW_ACT are the agents' (15 % of 10 000 mAh, land); a shorter timer saves 8 s
    with flying(tmp_path, ("BATT_LOW_TIMER=2",)) as (sw, sep, control):
        status, logs, procs = sw["status"], sw["logs"], sw["procs"]
        fs = query(status[514])["vehicle"]["failsafe"]["params"]
        assert (fs["BATT_LOW_MAH"], fs["BATT_FS_LOW_ACT"], fs["FENCE_ENABLE"]) == (1500.0, 1.0, 1.0)
        reply = request_sync("127.0.0.1", control, {"op": "gps", "uav": 2, "eph_m": 8.0})
        assert reply["ok"] and reply["gps"]["2"]["eph_m"] == 8.0
        poll(watching(sep, lambda: (query(status[515]) or {}).get("vehicle", {}).get("h_acc_m") == 8.0), 10,
             "515 reads its 8 m accuracy", procs)
        t_low = time.time()
        assert request_sync("127.0.0.1", control, {"op": "battery", "uav": 1, "remaining_pct": 14})["ok"]
        poll(watching(sep, lambda: (query(status[514]) or {}).get("mode") == "HANDS_OFF"), 15,
             "514 hands off when its battery failsafe lands it", procs)
        s514 = query(status[514])
        assert s514["vehicle"]["hands_off"]["mode"] == "LAND" and s514["vehicle"]["battery_pct"] <= 15
        poll(watching(sep, lambda: (query(status[516]) or {}).get("target") == 0), 60, "516 takes T0", procs)
        poll(watching(sep, lambda: all(v["landed"] for v in sep.sample()["vehicles"] if v["sysid"] == 1)), 60,
             "514 landed", procs)
        assert (query(status[515]) or {}).get("target") == 1
        takers = {u for u in IDS if any(e["event"] == "target_taken" and e["target"] == 0 and e["t"] >= t_low
                                        for e in protocol_events(logs[u]))}
        assert takers == {516}
        assert not [e for e in protocol_events(logs[515]) if e["event"].startswith("contention")]
        texts = [e.get("text", "") for e in protocol_events(logs[514])]
        assert [e["mode"] for e in protocol_events(logs[514]) if e["event"] == "hands_off"] == ["LAND"], texts
        print(f"least separation {sep.least:.1f} m between {sep.where}")
        assert sep.least >= SEPARATION_M, (sep.least, sep.where)
