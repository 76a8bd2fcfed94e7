"""A run's summary.json, computed the same way from either mode's events and telemetry.

Inputs are plain records (event dicts and telemetry rows in scenario seconds), so the
virtual swarm and the real-mode launcher share every rule of what counts as a detection,
a replacement, a recovery or a violation.
"""
from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import numpy as np

from agent.protocol.config import ProtocolConfig
from launcher.radio import hop_counts, range_adjacency
from launcher.rundir import TelemetryRow
from launcher.scenario import CutEvent, RadioSpec, Scenario
from launcher.separation import SeparationMeter

ACCEL_MPS2 = 2.5  # the airframe's horizontal acceleration (sitl.model.Limits), for the replacement window
DESCENT_MPS = 1.5  # its descent rate (sitl.model.Limits)
AIRBORNE_M = 10.0  # the 1 Hz telemetry estimate (plots, min_separation): pairs count once both are this high


def _first(events: list[dict], pred: Callable[[dict], bool]) -> dict | None:
    return next((e for e in events if pred(e)), None)


# -- assignments, from the events ------------------------------------------------------------
# Who holds what is read from the protocol's own events, never from the 1 Hz telemetry (a UAV
# cut 0.1 s after a take would be sampled with its old target): the mission file's targets at
# t = 0, an ``agent_started`` record (an insert or a restart: the new core's own target),
# ``target_taken``, and the drops: ``claim_yielded``, ``self_cut_off``, ``hands_off`` and a crash.
DROPS = ("claim_yielded", "self_cut_off", "hands_off")


def assignment_changes(scn: Scenario, events: list[dict]) -> dict[int, list[tuple[float, int | None]]]:
    """Each UAV's assignment as a list of (time, target or None) changes, in event order."""
    out: dict[int, list[tuple[float, int | None]]] = {u.id: [] for u in scn.mission_file.uavs}
    for u in scn.mission_file.uavs:
        if u.id not in scn.inserted:
            out[u.id].append((0.0, u.target))
    for e in events:
        uav, kind = e.get("uav"), e.get("kind")
        if uav not in out:
            continue
        if kind == "agent_started" or kind == "target_taken":
            out[uav].append((e["t"], e.get("target")))
        elif kind in DROPS or (kind == "fault" and e.get("action") == "crash"):
            out[uav].append((e["t"], None))
    return out


def _assigned_at(changes: list[tuple[float, int | None]], t: float) -> int | None:
    """The assignment in force just before ``t`` (a change at ``t`` itself is not yet in force)."""
    held = None
    for at, tgt in changes:
        if at >= t - 1e-9:
            break
        held = tgt
    return held


def _final(changes: dict[int, list[tuple[float, int | None]]]) -> dict[int, int | None]:
    return {u: (c[-1][1] if c else None) for u, c in changes.items()}


def _end_state(scn: Scenario, events: list[dict]) -> dict[int, set[str]]:
    """What keeps each UAV from taking a target at the end of the run, from scenario faults and events.

    ``cut_off``: its last self_cut_off has no reconnected after it; ``radio_cut``: cut and never
    restored; ``frozen`` / ``crashed``: its agent does not run; ``absent``: never started;
    ``homebound``: it was sent home; ``hands_off``: a pilot or the autopilot flies it.
    """
    out: dict[int, set[str]] = {u.id: set() for u in scn.mission_file.uavs}
    for u in scn.inserted:
        out[u].add("absent")
    for e in sorted(events, key=lambda e: e["t"]):
        uav = e.get("uav")
        if uav not in out:
            continue
        flag = _END_FLAGS.get((e.get("kind"), e.get("action")))
        if flag is not None:
            on, name = flag
            (out[uav].add if on else out[uav].discard)(name)
        if e.get("kind") == "fault" and e.get("action") in ("insert", "restart"):
            out[uav].discard("absent")
    return out


_END_FLAGS: dict[tuple[Any, Any], tuple[bool, str]] = {
    ("self_cut_off", None): (True, "cut_off"), ("reconnected", None): (False, "cut_off"),
    ("fault", "cut"): (True, "radio_cut"), ("fault", "restore"): (False, "radio_cut"),
    ("fault", "freeze"): (True, "frozen"), ("fault", "thaw"): (False, "frozen"),
    ("fault", "crash"): (True, "crashed"), ("fault", "restart"): (False, "crashed"),
    ("rtl", None): (True, "homebound"),
    ("hands_off", None): (True, "hands_off"), ("hands_on", None): (False, "hands_off"),
}


