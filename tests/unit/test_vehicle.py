"""The vehicle state against sitl's simulated ArduCopter, in virtual time.

Real MAVLink bytes both ways: the state's messages are packed with pymavlink and parsed
by the simulator's side, the simulator's telemetry is packed by its codec and parsed on
the agent's side. :class:`Bench` plays the driver's part without sockets or a clock: it
polls the state when a message arrives or its deadline comes, and does what the state
asks (send, reopen the link). Minutes of flight take milliseconds.
"""
from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.protocol.core import Setpoint
from agent.vehicle.connection import ConnectionStringError, parse_connection
from agent.vehicle.messages import MASK_POSITION, MASK_VELOCITY
from agent.vehicle.state import (
    HOUSEKEEPING_LATE,
    ControlChanged,
    DriverPhase,
    DriverSettings,
    GpsTime,
    LinkChanged,
    Reconnect,
    Send,
    VehicleReport,
    VehicleState,
)
from mavkit.geo import Origin
from mavkit.modes import CopterMode
from mavkit.signing import enable_mavlink_signing
from sitl.model import CommandKind
from sitl.vehicle import Vehicle, VehicleConfig

ORIGIN = Origin(1.2966, 103.7764, 10.0)
HOME = (5.0, -3.0)
DT = 0.02  # the simulator's physics step
GPS_EPOCH_S = 1_700_000_000
AGENT_COMPID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
KEY = bytes(range(32))
FAST = {"WPNAV_SPEED_UP": 1000, "WPNAV_SPEED": 1500, "WPNAV_ACCEL": 800, "WPNAV_SPEED_DN": 600, "LAND_SPEED": 400}


def goto(x: float, y: float, z: float, speed: float | None = None) -> Setpoint:
    return Setpoint("goto", x=x, y=y, z=z, speed=speed)  # type: ignore[arg-type]


class RecordingLog:
    def __init__(self) -> None:
        self.records: list[tuple[str, str, dict[str, Any]]] = []

    def _rec(self, level: str, event: str, **kw: Any) -> None:
        self.records.append((level, event, kw))

    def info(self, event: str, **kw: Any) -> None:
        self._rec("info", event, **kw)

    def warning(self, event: str, **kw: Any) -> None:
        self._rec("warning", event, **kw)

    def error(self, event: str, **kw: Any) -> None:
        self._rec("error", event, **kw)

    def events(self, name: str) -> list[dict[str, Any]]:
        return [kw for _, e, kw in self.records if e == name]


@dataclass
class Answer:
    """A fault on the link: the vehicle's reply to a command replaced (None: no reply at all)."""

    result: int | None
    text: str = ""


