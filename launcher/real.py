"""Real mode: one ``uav-sitl``, the radio medium and one ``uav-agent`` process per UAV.

The launcher moves processes, datagrams and faults; every protocol decision is the agents'.
It starts the children on free loopback ports, keeps the scenario clock, applies the
scenario's timed events through the same control interfaces ``uav-fault`` uses, polls
telemetry at 1 Hz, reads the vehicles' true positions at 10 Hz for separation and finally
builds the run directory exactly as the virtual mode does
(``launcher.summary.summarize`` and ``launcher.rundir.write_run``).

Clocks: scenario time is ``time.time() - t0``, ``t0`` the wall clock when every vehicle is
armed. The agents stamp their protocol events with their vehicle's GPS time, which need not
be the wall clock (ArduCopter SITL's lags it by 1-2.5 s, and two vehicles may disagree by a
second), so each agent's event times are converted with that agent's own offset, measured
from its log: every line carries the GPS time ``t`` and the wall-clock ``ts`` it was written
at. Telemetry and separation are stamped with the wall clock when the vehicles' state was
read. With ``--autopilot arducopter`` the vehicles are ArduCopter SITL processes
(:mod:`launcher.ardupilot`) instead of one ``uav-sitl``; everything else is the same.

Telemetry comes from polling while the run goes on, not from the ``.tlog`` files: one
``status`` request to the sitl gives every vehicle's position on one instant, and the
agents' status sockets give their mode and target at the same moment (the tlogs are kept
in the run directory for anyone who wants the full stream).
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import sys
import threading
import time
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

from launcher.ardupilot import ArduCopterFleet, ArduPilotError, ArduPilotSetup
from launcher.control import DEFAULT_CONTROL as LAUNCHER_CONTROL
from launcher.control import LauncherControl
from launcher.fault import event_record, event_request
from launcher.live import LiveView
from launcher.medium import DEFAULT_CONTROL as MEDIUM_CONTROL
from launcher.medium import sysid_map
from launcher.procs import Child, ChildCrashed, Supervisor, free_port, free_port_block, prefer_port
from launcher.rundir import TelemetryRow, copy_scenario, write_run
from launcher.scenario import (
    BatteryEvent,
    CrashEvent,
    EndEvent,
    FreezeEvent,
    GpsDegradeEvent,
    InsertEvent,
    RcModeEvent,
    Scenario,
    VehicleLinkEvent,
    load_scenario,
)
from launcher.separation import REAL_RATE_HZ, SeparationMeter
from launcher.summary import summarize
from mavkit.control_auth import signed_now
from mavkit.geo import Origin
from mavkit.modes import CopterMode
from sitl.control import request_sync

HOST = "127.0.0.1"
RC_MODES: tuple[str, ...] = typing.get_args(RcModeEvent.model_fields["mode"].annotation)  # the modes a pilot's switch sets
BOOT_DELAY_S = 1.0
SITL_CONTROL = 5750
TELEMETRY_PERIOD_S = 1.0
# Vehicle parameters of the simulated fleet. ArduCopter's 0.5 m/s final descent would take
# 20 s for the last 10 m; a faster one keeps runs short and closer to the virtual model's landing.
SITL_PARAMS = {"LAND_SPEED": 150}
LAND_WAIT_S = 60.0  # after the scenario's duration, how long to wait for every vehicle to land
START_TIMEOUT_S = 30.0
ARDUCOPTER_ARM_TIMEOUT_S = 150.0  # ArduCopter SITL's EKF takes ~40 s to use GPS; three vehicles boot together
AGENT_START_S = 1.0  # more start-up time per agent: a hundred Python processes importing at once take a minute on 2 cores
START_ATTEMPTS = 3
STATUS_TIMEOUT_S = 0.4


class LaunchError(RuntimeError):
    """The swarm could not be started or kept running; the message says which part and why."""


class _ExitedEarly(LaunchError):
    pass


@dataclass
class Ports:
    sitl_base: int
    sitl_control: int
    medium_listen: int
    medium_control: int
    heartbeat: dict[int, int]
    status: dict[int, int]
    launcher_control: int

    taken: set[int] = field(default_factory=set)

    @classmethod
    def allocate(cls, uavs: list[int]) -> Ports:
        taken: set[int] = set()
        base = free_port_block(len(uavs), 10, taken)
        return cls(
            sitl_base=base,
            sitl_control=prefer_port(SITL_CONTROL, taken),
            medium_listen=free_port(taken=taken),
            medium_control=prefer_port(MEDIUM_CONTROL[1], taken),
            heartbeat={u: free_port(taken=taken) for u in uavs},
            status={u: free_port(taken=taken) for u in uavs},
            launcher_control=prefer_port(LAUNCHER_CONTROL[1], taken),
            taken=taken,
        )

    def move_sitl(self, n: int) -> None:
        """New sitl ports after a start that lost a race for them to another process."""
        self.sitl_base = free_port_block(n, 10, self.taken)
        self.sitl_control = free_port(taken=self.taken)

    def move_medium(self) -> None:
        self.medium_listen = free_port(taken=self.taken)
        self.medium_control = free_port(taken=self.taken)


@dataclass
class Record:
    events: list[dict[str, Any]] = field(default_factory=list)  # fault records, scenario seconds
    telemetry: list[TelemetryRow] = field(default_factory=list)
    clock_offsets: list[float] = field(default_factory=list)  # sitl GPS minus wall clock, s


class SeparationSampler:
    """Reads every vehicle's true state from the sitl at ``REAL_RATE_HZ`` into a SeparationMeter.

    A thread of its own, because the 1 Hz telemetry poll waits up to STATUS_TIMEOUT_S on the
    agents' status sockets and separation must not wait behind it. Every vehicle of the sitl
    counts, whatever its agent does (frozen, crashed, cut off): the sitl is the sky.
    """

    def __init__(self, status: Callable[[], dict | None], sysids: dict[int, int], meter: SeparationMeter,
                 t0: float) -> None:
        self.status, self.meter, self.t0 = status, meter, t0
        self.uav_of = {sid: u for u, sid in sysids.items()}
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._loop, name="separation", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)

    def _loop(self) -> None:
        period = 1.0 / REAL_RATE_HZ
        next_at = time.monotonic()
        while not self._stop.is_set():
            st = self.status()
            if st is not None:
                self.observe(st, time.time())
            next_at += period
            self._stop.wait(max(0.0, next_at - time.monotonic()))

    def observe(self, st: dict, wall: float) -> None:
        """One status: all vehicles at the autopilots' one instant, stamped with the wall clock ``wall``
        when it was read (not the sitl's GPS time, which need not be the wall clock)."""
        p = self.meter.positions()
        for v in st["vehicles"]:
            u = self.uav_of.get(v["sysid"])
            if u is not None:
                loc = v["local"]
                p[self.meter.index[u]] = (loc["x"], loc["y"], loc["z"])
        with self._lock:
            self.meter.observe(wall - self.t0, p)


class RealRun:
    """One real-mode run: its children, ports, clock and records."""

    def __init__(self, scn: Scenario, out: Path, seed: int, view: LiveView | None = None,
                 arducopter: ArduPilotSetup | None = None, sitl_options: list[str] | None = None,
                 gcs: tuple[str, int] | None = None) -> None:
        self.scn = scn
        # where every vehicle's UDP stream goes for a ground station; None: no stream (not built for ArduCopter runs)
        self.gcs = gcs if arducopter is None else None
        self.mf = scn.mission_file
        self.sitl_options = list(sitl_options or [])
        self.sitl_ready_s = check_sitl_options(self.sitl_options, len(self.mf.uavs))  # the slowest vehicle's readiness, s
        if arducopter is not None:
            self._refuse_sitl_only_events()
        self.out = out
        self.seed = seed
        self.uavs = [u.id for u in self.mf.uavs]
        self.sysids = sysid_map(self.uavs)
        self.ports = Ports.allocate(self.uavs)
        self.sup = Supervisor()
        self.agents: dict[int, Child] = {}
        self.t0: float | None = None
        self.rec = Record()
        self.view = view
        self.last_status: dict[int, dict | None] = {}
        self.radio: dict | None = None
        self.ended = False
        self.separation = SeparationMeter(self.uavs, self.mf.protocol.layer_separation_m)
        self.sampler: SeparationSampler | None = None
        self.control: LauncherControl | None = None
        self.frozen: set[int] = set()  # agents stopped with SIGSTOP
        self.crashed: set[int] = set()  # agents killed, maybe to be started again
        self.restarts: list[tuple[float, int]] = []  # (scenario s, uav)
        self.rtl_pending: set[int] = set()  # restarted after the end: still to be sent home
        self.awaiting_start: dict[int, float] = {}  # agents started mid-run (scenario s), until their first status
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((HOST, 0))
        self.swarm_key, self.vehicle_key = out / "swarm.key", out / "vehicle.key"
        self.keys: Any = None  # the run's SwarmKeys, made at start
        self.fleet: ArduCopterFleet | None = None
        if arducopter is not None:
            homes = [(u.home[0], u.home[1]) for u in self.mf.uavs]
            o = self.mf.origin
            self.fleet = ArduCopterFleet(arducopter, [self.sysids[u] for u in self.uavs], homes,
                                         Origin(o.lat, o.lon, o.alt), out, self.ports.taken)
        self.clock_offsets: dict[int, float] = {}  # per UAV: its agent's GPS clock minus the wall clock, s

    def _refuse_sitl_only_events(self) -> None:
        """A vehicle-link fault, a battery charge and a GPS degradation are carried out by
        uav-sitl's control; ArduCopter SITL has no such control (an ``rc-mode`` it has: the tap
        sets the mode, ArduCopterFleet.set_mode)."""
        for e in self.scn.events:
            if isinstance(e, VehicleLinkEvent | BatteryEvent | GpsDegradeEvent):
                raise LaunchError(f"{self.scn.path}: event {e.action!r} at {e.at_s} s needs uav-sitl's control "
                                  f"(not available with --autopilot arducopter)")

    # -- start-up ----------------------------------------------------------------------
    def start(self) -> None:
        """sitl (booted), medium (answering), then every agent not inserted later; starts the clock."""
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "tlogs").mkdir(exist_ok=True)
        (self.out / "faults.jsonl").unlink(missing_ok=True)
        for uav in self.uavs:  # an agent appends to its log (a restart keeps its history); a new run starts afresh
            (self.out / f"agent-{uav}.log").unlink(missing_ok=True)
        self._make_keys()
        if self.fleet is not None:
            self._start_fleet()
        else:
            self._retry(self._start_sitl, lambda: self.ports.move_sitl(len(self.uavs)))
        self._retry(self._start_medium, self.ports.move_medium)
        self._start_control()
        self._write_control()
        self._announce_gcs()
        for u in self.uavs:
            if u not in self.scn.inserted:
                self.start_agent(u)
        arm_timeout = (ARDUCOPTER_ARM_TIMEOUT_S if self.fleet is not None
                       else START_TIMEOUT_S + self.sitl_ready_s + AGENT_START_S * len(self.agents))
        self._wait("every agent's vehicle armed", self._all_armed, list(self.agents.values()) + self._fleet_children(),
                   arm_timeout)
        self.t0 = time.time()
        self.sampler = SeparationSampler(self.sitl_status, self.sysids, self.separation, self.t0)
        self.sampler.start()

    def _start_fleet(self) -> None:
        """One ArduCopter SITL per UAV, all started and tapped at once; waited for until each is heard.

        An instance that exits at start-up (a port bound meanwhile by another process: the
        firmware exits on a failed bind) takes the whole fleet to new ports, at most
        START_ATTEMPTS times: the vehicles must boot together.
        """
        fleet = self.fleet
        assert fleet is not None
        for attempt in range(START_ATTEMPTS):
            fleet.start(self.sup)
            try:
                self._wait("every ArduCopter SITL heard", fleet.ready, fleet.children)
                return
            except _ExitedEarly:
                if attempt == START_ATTEMPTS - 1:
                    raise
                fleet.abandon(self.sup)
                fleet.move_ports()

    def _fleet_children(self) -> list[Child]:
        return self.fleet.children if self.fleet is not None else []

    def _all_armed(self) -> bool:
        """Scenario time 0 is when the swarm takes off, as in the virtual swarm (not process start-up)."""
        st = self.sitl_status()
        if st is None:
            return False
        by_sysid = {v["sysid"]: v for v in st["vehicles"]}
        return all(by_sysid[self.sysids[u]]["armed"] for u in self.agents)

    def _retry(self, start, move) -> None:
        """Start a child; if it dies at start-up (a port taken meanwhile), move its ports and retry."""
        for attempt in range(START_ATTEMPTS):
            try:
                return start()
            except _ExitedEarly:
                if attempt == START_ATTEMPTS - 1:
                    raise
                self.sup.children[-1].expected_exit = True
                move()

    def _write_control(self) -> None:
        """control.json: where uav-fault finds this run's control interfaces."""
        p = self.ports
        info: dict[str, Any] = {
            "medium": {"control": [HOST, p.medium_control], "listen": [HOST, p.medium_listen]},
            "sitl": {"control": [HOST, p.sitl_control], "base_port": p.sitl_base},
            "uavs": self.uavs,
            "sysids": {str(u): s for u, s in self.sysids.items()},
            "agents": {str(u): {"heartbeat": [HOST, p.heartbeat[u]], "status": [HOST, p.status[u]]} for u in self.uavs},
            "launcher": {"control": [HOST, p.launcher_control]},
            "launcher_pid": os.getpid(),
            "gcs": None if self.gcs is None else {"udp": list(self.gcs), "vehicle_key": str(self.vehicle_key)},
        }
        if self.fleet is not None:  # no uav-sitl: the vehicles are ArduCopter SITL processes
            del info["sitl"]
            info["arducopter"] = {"binary": str(self.fleet.setup.binary), "serial0_base_port": self.fleet.base,
                                  "agent_ports": [self.fleet.agent_port(i) for i in range(len(self.uavs))]}
        (self.out / "control.json").write_text(json.dumps(info, indent=2) + "\n")

    def _announce_gcs(self) -> None:
        """Tell the user where a ground station sees the swarm, and how to connect one."""
        if self.gcs is None:
            return
        host, port = self.gcs
        ids = ",".join(str(self.sysids[u]) for u in self.uavs)
        self._log(f"MAVLink for a ground station: UDP {host}:{port}, system IDs {ids} (QGroundControl listens there; "
                  f"mavproxy.py --master=udpin:{host}:{port}); commands need signing with {self.vehicle_key}")

    def _start_control(self) -> None:
        """The launcher's control socket (uav-fault freeze/thaw/crash); another port if ours was taken meanwhile."""
        try:
            self.control = LauncherControl(HOST, self.ports.launcher_control, self.keys.accepted)
        except OSError:
            self.control = LauncherControl(HOST, 0, self.keys.accepted)
            self.ports.launcher_control = int(self.control.address[1])
        self.control.start()

    def _start_sitl(self) -> None:
        o = self.mf.origin
        homes = ";".join(f"{u.home[0]},{u.home[1]}" for u in self.mf.uavs)
        argv = [_bin("uav-sitl"), "--ids", ",".join(str(self.sysids[u]) for u in self.uavs), f"--homes={homes}",
                f"--origin={o.lat},{o.lon},{o.alt}", "--base-port", str(self.ports.sitl_base),
                "--control", f"{HOST}:{self.ports.sitl_control}", "--tlog-dir", str(self.out / "tlogs"),
                "--boot-delay", str(BOOT_DELAY_S), "--seed", str(self.seed),
                *(["--gcs", f"{self.gcs[0]}:{self.gcs[1]}"] if self.gcs else ["--no-udp"]),
                "--signing-key", str(self.vehicle_key), "--control-key", str(self.swarm_key)]
        argv += [f"--param={name}={value}" for name, value in SITL_PARAMS.items()]
        argv += self.sitl_options
        child = self.sup.spawn("uav-sitl", argv, self.out / "sitl.log")
        self._wait("uav-sitl ready", lambda: self._sitl_ready(), [child], START_TIMEOUT_S + self.sitl_ready_s)

    def _sitl_ready(self) -> bool:
        """Our sitl (its TCP ports, not another run's on a contested control port) has booted."""
        st = self.sitl_status()
        if st is None:
            return False
        ports = [v.get("tcp_port") for v in st["vehicles"]]
        mine = [self.ports.sitl_base + 10 * i for i in range(len(self.uavs))]
        return ports == mine and all(v.get("ready") for v in st["vehicles"])

    def _medium_ready(self) -> bool:
        """Our medium answers: its UAV list and heartbeat port are this run's."""
        st = self.medium({"op": "status"})
        return st is not None and st.get("uavs") == self.uavs and st.get("listen") == [HOST, self.ports.medium_listen]

    def _start_medium(self) -> None:
        r = self.scn.radio
        argv = [sys.executable, "-m", "launcher.medium", "--listen", f"{HOST}:{self.ports.medium_listen}",
                "--control", f"{HOST}:{self.ports.medium_control}", "--latency", str(r.latency_s),
                "--jitter", str(r.jitter_s), "--loss", str(r.loss), "--seed", str(self.seed),
                "--stats-file", str(self.out / "medium.json"), "--control-key", str(self.swarm_key)]
        if r.air(self.uavs, self.seed) is not None:  # range, bursts, capacity: the sitl's positions decide
            argv += ["--scenario", str(self.out / "scenario.toml"), "--sitl-control", f"{HOST}:{self.ports.sitl_control}"]
        for u in self.uavs:
            argv += ["--agent", f"{u}={HOST}:{self.ports.heartbeat[u]}"]
        child = self.sup.spawn("medium", argv, self.out / "medium.log")
        self._wait("medium answering", self._medium_ready, [child])

    def start_agent(self, uav: int) -> None:
        i = self.uavs.index(uav)
        port = self.fleet.agent_port(i) if self.fleet is not None else self.ports.sitl_base + 10 * i
        argv = [_bin("uav-agent"), "--id", str(uav), "--mavlink", f"tcp:{HOST}:{port}",
                "--mission", str(self.out / "scenario.toml"), "--peers", f"{HOST}:{self.ports.medium_listen}",
                "--bind", f"{HOST}:{self.ports.heartbeat[uav]}", "--status", f"{HOST}:{self.ports.status[uav]}",
                "--log-format", "json", "--log-file", str(self.out / f"agent-{uav}.log"),
                "--key-file", str(self.swarm_key)]
        if self.fleet is None:  # ArduCopter SITL is not set up for MAVLink signing (docs/ardupilot.md)
            argv += ["--vehicle-key-file", str(self.vehicle_key)]
        self.agents[uav] = self.sup.spawn(f"uav-agent {uav}", argv, self.out / f"agent-{uav}.stderr")
        if self.t0 is not None:
            self.awaiting_start[uav] = self.now()

    def _wait(self, what: str, pred, children: list[Child], timeout_s: float = START_TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout_s
        while not pred():
            for c in children:
                if c.proc.poll() is not None:
                    raise _ExitedEarly(f"{c.name} exited with code {c.proc.returncode} before {what} (see {self.out})")
            if time.monotonic() > deadline:
                raise LaunchError(f"{what}: not reached within {timeout_s:.0f} s (see {self.out})")
            time.sleep(0.1)

    # -- control interfaces -------------------------------------------------------------
    def sitl_status(self) -> dict | None:
        """Every vehicle's state: uav-sitl's control status, or the ArduCopter fleet's in the same shape."""
        if self.fleet is not None:
            return self.fleet.status()
        return _request(self.ports.sitl_control, {"op": "status"})

    def medium(self, req: dict) -> dict | None:
        return _request(self.ports.medium_control, req)

    def agent_statuses(self) -> dict[int, dict | None]:
        """One status request to every running agent, replies collected together (a frozen or
        dead agent is not asked: it cannot answer, and waiting for it would stall the clock)."""
        running = [u for u in self.agents if u not in self.frozen | self.crashed]
        for u in running:
            self._sock.sendto(b'{"op":"status"}', (HOST, self.ports.status[u]))
        out: dict[int, dict | None] = {u: None for u in running}
        deadline = time.monotonic() + STATUS_TIMEOUT_S
        while any(v is None for v in out.values()) and (left := deadline - time.monotonic()) > 0:
            self._sock.settimeout(left)
            try:
                data, _ = self._sock.recvfrom(65536)
            except (TimeoutError, OSError):
                break
            try:
                reply = json.loads(data)
            except json.JSONDecodeError:
                continue
            if reply.get("ok") and reply.get("uav") in out:
                out[reply["uav"]] = reply
        return out

    def _make_keys(self) -> None:
        """Keys on by default: a fresh swarm key and vehicle signing key per run (run dir, mode 0600)."""
        from agent.keys import generate_key_file, load_key_file

        for path in (self.swarm_key, self.vehicle_key):
            path.unlink(missing_ok=True)
            generate_key_file(path)
        self.keys = load_key_file(self.swarm_key)

    def rtl_request(self) -> bytes:
        """An rtl request for an agent's status socket, signed with the run's swarm key."""
        from agent.keys import signed_request

        return json.dumps(signed_request(self.keys, {"op": "rtl"})).encode()

    def command_rtl(self, uav: int) -> bool:
        """Ask an agent to return to launch (its status socket's ``rtl`` op); a few tries over UDP."""
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.settimeout(0.5)
            for _ in range(5):
                try:
                    s.sendto(self.rtl_request(), (HOST, self.ports.status[uav]))
                    if json.loads(s.recvfrom(65536)[0]).get("ok"):
                        return True
                except (OSError, json.JSONDecodeError):
                    pass
        return False

    # -- the scenario --------------------------------------------------------------------
    def now(self) -> float:
        assert self.t0 is not None
        return time.time() - self.t0

    def apply(self, e) -> None:
        """Carry out one scenario event and record it as the virtual swarm does."""
        t = self.now()
        if isinstance(e, EndEvent):
            self.ended = True
            for u in self.frozen:  # queued in its socket: it goes home once thawed
                self._sock.sendto(self.rtl_request(), (HOST, self.ports.status[u]))
            failed = [u for u in self.agents if u not in self.frozen | self.crashed and not self.command_rtl(u)]
            if failed:
                self._log(f"end: no reply to rtl from {failed}")
        elif isinstance(e, InsertEvent):
            if e.uav not in self.agents:
                self.start_agent(e.uav)
        elif isinstance(e, FreezeEvent | CrashEvent):
            restart = e.restart_after_s if isinstance(e, CrashEvent) else None
            self.companion(e.action, e.uav, restart)
        elif isinstance(e, RcModeEvent) and self.fleet is not None:
            error = self.fleet.set_mode(self.sysids[e.uav], CopterMode[e.mode])
            if error is not None:
                raise LaunchError(f"event {e.action} at {e.at_s} s failed: {error}")
        else:
            target, req = event_request(e, self.sysids)
            req = signed_now(self.keys, req)  # the medium's and the sitl's control need the swarm key's tag
            reply = self.medium(req) if target == "medium" else _request(self.ports.sitl_control, req)
            if reply is None or not reply.get("ok"):
                raise LaunchError(f"event {e.action} at {e.at_s} s failed: {reply and reply.get('error')}")
        rec = event_record(e)
        rec["t"] = round(t, 6)
        self.rec.events.append(rec)
        self._log(f"t={t:.1f}s {e.action} " + " ".join(f"{k}={v}" for k, v in rec.items() if k not in ("t", "kind", "action")))

    def companion(self, action: str, uav: int, restart_after_s: float | None = None) -> None:
        """A companion-computer fault on the agent process: SIGSTOP, SIGCONT, or SIGKILL and,
        after ``restart_after_s``, the same command line again. Its vehicle flies on under the
        sitl's autopilot (the last setpoint, then the GCS failsafe)."""
        child = self.agents.get(uav)
        if child is None or uav in self.crashed:
            raise ValueError(f"{action}: UAV {uav} has no running agent")
        if action == "freeze":
            self.sup.pause(child)
            self.frozen.add(uav)
        elif action == "thaw":
            self.sup.resume(child)
            self.frozen.discard(uav)
        elif action == "crash":
            self.sup.kill(child)
            self.frozen.discard(uav)
            self.crashed.add(uav)
            if restart_after_s is not None:
                self.restarts.append((self.now() + restart_after_s, uav))
                self.restarts.sort()
        else:
            raise ValueError(f"unknown companion fault {action!r}")

    def _restart_due(self) -> None:
        """Start the crashed agents whose delay has passed, and record it."""
        while self.restarts and self.restarts[0][0] <= self.now():
            uav = self.restarts.pop(0)[1]
            self.agents[uav] = self.sup.restart(self.agents[uav])
            self.awaiting_start[uav] = self.now()
            self.crashed.discard(uav)
            if self.ended:
                self.rtl_pending.add(uav)
            self.rec.events.append({"t": round(self.now(), 6), "kind": "fault", "action": "restart", "uav": uav})
            self._log(f"t={self.now():.1f}s restart uav={uav}")

    def _control_request(self, req: dict) -> dict:
        """One request of the launcher's control socket (see launcher.control), in the loop's thread."""
        op = req.get("op")
        if op == "ping":
            return {"ok": True}
        if op == "status":
            return {"ok": True, "uavs": self.uavs, "frozen": sorted(self.frozen), "crashed": sorted(self.crashed),
                    "pids": {str(u): c.pid for u, c in self.agents.items()},
                    "t": round(self.now(), 3) if self.t0 is not None else None, "control": self.control.gate.status() if self.control is not None else None}
        if op == "note":
            return self._note(req.get("event"))
        if op == "rc_mode":
            return self._rc_mode(req)
        if op not in ("freeze", "thaw", "crash"):
            raise ValueError(f"unknown op {op!r} (expected freeze, thaw, crash, rc_mode, note, status or ping)")
        uav = req.get("uav")
        if uav not in self.uavs:
            raise ValueError(f"unknown UAV {uav!r}")
        restart = req.get("restart_after_s")
        if restart is not None and (not isinstance(restart, int | float) or not 0 <= restart <= 3600):
            raise ValueError("restart_after_s must be a number of seconds in [0, 3600]")
        self.companion(op, uav, restart)
        t = self.now()
        self._log(f"t={t:.1f}s {op} uav={uav} (uav-fault)")
        return {"ok": True, "t": round(t, 3), "frozen": sorted(self.frozen), "crashed": sorted(self.crashed)}

    def _rc_mode(self, req: dict) -> dict:
        """``uav-fault rc-mode`` on a run of ArduCopter SITL: the tap sets the mode, as for the scenario's event."""
        if self.fleet is None:
            raise ValueError("rc_mode: this run flies uav-sitl; its control carries the switch")
        uav, mode = req.get("uav"), req.get("mode")
        if uav not in self.uavs:
            raise ValueError(f"unknown UAV {uav!r}")
        if mode not in RC_MODES:
            raise ValueError(f"rc_mode: mode {mode!r} (expected one of {', '.join(RC_MODES)})")
        error = self.fleet.set_mode(self.sysids[uav], CopterMode[mode])
        if error is not None:
            raise ValueError(f"rc_mode: {error}")
        t = self.now()
        self._log(f"t={t:.1f}s rc-mode uav={uav} mode={mode} (uav-fault)")
        return {"ok": True, "t": round(t, 3), "mode": mode}

    def _note(self, event: Any) -> dict:
        """A fault uav-fault made on the medium or the sitl: an event line like the scenario's
        (the record itself comes from faults.jsonl with --run, as before)."""
        if not isinstance(event, dict) or not isinstance(event.get("action"), str):
            raise ValueError("note: expected an event with an action")
        t = self.now() if self.t0 is not None else 0.0
        fields = " ".join(f"{k}={v}" for k, v in event.items() if k not in ("t", "kind", "action") and v is not None)
        self._log(f"t={t:.1f}s {event['action']} {fields} (uav-fault)".replace("  ", " "))
        return {"ok": True, "t": round(t, 3)}

    def housekeeping(self) -> None:
        """What the loop does every pass besides events: control requests, restarts, pending RTLs."""
        if self.control is not None:
            self.control.serve(self._control_request)
        self._restart_due()

    def sample(self) -> dict | None:
        """One telemetry row per running UAV at the sitl's instant, and the live view; the sitl's status."""
        st = self.sitl_status()
        agents = self.agent_statuses()
        radio = self.medium({"op": "status"})
        self.radio = radio.get("radio") if radio else self.radio
        for u, s in agents.items():
            if s is not None:
                self.last_status[u] = s
                if u in self.rtl_pending and self.command_rtl(u):
                    self.rtl_pending.discard(u)
                if u in self.awaiting_start:  # the target the new core started with, for the summary
                    self.rec.events.append({"t": round(self.awaiting_start.pop(u), 6), "kind": "agent_started", "uav": u,
                                            "target": s.get("target")})
        if st is not None:
            wall = time.time()
            if self.fleet is None:
                self.rec.clock_offsets.append(round(st["time_unix_us"] / 1e6 - wall, 4))
            t = round(wall - (self.t0 or 0.0), 3)
            by_sysid = {v["sysid"]: v for v in st["vehicles"]}
            for u in self.uavs:
                v = by_sysid.get(self.sysids[u])
                if u in self.agents and v is not None:
                    self.rec.telemetry.append(_row(t, u, v, self.last_status.get(u)))
        if self.view is not None:
            shown = {u: agents.get(u) for u in self.agents}
            self.view.update(self.now(), self.uavs, shown, self.radio)
        return st

    def run(self) -> None:
        """The scenario clock: events at their times, telemetry every second, crash checks.

        The run ends at ``duration_s``, or earlier once an ``end`` event has been carried out,
        no event is left and every vehicle has landed and disarmed: nothing can happen after
        that, and the summary reads the same.
        """
        events = list(self.scn.events)
        duration = self.mf.duration_s
        next_tel = 0.0
        while (t := self.now()) < duration:
            self.sup.check()
            self.housekeeping()
            while events and events[0].at_s <= t:
                self.apply(events.pop(0))
            if t >= next_tel:
                st = self.sample()
                next_tel += TELEMETRY_PERIOD_S
                if self.ended and not events and st is not None and self._all_down(st):
                    self._log(f"all vehicles landed at t={self.now():.1f}s: nothing is left to happen, the run ends")
                    return
            nxt = min([next_tel, duration] + ([events[0].at_s] if events else []))
            time.sleep(max(0.0, min(0.1, nxt - self.now())))
        for e in events:  # events at exactly the duration
            self.apply(e)
        if self.ended:
            self._wait_landed(next_tel)

    def _wait_landed(self, next_tel: float) -> None:
        """After ``end``: keep recording until every flying vehicle is down, within LAND_WAIT_S."""
        deadline = time.monotonic() + LAND_WAIT_S
        while time.monotonic() < deadline:
            self.sup.check()
            self.housekeeping()
            st = self.sitl_status()
            if st is not None and self._all_down(st):
                self.sample()
                self._log(f"all vehicles landed at t={self.now():.1f}s")
                return
            if self.now() >= next_tel:
                self.sample()
                next_tel += TELEMETRY_PERIOD_S
            time.sleep(0.2)
        self._log(f"not every vehicle landed within {LAND_WAIT_S:.0f} s after the scenario")

    def _all_down(self, st: dict) -> bool:
        by_sysid = {v["sysid"]: v for v in st["vehicles"]}
        return all(by_sysid[self.sysids[u]]["landed"] and not by_sysid[self.sysids[u]]["armed"] for u in self.agents)

    def stop(self) -> None:
        """Stop every child; a second Ctrl-C must not cut the (bounded) clean-up short."""
        old = {sig: signal.signal(sig, signal.SIG_IGN) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            if self.sampler is not None:
                self.sampler.stop()
            if self.fleet is not None:
                self.fleet.stop()
            if self.control is not None:
                self.control.close()
            self.sup.stop_all()
            self._sock.close()
        finally:
            for sig, handler in old.items():
                signal.signal(sig, handler)

    # -- results ----------------------------------------------------------------------
    def agent_events(self) -> list[dict]:
        """The agents' protocol events from their structured logs, in scenario seconds."""
        out = []
        for u in self.agents:
            path = self.out / f"agent-{u}.log"
            if path.exists():
                events, offset = parse_agent_log(path, self.t0 or 0.0)
                out += events
                if offset is not None:
                    self.clock_offsets[u] = offset
        return out

    def _log(self, text: str) -> None:
        if self.view is not None:
            self.view.log(text)


def _row(t: float, uav: int, v: dict, st: dict | None) -> TelemetryRow:
    loc, vel = v["local"], v["velocity"]
    mode = st["mode"] if st else "GROUND"
    target = st.get("target") if st else None
    return TelemetryRow(t, uav, loc["x"], loc["y"], loc["z"], vel["vx"], vel["vy"], vel["vz"], mode, -1 if target is None else int(target))


LOG_ONLY_KEYS = ("event", "level", "ts", "src")


# uav-sitl options the launcher sets itself: --sitl-options may not change them
LAUNCHER_SITL_OPTIONS = ("--ids", "--homes", "--origin", "--base-port", "--control", "--control-key", "--tlog-dir",
                         "--no-udp", "--signing-key", "--count", "--scenario", "--seed")


def check_sitl_options(options: list[str], count: int) -> float:
    """Extra uav-sitl options (``uav-launch --sitl-options``), checked by uav-sitl's own parser
    before anything starts, for ``count`` vehicles; returns the slowest vehicle's readiness (s) they ask for.

    Raises UsageError naming the option: one the launcher sets itself, or one uav-sitl refuses.
    """
    import argparse
    import contextlib
    import io

    from mavkit.errors import UsageError
    from sitl.cli import build_parser, config_from_args

    for opt in options:
        if opt.split("=", 1)[0] in LAUNCHER_SITL_OPTIONS:
            raise UsageError(f"--sitl-options: {opt.split('=', 1)[0]} is set by uav-launch itself")
    parser: argparse.ArgumentParser = build_parser()
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            ids = ",".join(str(i) for i in range(1, count + 1))
            homes = ";".join(f"{10 * i},0" for i in range(count))
            args = parser.parse_args(["--ids", ids, f"--homes={homes}", *options])
    except SystemExit:
        raise UsageError(f"--sitl-options {' '.join(options)!r}: {err.getvalue().strip().splitlines()[-1]}") from None
    try:
        config = config_from_args(args)
    except UsageError as exc:
        raise UsageError(f"--sitl-options: {exc}") from None
    return max(v.ready_s for v in config.vehicles)


def parse_agent_log(path: Path, t0: float) -> tuple[list[dict], float | None]:
    """Protocol events (``src == "protocol"``) of one agent log, ``t`` made scenario seconds,
    and the agent's clock offset (its GPS time minus the wall clock, s; None if unmeasured).

    The agent's ``t`` is its vehicle's GPS time, which need not be the wall clock: ArduCopter
    SITL's lags it by 1-2.5 s. Every line also has ``ts``, the wall clock it was written at,
    a few ms after the event; the median of ``t - ts`` over the log is the offset, and
    scenario time is ``t - offset - t0``. Each log gives its own offset: two vehicles'
    clocks may disagree by a second.
    """
    recs = []
    for line in path.read_text(errors="replace").splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(rec, dict) and rec.get("src") == "protocol" and isinstance(rec.get("t"), int | float):
            recs.append(rec)
    offset = _clock_offset(recs)
    out = []
    for rec in recs:
        ev = {k: v for k, v in rec.items() if k not in LOG_ONLY_KEYS}
        ev["t"] = round(float(rec["t"]) - (offset or 0.0) - t0, 6)
        out.append(ev)
    return out, offset


def _clock_offset(recs: list[dict]) -> float | None:
    """Median of GPS time minus wall-clock write time over the records that have both."""
    diffs = []
    for rec in recs:
        ts = rec.get("ts")
        if not isinstance(ts, str):
            continue
        try:
            wall = datetime.fromisoformat(ts).timestamp()
        except ValueError:
            continue
        diffs.append(float(rec["t"]) - wall)
    if not diffs:
        return None
    diffs.sort()
    return round(diffs[len(diffs) // 2], 4)


def _medium_bandwidth(out: Path) -> dict | None:
    """The medium's bandwidth figures from its final status (medium.json), if it wrote one."""
    try:
        return json.loads((out / "medium.json").read_text()).get("bandwidth")
    except (OSError, ValueError):
        return None


def live_faults(out: Path, t0: float) -> list[dict]:
    """Faults injected by ``uav-fault --run`` during the run (its faults.jsonl), in scenario seconds."""
    path = out / "faults.jsonl"
    if not path.exists():
        return []
    recs = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
            rec["t"] = round(rec.pop("unix") - t0, 6)
        except (json.JSONDecodeError, KeyError, TypeError):
            continue
        rec["source"] = "uav-fault"
        recs.append(rec)
    return recs


def _request(port: int, msg: dict) -> dict | None:
    try:
        return request_sync(HOST, port, msg, timeout=2.0)
    except (OSError, ValueError):
        return None


def _bin(name: str) -> str:
    """A console script next to this interpreter (the venv), else on PATH."""
    here = Path(sys.executable).parent / name
    return str(here) if here.exists() else (shutil.which(name) or name)


class _Terminated(Exception):
    pass


def _on_sigterm(signum, frame) -> None:
    raise _Terminated()


def run_real(scenario_path: Path, out: Path, seed: int | None, plots: bool = True,
             arducopter: ArduPilotSetup | None = None, sitl_options: list[str] | None = None,
             gcs: tuple[str, int] | None = None) -> dict:
    """Run the scenario with real processes; write the run directory and return its summary.

    ``arducopter``: fly ArduCopter SITL processes (one per UAV) instead of uav-sitl.
    ``sitl_options``: more uav-sitl options (its ArduCopter habits, GPS clock offsets).
    ``gcs``: the UDP address every vehicle's MAVLink stream goes to, for a ground station.
    """
    scn = load_scenario(scenario_path)
    seed = scn.mission_file.seed if seed is None else seed
    copy_scenario(scenario_path, out)
    old = signal.signal(signal.SIGTERM, _on_sigterm)
    wall0 = time.perf_counter()
    view = LiveView(scn.name, scn.mission_file.duration_s)
    try:
        run = RealRun(scn, out, seed, view, arducopter, sitl_options, gcs=gcs)
    except (LaunchError, ArduPilotError) as err:
        signal.signal(signal.SIGTERM, old)
        print(f"uav-launch: {err}", file=sys.stderr)
        raise SystemExit(1) from None
    interrupted = None
    try:
        with view:
            try:
                run.start()
                run.run()
            except (KeyboardInterrupt, _Terminated):
                interrupted = "interrupted"
            finally:
                run.stop()
    except (LaunchError, ChildCrashed) as err:
        _finish(run, scn, seed, wall0, plots=False)
        print(f"uav-launch: {err}", file=sys.stderr)
        raise SystemExit(1) from None
    finally:
        signal.signal(signal.SIGTERM, old)
    summary = _finish(run, scn, seed, wall0, plots=plots and interrupted is None)
    if interrupted:
        print(f"uav-launch: {interrupted}; partial run written to {out}", file=sys.stderr)
        raise SystemExit(130)
    return summary


def _finish(run: RealRun, scn: Scenario, seed: int, wall0: float, plots: bool) -> dict:
    """The run directory from what was recorded, also for a run cut short (then without plots)."""
    events = run.rec.events + run.agent_events() + live_faults(run.out, run.t0 or 0.0)
    events.sort(key=lambda e: e["t"])
    summary = summarize(scn, "real", seed, events, run.rec.telemetry, time.perf_counter() - wall0,
                        separation=run.separation, bandwidth=_medium_bandwidth(run.out))
    write_run(run.out, summary, events, run.rec.telemetry)
    offs = run.rec.clock_offsets
    info = {"t0_unix": run.t0, "wall_time_s": summary.get("wall_time_s"), "telemetry_rows": len(run.rec.telemetry),
            "sitl_clock_minus_wall_s": {"min": min(offs), "max": max(offs), "samples": offs} if offs else None,
            "agent_clock_minus_wall_s": {str(u): off for u, off in sorted(run.clock_offsets.items())},
            "autopilot": "arducopter" if run.fleet is not None else "uav-sitl"}
    if run.fleet is not None:
        info["arducopter_clock_minus_wall_s"] = run.fleet.clock_report()
        info["arducopter_taps"] = run.fleet.tap_report()
    (run.out / "run.json").write_text(json.dumps(info, indent=2) + "\n")
    if plots:
        from launcher.rundir import render_plots

        render_plots(run.out, scn)
    return summary
