"""The vehicle as the agent knows it, and what to send it next: sans-IO.

:class:`VehicleState` is fed decoded MAVLink messages (``receive``) and the passing of
time (``poll``), each with ``now`` in seconds of a monotonic clock the caller owns. It
keeps what the autopilot reported (mode, arming, position, GPS time, EKF health, link
liveness), the commands waiting for their COMMAND_ACK, and the counters, and it puts what
should happen into ``outbox``: MAVLink messages to send, samples and link changes for the
agent, and a request to reopen the link. ``next_deadline()`` says when ``poll`` must run
at the latest. It opens no socket, starts no task and reads no clock, so it is driven in
virtual time by the tests and by :class:`agent.vehicle.driver.VehicleDriver` in real time.

Bring-up, with every command waiting for its COMMAND_ACK (timeout, retries):

1. wait for the autopilot's HEARTBEAT (learns its system and component IDs);
2. request the telemetry streams (MAV_CMD_SET_MESSAGE_INTERVAL, REQUEST_DATA_STREAM as a
   fallback for autopilots that do not support it);
   configure the GCS failsafe and read it back (:meth:`VehicleState._configure_failsafe`):
   the vehicle is to land by itself when our HEARTBEATs stop; it is not armed until the
   parameters read back as set;
3. wait until the vehicle is ready: a 3D GPS fix and EKF_STATUS_REPORT flags for attitude,
   velocity and absolute position (ArduCopter refuses a GUIDED take-off before);
4. set GUIDED and confirm it in the HEARTBEAT's custom_mode;
5. arm and confirm it in the HEARTBEAT's base_mode;
6. NAV_TAKEOFF to the mission altitude and wait for the climb;
7. fly: send SET_POSITION_TARGET_GLOBAL_INT as the core gives setpoints (again after
   ``setpoint_period_s`` if it falls silent), switch to LAND when asked. A LAND setpoint with a
   speed (the core's landing at home) is first flown as a position target at its point on
   the altitude the vehicle had, and LAND is set once the vehicle is within
   ``LAND_ALIGN_RADIUS_M`` of it and slow: ArduCopter's LAND lands where it starts, and the
   core asks for it anywhere within its arrival radius (3 m). A LAND setpoint without a
   speed (an operator's stop) lands at once where the vehicle is.

Hands off: in flight, a HEARTBEAT showing a mode the agent did not command (a pilot's RC
switch, a ground station, the autopilot's own failsafe) ends all commanding: no setpoint,
no mode change, until the vehicle is back in GUIDED by the operator's hand or the operator
releases it (``release``). Each change is handed to the caller (``ControlChanged``), and
the core announces the UAV as HANDS_OFF so the swarm replaces it. A mode the agent caused
itself is set again when it is no longer wanted, and so is one the vehicle entered while
our HEARTBEATs had stopped long enough for the GCS failsafe the agent configured.

A refusal (DENIED, TEMPORARILY_REJECTED, FAILED, UNSUPPORTED) or a missing ACK is logged
with the vehicle's latest STATUSTEXT and the step is retried with back-off; it is never
ignored. If no HEARTBEAT arrives for ``link_timeout_s``, the link is reported down, the
caller is asked to reopen it and the bring-up starts again from step 1, skipping arming
and take-off when the vehicle is still flying.

Each of these sequences is a generator that yields a :class:`Wait` (a condition and a
deadline) and is resumed by ``poll`` once the condition holds or the deadline passed:
the steps read in the order they happen, and no event loop is needed to run them.

Positions are exchanged in the shared mission frame (ENU metres about the mission origin),
converted with :class:`mavkit.geo.Origin`; altitudes go to the vehicle as AMSL
(MAV_FRAME_GLOBAL_INT), so vehicles with different home points agree.
"""
from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass
from enum import StrEnum
from typing import Any, Protocol, TypeVar

from agent.errors import AgentError
from agent.protocol.contingency import LAND_SWITCH_MAX_SPEED_MPS
from agent.vehicle.messages import (
    COMMAND_NAMES,
    EKF_BAD,
    EKF_REQUIRED,
    MASK_POSITION,
    MASK_VELOCITY,
    RESULT_NAMES,
    STREAMS,
    UNIX_US_PLAUSIBLE,
    mavlink,
)
from agent.vehicle.procedure import EARLY_S, Procedure, Steps, Wait, never
from mavkit.geo import Origin
from mavkit.modes import CopterMode, mode_name

MODE_RETRY_S = 2.0  # a mode change the vehicle refused or did not confirm is tried again after this
# housekeeping's deadline falls this many periods after its last run: later than the first
# position report after it is due, which runs it on a wake-up the agent has anyway
HOUSEKEEPING_LATE = 1.5
BEAT_PERIOD_S = 1.0  # our HEARTBEAT to the vehicle
CONFIRM_S = 3.0  # how long an accepted mode change or arming has to show in the HEARTBEAT
FIRST_SAMPLE_S = 10.0  # how long the bring-up waits for the first position report
STREAM_TIMEOUT_S, STREAM_TRIES = 1.0, 2  # per SET_MESSAGE_INTERVAL: optional, so tried briefly
# The GCS failsafe the agent sets (docs/agent.md, "Vehicle failsafe"): the GCS system ID is
# ours, so the failsafe watches our HEARTBEAT; Land, so a vehicle whose agent froze comes
# down where it is, the path the swarm can predict; ArduCopter's default 5 s timeout.
GCS_SYSID_NAMES = ("MAV_GCS_SYSID", "SYSID_MYGCS")  # ArduCopter 4.8's name first, then the older one
# Parameters ArduCopter 4.8 renamed with a new unit: old name -> (4.8 name, factor from the old unit).
# The 4.8 name is read first (older firmware and uav-sitl answer PARAM_ERROR or nothing), then the old one.
PARAM_RENAMES: dict[str, tuple[str, float]] = {"RTL_ALT": ("RTL_ALT_M", 0.01)}
FS_GCS_ENABLE_LAND = 5
FS_GCS_TIMEOUT_S = 5.0
PARAM_TOLERANCE = 1e-3
# A landing at home starts within this horizontal distance of the land point: the swarm's
# guarantee is within 2 m of home, and LAND drifts a few decimetres on its way down.
LAND_ALIGN_RADIUS_M = 1.0
LAND_ALIGN_TIMEOUT_S = 20.0  # a vehicle that cannot settle over the point (wind, a bad position) lands anyway
_AIRBORNE_STATES = (
    mavlink.MAV_LANDED_STATE_IN_AIR,
    mavlink.MAV_LANDED_STATE_TAKEOFF,
    mavlink.MAV_LANDED_STATE_LANDING,
)
_NOT_VEHICLES = (mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER)

T = TypeVar("T")


class DriverPhase(StrEnum):
    """Where the bring-up is; the value is what status reports and logs show."""

    STARTING = "starting"
    WAITING_HEARTBEAT = "waiting_heartbeat"
    REQUESTING_STREAMS = "requesting_streams"
    CONFIGURING_FAILSAFE = "configuring_failsafe"
    WAITING_READY = "waiting_ready"
    SETTING_GUIDED = "setting_guided"
    ARMING = "arming"
    TAKING_OFF = "taking_off"
    FLYING = "flying"
    STOPPED = "stopped"  # the safe stop handed the vehicle over: nothing more is commanded