@dataclass
class Bench:
    """One simulated ArduCopter, the agent's vehicle state, and the link between them."""

    settings: DriverSettings = field(default_factory=lambda: DriverSettings(
        takeoff_altitude_m=30.0, setpoint_period_s=0.2, command_timeout_s=0.5, max_backoff_s=0.5))
    boot_delay_s: float = 1.0
    params: dict[str, float] = field(default_factory=lambda: dict(FAST))
    signed_vehicle: bool = False
    signed_agent: bool = False
    habits: dict[str, Any] = field(default_factory=dict)  # VehicleConfig's ArduCopter options
    hidden_params: set[str] = field(default_factory=set)  # names the vehicle never answers (an old firmware)
    renamed_params: dict[str, str] = field(default_factory=dict)  # the agent's name -> the simulator's
    refused_params: set[str] = field(default_factory=set)  # PARAM_SET is ignored: the echo keeps the old value
    # a parameter the firmware renamed with a new unit: its name -> (the simulator's name, new unit per old unit)
    rescaled_params: dict[str, tuple[str, float]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.t = 0.0
        self.vehicle = Vehicle(VehicleConfig(1, HOME, ORIGIN, self.boot_delay_s, self.params, **self.habits),
                               lambda t: int((GPS_EPOCH_S + t) * 1e6))
        # our HEARTBEAT's system ID, as the driver sends it: the vehicle's own unless one is set
        own = getattr(self.settings, "source_system", None) or 1
        self.agent_mav = mavlink.MAVLink(None, srcSystem=own, srcComponent=AGENT_COMPID)
        self.agent_mav.robust_parsing = True
        self.sitl_rx = mavlink.MAVLink(None)
        self.sitl_rx.robust_parsing = True
        if self.signed_vehicle:
            enable_mavlink_signing(self.vehicle.mav, KEY)
            enable_mavlink_signing(self.sitl_rx, KEY)
        if self.signed_agent:
            enable_mavlink_signing(self.agent_mav, KEY)
        self.log = RecordingLog()
        self.state = VehicleState(ORIGIN, self.settings, log=self.log, now=0.0)
        self.answers: dict[int, Answer] = {}  # by command ID
        self.cut = False  # nothing passes either way
        self.silent = False  # the vehicle sends nothing, the link stays open
        self.frozen = False  # the agent is stopped (SIGSTOP): it reads, runs and sends nothing
        self.received: list[tuple[float, Any]] = []  # what reached the vehicle
        self.sent_at: dict[str, list[float]] = {}  # when the vehicle sent each message type
        self.samples: list[VehicleReport] = []
        self.links: list[bool] = []
        self.gps_times: list[float] = []
        self.controls: list[ControlChanged] = []
        self.reconnects = 0
        self._reopen_at: float | None = None
        self.link_open = True
        self.state.start(self.t)
        self.state.link_opened(self.t)
        self._carry_out()

    # -- driving -------------------------------------------------------------------------

    def run(self, seconds: float, until: Callable[[], bool] | None = None) -> bool:
        """Step the simulation for ``seconds``, or until ``until()`` holds; whether it did."""
        for _ in range(round(seconds / DT)):
            self.step()
            if until is not None and until():
                return True
        return until is None

    def fly_until(self, until: Callable[[], bool], seconds: float = 120.0, what: str = "condition") -> None:
        assert self.run(seconds, until), f"{what} not met in {seconds} s of flight (phase {self.state.phase})"

    def step(self) -> None:
        self.t = round(self.t + DT, 9)
        self.vehicle.tick(self.t, DT)
        self.vehicle.due(self.t)
        if self.frozen:
            self.vehicle.outbox = []
            return
        got = self._vehicle_output()
        for m in got:
            self.state.receive(m, self.t)
        deadline = self.state.next_deadline()
        if got or (deadline is not None and self.t >= deadline):
            self.state.poll(self.t)
        if self._reopen_at is not None and self.t >= self._reopen_at:
            self._reopen_at = None
            self.link_open = True
            self.state.link_opened(self.t)
        self._carry_out()

    def set_setpoint(self, sp: Setpoint | None) -> None:
        self.state.set_setpoint(sp, self.t)
        self.state.poll(self.t)
        self._carry_out()

    # -- the link ------------------------------------------------------------------------

    def _vehicle_output(self) -> list[Any]:
        out, self.vehicle.outbox = self.vehicle.outbox, []
        if self.cut or self.silent or not self.link_open:
            return []
        back = {v: k for k, v in self.renamed_params.items()}
        for i, m in enumerate(out):
            self.sent_at.setdefault(m.get_type(), []).append(self.t)
            if m.get_type() == "PARAM_VALUE" and m.param_id in back:  # a new message: pymavlink caches the packed name
                out[i] = self.vehicle.mav.param_value_encode(back[m.param_id].encode(), m.param_value, m.param_type,
                                                             m.param_count, m.param_index)
        data = b"".join(m.pack(self.vehicle.mav) for m in out)
        return list(self.agent_mav.parse_buffer(data) or [])

    def _carry_out(self) -> None:
        while self.state.outbox:
            item = self.state.outbox.popleft()
            if isinstance(item, Send):
                self._to_vehicle(item.message.pack(self.agent_mav))
            elif isinstance(item, VehicleReport):
                self.samples.append(item)
            elif isinstance(item, LinkChanged):
                self.links.append(item.up)
            elif isinstance(item, GpsTime):
                self.gps_times.append(item.unix_s)
            elif isinstance(item, ControlChanged):
                self.controls.append(item)
            elif isinstance(item, Reconnect):
                self.reconnects += 1
                self.link_open = False
                self.state.link_dropped(self.t)
                self._reopen_at = self.t + 0.2  # as the driver does

    def _to_vehicle(self, data: bytes) -> None:
        if self.cut or not self.link_open:
            return
        for m in self.sitl_rx.parse_buffer(data) or []:
            if m.get_type() == "BAD_DATA":
                continue
            self.received.append((self.t, m))
            if not self._param_passes(m):
                continue
            answer = self.answers.get(m.command) if m.get_type() == "COMMAND_LONG" else None
            own_system = self.agent_mav.srcSystem
            if answer is None:
                self.vehicle.handle(m, self.t)
            elif answer.result is not None:
                if answer.text:
                    self.vehicle.say(mavlink.MAV_SEVERITY_CRITICAL, answer.text)
                self.vehicle.emit(self.vehicle.mav.command_ack_encode(m.command, answer.result, 0, 0, own_system, AGENT_COMPID))

    def _param_passes(self, m: Any) -> bool:
        """Play an autopilot with other parameter names, or one that ignores or refuses some."""
        if m.get_type() not in ("PARAM_REQUEST_READ", "PARAM_SET"):
            return True
        if m.param_id in self.hidden_params:
            return False
        if m.param_id in self.refused_params and m.get_type() == "PARAM_SET":
            self.vehicle.emit(self.vehicle.msg_param(m.param_id))
            return False
        if m.param_id in self.rescaled_params:
            self._rescaled(m)
            return False
        name = self.renamed_params.get(m.param_id)
        if name is None:
            return True
        mav = self.agent_mav
        renamed = (mav.param_request_read_encode(m.target_system, m.target_component, name.encode(), m.param_index)
                   if m.get_type() == "PARAM_REQUEST_READ" else
                   mav.param_set_encode(m.target_system, m.target_component, name.encode(), m.param_value, m.param_type))
        self.vehicle.handle(self.sitl_rx.parse_buffer(renamed.pack(mav))[0], self.t)
        return False

    def _rescaled(self, m: Any) -> None:
        """Answer a renamed parameter in its new unit (ArduCopter 4.8's RTL_ALT_M, m, for RTL_ALT, cm)."""
        name, factor = self.rescaled_params[m.param_id]
        if m.get_type() == "PARAM_SET":
            self.vehicle.params.set(name, m.param_value / factor)
        self.vehicle.emit(self.vehicle.mav.param_value_encode(m.param_id.encode(), self.vehicle.params[name] * factor,
                                                              mavlink.MAV_PARAM_TYPE_REAL32, 1, 65535))

    # -- what happened -------------------------------------------------------------------

    def sent(self, mtype: str) -> list[Any]:
        return [m for _, m in self.received if m.get_type() == mtype]

    def commands(self, command: int) -> list[Any]:
        return [m for _, m in self.received if m.get_type() == "COMMAND_LONG" and m.command == command]

    def targets(self) -> list[Any]:
        return [m for _, m in self.received if m.get_type() == "SET_POSITION_TARGET_GLOBAL_INT"]

    def flying(self) -> bool:
        return self.state.phase is DriverPhase.FLYING


def flying_bench(**kw: Any) -> Bench:
    bench = Bench(**kw)
    bench.fly_until(bench.flying, what="flying")
    return bench


# -- connection strings -------------------------------------------------------------------


def test_parse_connection() -> None:
    assert parse_connection("udpin:127.0.0.1:14550").kind == "udpin"
    assert parse_connection("udp:0.0.0.0:14550").kind == "udpin"
    assert parse_connection("udpout:127.0.0.1:14550").port == 14550
    assert parse_connection("tcp:localhost:5760").host == "127.0.0.1"
    assert parse_connection("tcpin:0.0.0.0:5760").kind == "tcpin"
    s = parse_connection("/dev/ttyUSB0,57600")
    assert (s.kind, s.device, s.baud) == ("serial", "/dev/ttyUSB0", 57600)
    assert parse_connection("/dev/ttyACM0:115200").baud == 115200
    assert parse_connection("serial:/dev/ttyS1,9600").device == "/dev/ttyS1"
    assert str(parse_connection("/dev/ttyS0")) == "/dev/ttyS0,57600"


@pytest.mark.parametrize(
    "url, same_as",
    [
        ("tcp://127.0.0.1:5770", "tcp:127.0.0.1:5770"),
        ("tcpout://127.0.0.1:5770", "tcp:127.0.0.1:5770"),
        ("tcpin://0.0.0.0:5760", "tcpin:0.0.0.0:5760"),
        ("udp://:14540", "udpin:0.0.0.0:14540"),
        ("udpin://127.0.0.1:14540", "udpin:127.0.0.1:14540"),
        ("udpout://10.0.0.2:14550", "udpout:10.0.0.2:14550"),
        ("serial:///dev/ttyUSB0:57600", "/dev/ttyUSB0,57600"),
    ],
)
def test_mavsdk_urls_name_the_same_link_as_pymavlink_strings(url: str, same_as: str) -> None:
    """MAVSDK's spelling was read as host '//127.0.0.1' and retried forever; now it is the link it names."""
    assert parse_connection(url) == parse_connection(same_as)


def test_udpbcast_is_a_broadcast_link() -> None:
    s = parse_connection("udpbcast:192.168.1.255:14550")
    assert (s.kind, s.host, s.port) == ("udpbcast", "192.168.1.255", 14550)


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("http://127.0.0.1:80", "unknown scheme 'http://'"),
        ("tcp://:5760", "destination"),
        ("serial://COM1:57600", "serial:///dev/DEVICE:BAUD"),
        ("udpbcast::14550", "destination"),
    ],
)
def test_urls_that_name_no_link_are_refused_with_the_right_spelling(text: str, fragment: str) -> None:
    with pytest.raises(ConnectionStringError, match=fragment):
        parse_connection(text)


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("", "empty"),
        ("tcp:127.0.0.1", "HOST:PORT"),
        ("udpout:127.0.0.1:x", "not a number"),
        ("tcp:127.0.0.1:99999", "out of range"),
        ("/dev/ttyUSB0,12345", "unsupported baud"),
        ("/dev/ttyUSB0,fast", "not a number"),
        ("bogus", "not a connection string"),
        ("udpout::14550", "destination"),
    ],
)
def test_parse_connection_errors(text: str, fragment: str) -> None:
    with pytest.raises(ConnectionStringError, match=fragment):
        parse_connection(text)