# -- losses ---------------------------------------------------------------------------------
def replacement_window_s(scn: Scenario) -> float:
    """W: how long after a loss's first detection a take of its target still counts as its replacement.

    The coverage bound of docs/protocol.md for the worst case of this mission (the farthest
    designated UAV across the mission area, starting on the safe layer, having just joined):
    D + (s + 1)·T + I + max((1.5·d + 2(r + m))/v + v/a + |z_safe − z_mission|/1.5, 2Δ + h/climb) + Δ + T.
    A take later than that has another cause (a partition, a recovery), not this loss.
    """
    mf, cfg, r = scn.mission_file, scn.mission_file.protocol, scn.radio
    delta, T, c = cfg.lost_after_s, cfg.heartbeat_period_s, cfg.control_period_s
    D = delta + T + c + r.latency_s + r.jitter_s
    pts = [p for t in mf.targets for p in t.points] + [u.home for u in mf.uavs]
    d = math.hypot(max(p[0] for p in pts) - min(p[0] for p in pts), max(p[1] for p in pts) - min(p[1] for p in pts))
    v = cfg.cruise_speed_mps
    travel = (1.5 * d + 2 * (cfg.safety_radius_m + cfg.avoidance_margin_m)) / v + v / ACCEL_MPS2
    travel += abs(cfg.safe_altitude_m - mf.mission.altitude_m) / DESCENT_MPS
    climb_out = 2 * delta + cfg.layer_separation_m / cfg.climb_rate_mps
    return D + (cfg.contention_settle_periods + 1) * T + cfg.conflict_time_interval_s + max(travel, climb_out) + delta + T


def _joined_at(scn: Scenario, events: list[dict]) -> dict[int, float]:
    """When each UAV's current agent could first have heard anyone: 0, its insert, or its last restart."""
    out = {u.id: 0.0 for u in scn.mission_file.uavs if u.id not in scn.inserted}
    for e in events:
        if e.get("kind") == "fault" and e.get("action") in ("insert", "restart") and e.get("uav") is not None:
            out.setdefault(e["uav"], e["t"])
    return out


def _detections(events: list[dict], q: int, t0: float, restore: float | None, joined: dict[int, float]) -> tuple[dict[str, float], dict[str, float]]:
    """Observers' first `lost` of q after the cut: those in the swarm at the cut (they heard q),
    and those that joined after it (they never heard q: a relayed LOST, no detection)."""
    detected: dict[str, float] = {}
    learned: dict[str, float] = {}
    for e in events:
        if e.get("kind") != "lost" or e.get("subject") != q or e["t"] < t0 or (restore is not None and e["t"] > restore):
            continue
        obs = e["uav"]
        heard = obs in joined and joined[obs] < t0
        (detected if heard else learned).setdefault(str(obs), e["t"])
    return detected, learned


def _replacement(events: list[dict], q: int, target: int, t0: float, detected: dict[str, float], window: float) -> dict | None:
    """The first take of q's target by another UAV that names q as the replaced holder, within
    ``window`` of the loss's first detection (no detection, no replacement)."""
    if not detected:
        return None
    last = min(detected.values()) + window

    def credited(e: dict) -> bool:
        return (e.get("kind") == "target_taken" and e.get("target") == target and e["uav"] != q
                and t0 <= e["t"] <= last and e.get("replaced", q) == q)

    took = _first(events, credited)
    if took is None:
        return None
    entered = [e["t"] for e in events if e.get("kind") == "contention_entered" and e["uav"] == took["uav"]
               and e.get("target") == target and t0 <= e["t"] <= took["t"]]
    return {"target": target, "uav": took["uav"], "decided_at_s": entered[-1] if entered else took["t"], "arrived_at_s": took["t"]}


def _recovery(events: list[dict], q: int, restore: float | None) -> dict | None:
    if restore is None:
        return None
    rec = _first(events, lambda e: e.get("kind") == "target_taken" and e["uav"] == q and e["t"] >= restore)
    return None if rec is None else {"target": rec["target"], "arrived_at_s": rec["t"]}


def losses(scn: Scenario, events: list[dict], telemetry: list[TelemetryRow] | None = None) -> list[dict]:
    """One record per scenario cut: the lost UAV's target (from the events), who detected it,
    its replacement (see ``replacement_window_s``) and its recovery. ``telemetry`` is not read."""
    changes = assignment_changes(scn, events)
    joined = _joined_at(scn, events)
    window = replacement_window_s(scn)
    out = []
    for cut in (e for e in scn.events if isinstance(e, CutEvent) and e.action == "cut"):
        q, t0 = cut.uav, cut.at_s
        restore = next((e.at_s for e in scn.events if isinstance(e, CutEvent) and e.action == "restore" and e.uav == q and e.at_s > t0), None)
        detected, learned = _detections(events, q, t0, restore, joined)
        target = _assigned_at(changes.get(q, []), t0 + 1e-6)
        out.append({"uav": q, "target": target, "cut_at_s": t0, "restored_at_s": restore, "detected_at_s": detected,
                    "learned_by_later_joiners_at_s": learned,
                    "replacement": None if target is None else _replacement(events, q, target, t0, detected, window),
                    "recovery": _recovery(events, q, restore)})
        if scn.radio.range is not None:
            out[-1]["hops"] = _hops_at(scn, telemetry or [], q, t0)
    return out


