"""Targets, priorities and mission modes (Table 4, §6), and the mission/scenario file schema.

One TOML file describes a mission: origin, altitude, targets with priorities and modes,
the UAVs with their homes and first targets, static obstacles, protocol parameters, and
(for the launcher) radio conditions and timed events. The agent reads the same file as the
launcher, so every UAV agrees on target IDs, priorities and waypoints.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from agent.protocol.config import ProtocolConfig
from agent.protocol.errors import ProtocolError
from mavkit.geo import Origin

UNASSIGNED_TIER = 1_000_000  # tier of a UAV with no target: below every priority


class MissionFileError(ProtocolError):
    """A mission file that cannot be used; the message names the file, the field and the problem."""


class TargetMode(StrEnum):
    HOVER = "hover"
    PATROL = "patrol"
    ORBIT = "orbit"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class OriginSpec(_Strict):
    lat: float = Field(default=1.2966, ge=-90, le=90)
    lon: float = Field(default=103.7764, ge=-180, le=180)
    alt: float = Field(default=0.0, ge=-500, le=9000, description="metres AMSL")


class MissionSpec(_Strict):
    altitude_m: float = Field(default=60.0, gt=0, le=1000, description="flight layer of every UAV on its mission")
    orbit_points: int = Field(default=4, ge=3, le=64, description="k: points approximating an orbit (§6 uses 4)")


class TargetSpec(_Strict):
    id: int = Field(ge=0, lt=0xFFFF)
    name: str | None = None
    priority: int = Field(ge=1, le=255, description="1 is the highest; the paper uses 1 (high) and 3 (low)")
    mode: TargetMode = TargetMode.HOVER
    points: list[tuple[float, float]] = Field(min_length=1, description="hover point, patrol waypoints or orbit centre, metres ENU")
    radius_m: float = Field(default=10.0, gt=0, le=10_000, description="orbit radius")

    @model_validator(mode="after")
    def _points_fit_mode(self) -> TargetSpec:
        if self.mode is TargetMode.PATROL and len(self.points) < 2:
            raise ValueError("a patrol target needs at least 2 points")
        if self.mode is not TargetMode.PATROL and len(self.points) != 1:
            raise ValueError(f"a {self.mode.value} target has exactly 1 point")
        return self


class UavSpec(_Strict):
    id: int = Field(ge=0, lt=0xFFFF)
    home: tuple[float, float] = Field(description="take-off point, metres ENU about the origin")
    target: int | None = Field(default=None, description="first target; none: the UAV joins unassigned (recovery)")


class ObstacleSpec(_Strict):
    center: tuple[float, float]
    radius_m: float = Field(gt=0, le=10_000)


class MissionFile(_Strict):
    name: str = "mission"
    description: str = ""
    duration_s: float = Field(default=600.0, gt=0, le=86_400)
    seed: int = 0
    origin: OriginSpec = OriginSpec()
    mission: MissionSpec = MissionSpec()
    protocol: ProtocolConfig = ProtocolConfig()
    targets: list[TargetSpec] = Field(min_length=1)
    uavs: list[UavSpec] = Field(min_length=1)
    obstacles: list[ObstacleSpec] = []
    radio: dict[str, Any] = {}  # validated by the launcher
    events: list[dict[str, Any]] = []  # validated by the launcher

    @field_validator("targets")
    @classmethod
    def _unique_targets(cls, v: list[TargetSpec]) -> list[TargetSpec]:
        ids = [t.id for t in v]
        if len(set(ids)) != len(ids):
            raise ValueError(f"target ids repeat: {sorted(ids)}")
        return v

    @model_validator(mode="after")
    def _uavs_fit_targets(self) -> MissionFile:
        ids = [u.id for u in self.uavs]
        if len(set(ids)) != len(ids):
            raise ValueError(f"uav ids repeat: {sorted(ids)}")
        known = {t.id for t in self.targets}
        taken: dict[int, int] = {}
        for u in self.uavs:
            if u.target is None:
                continue
            if u.target not in known:
                raise ValueError(f"uav {u.id}: unknown target {u.target}")
            if u.target in taken:
                raise ValueError(f"uavs {taken[u.target]} and {u.id} both start on target {u.target}")
            taken[u.target] = u.id
        return self


def _format_validation(path: str, err: ValidationError) -> str:
    lines = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(top level)"
        lines.append(f"{path}: field '{loc}': {e['msg']}")
    return "\n".join(lines)


def parse_mission(data: dict[str, Any], source: str = "<mission>") -> MissionFile:
    """Validate a mission file's data; positions given in lat/lon are made ENU metres first."""
    try:
        return MissionFile.model_validate(resolve_latlon(data, source))
    except ValidationError as err:
        raise MissionFileError(_format_validation(source, err)) from None


MAX_LATLON_DISTANCE_M = 100_000.0  # farther from the origin than this, the origin is almost surely not set
# (field holding lat/lon, the ENU field it becomes): positions may be planned either way
_LATLON_FIELDS = {"targets": ("latlon", "points"), "uavs": ("home_latlon", "home"), "obstacles": ("center_latlon", "center")}