def test_a_connection_string_error_is_an_agent_error_and_a_value_error() -> None:
    from agent.errors import AgentError

    assert issubclass(ConnectionStringError, AgentError) and issubclass(ConnectionStringError, ValueError)


# -- bring-up and flight ------------------------------------------------------------------


def test_bring_up_waits_for_the_ekf_then_arms_takes_off_and_flies_setpoints() -> None:
    bench = flying_bench(boot_delay_s=3.0)
    v, st = bench.vehicle, bench.state
    assert v.armed and v.mode == "GUIDED" and bench.links == [True]
    arm = bench.commands(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
    armed_at = next(t for t, m in bench.received if m is arm[0])
    assert len(arm) == 1 and armed_at >= 3.0  # armed once, after the vehicle was ready
    # the streams the state asked for, at its rates
    assert v.streams[mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT].interval == pytest.approx(0.1)
    assert v.streams[mavlink.MAVLINK_MSG_ID_ATTITUDE].interval is None
    takeoff = bench.commands(mavlink.MAV_CMD_NAV_TAKEOFF)
    assert [m.param7 for m in takeoff] == [30.0]  # relative to home, which is at the origin's altitude
    assert bench.samples[-1].z >= 27.0 and bench.samples[-1].airborne
    assert bench.gps_times and bench.gps_times[-1] > GPS_EPOCH_S
    assert st.status()["phase"] == "flying" and st.last_error is None

    bench.set_setpoint(goto(40.0, -25.0, 35.0, speed=8.0))
    m = bench.targets()[-1]
    assert m.type_mask == MASK_POSITION and m.coordinate_frame == mavlink.MAV_FRAME_GLOBAL_INT
    x, y, _ = ORIGIN.to_local(m.lat_int / 1e7, m.lon_int / 1e7, m.alt)
    assert math.isclose(x, 40.0, abs_tol=0.05) and math.isclose(y, -25.0, abs_tol=0.05)
    assert math.isclose(m.alt, ORIGIN.alt + 35.0, abs_tol=0.01)  # AMSL
    bench.fly_until(lambda: v.guided_speed == 8.0, 2.0, "DO_CHANGE_SPEED")
    bench.fly_until(lambda: abs(bench.samples[-1].x - 40.0) < 0.1 and abs(bench.samples[-1].y + 25.0) < 0.1, what="arrival")

    bench.set_setpoint(Setpoint("velocity", vx=1.0, vy=2.0, vz=0.5))  # type: ignore[arg-type]
    m = bench.targets()[-1]
    assert m.type_mask == MASK_VELOCITY and (m.vx, m.vy, m.vz) == pytest.approx((2.0, 1.0, -0.5))  # NED
    bench.run(0.1)
    assert v.guided.kind is CommandKind.VELOCITY

    bench.set_setpoint(Setpoint("land", x=0.0, y=0.0))  # type: ignore[arg-type]
    bench.fly_until(lambda: v.mode == "LAND" and st.status()["mode"] == "LAND", 5.0, "LAND")
    bench.fly_until(lambda: not v.armed, what="landed and disarmed")
    assert st.counters.commands_refused == 0 and st.counters.command_timeouts == 0


def test_a_vehicle_not_ready_in_time_has_its_link_reopened() -> None:
    settings = DriverSettings(takeoff_altitude_m=30.0, ready_timeout_s=2.0)
    bench = Bench(settings=settings, boot_delay_s=1e9)
    bench.run(3.0)
    assert bench.log.events("vehicle_not_ready") and bench.reconnects == 1
    assert not bench.commands(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)


def test_a_refused_arm_is_logged_with_the_vehicles_reason_and_retried_with_back_off() -> None:
    bench = Bench()
    bench.answers[mavlink.MAV_CMD_COMPONENT_ARM_DISARM] = Answer(mavlink.MAV_RESULT_DENIED, "PreArm: Throttle below failsafe")
    bench.fly_until(lambda: bench.state.counters.commands_refused >= 3, 10.0, "arm retries")
    refused = bench.log.events("command_refused")
    assert refused and "DENIED" in refused[-1]["detail"] and "ARM_DISARM" in refused[-1]["detail"]
    assert "Throttle below failsafe" in refused[-1]["detail"]
    st = bench.state
    assert st.phase is DriverPhase.ARMING and st.counters.commands_refused >= 3
    assert "ARM_DISARM" in str(st.status()["last_error"])
    tries = [t for t, m in bench.received if m.get_type() == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM]
    gaps = [b - a for a, b in itertools.pairwise(tries)]
    assert gaps[0] >= 1.0  # back-off (1 s first) between tries, and GUIDED set again before each
    del bench.answers[mavlink.MAV_CMD_COMPONENT_ARM_DISARM]  # the pilot fixed it
    bench.fly_until(bench.flying, what="flying after refusals")


def test_a_command_never_acknowledged_times_out_with_the_confirmation_counted_up() -> None:
    bench = Bench()
    bench.answers[mavlink.MAV_CMD_COMPONENT_ARM_DISARM] = Answer(None)
    bench.fly_until(lambda: bench.state.counters.command_timeouts >= 2, 20.0, "command timeouts")
    assert bench.state.phase is DriverPhase.ARMING
    no_ack = bench.log.events("command_no_ack")
    assert no_ack and no_ack[0]["command"] == "ARM_DISARM"
    assert [m.confirmation for m in bench.commands(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)][:3] == [0, 1, 2]
    failed = bench.log.events("command_failed")
    assert failed and "not acknowledged" in failed[-1]["detail"]


def test_a_mode_change_accepted_but_never_shown_fails_and_is_retried() -> None:
    bench = Bench()
    bench.answers[mavlink.MAV_CMD_DO_SET_MODE] = Answer(mavlink.MAV_RESULT_ACCEPTED)
    bench.run(8.0)
    failed = bench.log.events("command_failed")
    assert failed and "heartbeat still shows STABILIZE, not GUIDED" in failed[-1]["detail"]
    del bench.answers[mavlink.MAV_CMD_DO_SET_MODE]
    bench.fly_until(bench.flying)


def test_an_autopilot_without_set_message_interval_gets_request_data_stream() -> None:
    bench = Bench()
    bench.answers[mavlink.MAV_CMD_SET_MESSAGE_INTERVAL] = Answer(mavlink.MAV_RESULT_UNSUPPORTED)
    bench.fly_until(bench.flying)
    legacy = [m for _, m in bench.received if m.get_type() == "REQUEST_DATA_STREAM"]
    assert len(legacy) == 1 and legacy[0].req_stream_id == mavlink.MAV_DATA_STREAM_ALL and legacy[0].req_message_rate == 10
    assert bench.vehicle.streams[mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT].interval == pytest.approx(0.1)


def _switched_to_loiter(bench: Bench) -> int:
    """The pilot's RC switch to LOITER in flight; the number of MAVLink frames sent so far."""
    bench.set_setpoint(goto(1.0, 2.0, 30.0))
    bench.run(1.0)
    bench.vehicle.set_mode("LOITER")  # the pilot's switch: the vehicle enters it by itself
    bench.fly_until(lambda: bench.state.hands_off is not None, 2.0, "hands off")
    return len(bench.received)


def test_a_mode_the_agent_did_not_command_is_hands_off_until_the_pilot_gives_guided_back() -> None:
    bench = flying_bench()
    frames = _switched_to_loiter(bench)
    assert bench.controls == [ControlChanged("LOITER")]
    assert bench.log.events("vehicle_hands_off")[0]["mode"] == "LOITER"
    for k in range(40):  # the core goes on giving setpoints for 20 s: none goes out, no mode change
        bench.set_setpoint(goto(10.0 + k, 2.0, 30.0))
        bench.run(0.5)
    sent = [m.get_type() for _, m in bench.received[frames:]]
    assert bench.vehicle.mode == "LOITER" and set(sent) <= {"HEARTBEAT"}, sorted(set(sent))
    assert bench.state.counters.mode_fallbacks == 0 and bench.state.status()["hands_off"]["mode"] == "LOITER"
    bench.vehicle.set_mode("GUIDED")  # the operator puts it back by hand
    bench.fly_until(lambda: bench.controls[-1] == ControlChanged(None, "guided"), 2.0, "handed back")
    bench.fly_until(lambda: abs(bench.vehicle.guided.x - 49.0) < 0.05, 2.0, "the core's setpoint flown again")
    assert bench.state.counters.hands_off_events == 1 and bench.state.counters.mode_fallbacks == 0


def test_a_signed_release_sets_guided_again() -> None:
    bench = flying_bench()
    _switched_to_loiter(bench)
    bench.run(5.0)
    assert bench.vehicle.mode == "LOITER"
    assert bench.state.release(bench.t) and not bench.state.release(bench.t)  # once: then nothing is hands off
    bench.fly_until(lambda: bench.vehicle.mode == "GUIDED" and abs(bench.vehicle.guided.x - 1.0) < 0.05, 3.0, "GUIDED")
    assert bench.controls[-1] == ControlChanged(None, "operator") and bench.state.counters.mode_fallbacks == 0


def test_the_failsafe_of_our_own_silence_is_taken_back() -> None:
    """FS_GCS_ENABLE = 5 as the agent set it: a frozen agent's vehicle lands; the agent, thawed,
    takes it back (the swarm held it lost and replaced it meanwhile), as before."""
    bench = flying_bench()
    bench.set_setpoint(goto(1.0, 2.0, 30.0))
    bench.run(2.0)
    bench.frozen = True
    bench.run(7.0)  # past FS_GCS_TIMEOUT: the vehicle lands
    assert bench.vehicle.mode == "LAND"
    bench.frozen = False
    bench.fly_until(lambda: bench.vehicle.mode == "GUIDED", 10.0, "GUIDED again")
    assert bench.state.hands_off is None and bench.controls == []


def test_the_safe_stop_leaves_a_hands_off_vehicle_alone() -> None:
    bench = flying_bench()
    _switched_to_loiter(bench)
    bench.vehicle.set_mode("POSHOLD")
    bench.fly_until(lambda: bench.controls[-1] == ControlChanged("POSHOLD"), 2.0, "the new mode handed on")
    stop = bench.state.safe_stop("rtl", 0.5, bench.t)
    bench.run(2.0)
    assert stop.result == "hands off (POSHOLD)" and bench.vehicle.mode == "POSHOLD"


def test_a_vehicle_disarmed_in_flight_is_brought_up_again() -> None:
    bench = flying_bench()
    bench.set_setpoint(goto(5.0, -3.0, 30.0))
    bench.vehicle.disarm("test")  # motors off: it falls
    bench.fly_until(lambda: bench.vehicle.state.on_ground, 60.0, "on the ground")
    bench.vehicle.set_mode("STABILIZE")  # the pilot's: hands off until the operator releases it
    bench.fly_until(lambda: bench.state.hands_off is not None, 3.0, "hands off")
    bench.run(5.0)
    assert not bench.vehicle.armed and len(bench.commands(mavlink.MAV_CMD_NAV_TAKEOFF)) == 1
    assert bench.state.release(bench.t)
    bench.fly_until(lambda: bool(bench.log.events("vehicle_disarmed_in_flight")), 3.0)
    bench.fly_until(lambda: bench.flying() and bench.vehicle.armed and bench.vehicle.state.z > 25.0, what="flying again")
    assert len(bench.commands(mavlink.MAV_CMD_NAV_TAKEOFF)) == 2


def test_a_setpoint_is_kept_alive_while_the_core_is_silent_and_repeats_are_not_resent() -> None:
    settings = DriverSettings(takeoff_altitude_m=30.0, setpoint_period_s=0.5, command_timeout_s=0.5)
    bench = flying_bench(settings=settings)
    sp = goto(5.0, 6.0, 30.0)
    bench.set_setpoint(sp)
    first = len(bench.targets())
    for _ in range(20):  # the core repeating itself every tick
        bench.set_setpoint(goto(5.0, 6.0, 30.0))
    bench.run(0.2)
    assert len(bench.targets()) == first
    bench.run(1.3)  # a silent core: the state sends it again about every 0.5 s
    again = bench.targets()[first:]
    assert 2 <= len(again) <= 4
    assert all((m.lat_int, m.lon_int) == (bench.targets()[0].lat_int, bench.targets()[0].lon_int) for m in again)


def test_housekeeping_rides_on_position_reports_while_they_come() -> None:
    """Our HEARTBEAT goes out on a position report's wake-up, not on a timer of its own."""
    settings = DriverSettings(takeoff_altitude_m=30.0, setpoint_period_s=1.0, position_rate_hz=1 / 0.3)
    bench = flying_bench(settings=settings)
    start = bench.t
    bench.run(4.2)
    beats = [t for t, m in bench.received if m.get_type() == "HEARTBEAT" and t > start]
    reports = set(bench.sent_at["GLOBAL_POSITION_INT"])
    assert 3 <= len(beats) <= 5 and all(t in reports for t in beats), (beats, sorted(reports))


def test_a_silent_vehicle_times_out_on_the_housekeeping_deadline_and_comes_back_without_rearming() -> None:
    settings = DriverSettings(takeoff_altitude_m=30.0, link_timeout_s=1.5, command_timeout_s=0.5)
    bench = flying_bench(settings=settings)
    bench.silent = True
    went_silent = bench.t
    bench.fly_until(lambda: bench.links[-1:] == [False], 5.0, "link down")
    # the timeout after the last HEARTBEAT (1 Hz), then at most the late housekeeping and a step
    assert bench.t - went_silent <= 1.0 + 1.5 + HOUSEKEEPING_LATE * settings.housekeeping_s + DT
    assert bench.log.events("vehicle_heartbeat_timeout") and bench.reconnects == 1
    assert bench.state.counters.link_losses == 1
    bench.silent = False
    bench.fly_until(lambda: bench.links[-1:] == [True] and bench.flying(), 10.0, "back")
    assert len(bench.commands(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)) == 1  # still flying: no second arm
    assert len(bench.commands(mavlink.MAV_CMD_NAV_TAKEOFF)) == 1
    assert bench.log.events("vehicle_already_flying")


def test_a_cut_link_is_reopened_until_the_vehicle_answers_again() -> None:
    bench = flying_bench()
    bench.set_setpoint(goto(20.0, 0.0, 30.0))
    bench.cut = True
    bench.run(10.0)
    assert bench.links == [True, False] and bench.state.phase is DriverPhase.WAITING_HEARTBEAT
    assert bench.state.status()["link"] == "down"
    bench.cut = False
    bench.fly_until(lambda: bench.flying(), 10.0, "flying again")
    bench.run(0.5)
    assert bench.links == [True, False, True]
    assert len(bench.commands(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)) == 1
    # the target goes out again on the new link
    m = bench.targets()[-1]
    x, _, _ = ORIGIN.to_local(m.lat_int / 1e7, m.lon_int / 1e7, m.alt)
    assert math.isclose(x, 20.0, abs_tol=0.05)


def test_safe_stop_before_flight_says_so_and_ends_the_bring_up() -> None:
    bench = Bench()
    early = bench.state.safe_stop("hold", 0.5, bench.t)
    assert early.done and early.result == "not flying"
    bench.run(10.0)
    assert not bench.vehicle.armed and bench.state.phase is DriverPhase.STOPPED
    assert not bench.commands(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)


def test_safe_stop_holds_in_loiter_and_says_when_there_is_nothing_to_do() -> None:
    bench = flying_bench()
    stop = bench.state.safe_stop("hold", 0.5, bench.t)
    bench.fly_until(lambda: stop.done, 1.0, "safe stop")
    assert stop.result == "LOITER"
    bench.fly_until(lambda: bench.state.custom_mode == CopterMode.LOITER, 2.0)
    assert bench.state.safe_stop("hold", 0.5, bench.t).result == "already"


def test_safe_stop_without_an_answer_fails_in_bounded_time() -> None:
    bench = flying_bench()
    bench.answers[mavlink.MAV_CMD_DO_SET_MODE] = Answer(None)
    stop = bench.state.safe_stop("rtl", 0.5, bench.t)
    bench.fly_until(lambda: stop.done, 0.6, "safe stop")
    assert str(stop.result).startswith("failed: DO_SET_MODE") and bench.log.events("safe_state_failed")


@pytest.mark.parametrize("mode, want", [("rtl", "RTL"), ("hold", "LOITER")])
def test_the_safe_state_sticks_when_the_vehicle_reports_its_mode_at_once(mode: str, want: str) -> None:
    """ArduCopter sends a HEARTBEAT with the new mode right after the ACK: the agent must not
    take that for a fallback and set GUIDED again (issue 19, item 1)."""
    bench = flying_bench(habits={"heartbeat_on_mode_change": True})
    bench.set_setpoint(goto(20.0, 0.0, 30.0))
    bench.run(1.0)
    commanded = len(bench.commands(mavlink.MAV_CMD_DO_SET_MODE))
    stop = bench.state.safe_stop(mode, 0.5, bench.t)
    bench.fly_until(lambda: stop.done, 1.0, "safe stop")
    bench.state.stop()  # the daemon cancels the driver once the safe stop is done: no more HEARTBEATs
    bench.run(8.0)  # longer than FS_GCS_TIMEOUT: the failsafe was handed back, so it does not land
    assert stop.result == want and bench.vehicle.mode == want and not bench.vehicle.failsafe
    assert (bench.vehicle.params["FS_GCS_ENABLE"], bench.vehicle.params["MAV_GCS_SYSID"]) == (0, 255)
    assert bench.log.events("vehicle_failsafe_restored")
    modes = [m.param2 for m in bench.commands(mavlink.MAV_CMD_DO_SET_MODE)[commanded:]]
    assert modes == [CopterMode[want]]  # the safe state's command, and nothing after it
    assert bench.state.counters.mode_fallbacks == 0 and not bench.log.events("vehicle_mode_fallback")
    assert bench.state.phase is DriverPhase.STOPPED


def test_after_the_safe_stop_nothing_more_is_commanded() -> None:
    bench = flying_bench()
    bench.set_setpoint(goto(20.0, 0.0, 30.0))
    stop = bench.state.safe_stop("rtl", 0.5, bench.t)
    bench.fly_until(lambda: stop.done, 1.0, "safe stop")
    before = len(bench.received)
    bench.set_setpoint(goto(-20.0, 0.0, 30.0))  # a late tick of the core
    bench.run(3.0)  # the state still runs (no stop()): the housekeeping keeps its HEARTBEAT going
    later = {m.get_type() for _, m in bench.received[before:]}
    assert later == {"HEARTBEAT"} and bench.vehicle.mode == "RTL"


# -- the vehicle's GCS failsafe --------------------------------------------------------------


def test_bring_up_points_the_gcs_failsafe_at_our_heartbeat_and_lands_when_the_agent_freezes() -> None:
    bench = flying_bench(settings=DriverSettings(takeoff_altitude_m=30.0, command_timeout_s=0.5, source_system=7))
    v, st = bench.vehicle, bench.state
    assert (v.params["MAV_GCS_SYSID"], v.params["FS_GCS_ENABLE"], v.params["FS_GCS_TIMEOUT"]) == (7, 5, 5)
    assert st.status()["failsafe"]["params"] == {"MAV_GCS_SYSID": 7.0, "FS_GCS_ENABLE": 5.0, "FS_GCS_TIMEOUT": 5.0}
    assert st.status()["failsafe"]["changed"] == ["MAV_GCS_SYSID", "FS_GCS_ENABLE"]
    order = [m.get_type() if m.get_type() != "COMMAND_LONG" else m.command for _, m in bench.received]
    assert order.index("PARAM_SET") < order.index(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)  # before arming
    reads = [m.param_id for m in bench.sent("PARAM_REQUEST_READ")]
    assert reads.count("MAV_GCS_SYSID") == 2 and "SYSID_MYGCS" not in reads  # read, then read back
    assert bench.log.events("vehicle_failsafe_configured")
    bench.set_setpoint(goto(5.0, -3.0, 30.0))
    bench.run(2.0)
    bench.frozen = True  # SIGSTOP: our HEARTBEATs stop
    frozen_at = bench.t
    bench.run(7.0, lambda: v.mode == "LAND")
    assert v.mode == "LAND" and v.failsafe and 4.0 <= bench.t - frozen_at <= 5.0 + 0.1


def test_an_older_autopilot_gets_sysid_mygcs() -> None:
    bench = flying_bench(hidden_params={"MAV_GCS_SYSID"}, renamed_params={"SYSID_MYGCS": "MAV_GCS_SYSID"})
    assert bench.vehicle.params["MAV_GCS_SYSID"] == 1  # the vehicle's own ID, which our HEARTBEAT carries
    assert bench.state.status()["failsafe"]["params"]["SYSID_MYGCS"] == 1.0
    assert next(m.param_id for m in bench.sent("PARAM_SET")) == "SYSID_MYGCS"


@pytest.mark.parametrize("fault, detail", [
    ({"hidden_params": {"FS_GCS_ENABLE"}}, "FS_GCS_ENABLE: the vehicle has no such parameter"),
    ({"refused_params": {"FS_GCS_ENABLE"}}, "FS_GCS_ENABLE: refused: set to 5, the vehicle keeps 0"),
    ({"hidden_params": {"MAV_GCS_SYSID", "SYSID_MYGCS"}}, "MAV_GCS_SYSID/SYSID_MYGCS: the vehicle has neither"),
])
def test_a_failsafe_parameter_missing_or_refused_keeps_the_vehicle_on_the_ground(fault: dict[str, Any],
                                                                                 detail: str) -> None:
    bench = Bench(**fault)
    bench.run(20.0)
    st = bench.state
    assert st.phase is DriverPhase.CONFIGURING_FAILSAFE and not bench.vehicle.armed
    assert not bench.commands(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
    errors = bench.log.events("parameter_failed")
    assert errors and detail in errors[-1]["detail"] and detail in str(st.status()["last_error"])
    assert st.status()["failsafe"] is None


FAILSAFE = (("RTL_ALT", 4000.0), ("FENCE_ENABLE", 1.0), ("FENCE_TYPE", 3.0), ("FENCE_ALT_MAX", 95.0),
            ("FENCE_RADIUS", 180.0), ("FENCE_ACTION", 2.0), ("BATT_FS_LOW_ACT", 1.0), ("BATT_LOW_MAH", 15.0))


def _failsafe_settings() -> DriverSettings:
    return DriverSettings(takeoff_altitude_m=30.0, command_timeout_s=0.5, max_backoff_s=0.5, failsafe_params=FAILSAFE)


def test_the_other_failsafe_parameters_are_set_and_read_back_before_arming() -> None:
    bench = flying_bench(settings=_failsafe_settings(), params={**FAST, "BATT_CAPACITY": 5200})
    v, fs = bench.vehicle, bench.state.status()["failsafe"]
    expected = {**dict(FAILSAFE), "BATT_LOW_MAH": 780.0}  # 15 % of the vehicle's 5200 mAh
    assert {n: v.params[n] for n in expected} == expected
    assert {n: fs["params"][n] for n in expected} == expected
    assert set(fs["changed"]) >= {"RTL_ALT", "FENCE_ENABLE", "FENCE_ALT_MAX", "FENCE_RADIUS", "BATT_LOW_MAH"}
    order = [m.get_type() if m.get_type() != "COMMAND_LONG" else m.command for _, m in bench.received]
    sets = [i for i, m in enumerate(order) if m == "PARAM_SET"]
    assert max(sets) < order.index(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
    # a deliberate stop hands back the GCS failsafe only: the fence and the battery failsafe stay
    stop = bench.state.safe_stop("hold", 0.5, bench.t)
    bench.fly_until(lambda: stop.done, 2.0, "safe stop")
    assert v.params["FS_GCS_ENABLE"] == 0 and v.params["FENCE_ENABLE"] == 1 and v.params["BATT_FS_LOW_ACT"] == 1


def test_arducopter_4_8s_rtl_alt_m_is_set_in_metres() -> None:
    """4.8 has RTL_ALT_M (m) for RTL_ALT (cm): asking for RTL_ALT kept the vehicle on the ground
    ("RTL_ALT: the vehicle has no such parameter", every bring-up retry on real ArduCopter)."""
    bench = flying_bench(settings=_failsafe_settings(), hidden_params={"RTL_ALT"},
                         rescaled_params={"RTL_ALT_M": ("RTL_ALT", 0.01)})
    fs = bench.state.status()["failsafe"]
    assert bench.vehicle.params["RTL_ALT"] == 4000  # 40 m, what RTL_ALT 4000 cm asks for
    assert fs["params"]["RTL_ALT_M"] == 40.0 and "RTL_ALT" not in fs["params"] and "RTL_ALT_M" in fs["changed"]
    assert "RTL_ALT" not in [m.param_id for m in bench.sent("PARAM_REQUEST_READ")]


def test_an_older_autopilot_gets_rtl_alt_in_centimetres() -> None:
    bench = flying_bench(settings=_failsafe_settings())  # uav-sitl: PARAM_ERROR for RTL_ALT_M
    assert bench.vehicle.params["RTL_ALT"] == 4000 and bench.state.status()["failsafe"]["params"]["RTL_ALT"] == 4000.0


@pytest.mark.parametrize("fault, detail", [
    ({"hidden_params": {"FENCE_RADIUS"}}, "FENCE_RADIUS: the vehicle has no such parameter"),
    ({"refused_params": {"FENCE_ENABLE"}}, "FENCE_ENABLE: refused: set to 1, the vehicle keeps 0"),
    ({"params": {**FAST, "BATT_CAPACITY": 0}}, "BATT_CAPACITY: 0: no capacity to set BATT_LOW_MAH from"),
])
def test_a_failsafe_the_vehicle_rejects_keeps_it_on_the_ground_with_its_name(fault: dict[str, Any], detail: str) -> None:
    bench = Bench(settings=_failsafe_settings(), **fault)
    bench.run(20.0)
    assert bench.state.phase is DriverPhase.CONFIGURING_FAILSAFE and not bench.vehicle.armed
    errors = bench.log.events("parameter_failed")
    assert errors and detail in errors[-1]["detail"], errors[-1:]


def test_a_hand_configured_vehicle_is_left_alone() -> None:
    bench = flying_bench(settings=DriverSettings(takeoff_altitude_m=30.0, command_timeout_s=0.5,
                                                 configure_failsafe=False))
    assert not bench.sent("PARAM_SET") and not bench.sent("PARAM_REQUEST_READ")
    assert bench.vehicle.params["FS_GCS_ENABLE"] == 0 and bench.state.status()["failsafe"] is None


def test_unsolicited_param_values_and_timesync_do_not_confuse_the_read_back() -> None:
    bench = flying_bench(habits={"timesync": True, "unsolicited_params": True})
    bench.run(35.0)
    assert bench.vehicle.params["FS_GCS_ENABLE"] == 5 and bench.state.counters.bad_frames == 0
    assert bench.sent_at["TIMESYNC"] and bench.flying()


# -- boot-time data ---------------------------------------------------------------------------


def test_positions_before_the_fix_are_ignored() -> None:
    bench = flying_bench(boot_delay_s=3.0, habits={"zero_position_before_fix": True})
    assert all(math.hypot(s.x, s.y) < 100.0 for s in bench.samples)  # never ~11,550 km away
    assert bench.state.counters.positions_without_fix >= 10  # 10 Hz for 3 s, less the start


def test_console_text_between_frames_is_counted_apart_from_bad_frames() -> None:
    """ArduPilot SITL prints its banner on its first MAVLink port, before and between frames."""
    from sitl.vehicle import BOOT_BANNER

    bench = Bench()
    v = bench.vehicle
    frame = v.msg_heartbeat().pack(v.mav)
    data = BOOT_BANNER + frame + b"Init Gyro*" + v.msg_heartbeat().pack(v.mav) + b"*\n"
    for m in bench.agent_mav.parse_buffer(data) or []:
        bench.state.receive(m, bench.t)
    c = bench.state.counters
    assert c.bad_frames == 0 and c.boot_text_bytes == len(BOOT_BANNER) + len(b"Init Gyro*") + 2
    assert c.frames_in == 2
    for m in bench.agent_mav.parse_buffer(b"\x00\x81garbage") or []:
        bench.state.receive(m, bench.t)
    assert c.bad_frames == 1


# -- who the vehicle is -------------------------------------------------------------------


def test_only_an_autopilot_heartbeat_names_the_vehicle_and_other_systems_are_foreign() -> None:
    st = VehicleState(ORIGIN, DriverSettings(takeoff_altitude_m=10.0))
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    other = mavlink.MAVLink(None, srcSystem=3, srcComponent=1)
    rx = mavlink.MAVLink(None)

    def feed(mav: Any, msg: Any) -> None:
        for m in rx.parse_buffer(msg.pack(mav)) or []:
            st.receive(m, 0.0)

    feed(gcs, gcs.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0))
    feed(other, other.global_position_int_encode(0, 0, 0, 0, 0, 0, 0, 0, 0))
    assert st.target_system is None and st.counters.foreign_frames == 2
    feed(other, other.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 4, 3))
    assert st.target_system == 3 and st.link_up and st.mode_label() == "GUIDED"
    feed(gcs, gcs.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0))
    assert st.counters.foreign_frames == 3 and st.counters.frames_in == 1
    assert list(st.outbox) == [LinkChanged(True)]


