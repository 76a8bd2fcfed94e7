"""QGroundControl ``.plan`` files (and Mission Planner's ``.waypoints``) as mission targets: the
mission a user planned in a ground station.

A scenario or mission TOML names the plan in a ``[plan]`` table; its mission items become
``[[targets]]`` in degrees (``latlon``), which ``agent.protocol.mission`` turns into ENU metres:

    [plan]
    file = "survey.plan"          # next to this file (or an absolute path)
    priority = 3                  # every target's priority ...
    priorities = { 2 = 1 }        # ... except these, by QGC's item number (1 is the highest)
    patrol = [[4, 5, 6]]          # optional: these items flown in turn as one patrol target

Each NAV_WAYPOINT, NAV_LOITER_UNLIM or NAV_LOITER_TIME item is a hover target and each
NAV_LOITER_TURNS an orbit (its radius, param 3); the target's ID is the item's number in QGC
(``doJumpId``), so ``[[uavs]]`` can name it. Take-off, land, return-to-launch and speed
changes are left out: the swarm takes off, flies and comes home by itself. Exclusion circles
of the geofence become obstacles. Anything else (survey and other complex items, DO_JUMP,
camera commands, fence polygons, rally points) is an error that names the item, since
leaving it out would fly a different mission than the one planned. Altitudes are not used:
every UAV flies its own layer. Without an ``[origin]`` in the TOML, the plan's planned home
position is the origin.

Mission Planner's ``.waypoints`` files (the ``QGC WPL 110`` text format) are read the same
way: line 0 is the home (the origin unless the TOML has one), and each following line is an
item numbered by its index, as Mission Planner's list shows it.
"""
from __future__ import annotations

import json
from pathlib import Path, PurePath
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from agent.protocol.mission import MissionFileError, _format_validation

HOVER = {16: "NAV_WAYPOINT", 17: "NAV_LOITER_UNLIM", 19: "NAV_LOITER_TIME"}
ORBIT = {18: "NAV_LOITER_TURNS"}
LEFT_TO_THE_SWARM = {20: "NAV_RETURN_TO_LAUNCH", 21: "NAV_LAND", 22: "NAV_TAKEOFF", 178: "DO_CHANGE_SPEED"}


class PlanSpec(BaseModel):
    """The ``[plan]`` table."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    file: str = Field(description="the QGroundControl .plan file, relative to the TOML's directory or absolute")
    priority: int = Field(default=3, ge=1, le=255, description="priority of every target not in priorities")
    priorities: dict[int, int] = Field(default={}, description="priority by QGC item number")
    patrol: list[list[int]] = Field(default=[], description="groups of item numbers flown as one patrol target each")


def plan_path(spec: PlanSpec, base: Path, where: str) -> Path:
    """Where the plan file is: absolute, or inside the TOML's directory (so a copy of the
    TOML and the plan side by side, as a run directory holds them, still finds it)."""
    p = PurePath(spec.file)
    if p.is_absolute():
        return Path(p)
    if ".." in p.parts:
        raise MissionFileError(f"{where}: field 'plan.file': {spec.file!r} leaves the directory of the TOML file; "
                               "put the .plan beside it (or below it), or give an absolute path")
    return base / p


def merge_plan(raw: dict[str, Any], base: Path, where: str) -> dict[str, Any]:
    """The mission data with its ``[plan]`` replaced by the plan's targets (and obstacles, origin)."""
    try:
        spec = PlanSpec.model_validate(raw["plan"])
    except ValidationError as err:
        raise MissionFileError(_format_validation(where, err).replace("field '", "field 'plan.")) from None
    path = plan_path(spec, base, where)
    try:
        text = path.read_text(encoding="utf-8")
        plan = waypoints_plan(text, str(path)) if text.startswith("QGC WPL") else json.loads(text)
    except FileNotFoundError:
        raise MissionFileError(f"{where}: field 'plan.file': {path}: file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise MissionFileError(f"{where}: field 'plan.file': {path}: not a readable .plan (JSON) or .waypoints "
                               f"(QGC WPL 110) file: {err}") from None
    found = plan_mission(plan, spec, str(path))
    out = {k: v for k, v in raw.items() if k != "plan"}
    out["targets"] = list(raw.get("targets", [])) + found["targets"]
    out["obstacles"] = list(raw.get("obstacles", [])) + found["obstacles"]
    if "origin" not in raw and found["origin"] is not None:
        out["origin"] = found["origin"]
    return out