def resolve_latlon(data: dict[str, Any], source: str = "<mission>") -> dict[str, Any]:
    """The mission data with every position given in degrees (``latlon``, ``home_latlon``,
    ``center_latlon``) turned into ENU metres about the file's origin, as a ground station's
    plan gives them. The input is not changed. A field in both forms, a malformed pair or a
    point implausibly far from the origin is a MissionFileError naming the field."""
    if not any(isinstance(e, dict) and geo in e for key, (geo, _) in _LATLON_FIELDS.items()
               for e in data.get(key) or [] if isinstance(data.get(key), list)):
        return data
    try:
        o = OriginSpec.model_validate(data.get("origin", {}))
    except ValidationError:
        return data  # the origin's own error is reported by the validation that follows
    origin = Origin(o.lat, o.lon, o.alt)
    out = dict(data)
    for key, (geo, enu) in _LATLON_FIELDS.items():
        if isinstance(data.get(key), list):
            out[key] = [_resolved(e, f"{key}.{i}", geo, enu, origin, source) for i, e in enumerate(data[key])]
    return out


def _resolved(entry: Any, where: str, geo: str, enu: str, origin: Origin, source: str) -> Any:
    if not isinstance(entry, dict) or geo not in entry:
        return entry
    if enu in entry:
        raise MissionFileError(f"{source}: field '{where}': give {enu} (metres ENU) or {geo} (degrees), not both")
    single = geo != "latlon"  # a home or centre is one pair; a target's latlon is a list of them
    pairs = [entry[geo]] if single else entry[geo]
    if not isinstance(pairs, list) or not pairs:
        raise MissionFileError(f"{source}: field '{where}.{geo}': expected a list of [lat, lon] pairs")
    points = [_local(p, f"{where}.{geo}" + ("" if single else f".{k}"), origin, source) for k, p in enumerate(pairs)]
    rest = {k: v for k, v in entry.items() if k != geo}
    return {**rest, enu: points[0] if single else points}


def _local(pair: Any, where: str, origin: Origin, source: str) -> list[float]:
    if (not isinstance(pair, list | tuple) or len(pair) != 2
            or not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in pair)):
        raise MissionFileError(f"{source}: field '{where}': expected [lat, lon] in degrees, got {pair!r}")
    lat, lon = float(pair[0]), float(pair[1])
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise MissionFileError(f"{source}: field '{where}': [{lat}, {lon}] is not a latitude in -90..90 and a longitude in -180..180")
    x, y, _ = origin.to_local(lat, lon, origin.alt)
    far = math.hypot(x, y)
    if far > MAX_LATLON_DISTANCE_M:
        raise MissionFileError(f"{source}: field '{where}': [{lat}, {lon}] is {far / 1000:.0f} km from the origin "
                               f"({origin.lat}, {origin.lon}); set [origin] where the mission flies")
    return [round(x, 3), round(y, 3)]


@dataclass(frozen=True)
class Target:
    """A mission target as the protocol sees it."""

    id: int
    priority: int
    mode: TargetMode
    waypoints: tuple[tuple[float, float], ...]
    reference: tuple[float, float]  # where distances are measured to: hover point, first patrol point, orbit centre
    name: str


def build_target(spec: TargetSpec, orbit_points: int) -> Target:
    if spec.mode is TargetMode.ORBIT:
        cx, cy = spec.points[0]
        wps = tuple(
            (cx + spec.radius_m * math.cos(2 * math.pi * k / orbit_points), cy + spec.radius_m * math.sin(2 * math.pi * k / orbit_points))
            for k in range(orbit_points)
        )
    else:
        wps = tuple((x, y) for x, y in spec.points)
    x0, y0 = spec.points[0]
    return Target(spec.id, spec.priority, spec.mode, wps, (x0, y0), spec.name or f"T{spec.id}")


@dataclass(frozen=True)
class Mission:
    """What one agent needs from the mission file."""

    targets: dict[int, Target]
    altitude_m: float
    origin: Origin
    homes: dict[int, tuple[float, float]]
    initial_targets: dict[int, int | None]
    obstacles: tuple[tuple[float, float, float], ...]  # (x, y, radius)

    @classmethod
    def from_file(cls, mf: MissionFile) -> Mission:
        return cls(
            targets={t.id: build_target(t, mf.mission.orbit_points) for t in mf.targets},
            altitude_m=mf.mission.altitude_m,
            origin=Origin(mf.origin.lat, mf.origin.lon, mf.origin.alt),
            homes={u.id: u.home for u in mf.uavs},
            initial_targets={u.id: u.target for u in mf.uavs},
            obstacles=tuple((o.center[0], o.center[1], o.radius_m) for o in mf.obstacles),
        )

    def tier_of(self, target_id: int | None) -> int:
        """Priority number of a UAV's current target; unassigned UAVs rank below every target."""
        t = self.targets.get(target_id) if target_id is not None else None
        return t.priority if t is not None else UNASSIGNED_TIER


class TargetTracker:
    """Which waypoint of a held target to fly next: patrol and orbit loop, hover stays."""

    def __init__(self, target: Target) -> None:
        self.target = target
        self.index = 0

    def waypoint(self, x: float, y: float, arrival_radius_m: float) -> tuple[float, float]:
        wps = self.target.waypoints
        if len(wps) > 1:
            wx, wy = wps[self.index]
            if math.hypot(wx - x, wy - y) <= arrival_radius_m:
                self.index = (self.index + 1) % len(wps)
        return wps[self.index]