def test_with_signing_on_both_ends_the_vehicle_flies() -> None:
    bench = flying_bench(signed_vehicle=True, signed_agent=True)
    assert all(m.get_signed() for _, m in bench.received)
    assert bench.vehicle.armed


def test_a_signing_agent_never_takes_an_unsigned_autopilot_for_its_vehicle() -> None:
    bench = Bench(signed_agent=True)
    bench.run(3.0)
    assert bench.state.target_system is None and bench.links == []
    assert bench.state.counters.frames_in == 0


def test_an_unsigned_agent_is_not_obeyed_by_a_signing_vehicle() -> None:
    bench = Bench(signed_vehicle=True)
    bench.run(5.0)
    assert bench.received == [] and bench.state.phase is DriverPhase.REQUESTING_STREAMS
    assert not bench.vehicle.armed


# -- the daemon's GPS clock, fed by the vehicle's time reports -----------------------------


def test_gps_clock_follows_earliest_reports_and_ignores_stale_ones() -> None:
    from agent.daemon import GpsClock

    log = RecordingLog()
    c = GpsClock(log, step_s=1.0, backstep_after_s=5.0)
    assert not c.ready
    c.observe(1000.0, 10.0)  # offset 990
    assert c.ready and c.offset == 990.0
    c.observe(1001.0, 11.2)  # arrived 0.2 s late: slewed in, barely
    assert 989.9 < c.offset <= 990.0
    t0 = c.now()
    # a burst of reports queued for 8 s (a paused process reading its socket backlog)
    for k in range(10):
        c.observe(1002.0 + 0.1 * k, 20.0 + 0.001 * k)
    assert 989.9 < c.offset <= 990.0 and c.stale_reports == 10
    assert c.now() >= t0
    assert log.events("clock_step") == []
    # a clock that really went back 100 s is believed after backstep_after_s of agreeing reports
    for k in range(7):
        c.observe(900.0 + 30.0 + k, 30.0 + k)
    assert c.offset == pytest.approx(900.0) and c.steps == 1
    # a jump forward is stepped at once
    c.observe(5000.0, 40.0)
    assert c.offset == 4960.0 and c.steps == 2