def _hops_at(scn: Scenario, telemetry: list[TelemetryRow], q: int, t: float) -> dict[str, int]:
    """Fewest radio hops from q to each other UAV at time t, from the telemetry row at or just
    before t (range-limited radios only; a UAV out of reach of q is left out)."""
    assert scn.radio.range is not None
    last: dict[int, TelemetryRow] = {}
    for row in telemetry:
        if row.t <= t + 1e-9:
            last[row.uav] = row
    if q not in last:
        return {}
    uavs = sorted(last)
    xyz = np.array([(last[u].x, last[u].y, last[u].z) for u in uavs])
    hops = hop_counts(range_adjacency(scn.radio.range, xyz), uavs.index(q))
    return {str(u): int(h) for u, h in zip(uavs, hops.tolist(), strict=True) if u != q and h > 0}


def detection_bound_s(cfg: ProtocolConfig, radio: RadioSpec, hops: int = 1) -> float:
    """Δ + T, and over h hops (T_r + L + J)·(h − 1) more: each relay adds its link's delay and
    at most T_r of waiting for its turn to relay (T_r = T, or k·T budgeted). Budgeted, the last
    entry may come by a relay even from one hop (its direct copy lost): T_r − T more
    (docs/protocol.md, Loss detection and Budgeted heartbeats)."""
    T, relay = cfg.heartbeat_period_s, cfg.relay_interval_s
    return cfg.lost_after_s + T + (relay - T) + max(0, hops - 1) * (relay + radio.latency_s + radio.jitter_s)


def min_separation(telemetry: list[TelemetryRow], layer_separation_m: float) -> tuple[float | None, list[dict]]:
    """Minimum horizontal distance of same-layer pairs in the 1 Hz telemetry, and where it was.

    An estimate only (a 1 Hz sample misses near passes at 10-14 m/s closing speed):
    ``summarize`` takes separation from a :class:`SeparationMeter` fed the vehicles' states.
    """
    by_t: dict[float, list[TelemetryRow]] = defaultdict(list)
    for row in telemetry:
        by_t[row.t].append(row)
    best = math.inf
    where: dict | None = None
    for t, rows in by_t.items():
        a = np.array([(r.x, r.y, r.z) for r in rows])
        if len(a) < 2:
            continue
        dx = a[:, None, 0] - a[None, :, 0]
        dy = a[:, None, 1] - a[None, :, 1]
        dz = np.abs(a[:, None, 2] - a[None, :, 2])
        hd = np.hypot(dx, dy)
        up = a[:, 2] >= AIRBORNE_M
        ok = (dz <= layer_separation_m) & up[:, None] & up[None, :]
        np.fill_diagonal(ok, False)
        if ok.any():
            i, j = np.unravel_index(np.argmin(np.where(ok, hd, np.inf)), hd.shape)
            if hd[i, j] < best:
                best = float(hd[i, j])
                where = {"t": t, "uavs": [rows[i].uav, rows[j].uav]}
    return (None if best == math.inf else round(best, 3)), ([where] if where else [])


def obstacle_clearance(scn: Scenario, telemetry: list[TelemetryRow]) -> float | None:
    """Smallest distance from an airborne UAV's centre to an obstacle's edge (negative: inside)."""
    obs = scn.mission_file.obstacles
    if not obs or not telemetry:
        return None
    a = np.array([(r.x, r.y, r.z) for r in telemetry])
    a = a[a[:, 2] >= AIRBORNE_M]
    if len(a) == 0:
        return None
    c = np.array([o.center for o in obs])
    r = np.array([o.radius_m for o in obs])
    gap = np.hypot(a[:, None, 0] - c[None, :, 0], a[:, None, 1] - c[None, :, 1]) - r[None, :]
    return round(float(gap.min()), 3)


def final_assignment(scn: Scenario, events: list[dict], telemetry: list[TelemetryRow] | None = None) -> dict[str, int | None]:
    """Target -> the UAV holding it at the end, by the events (the lowest ID when several do)."""
    out: dict[str, int | None] = {str(t.id): None for t in scn.mission_file.targets}
    for uav, tgt in sorted(_final(assignment_changes(scn, events)).items()):
        if tgt is not None and out.get(str(tgt)) is None:
            out[str(tgt)] = uav
    return out