class CommandFailed(AgentError):
    """A command the vehicle did not carry out: its name and why."""

    def __init__(self, name: str, reason: str) -> None:
        super().__init__(f"{name}: {reason}")
        self.name = name
        self.reason = reason


class CommandRefused(CommandFailed):
    """A COMMAND_ACK other than ACCEPTED; the reason carries the vehicle's last STATUSTEXT."""

    def __init__(self, name: str, result: int, text: str = "") -> None:
        reason = RESULT_NAMES.get(result, str(result)) + (f" ({text})" if text else "")
        super().__init__(name, reason)
        self.result = result


class CommandTimeout(CommandFailed):
    """No COMMAND_ACK after every try."""


class ParameterFailed(CommandFailed):
    """A parameter the vehicle lacks, refuses, or does not echo: its name and why."""


class _SessionOver(Exception):
    """The bring-up cannot go on over this connection: the link is to be reopened."""


class Log(Protocol):
    """The structured logger the state reports to (structlog's bound logger fits)."""

    def info(self, event: str, **kw: Any) -> Any: ...

    def warning(self, event: str, **kw: Any) -> Any: ...

    def error(self, event: str, **kw: Any) -> Any: ...


class NullLog:
    """Drops every record."""

    def info(self, event: str, **kw: Any) -> None:
        pass

    def warning(self, event: str, **kw: Any) -> None:
        pass

    def error(self, event: str, **kw: Any) -> None:
        pass


class SetpointLike(Protocol):
    """What the state reads of the core's setpoint (``agent.protocol.core.Setpoint``)."""

    @property
    def kind(self) -> str: ...
    @property
    def x(self) -> float: ...
    @property
    def y(self) -> float: ...
    @property
    def z(self) -> float: ...
    @property
    def vx(self) -> float: ...
    @property
    def vy(self) -> float: ...
    @property
    def vz(self) -> float: ...
    @property
    def speed(self) -> float | None: ...


@dataclass(frozen=True)
class VehicleReport:
    """What the vehicle reports: own position and velocity in the mission frame (ENU metres,
    m/s). The daemon hands it on to the core as the core's own ``VehicleSample``."""

    x: float
    y: float
    z: float
    vx: float
    vy: float
    vz: float
    airborne: bool
    battery_pct: float | None = None  # SYS_STATUS.battery_remaining; None: not reported
    fix_type: int = 0  # GPS_RAW_INT.fix_type
    h_acc_m: float | None = None  # GPS_RAW_INT.h_acc; None: not reported
    ekf_ok: bool = False  # EKF_STATUS_REPORT: attitude, velocity and absolute position good


@dataclass
class VehicleCounters:
    frames_in: int = 0
    frames_out: int = 0
    bytes_in: int = 0
    bytes_out: int = 0
    bad_frames: int = 0
    boot_text_bytes: int = 0  # console text between frames (ArduPilot SITL's boot banner): no MAVLink, no fault
    positions_without_fix: int = 0  # GLOBAL_POSITION_INT with lat = lon = 0, ignored
    foreign_frames: int = 0
    truncated_datagrams: int = 0
    link_losses: int = 0
    reconnects: int = 0
    commands_sent: int = 0
    commands_refused: int = 0
    command_timeouts: int = 0
    mode_fallbacks: int = 0
    hands_off_events: int = 0  # times the vehicle was taken out of our hands
    setpoints_sent: int = 0


# -- what the state asks of its caller -------------------------------------------------


@dataclass(frozen=True)
class Send:
    """A MAVLink message (pymavlink object, not yet packed) for the vehicle."""

    message: Any


@dataclass(frozen=True)
class LinkChanged:
    """The vehicle's HEARTBEATs started or stopped."""

    up: bool


@dataclass(frozen=True)
class GpsTime:
    """The vehicle's GPS time (UTC s), reported at ``at`` on the caller's clock."""

    unix_s: float
    at: float


@dataclass(frozen=True)
class Reconnect:
    """Close the link, open it again and call ``link_opened``."""

    reason: str


@dataclass(frozen=True)
class ControlChanged:
    """The vehicle was taken out of our hands (``mode``: the mode it is in) or handed back
    (``mode`` None; ``by``: "guided" by the operator's hand, or "operator", a release)."""

    mode: str | None
    by: str = "vehicle"


Output = Send | VehicleReport | LinkChanged | GpsTime | Reconnect | ControlChanged


@dataclass(frozen=True)
class DriverSettings:
    """The bring-up's altitude, rates, timeouts and retries."""

    takeoff_altitude_m: float
    setpoint_period_s: float = 0.2
    position_rate_hz: float = 10.0
    target_system: int | None = None  # None: the first autopilot heard
    command_timeout_s: float = 1.5
    command_retries: int = 3
    link_timeout_s: float = 3.0
    ready_timeout_s: float | None = None  # None: wait for GPS and EKF as long as it takes
    takeoff_timeout_s: float = 120.0
    max_backoff_s: float = 5.0
    source_system: int | None = None  # the system ID of our HEARTBEAT; None: the vehicle's own
    configure_failsafe: bool = True  # False: the operator set the vehicle's GCS failsafe by hand
    # the other failsafe parameters (agent.protocol.failsafe), set and read back after the GCS
    # failsafe's; BATT_LOW_MAH's value is a percentage of the vehicle's BATT_CAPACITY
    failsafe_params: tuple[tuple[str, float], ...] = ()

    @property
    def housekeeping_s(self) -> float:
        return max(0.1, min(1.0, self.link_timeout_s / 3, self.setpoint_period_s))


@dataclass
class _Pending:
    """A command waiting for its COMMAND_ACK."""

    result: int | None = None

    def answered(self) -> bool:
        return self.result is not None


# -- the state ---------------------------------------------------------------------------


