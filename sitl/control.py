"""Control interface of ``uav-sitl``: JSON lines over TCP on loopback.

One request per line, one JSON reply line per request; a connection may carry many.
Requests::

    {"op": "status"}
    {"op": "fault", "uav": 514, "latency_s": 0.2, "loss": 0.3, "cut": true}
    {"op": "fault", "uav": 514, "restore": true}
    {"op": "param", "uav": 514, "name": "FS_GCS_ENABLE", "value": 1}
    {"op": "rc_mode", "uav": 514, "mode": "LOITER"}
    {"op": "battery", "uav": 514, "remaining_pct": 25}
    {"op": "gps", "uav": 514, "fix_type": 2, "eph_m": 8.0, "ekf_ok": false}   # fields optional

``rc_mode`` is a pilot's flight-mode switch on the RC transmitter: the vehicle enters the
mode by itself, as ArduCopter does on a switch change, whoever commands it over MAVLink.
``uav`` is the MAVLink system ID; a fault or param request without it applies to every
vehicle. With a swarm key (``uav-sitl --control-key FILE``), fault and param must carry a
tag made with it inside the replay window (``mavkit.control_auth``, the format of the
agents' control requests); refusals are counted under ``control`` in the status and
logged. Without a key the interface binds loopback only. Fault fields are optional and only those given change; ``restore`` clears
everything first. Every reply has ``ok``; failures carry ``error`` and never stop the
server. The clients at the bottom (``request``, ``request_sync``) are what the launcher
and the fault CLI use.
"""
from __future__ import annotations

import asyncio
import json
import logging
import math
import socket
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from mavkit.control_auth import ControlGate
from mavkit.errors import ControlError
from mavkit.net import connected_to_itself
from sitl.params import ParamError
from sitl.vehicle import MODES

if TYPE_CHECKING:
    from sitl.link import VehicleLink
    from sitl.server import Swarm

MAX_LINE = 64 * 1024
log = logging.getLogger("sitl.control")


def handle_request(swarm: Swarm, request: Any) -> dict[str, Any]:
    """Carry out one decoded request and return the reply (errors become ``ok: false``)."""
    try:
        if not isinstance(request, dict):
            raise ControlError("request must be a JSON object")
        op = request.get("op")
        if op == "status":
            return swarm.status()
        if op == "fault":
            return _fault(swarm, request)
        if op == "param":
            return _param(swarm, request)
        if op == "rc_mode":
            return _rc_mode(swarm, request)
        if op == "battery":
            return _battery(swarm, request)
        if op == "gps":
            return _gps(swarm, request)
        if op == "ping":
            return {"ok": True}
        raise ControlError(f"unknown op {op!r} (expected status, fault, param, rc_mode, battery, gps or ping)")
    except (ControlError, ParamError) as exc:
        return {"ok": False, "error": str(exc)}


def _targets(swarm: Swarm, request: dict[str, Any]) -> list[VehicleLink]:
    uav = request.get("uav")
    if uav is None:
        return list(swarm.links)
    if not isinstance(uav, int) or isinstance(uav, bool):
        raise ControlError("uav must be an integer MAVLink system ID")
    link = swarm.by_sysid(uav)
    if link is None:
        raise ControlError(f"no vehicle with system ID {uav}")
    return [link]


def _number(request: dict[str, Any], key: str, lo: float, hi: float) -> float | None:
    value = request.get(key)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ControlError(f"{key} must be a number")
    if not lo <= value <= hi:
        raise ControlError(f"{key} must be within [{lo}, {hi}]")
    return float(value)


def _fault(swarm: Swarm, request: dict[str, Any]) -> dict[str, Any]:
    links = _targets(swarm, request)
    latency = _number(request, "latency_s", 0.0, 60.0)
    loss = _number(request, "loss", 0.0, 1.0)
    cut, restore = request.get("cut"), request.get("restore", False)
    if cut is not None and not isinstance(cut, bool):
        raise ControlError("cut must be true or false")
    if not isinstance(restore, bool):
        raise ControlError("restore must be true or false")
    faults = {}
    for link in links:
        faults[link.vehicle.sysid] = link.set_faults(latency, loss, cut, restore).to_dict()
    return {"ok": True, "faults": {str(k): v for k, v in faults.items()}}


def _param(swarm: Swarm, request: dict[str, Any]) -> dict[str, Any]:
    links = _targets(swarm, request)
    name, value = request.get("name"), _number(request, "value", -1e9, 1e9)
    if not isinstance(name, str) or value is None:
        raise ControlError("param needs a name and a numeric value")
    stored = {}
    for link in links:
        stored[str(link.vehicle.sysid)] = link.vehicle.params.set(name, value)
        link.vehicle.emit(link.vehicle.msg_param(name.upper()))  # tell clients, as PARAM_SET would
        link.flush()
    return {"ok": True, "values": stored}


def _rc_mode(swarm: Swarm, request: dict[str, Any]) -> dict[str, Any]:
    """The pilot's mode switch: the named vehicle (or every one) enters ``mode`` at once."""
    links = _targets(swarm, request)
    mode = request.get("mode")
    if not isinstance(mode, str) or mode.upper() not in MODES:
        raise ControlError(f"rc_mode: mode {mode!r} (expected one of {', '.join(sorted(MODES))})")
    for link in links:
        link.vehicle.set_mode(mode.upper())
        link.flush()
    return {"ok": True, "modes": {str(link.vehicle.sysid): link.vehicle.mode for link in links}}


