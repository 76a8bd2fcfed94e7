"""uav-agent: the agent daemon on a UAV's companion computer.

    uav-agent --id 514 --mavlink udpin:127.0.0.1:14550 --mission mission.toml \\
              --peers 127.255.255.255:47000 --bind 127.0.0.1 --status 127.0.0.1:47514

Exit codes: 0 after a clean shutdown (SIGINT/SIGTERM), 1 if the daemon could not run
(e.g. a port already in use), 2 for a command-line or mission-file error; every such
error is one line naming the option or the file and field, and the problem.
"""
from __future__ import annotations

import argparse
import asyncio
import sys
import time
from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from agent.transport.addresses import (
    DEFAULT_PEERS,
    EndpointError,
    PeerSpec,
    Resolver,
    lookup_ipv4,
    parse_hostport,
    parse_peers,
    resolve_peers,
)
from mavkit.errors import UsageError

if TYPE_CHECKING:  # the daemon is imported late: --help and usage errors stay fast
    from agent.daemon import DaemonOptions

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="uav-agent", description="UAV swarm agent: loss detection and auto-replacement daemon")
    p.add_argument("--id", required=True, help="this UAV's ID (as in the mission file's [[uavs]])")
    p.add_argument("--mavlink", required=True, metavar="CONN",
                   help="vehicle connection: udp:/udpin:HOST:PORT, udpout:HOST:PORT, udpbcast:BCAST:PORT, tcp:HOST:PORT, "
                        "tcpin:HOST:PORT, DEVICE,BAUD, or MAVSDK's udp://[HOST]:PORT, udpout://, tcp://HOST:PORT, "
                        "tcpin://, serial:///dev/DEVICE:BAUD")
    p.add_argument("--mission", required=True, metavar="FILE", help="mission/scenario TOML file")
    p.add_argument("--peers", default=DEFAULT_PEERS,
                   help=f"heartbeat destination: broadcast A.B.C.255:PORT, multicast group 239.x.y.z:PORT, "
                        f"or unicast HOST:PORT,HOST:PORT,... (default {DEFAULT_PEERS})")
    p.add_argument("--bind", metavar="HOST[:PORT]",
                   help="local address of the heartbeat sockets; broadcast/multicast: the interface address "
                        "(default 0.0.0.0); unicast: HOST:PORT we receive on (required)")
    p.add_argument("--accept-from", action="append", default=[], metavar="CIDR",
                   help="accept heartbeats only from these networks (repeatable)")
    p.add_argument("--status", default="off", metavar="HOST:PORT",
                   help='JSON-lines status socket (UDP), e.g. 127.0.0.1:47514, or "off" (default); another '
                        "address than loopback only with a swarm key. Requests that change state (rtl, stop, "
                        "release) must be signed with the swarm key when there is one")
    p.add_argument("--safe-state", choices=("hold", "rtl"), default="hold",
                   help="what the vehicle does when the agent stops: hold (LOITER) or rtl (default hold)")
    p.add_argument("--key-file", metavar="FILE",
                   help="swarm key file: heartbeats are signed and only authentic ones accepted; default "
                        "$UAV_SWARM_KEY_FILE, else /etc/uav-swarm/swarm.key, else ~/.config/uav-swarm/swarm.key; "
                        '"off": run unauthenticated (docs/security.md)')
    p.add_argument("--vehicle-key-file", metavar="FILE",
                   help="MAVLink 2 signing key file for the vehicle link (docs/security.md)")
    p.add_argument("--clock-wait", type=float, default=30.0, metavar="S",
                   help="seconds to wait for GPS time from the vehicle before using system time (default 30)")
    p.add_argument("--loop", choices=("auto", "uvloop", "asyncio"), default="auto",
                   help="event loop: uvloop when available (auto, default) or asyncio")
    p.add_argument("--log-format", choices=("json", "console"), help="default: json unless stderr is a terminal")
    p.add_argument("--log-level", choices=("debug", "info", "warning", "error"), default="info")
    p.add_argument("--log-file", metavar="FILE", help="append logs here instead of stderr")
    return p