class VehicleState:
    """One vehicle behind one MAVLink link: what it reported, and what it is to be sent."""

    def __init__(self, origin: Origin, settings: DriverSettings, *, log: Log | None = None, now: float = 0.0) -> None:
        self.origin = origin
        self.settings = settings
        self.log: Log = log if log is not None else NullLog()
        # the position stream at the rate it is used: each report is a wake-up of the agent
        self.streams: dict[int, float | None] = {
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: settings.position_rate_hz, **STREAMS}
        self.counters = VehicleCounters()
        self.outbox: deque[Output] = deque()
        self.now = now
        self._boot = now  # SET_POSITION_TARGET's time_boot_ms counts from here

        self.phase = DriverPhase.STARTING
        self.target_system: int | None = settings.target_system
        self.target_component = 1
        self.link_open = False  # the caller has a link open
        self.link_up = False  # the vehicle's HEARTBEATs arrive
        self.last_error: str | None = None
        self.last_statustext: str | None = None
        self.armed = False
        self.custom_mode: int | None = None
        self.system_status: int | None = None
        self.gps_fix = 0
        self.h_acc_m: float | None = None
        self.battery_pct: float | None = None
        self.ekf_flags: int | None = None
        self.landed_state: int | None = None
        self.sample: VehicleReport | None = None
        self.relative_alt_m: float | None = None
        self.home_z: float | None = None

        self.setpoint: SetpointLike | None = None  # latest from the core
        self._sent_setpoint: SetpointLike | None = None  # the setpoint last sent, as the core gave it
        self._setpoint_sent_at = -math.inf
        self._sent_speed: float | None = None
        self._pending: dict[int, _Pending] = {}  # by command ID
        self._procedures: list[Procedure[Any]] = []
        self._session: Procedure[None] | None = None
        self._speed: Procedure[None] | None = None
        self._fly_wake = False  # another mode is wanted or reported: the fly loop acts now
        self._running = False  # housekeeping on
        self._housekept_at = -math.inf
        self._beat_at = -math.inf
        self._last_heartbeat: float | None = None
        self._reported = False  # a position report came since the last poll
        self._params: dict[str, tuple[float, int]] = {}  # PARAM_VALUEs heard: value, type
        self._param_errors: dict[str, int] = {}  # PARAM_ERRORs heard
        self._param_types: dict[str, int] = {}  # as the vehicle reported them
        self.failsafe: dict[str, Any] | None = None  # what the failsafe set-up found and set
        self._caused: CopterMode | None = None  # the mode we last put the vehicle in
        self._land_over: tuple[float, float, float] | None = None  # a landing's point, flown to first (x, y, z)
        self._land_now = False  # over the land point (or told to land where it is): LAND, never back to GUIDED
        self._land_asked_at = 0.0
        self._requested: CopterMode | None = None  # a mode change of ours not yet confirmed
        self.hands_off: dict[str, Any] | None = None  # the vehicle is flown by someone else: mode, since
        self._released = False  # the safe stop ran: no more commands

    # -- inputs ------------------------------------------------------------------------

    def start(self, now: float) -> None:
        """Housekeeping from now on: our HEARTBEAT, the HEARTBEAT timeout, the setpoint keep-alive."""
        self.now = now
        self._running = True
        self._housekeep(now)

    def stop(self) -> None:
        """No more housekeeping or procedures."""
        self._running = False
        for proc in self._procedures:
            proc.cancel()
        self._procedures.clear()
        self._session = self._speed = None

    def link_opened(self, now: float) -> None:
        """A link is open: the bring-up starts from the HEARTBEAT."""
        self.now = now
        self.link_open = True
        self._end_session()
        if not self._released:
            self._session = self._start(Procedure("session", self._run_session()))

    def link_dropped(self, now: float) -> None:
        """The link is closed: the bring-up stops; a reopened link starts it again."""
        self.now = now
        self.link_open = False
        self._end_session()
        self._sent_setpoint = None
        self._set_link(False)

    def receive(self, msg: Any, now: float) -> None:
        """One decoded MAVLink message from the link; a message that breaks a handler is counted, not raised."""
        self.now = now
        try:
            self._receive(msg)
        except Exception as exc:  # a malformed message must not stop the link
            self.counters.bad_frames += 1
            self.record_error("bad_message", f"{msg.get_type()}: {exc}")

    def set_setpoint(self, setpoint: SetpointLike | None, now: float) -> None:
        """The core's latest setpoint: sent at once when flying in GUIDED, else it wakes the mode change.

        Sending here rather than on a timer of its own saves the agent a wake-up per
        setpoint. A setpoint equal to the last one sent is not sent again until the
        keep-alive in the housekeeping: a hovering UAV's target does not change for
        minutes.
        """
        self.now = now
        self.setpoint = setpoint
        self._track_landing(setpoint)
        if self.phase is not DriverPhase.FLYING or self._released or self.hands_off is not None:
            return
        want = self._desired_mode()
        if want == CopterMode.GUIDED and self.custom_mode == CopterMode.GUIDED:
            if setpoint != self._sent_setpoint:
                self._send_setpoint()
        elif want is not None and want != self.custom_mode:
            self._fly_wake = True

    def poll(self, now: float) -> None:
        """Run what is due at ``now``: procedures whose wait is over, then the housekeeping."""
        self.now = now
        self._run_procedures(now)
        if self._running and self._housekeeping_due(now):
            self._housekeep(now)
            self._run_procedures(now)
        self._reported = False

    def safe_stop(self, mode: str, timeout_s: float, now: float) -> Procedure[str]:
        """Put a flying vehicle in a safe state: 'hold' (LOITER) or 'rtl'; one try, bounded in time.

        The procedure's result says what happened: the mode's name, 'not flying',
        'already' or 'failed: ...'.

        It ends all commanding first: the bring-up and fly loop stop, and no setpoint or
        mode change goes out any more. ArduCopter reports the new mode in a HEARTBEAT at
        once; a fly loop still running would take that for a fallback and set GUIDED again
        within milliseconds, leaving the vehicle flying where the operator asked it to hold
        or return.
        """
        self.now = now
        self._release()
        return self._start(Procedure("safe-stop", self._run_safe_stop(mode, timeout_s)))

    def release(self, now: float) -> bool:
        """The operator hands the vehicle back (a signed release): GUIDED is set again and the
        core's setpoints flown. False when it was not hands off."""
        self.now = now
        if self.hands_off is None:
            return False
        self._hand_back("operator")
        return True

    def _release(self) -> None:
        self._released = True
        self._end_session()
        if self._speed is not None:
            self._speed.cancel()
            if self._speed in self._procedures:
                self._procedures.remove(self._speed)
            self._speed = None
        self.phase = DriverPhase.STOPPED

    def record_error(self, what: str, detail: str) -> None:
        """Log an error and keep it as ``last_error`` for the status."""
        self.last_error = f"{what}: {detail}"
        self.log.error(what, detail=detail, phase=self.phase.value)

    # -- queries -----------------------------------------------------------------------

    def next_deadline(self) -> float | None:
        """When ``poll`` must run at the latest (caller's clock), or None when nothing is timed."""
        soonest = self._housekept_at + HOUSEKEEPING_LATE * self.settings.housekeeping_s if self._running else math.inf
        for proc in self._procedures:
            deadline = proc.deadline
            if deadline is not None and deadline < soonest:
                soonest = deadline
        return None if soonest == math.inf else soonest

    def ekf_ok(self) -> bool:
        if self.ekf_flags is None:
            return False
        return (self.ekf_flags & EKF_REQUIRED) == EKF_REQUIRED and not (self.ekf_flags & EKF_BAD)

    def ready(self) -> bool:
        """Whether ArduCopter would take off in GUIDED: 3D fix, healthy EKF, a position."""
        return self.gps_fix >= 3 and self.ekf_ok() and self.sample is not None

    def airborne(self) -> bool:
        return self.armed and self.sample is not None and self.sample.airborne

    def mode_label(self) -> str | int | None:
        return None if self.custom_mode is None else mode_name(self.custom_mode)

    def status(self) -> dict[str, Any]:
        """The vehicle's part of the agent's status, JSON-ready."""
        s = self.sample
        return {
            "link": "up" if self.link_up else "down",
            "phase": self.phase.value,
            "target_system": self.target_system,
            "mode": self.mode_label(),
            "armed": self.armed,
            "gps_fix": self.gps_fix,
            "h_acc_m": self.h_acc_m,
            "battery_pct": self.battery_pct,
            "ekf_ok": self.ekf_ok(),
            "position": None if s is None else [round(s.x, 2), round(s.y, 2), round(s.z, 2)],
            "airborne": None if s is None else s.airborne,
            "last_error": self.last_error,
            "last_statustext": self.last_statustext,
            "failsafe": self.failsafe,
            "hands_off": None if self.hands_off is None else dict(self.hands_off),
            **asdict(self.counters),
        }

    # -- receive -----------------------------------------------------------------------

    def _receive(self, m: Any) -> None:
        mtype = m.get_type()
        if mtype == "BAD_DATA":
            if _is_text(m.data):
                self.counters.boot_text_bytes += len(m.data)  # console text, e.g. ArduPilot SITL's banner
            else:
                self.counters.bad_frames += 1
            return
        if not self._from_vehicle(m, mtype):
            self.counters.foreign_frames += 1
            return
        self.counters.frames_in += 1
        handler = _HANDLERS.get(mtype)
        if handler is not None:
            handler(self, m)

    def _from_vehicle(self, m: Any, mtype: str) -> bool:
        """Whether ``m`` comes from our autopilot; the first autopilot HEARTBEAT names it."""
        if self.target_system is None:
            if mtype != "HEARTBEAT" or m.autopilot == mavlink.MAV_AUTOPILOT_INVALID or m.type in _NOT_VEHICLES:
                return False
            self.target_system = m.get_srcSystem()
            self.target_component = m.get_srcComponent()
            self.log.info("vehicle_found", system=self.target_system, component=self.target_component,
                          autopilot=m.autopilot)
        return bool(m.get_srcSystem() == self.target_system)

    def _on_heartbeat(self, m: Any) -> None:
        if m.get_srcComponent() != self.target_component:
            return
        self._last_heartbeat = self.now
        armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        if m.custom_mode != self.custom_mode:
            self._sent_setpoint = None  # a mode change drops the vehicle's target: the next setpoint goes out
        if m.custom_mode != self.custom_mode or armed != self.armed:
            self._fly_wake = True  # the fly loop checks the mode (a fallback, a disarm)
        changed = self.custom_mode is not None and m.custom_mode != self.custom_mode
        silent_s = self.now - self._beat_at  # before our HEARTBEAT of this round: how long the vehicle missed us
        self.armed = armed
        self.custom_mode = m.custom_mode
        self.system_status = m.system_status
        self._set_link(True)
        if changed:
            self._watch_control(silent_s)

    def _watch_control(self, silent_s: float) -> None:
        """A mode change in flight: someone else's takes the vehicle out of our hands; GUIDED
        while hands off hands it back. Ours (asked for, or the failsafe of our own silence,
        FS_GCS_ENABLE as we set it) changes nothing here."""
        if self.phase is not DriverPhase.FLYING or self._released:
            return
        mode = self.custom_mode
        if self.hands_off is not None:
            if mode == CopterMode.GUIDED:
                self._hand_back("guided")
            else:
                self.hands_off["mode"] = self.mode_label()
                self.outbox.append(ControlChanged(str(self.mode_label())))
            return
        if mode in (self._caused, self._requested) or silent_s >= FS_GCS_TIMEOUT_S - BEAT_PERIOD_S:
            return
        self.hands_off = {"mode": self.mode_label(), "since": round(self.now, 3)}
        self.counters.hands_off_events += 1
        self._sent_setpoint = None
        self.log.warning("vehicle_hands_off", mode=self.mode_label(), commanded=None if self._caused is None
                         else self._caused.name)
        self.outbox.append(ControlChanged(str(self.mode_label())))

    def _hand_back(self, by: str) -> None:
        """Commanding resumes: the mode the vehicle is in now counts as ours (no fallback)."""
        self.hands_off = None
        if self.custom_mode is not None and self.custom_mode in CopterMode._value2member_map_:
            self._caused = CopterMode(self.custom_mode)
        self._fly_wake = True
        self.log.warning("vehicle_hands_on", by=by, mode=self.mode_label())
        self.outbox.append(ControlChanged(None, by))

    def _on_position(self, m: Any) -> None:
        if m.lat == 0 and m.lon == 0:
            # ArduCopter before its EKF origin is set: not a position (it would map thousands of km away)
            self.counters.positions_without_fix += 1
            return
        x, y, z = self.origin.to_local(m.lat / 1e7, m.lon / 1e7, m.alt / 1000.0)
        self.relative_alt_m = m.relative_alt / 1000.0
        if self.landed_state is not None and self.landed_state != mavlink.MAV_LANDED_STATE_UNDEFINED:
            airborne = self.landed_state in _AIRBORNE_STATES
        else:
            airborne = self.armed and self.relative_alt_m > 0.5
        # NED cm/s to ENU m/s
        self.sample = VehicleReport(x, y, z, m.vy / 100.0, m.vx / 100.0, -m.vz / 100.0, airborne,
                                    self.battery_pct, self.gps_fix, self.h_acc_m, self.ekf_ok())
        self._check_over_land_point()
        self.outbox.append(self.sample)
        self._reported = True

    def _on_gps_raw(self, m: Any) -> None:
        self.gps_fix = m.fix_type
        h_acc = getattr(m, "h_acc", 0)  # mm, a MAVLink 2 extension: 0 when the autopilot does not fill it
        self.h_acc_m = h_acc / 1000.0 if h_acc else None
        if m.fix_type >= 3 and m.time_usec > UNIX_US_PLAUSIBLE:
            self.outbox.append(GpsTime(m.time_usec / 1e6, self.now))

    def _on_system_time(self, m: Any) -> None:
        if m.time_unix_usec > UNIX_US_PLAUSIBLE:
            self.outbox.append(GpsTime(m.time_unix_usec / 1e6, self.now))

    def _on_ekf(self, m: Any) -> None:
        self.ekf_flags = m.flags

    def _on_sys_status(self, m: Any) -> None:
        self.battery_pct = None if m.battery_remaining < 0 else float(m.battery_remaining)

    def _on_extended_sys_state(self, m: Any) -> None:
        self.landed_state = m.landed_state

    def _on_statustext(self, m: Any) -> None:
        text = m.text.rstrip("\x00") if isinstance(m.text, str) else str(m.text)
        self.last_statustext = text
        self.log.info("vehicle_statustext", text=text, severity=m.severity)

    def _on_param_value(self, m: Any) -> None:
        self._params[_param_name(m.param_id)] = (float(m.param_value), int(m.param_type))

    def _on_param_error(self, m: Any) -> None:
        self._param_errors[_param_name(m.param_id)] = int(m.error)

    def _on_ack(self, m: Any) -> None:
        pending = self._pending.get(m.command)
        if pending is not None and pending.result is None and m.result != mavlink.MAV_RESULT_IN_PROGRESS:
            pending.result = m.result

    def _set_link(self, up: bool) -> None:
        if up == self.link_up:
            return
        self.link_up = up
        if not up:
            self.counters.link_losses += 1
            self.log.warning("vehicle_link_down", phase=self.phase.value)
        else:
            self.log.info("vehicle_link_up", target_system=self.target_system)
        self.outbox.append(LinkChanged(up))

    # -- procedures --------------------------------------------------------------------

    def _start(self, proc: Procedure[T]) -> Procedure[T]:
        if not proc.done:
            self._procedures.append(proc)
        self._settle(proc)
        return proc

    def _run_procedures(self, now: float) -> None:
        for _ in range(1000):
            moved = False
            for proc in list(self._procedures):
                if proc.advance(now):
                    moved = True
                    self._settle(proc)
            if not moved:
                return
        raise RuntimeError("vehicle procedures do not settle")  # a wait whose condition never clears

    def _settle(self, proc: Procedure[Any]) -> None:
        """Forget a finished procedure; a session that gave up asks for the link again, a bug is raised."""
        if not proc.done:
            return
        if proc in self._procedures:
            self._procedures.remove(proc)
        if proc is self._session:
            self._session = None
        error = proc.error
        if isinstance(error, _SessionOver):
            self.outbox.append(Reconnect(str(error)))
        elif error is not None:
            raise error

    def _end_session(self) -> None:
        if self._session is not None:
            self._session.cancel()
            self._procedures.remove(self._session)
            self._session = None

    def _wait(self, until: Callable[[], bool], timeout_s: float | None) -> Steps[bool]:
        if until():
            return True
        return (yield Wait(until, None if timeout_s is None else self.now + timeout_s))

    def _sleep(self, seconds: float) -> Steps[None]:
        yield Wait(never, self.now + seconds)

    # -- commands ----------------------------------------------------------------------

    def _command(self, cmd: int, *params: float, timeout_s: float | None = None, retries: int | None = None) -> Steps[int]:
        """COMMAND_LONG, waiting for its COMMAND_ACK; retried on timeout with ``confirmation`` counted up.

        Returns MAV_RESULT_ACCEPTED; raises CommandRefused for any other result and
        CommandTimeout if no ACK came after all tries.
        """
        name = COMMAND_NAMES.get(cmd, str(cmd))
        timeout = self.settings.command_timeout_s if timeout_s is None else timeout_s
        tries = self.settings.command_retries if retries is None else retries
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        for attempt in range(tries):
            if self.target_system is None:
                raise CommandTimeout(name, "no vehicle")
            pending = self._pending[cmd] = _Pending()
            self.counters.commands_sent += 1
            self._send(mavlink.MAVLink_command_long_message(
                self.target_system, self.target_component, cmd, min(attempt, 255), *p))
            try:
                acked = yield Wait(pending.answered, self.now + timeout)
            finally:
                if self._pending.get(cmd) is pending:
                    del self._pending[cmd]
            if not acked:
                self.log.warning("command_no_ack", command=name, attempt=attempt + 1, of=tries, timeout_s=timeout)
                continue
            assert pending.result is not None
            if pending.result == mavlink.MAV_RESULT_ACCEPTED:
                return pending.result
            self.counters.commands_refused += 1
            raise CommandRefused(name, pending.result, self.last_statustext or "")
        self.counters.command_timeouts += 1
        raise CommandTimeout(name, f"not acknowledged after {tries} tries of {timeout:g} s")

    def _set_mode(self, mode: CopterMode) -> Steps[None]:
        self._requested = mode  # ArduCopter may report the new mode before its ACK: that change is ours
        try:
            try:
                yield from self._command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)
            except CommandRefused as exc:
                if exc.result != mavlink.MAV_RESULT_UNSUPPORTED:
                    raise
                # older autopilots: the SET_MODE message, confirmed by heartbeat only
                self._send(mavlink.MAVLink_set_mode_message(self.target_system, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode))
            self._caused = mode
            if not (yield from self._wait(lambda: self.custom_mode == mode, CONFIRM_S)):
                raise CommandFailed("DO_SET_MODE", f"accepted but heartbeat still shows {self.mode_label()}, not {mode.name}")
        finally:
            self._requested = None
        self.log.info("vehicle_mode", mode=mode.name)

    def _run_safe_stop(self, mode: str, timeout_s: float) -> Steps[str]:
        deadline = self.now + timeout_s
        result = yield from self._enter_safe_mode(mode, timeout_s)
        yield from self._hand_back_failsafe(max(0.1, deadline - self.now))
        return result

    def _enter_safe_mode(self, mode: str, timeout_s: float) -> Steps[str]:
        if not self.link_up or not self.armed:
            return "not flying"
        if self.hands_off is not None:
            return f"hands off ({self.hands_off['mode']})"  # the pilot or the failsafe flies it: leave it be
        want = CopterMode.RTL if mode == "rtl" else CopterMode.LOITER
        if self.custom_mode == want:
            return "already"
        self._caused = want
        try:
            yield from self._command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, want,
                                     timeout_s=timeout_s, retries=1)
        except CommandFailed as exc:
            self.record_error("safe_state_failed", str(exc))
            return f"failed: {exc}"
        return want.name

    def _hand_back_failsafe(self, timeout_s: float) -> Steps[None]:
        """A deliberate stop puts back the failsafe parameters we changed, all at once, one try.

        Otherwise the failsafe, still watching our now silent HEARTBEAT, would switch the
        safe state to Land FS_GCS_TIMEOUT s later (seen on ArduCopter: RTL, then LAND 5.0 s
        after the agent exited). A frozen or killed agent never gets here: its vehicle lands.
        """
        # only the GCS failsafe's: it would land the vehicle on our silence; the fence and the
        # battery failsafe stay, protecting the vehicle whoever flies it next
        changed = [] if self.failsafe is None or not self.link_up else [
            n for n in self.failsafe["changed"] if n in (*GCS_SYSID_NAMES, "FS_GCS_ENABLE", "FS_GCS_TIMEOUT")]
        restore = {name: float(self.failsafe["before"][name]) for name in changed} if self.failsafe else {}
        for name, value in restore.items():
            self._params.pop(name, None)
            self._send(mavlink.MAVLink_param_set_message(self.target_system, self.target_component,
                                                         name.encode("ascii"), value, self._param_types[name]))
        if not restore:
            return

        def restored() -> bool:
            return all(abs(self._params.get(n, (math.nan, 0))[0] - v) <= PARAM_TOLERANCE for n, v in restore.items())

        if (yield from self._wait(restored, timeout_s)):
            assert self.failsafe is not None
            left = [n for n in self.failsafe["changed"] if n not in restore]
            self.failsafe = {**self.failsafe, "changed": left, "restored": restore}
            self.log.info("vehicle_failsafe_restored", params=restore)
        else:
            self.record_error("parameter_failed", f"failsafe not restored to {restore}: the vehicle may land "
                                                  f"FS_GCS_TIMEOUT s after we stop")

    # -- bring-up ------------------------------------------------------------------------

    def _run_session(self) -> Steps[None]:
        self.phase = DriverPhase.WAITING_HEARTBEAT
        if self.settings.target_system is None and not self.link_up:
            # a new link may lead to another vehicle; but a HEARTBEAT may have come before the
            # session started (a busy autopilot on a second port talks at once): it named ours
            self.target_system = None
        yield from self._wait(lambda: self.link_up, None)
        self.phase = DriverPhase.REQUESTING_STREAMS
        yield from self._request_streams()
        if self.airborne():
            assert self.sample is not None
            self.log.info("vehicle_already_flying", z=round(self.sample.z, 1))
            yield from self._check_failsafe_in_flight()
            if self.hands_off is None:  # hands off across a link loss: still not ours
                yield from self._step(DriverPhase.SETTING_GUIDED, lambda: self._set_mode(CopterMode.GUIDED))
        else:
            if self.settings.configure_failsafe:
                yield from self._step(DriverPhase.CONFIGURING_FAILSAFE, self._configure_failsafe)
            self.phase = DriverPhase.WAITING_READY
            since, timeout = self.now, self.settings.ready_timeout_s
            # no position before the fix (lat = lon = 0 is ignored): the ready timeout counts from here
            yield from self._wait(lambda: self.sample is not None, min(FIRST_SAMPLE_S, timeout or FIRST_SAMPLE_S))
            if not (yield from self._wait(self.ready, None if timeout is None else max(0.0, since + timeout - self.now))):
                self.record_error("vehicle_not_ready", f"gps_fix={self.gps_fix} ekf_flags={self.ekf_flags}")
                raise _SessionOver("vehicle not ready")
            self.log.info("vehicle_ready", gps_fix=self.gps_fix, ekf_flags=self.ekf_flags)
            yield from self._bring_up()
        self.phase = DriverPhase.FLYING
        self.last_error = None
        yield from self._fly()

    def _request_streams(self) -> Steps[None]:
        legacy = False
        for msg_id, hz in self.streams.items():
            try:
                yield from self._command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, -1 if hz is None else 1e6 / hz,
                                         timeout_s=STREAM_TIMEOUT_S, retries=STREAM_TRIES)
            except CommandRefused as exc:
                # FAILED: the vehicle does not send this message; UNSUPPORTED: it lacks the command
                self.log.warning("stream_request_failed", message=msg_id, detail=str(exc))
                legacy = legacy or exc.result == mavlink.MAV_RESULT_UNSUPPORTED
            except CommandFailed as exc:
                self.log.warning("stream_request_failed", message=msg_id, detail=str(exc))
                legacy = True
        if legacy:
            # older autopilots: REQUEST_DATA_STREAM (no ACK defined), position at the highest rate
            rate = int(max(hz for hz in self.streams.values() if hz is not None))
            self._send(mavlink.MAVLink_request_data_stream_message(
                self.target_system, self.target_component, mavlink.MAV_DATA_STREAM_ALL, rate, 1))

    # -- the GCS failsafe ----------------------------------------------------------------

    def _configure_failsafe(self) -> Steps[None]:
        """Point the vehicle's GCS failsafe at our HEARTBEAT and make it land; read each back.

        The parameter that names the GCS is found by reading it: MAV_GCS_SYSID (ArduCopter
        4.8), else SYSID_MYGCS (before). A parameter the vehicle lacks, refuses or does not
        echo raises ParameterFailed naming it, and the bring-up does not go on to arming.
        """
        own = self.settings.source_system if self.settings.source_system is not None else self.target_system
        if own is None:
            raise ParameterFailed("failsafe", "no vehicle")
        name, found = yield from self._gcs_sysid_param()
        wanted = {name: float(own), "FS_GCS_ENABLE": float(FS_GCS_ENABLE_LAND), "FS_GCS_TIMEOUT": FS_GCS_TIMEOUT_S}
        before: dict[str, float] = {}
        for param, value in wanted.items():
            before[param] = yield from self._ensure_param(param, value, found if param == name else None)
        for param, value in self.settings.failsafe_params:
            if param == "BATT_LOW_MAH":
                value = yield from self._of_capacity(value)
            param, value, held = yield from self._firmware_name(param, value)
            wanted[param] = value
            before[param] = yield from self._ensure_param(param, value, held)
        changed = [p for p, v in wanted.items() if abs(before[p] - v) > PARAM_TOLERANCE]
        self.failsafe = {"params": wanted, "changed": changed, "before": before}
        self.log.info("vehicle_failsafe_configured", params=wanted, changed=changed)

    def _firmware_name(self, name: str, value: float) -> Steps[tuple[str, float, tuple[float, int] | None]]:
        """The name (and value in its unit) this firmware knows ``name`` by, with what it holds when renamed.

        ArduCopter 4.8 has RTL_ALT_M (m) for RTL_ALT (cm): setting the old name there fails
        with "no such parameter", and the agent would never fly. None as the third item: the
        old name, not read yet.
        """
        renamed = PARAM_RENAMES.get(name)
        if renamed is None:
            return name, value, None
        new, factor = renamed
        found = yield from self._read_param(new)
        if found is None:
            return name, value, None
        return new, round(value * factor, 2), found

    def _of_capacity(self, pct: float) -> Steps[float]:
        """``pct`` of the vehicle's BATT_CAPACITY, in mAh; a vehicle without a capacity is refused."""
        cap = yield from self._read_param("BATT_CAPACITY")
        if cap is None:
            raise ParameterFailed("BATT_CAPACITY", "the vehicle has no such parameter (needed for BATT_LOW_MAH)")
        if not cap[0] > 0:
            raise ParameterFailed("BATT_CAPACITY", f"{cap[0]:g}: no capacity to set BATT_LOW_MAH from")
        return float(round(cap[0] * pct / 100.0))

    def _check_failsafe_in_flight(self) -> Steps[None]:
        """Found flying (a reconnect, a restarted agent): set the failsafe up once, never hold the flight for it."""
        if not self.settings.configure_failsafe:
            return
        self.phase = DriverPhase.CONFIGURING_FAILSAFE
        try:
            yield from self._configure_failsafe()
        except CommandFailed as exc:
            self.record_error("parameter_failed", f"in flight: {exc}")

    def _gcs_sysid_param(self) -> Steps[tuple[str, tuple[float, int]]]:
        """The name this firmware gives the GCS system ID, found by reading it, and its value."""
        for name in GCS_SYSID_NAMES:
            found = yield from self._read_param(name)
            if found is not None:
                return name, found
        raise ParameterFailed("/".join(GCS_SYSID_NAMES), "the vehicle has neither parameter")

    def _ensure_param(self, name: str, value: float, found: tuple[float, int] | None = None) -> Steps[float]:
        """Read ``name`` (unless ``found``), set it to ``value`` if it differs, read it back; returns the value found first."""
        if found is None:
            found = yield from self._read_param(name)
        if found is None:
            raise ParameterFailed(name, "the vehicle has no such parameter")
        current, ptype = found
        self._param_types[name] = ptype
        if abs(current - value) > PARAM_TOLERANCE:
            yield from self._set_param(name, value, ptype)
            back = yield from self._read_param(name)
            if back is None or abs(back[0] - value) > PARAM_TOLERANCE:
                raise ParameterFailed(name, f"set to {value:g} but reads back {None if back is None else back[0]}")
        return current

    def _param_request(self, name: str, send: Callable[[], None]) -> Steps[tuple[float, int] | None]:
        """Send a parameter request and wait for the PARAM_VALUE of ``name`` (None: PARAM_ERROR or none)."""
        for _ in range(self.settings.command_retries):
            self._params.pop(name, None)
            self._param_errors.pop(name, None)
            send()
            answered = yield from self._wait(lambda: name in self._params or name in self._param_errors,
                                             self.settings.command_timeout_s)
            if answered:
                return self._params.get(name)
        return None

    def _read_param(self, name: str) -> Steps[tuple[float, int] | None]:
        return (yield from self._param_request(name, lambda: self._send(mavlink.MAVLink_param_request_read_message(
            self.target_system, self.target_component, name.encode("ascii"), -1))))

    def _set_param(self, name: str, value: float, ptype: int) -> Steps[None]:
        echo = yield from self._param_request(name, lambda: self._send(mavlink.MAVLink_param_set_message(
            self.target_system, self.target_component, name.encode("ascii"), value, ptype)))
        if echo is None:
            error = self._param_errors.get(name)
            raise ParameterFailed(name, f"refused (PARAM_ERROR {error})" if error is not None
                                  else f"no PARAM_VALUE after {self.settings.command_retries} tries")
        if abs(echo[0] - value) > PARAM_TOLERANCE:
            raise ParameterFailed(name, f"refused: set to {value:g}, the vehicle keeps {echo[0]:g}")
        self.log.info("vehicle_param_set", name=name, value=value)

    def _step(self, phase: DriverPhase, attempt: Callable[[], Steps[None]]) -> Steps[None]:
        """Run one bring-up step until it succeeds, logging each failure, with back-off."""
        self.phase = phase
        backoff = 1.0
        while True:
            try:
                yield from attempt()
                return
            except CommandFailed as exc:
                self.record_error(_failure_kind(exc), f"{phase.value}: {exc}")
            yield from self._sleep(backoff)
            backoff = min(backoff * 2, self.settings.max_backoff_s)

    def _bring_up(self) -> Steps[None]:
        while True:
            yield from self._step(DriverPhase.SETTING_GUIDED, lambda: self._set_mode(CopterMode.GUIDED))
            yield from self._step(DriverPhase.ARMING, self._arm)
            if not self.armed:
                continue
            yield from self._step(DriverPhase.TAKING_OFF, self._takeoff)
            if self.airborne():
                return

    def _arm(self) -> Steps[None]:
        if self.armed:
            return
        if self.custom_mode != CopterMode.GUIDED:
            yield from self._set_mode(CopterMode.GUIDED)
        yield from self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if not (yield from self._wait(lambda: self.armed, CONFIRM_S)):
            raise CommandFailed("ARM_DISARM", "accepted but heartbeat does not show armed")
        self.home_z = self.sample.z if self.sample is not None else None
        self.log.info("vehicle_armed")

    def _takeoff(self) -> Steps[None]:
        if not self.armed:
            return  # disarmed meanwhile (e.g. auto-disarm): the outer loop arms again
        if self.custom_mode != CopterMode.GUIDED:
            yield from self._set_mode(CopterMode.GUIDED)
        home_z = self.home_z if self.home_z is not None else (self.sample.z if self.sample else 0.0)
        target = self.settings.takeoff_altitude_m
        rel = max(2.0, target - home_z)
        yield from self._command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, rel)
        self.log.info("vehicle_takeoff", altitude_m=target, relative_m=round(rel, 1))
        goal = home_z + 0.9 * rel
        climbed = yield from self._wait(
            lambda: (self.sample is not None and self.sample.z >= goal) or not self.armed,
            self.settings.takeoff_timeout_s,
        )
        if not self.armed:
            raise CommandFailed("NAV_TAKEOFF", "vehicle disarmed during take-off")
        if not climbed:
            raise CommandFailed("NAV_TAKEOFF", f"climb not reached in {self.settings.takeoff_timeout_s:g} s")

    # -- flight ------------------------------------------------------------------------

    def _desired_mode(self) -> CopterMode | None:
        kind = None if self.setpoint is None else self.setpoint.kind
        if kind in ("goto", "velocity"):
            return CopterMode.GUIDED
        if kind == "land":
            return CopterMode.LAND if self._land_now else CopterMode.GUIDED
        return None

    def _track_landing(self, sp: SetpointLike | None) -> None:
        """A new landing: where to fly before LAND (its point at today's altitude), or LAND at once.

        Without a speed (an operator's stop), on the ground, or without a position, it is LAND
        where the vehicle is. The altitude is the one the vehicle had when the landing was
        asked for: its layer, which the core has kept clear on the way home.
        """
        if sp is None or sp.kind != "land":
            self._land_over, self._land_now = None, False
            return
        if self._land_now or self._land_over is not None:
            return
        s = self.sample
        if sp.speed is None or s is None or not self.airborne():
            self._land_now = True
            return
        self._land_over = (float(sp.x), float(sp.y), s.z)
        self._land_asked_at = self.now
        self._check_over_land_point()

    def _check_over_land_point(self) -> None:
        """On each position report: once within LAND_ALIGN_RADIUS_M of the land point and slow, LAND
        (or after LAND_ALIGN_TIMEOUT_S, wherever it is: a landing must never be put off for good)."""
        s, over = self.sample, self._land_over
        if self._land_now or over is None or s is None:
            return
        near = math.hypot(s.x - over[0], s.y - over[1]) <= LAND_ALIGN_RADIUS_M
        if (near and math.hypot(s.vx, s.vy) <= LAND_SWITCH_MAX_SPEED_MPS) or self.now - self._land_asked_at > LAND_ALIGN_TIMEOUT_S:
            self._land_now = True
            self._fly_wake = True
            self.log.info("vehicle_over_land_point", x=round(s.x, 2), y=round(s.y, 2))

    def _fly(self) -> Steps[None]:
        """Keep the vehicle in the mode the setpoint needs.

        Setpoints go out from ``set_setpoint`` as the core makes them, and again from the
        housekeeping when none went out for ``setpoint_period_s``. This loop waits until
        something needs a mode: a setpoint of another kind, or a HEARTBEAT with another
        mode of ours (``_watch_control``: anyone else's is hands off), or a disarm.
        A refused mode change is tried again every MODE_RETRY_S.
        """
        last_mode_try = -math.inf
        if self.hands_off is not None and self.custom_mode == CopterMode.GUIDED:
            self._hand_back("guided")  # back in GUIDED while the link was down
        while True:
            self._fly_wake = False
            want = self._desired_mode()
            retry_at: float | None = None
            if self.hands_off is not None:
                pass  # flown by someone else: wait to be handed back
            elif want is not None and self.custom_mode != want:
                retry_at = last_mode_try + MODE_RETRY_S
                if retry_at <= self.now:
                    last_mode_try = self.now
                    yield from self._change_mode_in_flight(want)
                    continue
            elif want == CopterMode.GUIDED and self.setpoint != self._sent_setpoint:
                self._send_setpoint()  # GUIDED is (back) on: its target goes out at once
            yield Wait(lambda: self._fly_wake, retry_at)

    def _change_mode_in_flight(self, want: CopterMode) -> Steps[None]:
        if want == CopterMode.GUIDED:
            if not self.armed:
                self.log.warning("vehicle_disarmed_in_flight", mode=self.mode_label())
                self.phase = DriverPhase.WAITING_READY
                yield from self._wait(self.ready, self.settings.ready_timeout_s)
                yield from self._bring_up()
                self.phase = DriverPhase.FLYING
                return
            if self._caused == CopterMode.GUIDED:  # it left the GUIDED we set: the pilot or a failsafe
                self.counters.mode_fallbacks += 1
                self.log.warning("vehicle_mode_fallback", mode=self.mode_label(), want="GUIDED")
        try:
            yield from self._set_mode(want)
        except CommandFailed as exc:
            self.record_error(_failure_kind(exc), f"flying: {exc}")

    # -- setpoints ---------------------------------------------------------------------

    def _send_setpoint(self) -> None:
        sp = self.setpoint
        if sp is None or sp.kind not in ("goto", "velocity", "land") or (sp.kind == "land" and self._land_over is None):
            return
        boot_ms = int((self.now - self._boot) * 1000) & 0xFFFFFFFF
        if sp.kind == "land":  # on the way to the land point, before LAND
            assert self._land_over is not None
            lat, lon, alt = self.origin.to_global(*self._land_over)
            msg = mavlink.MAVLink_set_position_target_global_int_message(
                boot_ms, self.target_system, self.target_component, mavlink.MAV_FRAME_GLOBAL_INT, MASK_POSITION,
                round(lat * 1e7), round(lon * 1e7), float(alt), 0, 0, 0, 0, 0, 0, 0, 0,
            )
        elif sp.kind == "velocity":
            msg = mavlink.MAVLink_set_position_target_global_int_message(
                boot_ms, self.target_system, self.target_component, mavlink.MAV_FRAME_GLOBAL_INT, MASK_VELOCITY,
                0, 0, 0.0, float(sp.vy), float(sp.vx), float(-sp.vz), 0, 0, 0, 0, 0,
            )  # ENU -> NED
        else:
            self._maybe_change_speed(sp.speed)
            lat, lon, alt = self.origin.to_global(float(sp.x), float(sp.y), float(sp.z))
            msg = mavlink.MAVLink_set_position_target_global_int_message(
                boot_ms, self.target_system, self.target_component, mavlink.MAV_FRAME_GLOBAL_INT, MASK_POSITION,
                round(lat * 1e7), round(lon * 1e7), float(alt), 0, 0, 0, 0, 0, 0, 0, 0,
            )
        self.counters.setpoints_sent += 1
        self._setpoint_sent_at = self.now
        self._sent_setpoint = sp
        self._send(msg)

    def _maybe_change_speed(self, speed: float | None) -> None:
        if speed is None or not speed > 0 or (self._sent_speed is not None and abs(speed - self._sent_speed) < 0.05):
            return
        if self._speed is not None and not self._speed.done:
            return
        self._sent_speed = speed
        self._speed = self._start(Procedure("speed", self._change_speed(speed)))

    def _change_speed(self, speed: float) -> Steps[None]:
        try:
            yield from self._command(mavlink.MAV_CMD_DO_CHANGE_SPEED, 1, speed, -1)
        except CommandFailed as exc:
            self._sent_speed = None
            self.record_error("command_failed", f"speed {speed:g} m/s: {exc}")

    # -- housekeeping ------------------------------------------------------------------

    def _housekeeping_due(self, now: float) -> bool:
        """On the first position report a period after the last run, or late when no report comes."""
        period = self.settings.housekeeping_s
        if self._reported and now - self._housekept_at >= period:
            return True
        return now + EARLY_S >= self._housekept_at + HOUSEKEEPING_LATE * period

    def _housekeep(self, now: float) -> None:
        """Our HEARTBEAT to the vehicle every second, the vehicle's HEARTBEAT timeout, and
        the setpoint keep-alive.

        It rides on the wake-up of the first position report after it is due, and falls
        due on its own (``next_deadline``) only when no report comes in time (the link is
        down or the stream stopped): each wake-up of the agent costs more than this work.
        """
        self._housekept_at = now
        if self.link_open and now - self._beat_at >= BEAT_PERIOD_S - 1e-3:
            self._beat_at = now
            self._send(mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3))
        if self.link_up and self._last_heartbeat is not None and now - self._last_heartbeat > self.settings.link_timeout_s:
            self.log.warning("vehicle_heartbeat_timeout", timeout_s=self.settings.link_timeout_s)
            self._set_link(False)
            self._end_session()
            self.outbox.append(Reconnect("heartbeat timeout"))
        if self.link_up:
            self._keep_setpoint_alive(now)

    def _keep_setpoint_alive(self, now: float) -> None:
        """Send the last setpoint again if none went out for ``setpoint_period_s``."""
        if (self.phase is DriverPhase.FLYING and self.custom_mode == CopterMode.GUIDED and self.hands_off is None
                and self._desired_mode() == CopterMode.GUIDED
                and now - self._setpoint_sent_at >= 0.9 * self.settings.setpoint_period_s):
            self._send_setpoint()

    def _send(self, message: Any) -> None:
        self.outbox.append(Send(message))