def waypoints_plan(text: str, where: str) -> dict[str, Any]:
    """A ``QGC WPL 110`` file (Mission Planner's .waypoints) as the .plan structure: line 0 the
    planned home, every other line a simple item numbered by its index."""
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if lines[0].split()[:3] != ["QGC", "WPL", "110"]:
        raise MissionFileError(f"{where}: line 1: expected the header 'QGC WPL 110', got {lines[0]!r}")
    items, home = [], None
    for k, line in enumerate(lines[1:], start=2):
        cols = line.split("\t") if "\t" in line else line.split()
        try:
            index, frame, command = int(cols[0]), int(cols[2]), int(cols[3])
            params = [float(v) for v in cols[4:11]]
        except (ValueError, IndexError):
            raise MissionFileError(f"{where}: line {k}: expected 12 tab-separated fields "
                                   "(index, current, frame, command, 4 params, lat, lon, alt, autocontinue)") from None
        if index == 0:
            home = params[4:7]
            continue
        items.append({"type": "SimpleItem", "command": command, "frame": frame, "doJumpId": index, "params": params})
    return {"fileType": "Plan", "mission": {"items": items, "plannedHomePosition": home},
            "geoFence": {}, "rallyPoints": {}}


def plan_mission(plan: Any, spec: PlanSpec, where: str) -> dict[str, Any]:
    """Targets, obstacles and origin of a parsed .plan; MissionFileError for what cannot be mapped."""
    if not isinstance(plan, dict) or plan.get("fileType") != "Plan" or not isinstance(plan.get("mission"), dict):
        raise MissionFileError(f"{where}: not a QGroundControl plan (expected \"fileType\": \"Plan\" and a \"mission\")")
    mission = plan["mission"]
    points = _points(mission.get("items", []), where)
    if not points:
        raise MissionFileError(f"{where}: the mission has no waypoint or loiter item to make a target of")
    _check_numbers(spec, points, where)
    return {
        "targets": _targets(points, spec),
        "obstacles": _fence(plan.get("geoFence") or {}, where) + _rally(plan.get("rallyPoints") or {}, where),
        "origin": _origin(mission.get("plannedHomePosition")),
    }


def _points(items: Any, where: str) -> dict[int, tuple[list[float], float | None]]:
    """Item number -> ([lat, lon], orbit radius or None), in the plan's order."""
    if not isinstance(items, list):
        raise MissionFileError(f"{where}: mission.items: expected a list")
    out: dict[int, tuple[list[float], float | None]] = {}
    for i, item in enumerate(items):
        n = item.get("doJumpId", i + 1) if isinstance(item, dict) else i + 1
        what = f"{where}: mission item {n}"
        if not isinstance(item, dict) or item.get("type") != "SimpleItem":
            kind = item.get("complexItemType", item.get("type")) if isinstance(item, dict) else type(item).__name__
            raise MissionFileError(f"{what}: a {kind!r} item cannot be mapped to targets; "
                                   "give its points as waypoints (QGC: convert it, or add waypoints)")
        cmd, params = item.get("command"), item.get("params")
        if cmd in LEFT_TO_THE_SWARM:
            continue
        if cmd not in HOVER and cmd not in ORBIT:
            raise MissionFileError(f"{what}: command {cmd} cannot be a target (waypoints and loiters are; take-off, "
                                   "land, return-to-launch and speed changes are left to the swarm)")
        if not isinstance(params, list) or len(params) < 7 or not all(isinstance(v, int | float) for v in params[4:6]):
            raise MissionFileError(f"{what}: params: expected 7 values with latitude and longitude at 5 and 6")
        lat, lon = float(params[4]), float(params[5])
        if lat == 0.0 and lon == 0.0:
            raise MissionFileError(f"{what}: has no position (latitude and longitude 0)")
        radius = None
        if cmd in ORBIT:
            radius = abs(float(params[2] or 0.0))
            if radius == 0.0:
                raise MissionFileError(f"{what}: NAV_LOITER_TURNS with radius 0 (param 3): give the orbit's radius")
        if n in out:
            raise MissionFileError(f"{what}: item number {n} repeats")
        out[int(n)] = ([lat, lon], radius)
    return out


