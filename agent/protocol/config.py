"""The one protocol configuration object, with the paper's parameters as named fields.

Every field carries its unit in its name. Defaults follow the paper where it gives a value
(Δ = 4T, safe altitude 75 m, safety radius 15 m) and are chosen for a LAN-sized swarm
of small multicopters elsewhere; docs/protocol.md explains each choice.
"""
from __future__ import annotations

import math
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

MIN_SLACK_HEARTBEATS = 3  # below this, false losses under radio loss rise by orders of magnitude (docs/protocol.md)


class ProtocolConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    heartbeat_period_s: float = Field(default=1.0, gt=0, le=60, description="T: period of heartbeat broadcast")
    lost_after_periods: float = Field(default=4.0, ge=1, le=100, description="Δ/T: a UAV is lost after Δ = this × T without fresh information")
    distance_tolerance_m: float = Field(default=2.0, ge=0, le=1000, description="Δd: tolerance of the nearest-UAV distance check (above GPS error)")
    conflict_time_interval_s: float = Field(default=2.0, ge=0, le=600, description="time_interval: wait per rank among equal-cost contenders")
    contention_settle_periods: float = Field(default=2.0, ge=0, le=100, description="a new contender holds still this many T so rivals' costs reach it before ranks are set")
    safe_altitude_m: float = Field(default=75.0, gt=0, le=1000, description="height a cut-off UAV climbs to and holds")
    climb_rate_mps: float = Field(default=2.5, gt=0, le=20, description="climb rate of a cut-off UAV leaving its layer (ArduCopter WPNAV_SPEED_UP)")
    cruise_speed_mps: float = Field(default=5.0, gt=0, le=50, description="horizontal speed to targets")
    arrival_radius_m: float = Field(default=3.0, gt=0, le=100, description="a UAV is at a target point within this horizontal distance")
    control_period_s: float = Field(default=0.2, gt=0, le=10, description="period of the protocol/control tick")
    fusion_period_s: float | None = Field(
        default=None, ge=0, le=60,
        description="received heartbeats are fused on the first tick at least this long after the last fusion "
        "(less a tenth of a tick), and at once when a timeout falls due; none: T/2",
    )
    datagram_budget_bytes: int = Field(default=1400, ge=128, le=65000, description="largest heartbeat datagram; bigger tables are split")
    max_swarm_size: int = Field(default=256, ge=1, le=4096, description="bound on the peer table (memory and CPU bound under floods)")
    max_clock_skew_s: float = Field(default=2.0, ge=0, le=3600, description="bound on how far UAV clocks disagree: entries stamped further than this in our future are refused and counted")
    expected_latency_s: float = Field(default=0.0, ge=0, le=10, description="one-way radio delay plus jitter the deployment expects: only checked against Δ (slack), never used to decide")
    safety_radius_m: float = Field(default=15.0, ge=0, le=1000, description="avoidance: each UAV's protected radius (pairs keep 2× this)")
    avoidance_margin_m: float = Field(default=3.0, ge=0, le=100, description="avoidance: added to the safety radius for lag and heartbeat age (contact = 2 × (radius + margin))")
    layer_separation_m: float = Field(default=10.0, ge=0, le=1000, description="avoidance: UAVs further apart vertically are on other layers")
    avoidance_enabled: bool = Field(default=True, description="fly velocity-obstacle-safe velocities instead of straight setpoints")
    max_position_error_m: float = Field(default=5.0, gt=0, le=1000, description="a UAV whose vehicle reports a horizontal accuracy worse than this (or no 3D fix, or a bad EKF) does not contend")
    battery_reserve_pct: float = Field(default=20.0, ge=0, le=100, description="battery kept for the way home and the landing: never spent on a target")
    endurance_s: float = Field(default=1200.0, gt=0, le=86400, description="flight time on a full battery, for the reach of a contender")
    min_hold_s: float = Field(default=120.0, ge=0, le=86400, description="a contender must be able to hold the target this long above its reserve once there")
    heartbeat_mode: Literal["full", "budgeted"] = Field(
        default="full", description="full: the own entry and the whole fused table every T (the paper); "
        "budgeted: the own entry and the others chosen by news value and rotation within heartbeat_budget_bytes")
    heartbeat_budget_bytes: int = Field(default=1400, ge=128, le=1_000_000, description="budgeted mode: bytes of heartbeat per period T, all datagrams together")
    relay_every_periods: int = Field(default=2, ge=1, le=100, description="budgeted mode: k, every entry is relayed at least every k periods")
    dead_reckoning_error_m: float = Field(default=5.0, gt=0, le=1000, description="budgeted mode: a position further than this from its dead-reckoned track is news")

    @property
    def lost_after_s(self) -> float:
        """Δ, seconds."""
        return self.lost_after_periods * self.heartbeat_period_s

    @property
    def relay_interval_s(self) -> float:
        """The longest a relay may take to pass on a newer entry: T, or k·T in budgeted mode."""
        if self.heartbeat_mode == "budgeted":
            return self.relay_every_periods * self.heartbeat_period_s
        return self.heartbeat_period_s

    @model_validator(mode="before")
    @classmethod
    def _old_names(cls, data: object) -> object:
        """Mission files written before max_clock_skew_s replaced max_future_skew_s still load."""
        if isinstance(data, dict) and "max_future_skew_s" in data:
            data = dict(data)
            old = data.pop("max_future_skew_s")
            data.setdefault("max_clock_skew_s", old)
        return data

    @property
    def fusion_every_s(self) -> float:
        """The fusion period in effect: ``fusion_period_s``, T/2 when not set.

        A fusion costs more than the data in it, so the shells hand their queued datagrams
        over twice per period T rather than every tick; a heartbeat then reaches the core
        at most T/2 and a tick after it arrived, which the protocol tolerates (it decides
        on GPS times, and a due timeout always fuses first).
        """
        return self.heartbeat_period_s / 2 if self.fusion_period_s is None else self.fusion_period_s

    @model_validator(mode="after")
    def _tick_fits_period(self) -> ProtocolConfig:
        if self.control_period_s > self.heartbeat_period_s:
            raise ValueError("control_period_s must not exceed heartbeat_period_s")
        return self

    def slack_heartbeats(self, latency_s: float, jitter_s: float = 0.0) -> int:
        """n = ⌊(Δ − latency − jitter − control period) / T⌋: heartbeats that may be lost in a
        row before a live UAV is declared lost."""
        return math.floor((self.lost_after_s - latency_s - jitter_s - self.control_period_s) / self.heartbeat_period_s + 1e-9)

    def slack_warning(self, latency_s: float, jitter_s: float = 0.0) -> str | None:
        """A message naming the fields when the slack is below MIN_SLACK_HEARTBEATS, else None."""
        n = self.slack_heartbeats(latency_s, jitter_s)
        if n >= MIN_SLACK_HEARTBEATS:
            return None
        return (f"only {n} heartbeat(s) of slack in Δ (need {MIN_SLACK_HEARTBEATS}): "
                f"n = ⌊(Δ {self.lost_after_s:g} s − latency {latency_s:g} s − jitter {jitter_s:g} s − "
                f"control_period_s {self.control_period_s:g} s) / heartbeat_period_s {self.heartbeat_period_s:g} s⌋ = {n}; "
                f"expect false losses under radio loss: raise lost_after_periods or lower heartbeat_period_s")

    def summary(self) -> dict[str, Any]:
        """Parameters as they appear in a run's summary.json."""
        d = self.model_dump()
        d["lost_after_s"] = self.lost_after_s
        d["fusion_period_s"] = self.fusion_every_s
        return d