def _failure_kind(exc: CommandFailed) -> str:
    if isinstance(exc, ParameterFailed):
        return "parameter_failed"
    return "command_refused" if isinstance(exc, CommandRefused) else "command_failed"


def _param_name(param_id: Any) -> str:
    text = param_id.decode("ascii", "replace") if isinstance(param_id, bytes | bytearray) else str(param_id)
    return text.rstrip("\x00")


def _is_text(data: Any) -> bool:
    """Whether undecodable bytes are console text (printable ASCII, tabs, newlines): no damaged frame."""
    raw = bytes(data)
    return bool(raw) and all(32 <= b < 127 or b in (9, 10, 13) for b in raw)


_HANDLERS: dict[str, Callable[[VehicleState, Any], None]] = {
    "HEARTBEAT": VehicleState._on_heartbeat,
    "GLOBAL_POSITION_INT": VehicleState._on_position,
    "GPS_RAW_INT": VehicleState._on_gps_raw,
    "SYSTEM_TIME": VehicleState._on_system_time,
    "EKF_STATUS_REPORT": VehicleState._on_ekf,
    "SYS_STATUS": VehicleState._on_sys_status,
    "EXTENDED_SYS_STATE": VehicleState._on_extended_sys_state,
    "STATUSTEXT": VehicleState._on_statustext,
    "COMMAND_ACK": VehicleState._on_ack,
    "PARAM_VALUE": VehicleState._on_param_value,
    "PARAM_ERROR": VehicleState._on_param_error,
}
