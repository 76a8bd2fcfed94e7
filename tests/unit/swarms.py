"""Small scenario builders for the virtual-time tests."""
from __future__ import annotations

from launcher.scenario import Scenario, scenario_from_dict


def build(
    uavs: list[tuple[int, tuple[float, float], int | None]],
    targets: list[tuple[int, int, tuple[float, float]]],
    events: list[dict] | None = None,
    duration_s: float = 200.0,
    latency_s: float = 0.02,
    jitter_s: float = 0.0,
    loss: float = 0.0,
    seed: int = 0,
    **protocol,
) -> Scenario:
    """uavs: (id, home, first target); targets: (id, priority, hover point)."""
    proto = {"cruise_speed_mps": 10.0, "avoidance_enabled": False, **protocol}
    return scenario_from_dict(
        {
            "name": "test",
            "duration_s": duration_s,
            "seed": seed,
            "protocol": proto,
            "radio": {"latency_s": latency_s, "jitter_s": jitter_s, "loss": loss},
            "targets": [{"id": t, "priority": p, "points": [list(pt)]} for t, p, pt in targets],
            "uavs": [{"id": u, "home": list(h), **({"target": tg} if tg is not None else {})} for u, h, tg in uavs],
            "events": events or [],
        }
    )


def holders(swarm) -> dict[int, list[int]]:
    """Target -> UAVs holding it, among UAVs that are connected (not cut off)."""
    out: dict[int, list[int]] = {}
    for uav, u in swarm.uavs.items():
        a = u.agent
        if a.target is not None and not a.cut_off:
            out.setdefault(a.target, []).append(uav)
    return out