def parse_options(argv: list[str] | None) -> tuple[argparse.Namespace, DaemonOptions]:
    """Parse and validate everything; raise UsageError with a one-line message."""
    from agent.daemon import DaemonOptions
    from agent.missionfile import load_mission
    from agent.protocol.mission import MissionFileError
    args = build_parser().parse_args(argv)
    try:
        uav_id = int(args.id)
    except ValueError:
        raise UsageError(f"--id: {args.id!r} is not an integer") from None
    if not 0 <= uav_id < 0xFFFF:
        raise UsageError(f"--id: {uav_id} out of range 0..65534")
    from agent.vehicle.connection import ConnectionStringError, parse_connection  # here, after entry() chose the imports

    try:
        conn = parse_connection(args.mavlink)
    except ConnectionStringError as exc:
        raise UsageError(f"--mavlink: {exc}") from None
    try:
        peers = parse_peers(args.peers)
    except EndpointError as exc:
        raise UsageError(f"--peers: {exc}") from None
    bind = None
    try:
        if args.bind:
            bind = parse_hostport(args.bind, default_port=0, what="bind address")
        if peers.mode == "unicast" and (bind is None or bind[1] == 0):
            raise UsageError("--bind: unicast peers need HOST:PORT to receive on")
        status = None if args.status.lower() == "off" else parse_hostport(args.status, what="status address")
    except EndpointError as exc:
        raise UsageError(f"--bind/--status: {exc}") from None
    if args.clock_wait < 0:
        raise UsageError("--clock-wait: must not be negative")
    import ipaddress

    for net in args.accept_from:
        try:
            ipaddress.IPv4Network(net, strict=False)
        except ValueError as exc:
            raise UsageError(f"--accept-from: {exc}") from None
    from agent.keys import find_key_file, load_key_file
    from mavkit.keyfile import KeyFileError, load_single_key
    key_file, key_source = find_key_file(args.key_file)
    swarm_keys = vehicle_key = None
    try:
        if key_file is not None:
            swarm_keys = load_key_file(key_file)
    except KeyFileError as exc:
        where = "--key-file" if key_source == "--key-file" else f"--key-file (from {key_source})"
        raise UsageError(f"{where} {exc}") from None
    if status is not None and swarm_keys is None and not ipaddress.IPv4Address(status[0]).is_loopback:
        raise UsageError(f"--status {args.status}: binds {status[0]}, not loopback; without a swarm key "
                         "the status socket stays on 127.0.0.1 (give --key-file, or a loopback address)")
    try:
        if args.vehicle_key_file:
            vehicle_key = load_single_key(args.vehicle_key_file)
    except KeyFileError as exc:
        raise UsageError(f"--vehicle-key-file {exc}") from None
    try:
        mission, protocol, mf = load_mission(args.mission, uav_id)
    except MissionFileError as exc:
        raise UsageError(str(exc)) from None
    opts = DaemonOptions(
        uav_id=uav_id,
        mission_path=Path(args.mission),
        mission=mission,
        protocol=protocol,
        duration_s=mf.duration_s,
        connection=conn,
        peers=peers,
        bind=bind,
        status=status,
        safe_state=args.safe_state,
        clock_wait_s=args.clock_wait,
        accept_from=list(args.accept_from),
        key_file=key_file,
        key_source=key_source,
        swarm_keys=swarm_keys,
        vehicle_key=vehicle_key,
    )
    return args, opts


RESOLVE_WAIT_S = 30.0  # how long a peer's name may take to appear (a container started together with ours)


def resolve_named_peers(peers: PeerSpec, wait_s: float = RESOLVE_WAIT_S, resolve: Resolver = lookup_ipv4,
                        waiting: Callable[[EndpointError], None] | None = None) -> PeerSpec:
    """Look up the peers' host names once, before the transport opens, asking again for up to
    ``wait_s``: a Compose service's name resolves only once its container has started.
    ``waiting`` hears the first failure, so a wrong name is not a silent pause."""
    deadline = time.monotonic() + wait_s
    told = False
    while True:
        try:
            return resolve_peers(peers, resolve) if peers.names else peers
        except EndpointError as exc:
            if time.monotonic() >= deadline:
                raise
            if waiting is not None and not told:
                waiting(exc)
                told = True
            time.sleep(0.5)


def _waiting_for_names(exc: EndpointError) -> None:
    print(f"uav-agent: --peers: {exc}; asking again for up to {RESOLVE_WAIT_S:g} s", file=sys.stderr)


def _log_stream(path: str | None) -> TextIO:
    if path is None:
        return sys.stderr
    try:
        return open(path, "a", encoding="utf-8", buffering=1)
    except OSError as exc:
        raise UsageError(f"--log-file {path}: cannot open: {exc.strerror or exc}") from None


def _lean_imports() -> None:
    """Keep two optional accelerators of other parts out of the agent process.

    structlog imports rich for pretty tracebacks whenever it is installed (the launcher's
    tables need it): about 5 MB resident that a daemon on a companion computer, logging
    JSON lines, never uses; structlog falls back to plain tracebacks without it. pymavlink
    computes the MAVLink CRC with fastcrc when it is installed (the simulated autopilot,
    streaming for many vehicles, gains from it): 0.8 MB resident for an agent whose couple
    of dozen frames a second cost it a few hundredths of a percent of a core in plain Python.
    """
    for name, user in (("rich", "structlog"), ("fastcrc", "pymavlink")):
        if name not in sys.modules and user not in sys.modules:
            sys.modules[name] = None  # type: ignore[assignment]


def main(argv: list[str] | None = None) -> int:
    try:
        args, opts = parse_options(argv)
        stream = _log_stream(args.log_file)
    except UsageError as exc:
        print(f"uav-agent: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        opts.peers = resolve_named_peers(opts.peers, waiting=_waiting_for_names)
    except EndpointError as exc:
        print(f"uav-agent: error: --peers: {exc}", file=sys.stderr)
        return EXIT_USAGE

    from agent import log as agent_logging
    from agent.daemon import Daemon

    agent_logging.configure(args.log_format, args.log_level, stream)
    runner: Callable[[Coroutine[Any, Any, int]], int | None] | None = None
    if args.loop in ("auto", "uvloop"):
        try:
            import uvloop

            runner = uvloop.run
            opts.loop_name = "uvloop"
        except ImportError:
            if args.loop == "uvloop":
                print("uav-agent: error: --loop uvloop: uvloop is not installed", file=sys.stderr)
                return EXIT_USAGE
    if runner is None:
        runner = asyncio.run
        opts.loop_name = "asyncio"

    async def _main() -> int:
        return await Daemon(opts).run()

    try:
        code = runner(_main())
    except KeyboardInterrupt:  # a second Ctrl-C during shutdown
        return 0
    return 0 if code is None else code


def entry() -> int:
    """The ``uav-agent`` console script: a process of its own, so it may leave rich and fastcrc out."""
    _lean_imports()
    return main()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(entry())