def _land(x: float, y: float, speed: float | None) -> Setpoint:
    return Setpoint("land", x=x, y=y, z=0.0, speed=speed)  # type: ignore[arg-type]


def test_a_landing_at_home_flies_over_the_land_point_first_and_lands_on_it() -> None:
    """The core asks for LAND anywhere within its 3 m arrival radius; LAND lands where it starts."""
    bench = flying_bench()
    v, st = bench.vehicle, bench.state
    bench.set_setpoint(goto(40.0, -25.0, 30.0, speed=8.0))
    bench.fly_until(lambda: math.hypot(bench.samples[-1].x - 40.0, bench.samples[-1].y + 25.0) < 0.1, what="arrival")
    home = (42.6, -25.0)  # 2.6 m away: inside the core's arrival radius
    bench.set_setpoint(_land(*home, speed=8.0))
    bench.run(0.5)
    assert v.mode == "GUIDED"  # not yet: it is flown over the point on its altitude first
    m = bench.targets()[-1]
    x, y, _ = ORIGIN.to_local(m.lat_int / 1e7, m.lon_int / 1e7, m.alt)
    assert (x, y) == pytest.approx(home, abs=0.05) and m.alt == pytest.approx(ORIGIN.alt + 30.0, abs=0.5)
    bench.fly_until(lambda: v.mode == "LAND", 20.0, "LAND")
    s = bench.samples[-1]
    assert math.hypot(s.x - home[0], s.y - home[1]) <= 1.0 and math.hypot(s.vx, s.vy) <= 0.5
    assert s.z > 25.0  # switched high up, over the point
    bench.fly_until(lambda: not v.armed, what="landed and disarmed")
    s = bench.samples[-1]
    assert math.hypot(s.x - home[0], s.y - home[1]) <= 1.0
    bench.set_setpoint(_land(*home, speed=8.0))  # the core goes on asking: nothing flies again
    bench.run(2.0)
    assert not v.armed and st.counters.mode_fallbacks == 0



def test_a_vehicle_heard_before_the_session_starts_is_brought_up() -> None:
    """ArduCopter SITL's second port streams as soon as it is connected: its HEARTBEAT may be
    read before the driver starts the session. That HEARTBEAT names the vehicle; forgetting it
    left the bring-up asking "no vehicle" for its streams and waiting for a fix for ever."""
    bench = Bench()
    st = bench.state
    st.link_dropped(bench.t)
    bench.run(1.5)  # the vehicle's HEARTBEATs arrive on a link the state does not know is open yet
    assert st.link_up and st.target_system == 1
    st.link_opened(bench.t)
    bench.fly_until(bench.flying, 60.0, "flying")
    assert st.counters.commands_sent > 0 and st.last_error is None
