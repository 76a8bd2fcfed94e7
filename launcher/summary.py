"""A run's summary.json, computed the same way from either mode's events and telemetry.

Inputs are plain records (event dicts and telemetry rows in scenario seconds), so the
virtual swarm and the real-mode launcher share every rule of what counts as a detection,
a replacement, a recovery or a violation.
"""
from __future__ import annotations

import math
from collections import defaultdict
from typing import Any

import numpy as np

from launcher.rundir import TelemetryRow
from launcher.scenario import CutEvent, Scenario
from launcher.separation import SeparationMeter

AIRBORNE_M = 10.0  # the 1 Hz telemetry estimate (plots, min_separation): pairs count once both are this high


def _first(events: list[dict], pred) -> dict | None:
    return next((e for e in events if pred(e)), None)


def _targets_at(telemetry: list[TelemetryRow], t: float) -> dict[int, int | None]:
    """Each UAV's target at the last telemetry sample not after t."""
    out: dict[int, int | None] = {}
    for row in telemetry:
        if row.t > t + 1e-9:
            break
        out[row.uav] = None if row.target < 0 else row.target
    return out


def losses(scn: Scenario, events: list[dict], telemetry: list[TelemetryRow]) -> list[dict]:
    cuts = [e for e in scn.events if isinstance(e, CutEvent) and e.action == "cut"]
    out = []
    for cut in cuts:
        q, t0 = cut.uav, cut.at_s
        restore = next((e.at_s for e in scn.events if isinstance(e, CutEvent) and e.action == "restore" and e.uav == q and e.at_s > t0), None)
        detected: dict[str, float] = {}
        for e in events:
            if e.get("kind") == "lost" and e.get("subject") == q and e["t"] >= t0 and (restore is None or e["t"] <= restore):
                detected.setdefault(str(e["uav"]), e["t"])
        lost_target = _targets_at(telemetry, t0).get(q)
        replacement = None
        if lost_target is not None:
            took = _first(events, lambda e: e.get("kind") == "target_taken" and e.get("target") == lost_target and e["uav"] != q and e["t"] >= t0)
            if took is not None:
                entered = [e["t"] for e in events if e.get("kind") == "contention_entered" and e["uav"] == took["uav"] and e.get("target") == lost_target and t0 <= e["t"] <= took["t"]]
                replacement = {"target": lost_target, "uav": took["uav"], "decided_at_s": entered[-1] if entered else took["t"], "arrived_at_s": took["t"]}
        recovery = None
        if restore is not None:
            rec = _first(events, lambda e: e.get("kind") == "target_taken" and e["uav"] == q and e["t"] >= restore)
            if rec is not None:
                recovery = {"target": rec["target"], "arrived_at_s": rec["t"]}
        out.append({"uav": q, "target": lost_target, "cut_at_s": t0, "restored_at_s": restore, "detected_at_s": detected, "replacement": replacement, "recovery": recovery})
    return out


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


def final_assignment(scn: Scenario, telemetry: list[TelemetryRow]) -> dict[str, int | None]:
    last = _targets_at(telemetry, math.inf)
    out: dict[str, int | None] = {str(t.id): None for t in scn.mission_file.targets}
    for uav, tgt in sorted(last.items()):
        if tgt is not None:
            key = str(tgt)
            out[key] = uav if out[key] is None else out[key]
    return out


def check_invariants(scn: Scenario, events: list[dict], telemetry: list[TelemetryRow], loss_list: list[dict], min_sep: float | None, clearance: float | None = None) -> list[str]:
    cfg = scn.mission_file.protocol
    v = []
    last = _targets_at(telemetry, math.inf)
    holders: dict[int, list[int]] = defaultdict(list)
    for uav, tgt in last.items():
        if tgt is not None:
            holders[tgt].append(uav)
    for tgt, us in sorted(holders.items()):
        if len(us) > 1:
            v.append(f"target {tgt} held by {len(us)} UAVs at the end: {sorted(us)}")
    prios = {t.id: t.priority for t in scn.mission_file.targets}
    for tid, p in sorted(prios.items()):
        if tid not in holders:
            eligible = [u for u, tgt in last.items() if tgt is None or prios[tgt] > p]
            if eligible and p < max(prios.values()):
                v.append(f"high-priority target {tid} empty at the end while UAVs {sorted(eligible)} could take it")
    bound = cfg.lost_after_s + cfg.heartbeat_period_s
    for L in loss_list:
        if L["restored_at_s"] is not None and L["restored_at_s"] - L["cut_at_s"] < bound:
            continue
        for obs, t in L["detected_at_s"].items():
            if t - L["cut_at_s"] > bound + 1e-6:
                v.append(f"UAV {obs} detected the loss of {L['uav']} after {t - L['cut_at_s']:.2f} s (> Δ+T = {bound:.2f} s)")
    if cfg.avoidance_enabled and min_sep is not None and min_sep < 2 * cfg.safety_radius_m - 1e-6:
        v.append(f"minimum same-layer separation {min_sep:.2f} m < {2 * cfg.safety_radius_m:.0f} m")
    if cfg.avoidance_enabled and clearance is not None and clearance < cfg.safety_radius_m - 1e-6:
        v.append(f"a UAV came within {clearance:.2f} m of an obstacle's edge (< safety radius {cfg.safety_radius_m:.0f} m)")
    v += _homecoming(scn, telemetry)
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
              separation: SeparationMeter | None = None) -> dict[str, Any]:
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
        "final_assignment": final_assignment(scn, telemetry),
        "losses": loss_list,
        "min_separation_m": min_sep,
        "min_separation_at": where,
        "closest_approach": separation.closest_approach() if separation is not None else [],
        "separation_samples": separation.samples if separation is not None else 0,
        "min_obstacle_clearance_m": clearance,
        "returned_home": not _homecoming(scn, telemetry) if any(getattr(e, "action", None) == "end" for e in scn.events) else None,
        "violations": check_invariants(scn, events, telemetry, loss_list, min_sep, clearance),
    }
    if wall_s is not None:
        summary["wall_time_s"] = round(wall_s, 3)
    return summary
