"""uav-sitl: serve N simulated ArduCopter vehicles over MAVLink.

Exit codes: 0 after a clean stop (Ctrl-C or SIGTERM), 2 for bad arguments or a port
that cannot be opened.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import logging
import signal
import sys
import tomllib
from pathlib import Path
from typing import Any

from mavkit.control_auth import ControlGate, is_loopback
from mavkit.errors import UsageError
from mavkit.geo import Origin
from mavkit.sysids import sysid_map
from sitl import control
from sitl.params import ParamError, parse_param_assignment
from sitl.server import ServerConfig, Swarm
from sitl.vehicle import VehicleConfig

log = logging.getLogger("sitl")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="uav-sitl", description=__doc__.splitlines()[0])
    p.add_argument("--count", type=int, help="number of vehicles (default: from --ids, --homes or 1)")
    p.add_argument("--ids", help="MAVLink system IDs, comma-separated (default 1..N)")
    p.add_argument("--homes", help='start positions, local ENU metres "x,y;x,y;..." (default a row 10 m apart)')
    p.add_argument("--scenario", type=Path,
                   help="a scenario TOML file (configs/*.toml: its origin and [[uavs]] homes; UAV IDs beyond 255 "
                        'fly system IDs 1..N in order), or JSON {"origin": [lat, lon, alt], "vehicles": '
                        '[{"id": 14, "home": [x, y]}, ...]}')
    p.add_argument("--origin", help="LAT,LON,ALT of the local frame origin (default 1.2966,103.7764,0)")
    p.add_argument("--rate", type=float, default=50.0, help="physics steps per simulated second (default 50)")
    p.add_argument("--speedup", type=float, default=1.0, help="simulation time per wall second (default 1)")
    p.add_argument("--bind", default="127.0.0.1", help="host the TCP servers listen on (default 127.0.0.1)")
    p.add_argument("--base-port", type=int, default=5760, help="TCP port of vehicle 0; vehicle i adds 10*i (default 5760)")
    p.add_argument("--out-host", default="127.0.0.1", help="where the UDP streams go (default 127.0.0.1)")
    p.add_argument("--out-base-port", type=int, default=14550, help="UDP port of vehicle 0; vehicle i adds 10*i (default 14550)")
    p.add_argument("--no-udp", action="store_true", help="serve TCP only")
    p.add_argument("--gcs", metavar="HOST:PORT",
                   help="every vehicle's UDP stream to this one address, where a ground station listens "
                        "(QGroundControl and MAVProxy: 127.0.0.1:14550), instead of --out-base-port + 10*i; "
                        "each vehicle sends from its own port and answers whoever writes to it")
    p.add_argument("--control", default="127.0.0.1:5750",
                   help='control interface HOST:PORT, or "off" (default 127.0.0.1:5750); a non-loopback HOST needs --control-key')
    p.add_argument("--control-key", type=Path, metavar="FILE",
                   help="swarm key file: fault and param requests must be signed with it (mavkit.control_auth)")
    p.add_argument("--tlog-dir", type=Path, help="write DIR/vehicle-<sysid>.tlog")
    p.add_argument("--boot-delay", type=float, default=3.0, help="seconds until GPS fix and EKF ready (default 3)")
    p.add_argument("--ready-after-s", type=float, metavar="S",
                   help="seconds until the EKF uses GPS and the vehicle arms (default: the boot delay; "
                        "ArduCopter SITL takes about 40)")
    p.add_argument("--gps-offset", metavar="S[,S...]",
                   help="each vehicle's GPS clock against the process's, seconds: one value, or one per vehicle")
    p.add_argument("--gps-whole-second", action="store_true",
                   help="GPS time is the start time truncated to the second plus simulated time, as ArduPilot SITL")
    p.add_argument("--mode-heartbeat", action="store_true",
                   help="a HEARTBEAT at once on every mode change, as ArduCopter sends")
    p.add_argument("--position-before-fix", action="store_true",
                   help="report the true lat/lon before the GPS fix (ArduCopter sends 0, 0; default)")
    p.add_argument("--boot-banner", action="store_true", help="ArduPilot SITL's boot text on a TCP client's link")
    p.add_argument("--timesync", action="store_true", help="send TIMESYNC requests every 10 s, as ArduCopter")
    p.add_argument("--unsolicited-params", action="store_true",
                   help="send PARAM_VALUE unasked (STAT_RUNTIME every 30 s), as ArduCopter")
    p.add_argument("--arducopter-like", action="store_true",
                   help="all of ArduCopter SITL's habits: --ready-after-s 40 (unless given), --gps-whole-second, "
                        "--mode-heartbeat, --boot-banner, --timesync, --unsolicited-params")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="parameter default for every vehicle, repeatable (e.g. FS_GCS_ENABLE=1)")
    p.add_argument("--seed", type=int, help="seed of the loss-fault randomness")
    p.add_argument("--signing-key", type=Path, metavar="FILE",
                   help="MAVLink 2 signing key file: sign telemetry, refuse unsigned or badly signed commands")
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return p


def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError as exc:
        raise UsageError(f"{what}: {text!r} is not {n} comma-separated numbers") from exc
    if len(values) != n:
        raise UsageError(f"{what}: expected {n} comma-separated numbers, got {text!r}")
    return values


def _parse_ids(text: str) -> list[int]:
    try:
        ids = [int(v) for v in text.split(",") if v.strip()]
    except ValueError as exc:
        raise UsageError(f"--ids: {text!r} is not a comma-separated list of integers") from exc
    if not ids or any(not 1 <= i <= 255 for i in ids) or len(set(ids)) != len(ids):
        raise UsageError("--ids: system IDs must be distinct integers in 1..255")
    return ids


def _parse_homes(text: str) -> list[tuple[float, float]]:
    return [_floats(part, 2, "--homes") for part in text.split(";") if part.strip()]  # type: ignore[misc]


def _load_scenario(path: Path) -> tuple[Origin | None, list[int], list[tuple[float, float]]]:
    """Origin, system IDs and homes from a scenario file: TOML (the launcher's) or JSON."""
    try:
        text = path.read_text(encoding="utf-8")
        if path.suffix.lower() != ".json":
            try:
                return _scenario_toml(tomllib.loads(text), path.parent)
            except tomllib.TOMLDecodeError as exc:
                if path.suffix.lower() == ".toml":
                    raise UsageError(f"--scenario {path}: not valid TOML: {exc}") from None
        data = json.loads(text)
        origin = Origin(*map(float, data["origin"])) if "origin" in data else None
        vehicles = data.get("vehicles", [])
        ids = [int(v["id"]) for v in vehicles]
        homes = [(float(v["home"][0]), float(v["home"][1])) for v in vehicles]
    except (OSError, ValueError, KeyError, TypeError, IndexError) as exc:
        raise UsageError(f"--scenario {path}: {exc}") from exc
    return origin, ids, homes


def _scenario_toml(data: dict[str, Any], base: Path) -> tuple[Origin | None, list[int], list[tuple[float, float]]]:
    """What the sitl needs of a scenario TOML: its [origin] (else the planned home of the
    QGroundControl plan it names, as the agents take it) and each [[uavs]] entry's home, the
    UAV IDs made system IDs by the launcher's rule (mavkit.sysids)."""
    o = data.get("origin") or _plan_home(data.get("plan"), base)
    default = Origin()
    origin = None if o is None else Origin(float(o.get("lat", default.lat)), float(o.get("lon", default.lon)),
                                           float(o.get("alt", default.alt)))
    uavs = data.get("uavs")
    if not isinstance(uavs, list) or not uavs:
        raise ValueError("field 'uavs': a scenario TOML needs [[uavs]] entries with id and home")
    frame = origin or default
    homes = [_toml_home(u, i, frame) for i, u in enumerate(uavs)]
    sysids = sysid_map([int(u["id"]) for u in uavs])
    return origin, [sysids[int(u["id"])] for u in uavs], homes


def _plan_home(plan: Any, base: Path) -> dict[str, float] | None:
    """The planned home position of a [plan] table's file, as {lat, lon, alt}: a QGroundControl
    .plan's plannedHomePosition, or line 0 of Mission Planner's .waypoints (QGC WPL 110)."""
    if not isinstance(plan, dict) or "file" not in plan:
        return None
    path = Path(str(plan["file"]))
    text = (path if path.is_absolute() else base / path).read_text(encoding="utf-8")
    if text.startswith("QGC WPL"):
        row = next(r.split() for r in text.splitlines()[1:] if r.split() and r.split()[0] == "0")
        home = [float(v) for v in row[8:11]]
    else:
        home = json.loads(text)["mission"]["plannedHomePosition"]
    return {"lat": float(home[0]), "lon": float(home[1]), "alt": float(home[2]) if len(home) > 2 else 0.0}


def _toml_home(u: dict[str, Any], i: int, origin: Origin) -> tuple[float, float]:
    if "home" in u:
        return float(u["home"][0]), float(u["home"][1])
    if "home_latlon" in u:
        x, y, _ = origin.to_local(float(u["home_latlon"][0]), float(u["home_latlon"][1]), origin.alt)
        return round(x, 3), round(y, 3)  # to the millimetre, as the agents' mission file reads it
    raise KeyError(f"uavs.{i}.home")


def config_from_args(args: argparse.Namespace) -> ServerConfig:
    """Turn the command line into a server configuration, or raise UsageError."""
    origin = Origin()
    ids: list[int] = []
    homes: list[tuple[float, float]] = []
    if args.scenario:
        scenario_origin, ids, homes = _load_scenario(args.scenario)
        origin = scenario_origin or origin
    if args.origin:
        origin = Origin(*_floats(args.origin, 3, "--origin"))
    if args.ids:
        ids = _parse_ids(args.ids)
    if args.homes:
        homes = _parse_homes(args.homes)
    count = args.count or len(ids) or len(homes) or 1
    ids = ids or list(range(1, count + 1))
    homes = homes or [(10.0 * i, 0.0) for i in range(count)]
    if not len(ids) == len(homes) == count:
        raise UsageError(f"--count {count}, {len(ids)} IDs and {len(homes)} homes do not agree")
    _parse_ids(",".join(map(str, ids)))
    _check_numbers(args, count)
    params = dict(parse_param_assignment(text) for text in args.param)
    offsets = _gps_offsets(args.gps_offset, count)
    vehicles = [_vehicle(args, sysid, home, origin, params, offset)
                for sysid, home, offset in zip(ids, homes, offsets, strict=True)]
    return ServerConfig(
        vehicles=vehicles, origin=origin, bind=args.bind, base_port=args.base_port,
        out_host=None if args.no_udp else args.out_host, out_base_port=args.out_base_port, gcs=_gcs(args),
        rate_hz=args.rate, speedup=args.speedup, control=_parse_control(args.control),
        tlog_dir=args.tlog_dir, seed=args.seed, signing_key=_signing_key(args.signing_key))


def control_gate(args: argparse.Namespace) -> ControlGate | None:
    """The control interface's gate from --control-key; a non-loopback bind without one is
    refused, since anyone who reaches the port could cut vehicle links or set parameters."""
    control_at = _parse_control(args.control)
    if args.control_key is None:
        if control_at is not None and not is_loopback(control_at[0]):
            raise UsageError(f"--control {args.control}: a non-loopback address needs --control-key")
        return None
    from mavkit.keyfile import KeyFileError, load_keys
    try:
        _, accepted = load_keys(args.control_key)
    except KeyFileError as exc:
        raise UsageError(f"--control-key {exc}") from None
    return ControlGate(accepted)


def _vehicle(args: argparse.Namespace, sysid: int, home: tuple[float, float], origin: Origin,
             params: dict[str, float], gps_offset_s: float) -> VehicleConfig:
    """One vehicle's configuration, with the ArduCopter habits the options switch on."""
    like = args.arducopter_like
    ready = args.ready_after_s if args.ready_after_s is not None else (40.0 if like else None)
    return VehicleConfig(
        sysid, home, origin, args.boot_delay, params, ready_after_s=ready,
        heartbeat_on_mode_change=args.mode_heartbeat or like, zero_position_before_fix=not args.position_before_fix,
        boot_banner=args.boot_banner or like, gps_offset_s=gps_offset_s,
        gps_whole_second=args.gps_whole_second or like, timesync=args.timesync or like,
        unsolicited_params=args.unsolicited_params or like)


def _gps_offsets(text: str | None, count: int) -> list[float]:
    if text is None:
        return [0.0] * count
    values = _floats(text, len(text.split(",")), "--gps-offset")
    if len(values) == 1:
        return list(values) * count
    if len(values) != count:
        raise UsageError(f"--gps-offset: one value or {count} (one per vehicle), got {len(values)}")
    return list(values)


def _signing_key(path: Path | None) -> bytes | None:
    if path is None:
        return None
    from mavkit.keyfile import KeyFileError, load_single_key
    try:
        return load_single_key(path)
    except KeyFileError as exc:
        raise UsageError(f"--signing-key {exc}") from None


def _check_numbers(args: argparse.Namespace, count: int) -> None:
    if not 0.0 < args.rate <= 1000.0:
        raise UsageError("--rate must be in (0, 1000] Hz")
    if not 0.0 < args.speedup <= 100.0:
        raise UsageError("--speedup must be in (0, 100]")
    if args.boot_delay < 0.0:
        raise UsageError("--boot-delay must not be negative")
    if args.ready_after_s is not None and not 0.0 <= args.ready_after_s <= 3600.0:
        raise UsageError("--ready-after-s must be in [0, 3600]")
    for name, base in (("--base-port", args.base_port), ("--out-base-port", args.out_base_port)):
        if not (base >= 1 and base + 10 * (count - 1) <= 65535):
            raise UsageError(f"{name} {base}: ports {base}..{base + 10 * (count - 1)} must lie in 1..65535")


def _gcs(args: argparse.Namespace) -> tuple[str, int] | None:
    if args.gcs is None:
        return None
    if args.no_udp:
        raise UsageError("--gcs and --no-udp: the ground station's stream is UDP; give one of them")
    host, sep, port = args.gcs.rpartition(":")
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise UsageError(f"--gcs: expected HOST:PORT (e.g. 127.0.0.1:14550), got {args.gcs!r}")
    return host, int(port)


def _parse_control(text: str) -> tuple[str, int] | None:
    if text.lower() == "off":
        return None
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise UsageError(f'--control: expected HOST:PORT or "off", got {text!r}')
    return host or "127.0.0.1", int(port)


async def serve(config: ServerConfig, gate: ControlGate | None = None) -> int:
    """Run until SIGINT/SIGTERM; 2 if an endpoint cannot be opened."""
    swarm = Swarm(config)
    control_server = None
    try:
        await swarm.start()
        if config.control:
            control_server = await control.serve(swarm, *config.control, gate=gate)
            log.info("control interface on %s:%d", *control_server.sockets[0].getsockname()[:2])
    except OSError as exc:
        print(f"uav-sitl: cannot open endpoint: {exc}", file=sys.stderr)
        await swarm.close()
        return 2
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    log.info("%d vehicle(s) running, %.0f Hz physics, speed-up %g", len(config.vehicles), config.rate_hz,
             config.speedup)
    await swarm.run(stop)
    log.info("stopping")
    if control_server:
        control_server.close()
    await swarm.close()
    return 0


def _run(config: ServerConfig, gate: ControlGate | None = None) -> int:
    """uvloop when importable (it is faster at many small sends), asyncio otherwise."""
    try:
        import uvloop
    except ImportError:
        return asyncio.run(serve(config, gate))
    return uvloop.run(serve(config, gate))


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse has printed the message
        return int(exc.code or 0)
    logging.basicConfig(level=args.log_level, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        config = config_from_args(args)
        gate = control_gate(args)
    except (UsageError, ParamError) as exc:
        print(f"uav-sitl: error: {exc}", file=sys.stderr)
        return 2
    return _run(config, gate)


if __name__ == "__main__":
    raise SystemExit(main())