def _check_numbers(spec: PlanSpec, points: dict[int, tuple[list[float], float | None]], where: str) -> None:
    for n in spec.priorities:
        if n not in points:
            raise MissionFileError(f"{where}: plan.priorities names item {n}, which is no waypoint or loiter of the plan "
                                   f"(those are {', '.join(map(str, points))})")
    seen: set[int] = set()
    for group in spec.patrol:
        if len(group) < 2:
            raise MissionFileError(f"{where}: plan.patrol {group}: a patrol needs at least 2 items")
        for n in group:
            if n not in points or points[n][1] is not None:
                raise MissionFileError(f"{where}: plan.patrol {group}: item {n} is no waypoint of the plan")
            if n in seen:
                raise MissionFileError(f"{where}: plan.patrol: item {n} is in two patrols")
            seen.add(n)
        extra = [n for n in group[1:] if n in spec.priorities]
        if extra:
            raise MissionFileError(f"{where}: plan.priorities: item {extra[0]} is part of the patrol that starts at "
                                   f"item {group[0]}; give the patrol's priority under item {group[0]}")


def _targets(points: dict[int, tuple[list[float], float | None]], spec: PlanSpec) -> list[dict[str, Any]]:
    grouped = {n: g for g in spec.patrol for n in g}
    targets = []
    for n, (latlon, radius) in points.items():
        group = grouped.get(n)
        if group is not None and n != group[0]:
            continue
        t: dict[str, Any] = {"id": n, "name": f"WP{n}", "priority": spec.priorities.get(n, spec.priority)}
        if group is not None:
            t |= {"mode": "patrol", "latlon": [points[m][0] for m in group]}
        elif radius is not None:
            t |= {"mode": "orbit", "latlon": [latlon], "radius_m": radius}
        else:
            t |= {"mode": "hover", "latlon": [latlon]}
        targets.append(t)
    return targets


def _fence(fence: Any, where: str) -> list[dict[str, Any]]:
    """Exclusion circles become obstacles; other fence shapes have no counterpart here."""
    if fence.get("polygons"):
        raise MissionFileError(f"{where}: geoFence: polygons cannot be mapped (the swarm knows circular obstacles "
                               "only); use exclusion circles, or remove the polygons and keep the fence on the vehicles")
    out = []
    for k, c in enumerate(fence.get("circles") or []):
        circle = c.get("circle", {}) if isinstance(c, dict) else {}
        if c.get("inclusion", True) if isinstance(c, dict) else True:
            raise MissionFileError(f"{where}: geoFence circle {k + 1}: an inclusion circle cannot be mapped "
                                   "(exclusion circles become obstacles)")
        center = circle.get("center")
        out.append({"center_latlon": center, "radius_m": circle.get("radius")})
    return out


def _rally(rally: Any, where: str) -> list[dict[str, Any]]:
    if rally.get("points"):
        raise MissionFileError(f"{where}: rallyPoints cannot be mapped (every UAV returns to its own home); remove them")
    return []


def _origin(home: Any) -> dict[str, float] | None:
    if isinstance(home, list) and len(home) >= 2 and all(isinstance(v, int | float) for v in home[:2]):
        alt = float(home[2]) if len(home) > 2 and isinstance(home[2], int | float) else 0.0
        return {"lat": float(home[0]), "lon": float(home[1]), "alt": alt}
    return None