def check_invariants(scn: Scenario, events: list[dict], telemetry: list[TelemetryRow], loss_list: list[dict], min_sep: float | None, clearance: float | None = None) -> list[str]:
    cfg = scn.mission_file.protocol
    v = _end_assignment(scn, events)
    bound = cfg.lost_after_s + cfg.heartbeat_period_s
    for L in loss_list:
        if L["restored_at_s"] is not None and L["restored_at_s"] - L["cut_at_s"] < bound:
            continue
        for obs, t in L["detected_at_s"].items():
            h = L.get("hops", {}).get(obs, 1)
            b = detection_bound_s(cfg, scn.radio, h)
            if t - L["cut_at_s"] > b + 1e-6:
                what = "Δ+T" if h <= 1 else f"the {h}-hop bound"
                v.append(f"UAV {obs} detected the loss of {L['uav']} after {t - L['cut_at_s']:.2f} s (> {what} = {b:.2f} s)")
    if cfg.avoidance_enabled and min_sep is not None and min_sep < 2 * cfg.safety_radius_m - 1e-6:
        v.append(f"minimum same-layer separation {min_sep:.2f} m < {2 * cfg.safety_radius_m:.0f} m")
    if cfg.avoidance_enabled and clearance is not None and clearance < cfg.safety_radius_m - 1e-6:
        v.append(f"a UAV came within {clearance:.2f} m of an obstacle's edge (< safety radius {cfg.safety_radius_m:.0f} m)")
    v += _homecoming(scn, telemetry)
    return v


def _end_assignment(scn: Scenario, events: list[dict]) -> list[str]:
    """One live holder per target at the end; no high-priority target empty while an able UAV
    (running, connected, not cut off, not homebound, on a lower-priority target or none) exists."""
    final = _final(assignment_changes(scn, events))
    blocked = _end_state(scn, events)
    holders: dict[int, list[int]] = defaultdict(list)
    for uav, tgt in final.items():
        if tgt is not None and not blocked[uav] & {"frozen", "crashed", "absent"}:
            holders[tgt].append(uav)
    v = [f"target {tgt} held by {len(us)} UAVs at the end: {sorted(us)}" for tgt, us in sorted(holders.items()) if len(us) > 1]
    prios = {t.id: t.priority for t in scn.mission_file.targets}
    for tid, p in sorted(prios.items()):
        if tid in holders or p >= max(prios.values()):
            continue
        able = [u for u, tgt in final.items() if not blocked[u] and (tgt is None or prios[tgt] > p)]
        if able:
            v.append(f"high-priority target {tid} empty at the end while UAVs {sorted(able)} could take it")
    return v


def _homecoming(scn: Scenario, telemetry: list[TelemetryRow]) -> list[str]:
    """After an ``end`` event every UAV must be landed at its home by the end of the run."""
    if not any(getattr(e, "action", None) == "end" for e in scn.events):
        return []
    last: dict[int, TelemetryRow] = {}
    for row in telemetry:
        last[row.uav] = row
    homes = {u.id: u.home for u in scn.mission_file.uavs}
    out = []
    for uav, row in sorted(last.items()):
        hx, hy = homes[uav]
        if math.hypot(row.x - hx, row.y - hy) > 5.0 or row.z > 1.0:
            out.append(f"UAV {uav} not landed at home at the end (at {row.x:.1f}, {row.y:.1f}, {row.z:.1f})")
    return out


def summarize(scn: Scenario, mode: str, seed: int, events: list[dict], telemetry: list[TelemetryRow], wall_s: float | None = None,
              separation: SeparationMeter | None = None, bandwidth: dict[str, Any] | None = None) -> dict[str, Any]:
    """The run's summary.json. Separation comes only from ``separation`` (true vehicle states):
    without a meter it is reported as not measured (null), never estimated from telemetry."""
    mf = scn.mission_file
    loss_list = losses(scn, events, telemetry)
    min_sep, where = separation.min_separation() if separation is not None else (None, [])
    clearance = obstacle_clearance(scn, telemetry)
    summary = {
        "scenario": mf.name,
        "mode": mode,
        "seed": seed,
        "duration_s": mf.duration_s,
        "uavs": [u.id for u in mf.uavs],
        "params": {"heartbeat_period_s": mf.protocol.heartbeat_period_s, "lost_after_s": mf.protocol.lost_after_s, **mf.protocol.summary()},
        "final_assignment": final_assignment(scn, events),
        "replacement_window_s": round(replacement_window_s(scn), 3),
        "losses": loss_list,
        "min_separation_m": min_sep,
        "min_separation_at": where,
        "closest_approach": separation.closest_approach() if separation is not None else [],
        "separation_samples": separation.samples if separation is not None else 0,
        "min_obstacle_clearance_m": clearance,
        "returned_home": not _homecoming(scn, telemetry) if any(getattr(e, "action", None) == "end" for e in scn.events) else None,
        "violations": check_invariants(scn, events, telemetry, loss_list, min_sep, clearance),
    }
    if bandwidth is not None:
        summary["bandwidth"] = bandwidth
    if wall_s is not None:
        summary["wall_time_s"] = round(wall_s, 3)
    return summary
