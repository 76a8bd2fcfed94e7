"""Scenario files: a mission file plus radio conditions and timed fault events.

The same file drives the virtual-time swarm and the real-mode launcher; each event is an
action of ``uav-fault`` (or ``end`` / ``insert``) at a scenario time.
"""
from __future__ import annotations

import logging
import math
import warnings
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from agent.missionfile import read_mission_file
from agent.protocol.mission import MissionFile, MissionFileError, _format_validation, parse_mission
from agent.protocol.relay import entries_within
from launcher.radio import Air, BurstSpec, CapacitySpec, RangeSpec


class SlackWarning(UserWarning):
    """Radio latency, jitter and the control period leave fewer than 3 heartbeats of slack in Δ."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class RadioSpec(_Strict):
    latency_s: float = Field(0.02, ge=0, le=10, description="one-way delay of every link")
    jitter_s: float = Field(0.005, ge=0, le=10, description="uniform extra delay in [0, jitter]")
    loss: float = Field(0.0, ge=0, le=1, description="probability a datagram is dropped on a link")
    range: RangeSpec | None = Field(None, description="[radio.range]: links only within range of the true positions")
    burst: BurstSpec | None = Field(None, description="[radio.burst]: Gilbert–Elliott burst loss per link")
    capacity: CapacitySpec | None = Field(None, description="[radio.capacity]: one shared channel of limited bytes/s")

    def air(self, uavs: list[int], seed: int | None) -> Air | None:
        """The air model of this radio, or None when none of its sub-tables is given (today's radio)."""
        if self.range is None and self.burst is None and self.capacity is None:
            return None
        return Air(uavs, seed, self.range, self.burst, self.capacity)


class _At(_Strict):
    at_s: float = Field(ge=0)


class CutEvent(_At):
    action: Literal["cut", "restore"]
    uav: int


class LatencyEvent(_At):
    action: Literal["latency"]
    latency_s: float = Field(ge=0, le=10)
    jitter_s: float = Field(0.0, ge=0, le=10)
    uav: int | None = None


class LossEvent(_At):
    action: Literal["loss"]
    loss: float = Field(ge=0, le=1)
    uav: int | None = None


class PartitionEvent(_At):
    action: Literal["partition"]
    groups: list[list[int]] = Field(min_length=2)


class HealEvent(_At):
    action: Literal["heal"]


class VehicleLinkEvent(_At):
    action: Literal["vehicle-link"]
    state: Literal["cut", "restore"]
    uav: int


class FreezeEvent(_At):
    """The UAV's companion computer hangs (freeze) or resumes (thaw): SIGSTOP / SIGCONT of its agent."""

    action: Literal["freeze", "thaw"]
    uav: int


class CrashEvent(_At):
    """The UAV's agent dies (SIGKILL); with ``restart_after_s`` the same agent is started again that much later."""

    action: Literal["crash"]
    uav: int
    restart_after_s: float | None = Field(None, ge=0, le=3600)


class RcModeEvent(_At):
    """A pilot's RC mode switch on the UAV's vehicle (``mode`` an ArduCopter mode name): any mode
    but GUIDED takes the vehicle out of its agent's hands; GUIDED hands it back."""

    action: Literal["rc-mode"]
    uav: int
    mode: Literal["GUIDED", "LOITER", "POSHOLD", "ALT_HOLD", "STABILIZE", "BRAKE", "LAND"]


class BatteryEvent(_At):
    """The charge left on the UAV's battery (it drains on from there; below the failsafe's
    threshold the autopilot lands the vehicle)."""

    action: Literal["battery"]
    uav: int
    remaining_pct: float = Field(ge=0, le=100)


class GpsDegradeEvent(_At):
    """The UAV's GPS as its vehicle reports it from now on: fix type, horizontal accuracy, EKF health."""

    action: Literal["gps-degrade"]
    uav: int
    fix_type: int = Field(3, ge=0, le=6)
    eph_m: float = Field(1.2, gt=0, le=650)
    ekf_ok: bool = True


class EndEvent(_At):
    action: Literal["end"]


class InsertEvent(_At):
    action: Literal["insert"]
    uav: int


ScenarioEvent = Annotated[
    CutEvent | LatencyEvent | LossEvent | PartitionEvent | HealEvent | VehicleLinkEvent | FreezeEvent | CrashEvent
    | RcModeEvent | BatteryEvent | GpsDegradeEvent | EndEvent | InsertEvent,
    Field(discriminator="action"),
]
_events = TypeAdapter(list[ScenarioEvent])


class Scenario:
    """A validated scenario: the mission file, its radio and its events in time order."""

    def __init__(self, mf: MissionFile, radio: RadioSpec, events: list, path: str) -> None:
        self.mission_file = mf
        self.radio = radio
        self.events = sorted(events, key=lambda e: e.at_s)
        self.path = path

    @property
    def name(self) -> str:
        return self.mission_file.name

    @property
    def inserted(self) -> set[int]:
        """UAVs that join mid-run (an ``insert`` event) and are not flying at the start."""
        return {e.uav for e in self.events if isinstance(e, InsertEvent)}


def load_scenario(path: str | Path) -> Scenario:
    return _validate(read_mission_file(path), str(path))


def scenario_from_dict(data: dict, source: str = "<scenario>") -> Scenario:
    """A scenario built in code (tests, benchmarks), validated exactly like a file."""
    return _validate(parse_mission(data, source), source)


def _validate(mf: MissionFile, path: str) -> Scenario:
    try:
        radio = RadioSpec.model_validate(mf.radio)
    except ValidationError as err:
        raise MissionFileError(_format_validation(path, err).replace("field '", "field 'radio.")) from None
    try:
        events = _events.validate_python(mf.events)
    except ValidationError as err:
        raise MissionFileError(_format_validation(path, err).replace("field '", "field 'events.")) from None
    ids = {u.id for u in mf.uavs}
    for i, e in enumerate(events):
        for uav in _uavs_named(e):
            if uav not in ids:
                raise MissionFileError(f"{path}: field 'events.{i}': unknown uav {uav}")
        if e.at_s > mf.duration_s:
            raise MissionFileError(f"{path}: field 'events.{i}.at_s': {e.at_s} is after duration_s {mf.duration_s}")
    _warn_slack(mf, radio, events, path)
    _warn_budget(mf, path)
    return Scenario(mf, radio, events, str(path))


def _warn_budget(mf: MissionFile, path: str) -> None:
    """Warn (SlackWarning) when a budgeted heartbeat cannot hold its rotation for this swarm:
    fewer than ⌈(N − 1) / k⌉ others fit the budget, so entries come less often than every k
    periods and the detection bound stretches (docs/protocol.md, Budgeted heartbeats)."""
    cfg = mf.protocol
    if cfg.heartbeat_mode != "budgeted":
        return
    room = entries_within(cfg.heartbeat_budget_bytes, cfg.datagram_budget_bytes, with_tag=True)
    need = math.ceil((len(mf.uavs) - 1) / cfg.relay_every_periods)
    if room < need:
        text = (f"{path}: fields 'protocol.heartbeat_budget_bytes', 'protocol.relay_every_periods': {cfg.heartbeat_budget_bytes} B "
                f"per period holds {room} others (tagged), but {len(mf.uavs) - 1} others every {cfg.relay_every_periods} periods "
                f"need {need}: entries will be relayed only every {math.ceil((len(mf.uavs) - 1) / max(room, 1))} periods")
        logging.getLogger(__name__).warning(text)
        warnings.warn(text, SlackWarning, stacklevel=3)


def _warn_slack(mf: MissionFile, radio: RadioSpec, events: list, path: str) -> None:
    """Warn loudly (SlackWarning and the log) when a radio setting of the scenario leaves
    fewer than 3 heartbeats of slack in Δ: false losses there are orders of magnitude
    more frequent (docs/protocol.md, Slack). A warning, not a refusal: tests and soaks
    run such settings on purpose."""
    cfg = mf.protocol
    settings = [("radio", radio.latency_s, radio.jitter_s)]
    settings += [(f"events.{i} (latency)", e.latency_s, e.jitter_s) for i, e in enumerate(events) if isinstance(e, LatencyEvent)]
    for where, latency, jitter in settings:
        msg = cfg.slack_warning(max(latency, cfg.expected_latency_s), jitter)
        if msg is not None:
            text = f"{path}: fields '{where}.latency_s', '{where}.jitter_s', 'protocol': {msg}"
            logging.getLogger(__name__).warning(text)
            warnings.warn(text, SlackWarning, stacklevel=3)


def _uavs_named(e) -> list[int]:
    if isinstance(e, PartitionEvent):
        return [u for g in e.groups for u in g]
    u = getattr(e, "uav", None)
    return [] if u is None else [u]
