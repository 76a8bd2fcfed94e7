"""The silent-UAV scenario files in virtual time: every pair keeps 2r on one layer at every
physics step (true vehicle states), and each vacated priority-1 target gets exactly one
replacer, which reaches it within the documented standoff bound (docs/protocol.md)."""
from __future__ import annotations

import math
from pathlib import Path

import pytest

from agent.protocol.core import Agent
from agent.protocol.keepout import ACCEL_MPS2, standoff_bound_s
from launcher.scenario import load_scenario
from launcher.virtual import VirtualSwarm

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
FILES = [
    "freeze-3uav.toml",
    "experiment-6uav-freeze.toml",
    *(f"experiment-6uav-recover-cut{t}.toml" for t in (39, 40, 41, 42)),
    "paper-case1-freeze.toml",
    "paper-case2-freeze.toml",
    "paper-case3-freeze.toml",
]
FAULTS = ("cut", "freeze", "crash")
SLACK_S = 2.0  # the arrival test's resolution: a tick, and the arrival radius flown at cruise speed


class _Watched(VirtualSwarm):
    """Records, at every tick after a fault, the first time each UAV is over each target."""

    def __init__(self, *a, **k) -> None:
        super().__init__(*a, **k)
        self.first_fault = min((e.at_s for e in self.scenario.events if getattr(e, "action", "") in FAULTS), default=0.0)
        self.reach: dict[tuple[int, int], float] = {}
        self.holders: dict[float, dict[int, int | None]] = {}  # fault time -> uav -> target held then
        self.where: dict[float, dict[int, tuple[float, float]]] = {}

    def watch(self, sw: VirtualSwarm) -> None:
        for e in self.scenario.events:
            if getattr(e, "action", "") in FAULTS and abs(e.at_s - self.t) < 1e-6:
                self.holders[e.at_s] = {u: x.agent.target for u, x in self.uavs.items()}
                self.where[e.at_s] = {u: (x.state.x, x.state.y) for u, x in self.uavs.items()}
        if self.t < self.first_fault:
            return
        for uav, u in self.uavs.items():
            for tid, tgt in self.mission.targets.items():
                if (uav, tid) in self.reach:
                    continue
                d = min(math.hypot(u.state.x - x, u.state.y - y) for x, y in tgt.waypoints)
                if d <= self.cfg.arrival_radius_m + 1.0 and abs(u.state.z - self.mission.altitude_m) < 2.0:
                    self.reach[(uav, tid)] = self.t


def _bound_s(sw: _Watched, distance_m: float) -> float:
    """Arrival bound after the fault: the usual detection, contention and flight, or the
    standoff's (the failsafe's layer clearance, then the standoff distance), whichever is later."""
    cfg = sw.cfg
    v = cfg.cruise_speed_mps
    usual = (cfg.lost_after_s + (cfg.contention_settle_periods + 1) * cfg.heartbeat_period_s
             + cfg.conflict_time_interval_s + cfg.control_period_s + distance_m / v + 2 * v / ACCEL_MPS2)
    keep = Agent(next(iter(sw.uavs)), sw.mission, cfg)._keep
    return max(usual, standoff_bound_s(keep, max(v, 7.0), v)) + SLACK_S


BACK = {"cut": "restore", "freeze": "thaw"}


def _alone_from(sw: _Watched, fault) -> float:
    """When the faulted UAV is silent alone: a UAV that fell silent together with it (a fault
    within 2T + c) may be the far side of a partition with it, so its keep-out stays until that
    UAV is heard again (docs/protocol.md, "Silent UAVs", rule (d)): the bound runs from its restore."""
    keep = Agent(next(iter(sw.uavs)), sw.mission, sw.cfg)._keep
    since = fault.at_s
    for o in sw.scenario.events:
        if getattr(o, "action", "") in FAULTS and o.uav != fault.uav and abs(o.at_s - fault.at_s) <= keep.together_s:
            back = [b.at_s for b in sw.scenario.events if getattr(b, "action", "") == BACK.get(o.action) and b.uav == o.uav and b.at_s > o.at_s]
            since = max(since, min(back, default=math.inf))
    return since


@pytest.mark.slow(seconds=60)
@pytest.mark.parametrize("name", FILES)
def test_silent_uav_scenarios_keep_separation_and_replace_once(name: str) -> None:
    sw = _Watched(load_scenario(CONFIGS / name))
    rec = sw.run(sw.watch)
    min_sep, where = sw.separation.min_separation()
    assert min_sep is None or min_sep >= 2 * sw.cfg.safety_radius_m, (min_sep, where)
    taken = [e for e in rec.events if e.get("kind") == "target_taken"]
    checked = 0
    for at, held in sw.holders.items():
        for e in sw.scenario.events:
            if getattr(e, "action", "") not in FAULTS or e.at_s != at:
                continue
            target = held.get(e.uav)
            if target is None or sw.mission.targets[target].priority != 1:
                continue
            takers = {x["uav"] for x in taken if x["target"] == target and x["t"] >= at and x["uav"] != e.uav}
            assert len(takers) == 1, (e.uav, target, takers)
            uav = takers.pop()
            arrived = sw.reach.get((uav, target))
            assert arrived is not None, f"UAV {uav} never reached target {target}"
            x, y = sw.where[at][uav]
            rx, ry = sw.mission.targets[target].reference
            since = _alone_from(sw, e)
            assert arrived - since <= _bound_s(sw, math.hypot(rx - x, ry - y)), (uav, target, arrived - since)
            checked += 1
    assert checked >= 1


@pytest.mark.slow(seconds=30)
def test_the_safe_layer_is_shared() -> None:
    """Three UAVs cut off one after another over T1, a restored UAV recovering past them, and
    everyone home after the end (the cut-off ones blind, on their slots): 2r on one layer at
    every physics step, and every vehicle landed at its home."""
    sw = VirtualSwarm(load_scenario(CONFIGS / "safe-layer-stack.toml"))
    rec = sw.run()
    min_sep, where = sw.separation.min_separation()
    assert min_sep is not None and min_sep >= 2 * sw.cfg.safety_radius_m, (min_sep, where)
    cut_on_t1 = [e["uav"] for e in rec.events if e.get("kind") == "self_cut_off" and e.get("target") == 1]
    assert cut_on_t1 == [1, 5, 2]
    assert any(e.get("kind") == "recovery_done" and e["uav"] == 1 for e in rec.events)
    for uav, u in sw.uavs.items():
        hx, hy = sw.mission.homes[uav]
        assert u.state.z < 0.5 and math.hypot(u.state.x - hx, u.state.y - hy) < 3.0, (uav, u.state)