def _battery(swarm: Swarm, request: dict[str, Any]) -> dict[str, Any]:
    """The charge left, in percent of BATT_CAPACITY: drains on from there, and may start the failsafe."""
    links = _targets(swarm, request)
    pct = _number(request, "remaining_pct", 0.0, 100.0)
    if pct is None:
        raise ControlError("battery needs remaining_pct")
    for link in links:
        link.vehicle.battery.set_remaining(pct, link.vehicle.params["BATT_CAPACITY"])
    return {"ok": True, "remaining_pct": {str(link.vehicle.sysid): pct for link in links}}


def _gps(swarm: Swarm, request: dict[str, Any]) -> dict[str, Any]:
    """Degrade (or restore) the GPS: fix type (0-6), horizontal accuracy in metres, the EKF's position."""
    links = _targets(swarm, request)
    fix = _number(request, "fix_type", 0, 6)
    eph = _number(request, "eph_m", 0.0, 650.0)
    ekf_ok = request.get("ekf_ok")
    if ekf_ok is not None and not isinstance(ekf_ok, bool):
        raise ControlError("ekf_ok must be true or false")
    if fix is None and eph is None and ekf_ok is None:
        raise ControlError("gps needs fix_type, eph_m or ekf_ok")
    for link in links:
        link.vehicle.set_gps(None if fix is None else int(fix), eph, ekf_ok)
    return {"ok": True, "gps": {str(link.vehicle.sysid): link.vehicle.status()["gps"] for link in links}}


async def serve(swarm: Swarm, host: str, port: int, gate: ControlGate | None = None) -> asyncio.Server:
    """Start the control server; raises OSError when the port is taken."""
    return await serve_json_lines(lambda request: handle_request(swarm, request), host, port, gate)


def gated(handle: Callable[[Any], dict[str, Any]], gate: ControlGate | None) -> Callable[[Any], dict[str, Any]]:
    """``handle`` behind the gate: a state-changing request without a good, fresh tag is
    refused (and logged) before it reaches the handler; a status reply shows the counts."""
    if gate is None:
        return handle

    def checked(request: Any) -> dict[str, Any]:
        if isinstance(request, dict):
            reason = gate.refusal(request)
            if reason is not None:
                log.warning("control request refused: op %r, %s", request.get("op"), reason)
                return {"ok": False, "error": f"refused: {reason} (state-changing requests need the swarm key's tag)"}
        reply = handle(request)
        if isinstance(request, dict) and request.get("op") == "status" and isinstance(reply, dict):
            reply["control"] = gate.status()
        return reply

    return checked


async def serve_json_lines(handle: Callable[[Any], dict[str, Any]], host: str, port: int,
                           gate: ControlGate | None = None) -> asyncio.Server:
    """A TCP server answering each JSON line with ``handle(request)`` as one JSON line.

    A line that is not JSON gets an error reply; an over-long line or a broken connection
    ends that client only. With a ``gate``, state-changing requests need a tag (``gated``).
    Raises OSError when the port is taken.
    """
    handle = gated(handle, gate)

    async def client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while line := await reader.readline():
                try:
                    reply = handle(json.loads(line))
                except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                    reply = {"ok": False, "error": f"invalid JSON: {exc}"}
                writer.write(json.dumps(reply).encode() + b"\n")
                await writer.drain()
        except (ConnectionError, asyncio.LimitOverrunError, ValueError):
            pass
        finally:
            writer.close()

    return await asyncio.start_server(client, host, port, limit=MAX_LINE, reuse_address=True)


async def request(host: str, port: int, msg: dict[str, Any], timeout: float = 5.0) -> dict[str, Any]:
    """Send one request to a running ``uav-sitl`` and return its reply."""
    reader, writer = await asyncio.wait_for(asyncio.open_connection(host, port, limit=16 * MAX_LINE), timeout)
    if connected_to_itself(writer.get_extra_info("socket")):
        writer.close()
        raise ConnectionRefusedError(f"{host}:{port}: no control server (the connection reached itself)")
    try:
        writer.write(json.dumps(msg).encode() + b"\n")
        await writer.drain()
        line = await asyncio.wait_for(reader.readline(), timeout)
    finally:
        writer.close()
    if not line:
        raise ConnectionError("control server closed the connection without a reply")
    return json.loads(line)


def request_sync(host: str, port: int, msg: dict[str, Any], timeout: float = 5.0) -> dict[str, Any]:
    """Blocking ``request`` for scripts and tests that have no event loop."""
    with socket.create_connection((host, port), timeout=timeout) as sock:
        if connected_to_itself(sock):
            raise ConnectionRefusedError(f"{host}:{port}: no control server (the connection reached itself)")
        sock.sendall(json.dumps(msg).encode() + b"\n")
        data = b""
        while not data.endswith(b"\n"):
            chunk = sock.recv(65536)
            if not chunk:
                raise ConnectionError("control server closed the connection without a reply")
            data += chunk
    return json.loads(data)
