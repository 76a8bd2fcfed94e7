"""The radio medium: agents' heartbeats relayed over real UDP under the shared radio model.

Each agent sends its heartbeat datagrams to the medium's one UDP socket (agent option
``--peers MEDIUM_HOST:PORT``, unicast). The medium reads the sender's UAV ID from the
heartbeat header, asks ``launcher.radio.RadioModel`` who receives it and after what delay
(latency, jitter, loss, cut UAVs, partitions: the same rules the virtual swarm uses), and
sends the unchanged bytes to each receiver's address when its delay has passed. Anything
that is not a heartbeat from a known UAV is dropped and counted.

Control interface: JSON lines over TCP, like the sitl's (``sitl/control.py``)::

    {"op": "status"}
    {"op": "cut", "uav": 515}            {"op": "restore", "uav": 515}
    {"op": "latency", "latency_s": 0.2, "jitter_s": 0.05, "uav": 514}   # uav optional
    {"op": "loss", "loss": 0.3, "uav": 514}                             # uav optional
    {"op": "partition", "groups": [[514, 515], [516, 517]]}
    {"op": "heal"}
    {"op": "ping"}

With ``--scenario FILE`` the scenario's ``[radio]`` sub-tables (``range``, ``burst``,
``capacity``) apply to real datagrams as in the virtual swarm, and with ``--sitl-control
HOST:PORT`` the air reads the vehicles' true positions from the sitl (its status, polled
``POSITION_HZ`` times a second; until the first answer everyone is at the origin).

Every reply has ``ok``; a failed request has ``"ok": false, "error": "..."``. With a swarm
key (``--control-key FILE``, which ``uav-launch`` passes), every request but status and
ping must carry a tag made with it inside the replay window (``mavkit.control_auth``);
refusals are counted under ``control`` in the status and logged. Without a key the control
interface binds loopback only.

    python -m launcher.medium --listen 127.0.0.1:47100 --control 127.0.0.1:47900 \\
        --agent 514=127.0.0.1:47514 --agent 515=127.0.0.1:47515 --latency 0.02 --jitter 0.01
"""
from __future__ import annotations

import argparse
import asyncio
import json
import math
import signal
import socket
import sys
from collections import Counter
from pathlib import Path
from typing import Any, cast

import numpy as np

from agent.protocol import heartbeat as hb
from launcher import sendmmsg
from launcher.radio import BandwidthMeter, LinkConditions, RadioModel
from launcher.sendmmsg import BatchSender, sockaddr_in
from mavkit.control_auth import ControlGate, is_loopback
from mavkit.errors import ControlError
from mavkit.keyfile import KeyFileError, load_keys
from mavkit.sysids import sysid_map  # also imported from here by the launcher and uav-fault
from sitl.control import request as sitl_request
from sitl.control import serve_json_lines

DEFAULT_CONTROL = ("127.0.0.1", 47900)
DEFAULT_LISTEN = ("127.0.0.1", 47100)
EXIT_USAGE = 2
POSITION_HZ = 5.0  # how often the air reads the vehicles' positions from the sitl
DELIVERY_QUANTUM_S = 0.001  # receivers due within the same millisecond are sent to together


class Medium(asyncio.DatagramProtocol):
    """The relay: one UDP socket in, the same socket out, the radio model in between."""

    def __init__(self, agents: dict[int, tuple[str, int]], radio: RadioModel, seed: int | None = None,
                 batch: bool = True) -> None:
        self.agents = dict(agents)
        # one sendmmsg per datagram and delivery millisecond, instead of a timer and a sendto per receiver
        self.batch = BatchSender() if batch and sendmmsg.available() else None
        self.sockaddrs: dict[int, bytes] = {}
        self.radio = radio
        self.rng = np.random.default_rng(seed)
        self.counters: Counter[str] = Counter()
        self.rx_by_uav: Counter[int] = Counter()
        self.transport: asyncio.DatagramTransport | None = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self.resolved: dict[int, tuple[str, int]] = {}
        self.listen: tuple[str, int] | None = None
        self.bandwidth = BandwidthMeter()
        self.started: float | None = None  # loop time of the first datagram, the bandwidth's time zero

    # -- datagrams ---------------------------------------------------------------------
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        # a datagram endpoint's transport (uvloop's is no asyncio.DatagramTransport subclass)
        self.transport = cast(asyncio.DatagramTransport, transport)
        self.loop = asyncio.get_running_loop()

    def datagram_received(self, data: bytes, addr: tuple[Any, ...]) -> None:
        self.counters["datagrams_in"] += 1
        sender = self._sender(data)
        if sender is None:
            self.counters["garbage"] += 1
            return
        self.rx_by_uav[sender] += 1
        receivers = [u for u in self.agents if u != sender]
        assert self.loop is not None
        now = self.loop.time()
        if self.started is None:
            self.started = now
        self.bandwidth.sent(sender, now - self.started, len(data))
        deliveries = self.radio.deliveries(sender, receivers, self.rng, now, len(data))
        self.counters["blocked"] += len(receivers) - len(deliveries)
        if self.batch is None:
            for r, delay in deliveries:
                self.loop.call_later(delay, self._deliver, r, data)
            return
        for delay, group in _by_delay(deliveries):
            self.loop.call_later(delay, self._deliver_many, group, data)

    def error_received(self, exc: Exception) -> None:  # ICMP port unreachable: an agent not (yet) up
        self.counters["send_errors"] += 1

    def _sender(self, data: bytes) -> int | None:
        """The UAV ID in a well-formed heartbeat header from a known UAV, else None."""
        if len(data) < hb.HEADER_LEN:
            return None
        magic, version, _flags, _key, _res, sender, _count, _seq, _sent = hb.HEADER.unpack_from(data)
        if magic != hb.MAGIC or version != hb.VERSION or sender not in self.agents:
            return None
        return sender

    def _deliver(self, receiver: int, data: bytes) -> None:
        addr = self._address(receiver)
        if self.transport is None or addr is None:
            self.counters["send_errors"] += 1
            return
        try:
            self.transport.sendto(data, addr)
            self.counters["delivered"] += 1
        except OSError:
            self.counters["send_errors"] += 1

    def _deliver_many(self, receivers: list[int], data: bytes) -> None:
        """One datagram to a group of receivers due at the same millisecond: one sendmmsg call
        (what the socket buffer cannot take now goes through the transport, which queues it)."""
        assert self.batch is not None
        names, addrs = [], []
        for r in receivers:
            addr = self._address(r)
            if addr is None:
                self.counters["send_errors"] += 1
                continue
            names.append(self._sockaddr(r, addr))
            addrs.append(addr)
        if self.transport is None or not names:
            return
        sock = self.transport.get_extra_info("socket")
        sent, failed = self.batch.send(sock.fileno(), data, names)
        self.counters["delivered"] += sent
        self.counters["send_errors"] += failed
        self.counters["sendmmsg_calls"] += 1
        for addr in addrs[sent + failed:]:
            try:
                self.transport.sendto(data, addr)
                self.counters["delivered"] += 1
            except OSError:
                self.counters["send_errors"] += 1

    def _sockaddr(self, uav: int, addr: tuple[str, int]) -> bytes:
        got = self.sockaddrs.get(uav)
        if got is None:
            got = self.sockaddrs[uav] = sockaddr_in(*addr)
        return got

    def _address(self, uav: int) -> tuple[str, int] | None:
        """The receiver's numeric address; host names (compose services) resolve once up."""
        if uav in self.resolved:
            return self.resolved[uav]
        host, port = self.agents[uav]
        try:
            ip = str(socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)[0][4][0])
        except OSError:
            return None
        self.resolved[uav] = (ip, port)
        return self.resolved[uav]

    # -- control -----------------------------------------------------------------------
    def handle(self, req: Any) -> dict[str, Any]:
        """Carry out one decoded control request (errors become ``ok: false``)."""
        try:
            if not isinstance(req, dict):
                raise ControlError("request must be a JSON object")
            op = req.get("op")
            handler = _OPS.get(op) if isinstance(op, str) else None
            if handler is None:
                raise ControlError(f"unknown op {op!r} (expected {', '.join(sorted(_OPS))})")
            handler(self, req)
            return {"ok": True, **self.status()}
        except ControlError as exc:
            return {"ok": False, "error": str(exc)}

    def status(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "uavs": list(self.agents),
            "listen": list(self.listen) if self.listen else None,
            "radio": self.radio.describe(),
            "counters": dict(self.counters),
            "rx_by_uav": {str(k): v for k, v in sorted(self.rx_by_uav.items())},
        }
        if self.started is not None and self.loop is not None:
            elapsed = self.loop.time() - self.started
            bw = {**self.bandwidth.summary(list(self.agents), elapsed), "elapsed_s": round(elapsed, 3)}
            if self.radio.air is not None:
                bw.update(self.radio.air.describe(elapsed))
            out["bandwidth"] = bw
        return out

    def observe_sitl(self, st: dict[str, Any]) -> int:
        """Positions from one sitl status into the air; how many of our UAVs it placed."""
        if self.radio.air is None:
            return 0
        uav_of = {sid: u for u, sid in sysid_map(list(self.agents)).items()}
        ids, xyz = [], []
        for v in st.get("vehicles", []):
            u = uav_of.get(v.get("sysid"))
            if u is not None:
                loc = v["local"]
                ids.append(u)
                xyz.append((loc["x"], loc["y"], loc["z"]))
        if ids:
            self.radio.air.set_positions(ids, np.array(xyz, dtype=float))
        return len(ids)

    def _uav(self, req: dict, required: bool) -> int | None:
        uav = req.get("uav")
        if uav is None and not required:
            return None
        if not isinstance(uav, int) or isinstance(uav, bool):
            raise ControlError("uav must be an integer UAV ID")
        if uav not in self.agents:
            raise ControlError(f"unknown UAV {uav} (known: {', '.join(map(str, self.agents))})")
        return uav


def _by_delay(deliveries: list[tuple[int, float]]) -> list[tuple[float, list[int]]]:
    """The receivers grouped by their delay, rounded up to DELIVERY_QUANTUM_S (at most 1 ms late)."""
    groups: dict[int, list[int]] = {}
    for r, delay in deliveries:
        groups.setdefault(math.ceil(delay / DELIVERY_QUANTUM_S - 1e-9), []).append(r)
    return [(k * DELIVERY_QUANTUM_S, rs) for k, rs in groups.items()]


async def follow_sitl(medium: Medium, host: str, port: int) -> None:
    """Keep the air's positions those of the sitl's vehicles (its status; errors are counted, not fatal)."""
    while True:
        try:
            medium.observe_sitl(await sitl_request(host, port, {"op": "status"}, timeout=2.0))
            medium.counters["sitl_polls"] += 1
        except (TimeoutError, OSError, ValueError, KeyError, TypeError):
            medium.counters["sitl_poll_errors"] += 1
        await asyncio.sleep(1.0 / POSITION_HZ)


def _number(req: dict, key: str, lo: float, hi: float, default: float | None = None) -> float:
    value = req.get(key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ControlError(f"{key} must be a number")
    if not lo <= value <= hi:
        raise ControlError(f"{key} must be within [{lo}, {hi}]")
    return float(value)


def _op_cut(m: Medium, req: dict) -> None:
    m.radio.cut_uav(m._uav(req, True))  # type: ignore[arg-type]


def _op_restore(m: Medium, req: dict) -> None:
    m.radio.restore_uav(m._uav(req, True))  # type: ignore[arg-type]


def _op_latency(m: Medium, req: dict) -> None:
    lat, jit = _number(req, "latency_s", 0, 10), _number(req, "jitter_s", 0, 10, 0.0)
    m.radio.set_latency(lat, jit, m._uav(req, False))


def _op_loss(m: Medium, req: dict) -> None:
    m.radio.set_loss(_number(req, "loss", 0, 1), m._uav(req, False))


def _op_partition(m: Medium, req: dict) -> None:
    groups = req.get("groups")
    if not isinstance(groups, list) or len(groups) < 2 or not all(isinstance(g, list) and g for g in groups):
        raise ControlError("groups must be a list of at least two non-empty lists of UAV IDs")
    seen: set[int] = set()
    for g in groups:
        for u in g:
            m._uav({"uav": u}, True)
            if u in seen:
                raise ControlError(f"UAV {u} is in more than one group")
            seen.add(u)
    m.radio.partition(groups)


def _op_heal(m: Medium, req: dict) -> None:
    m.radio.heal()


def _op_none(m: Medium, req: dict) -> None:
    pass


_OPS = {
    "cut": _op_cut, "restore": _op_restore, "latency": _op_latency, "loss": _op_loss,
    "partition": _op_partition, "heal": _op_heal, "status": _op_none, "ping": _op_none,
}


async def serve_control(medium: Medium, host: str, port: int, gate: ControlGate | None = None) -> asyncio.Server:
    """JSON-lines control server, the same protocol as uav-sitl's; raises OSError when the port is taken."""
    return await serve_json_lines(medium.handle, host, port, gate)


# -- command line ----------------------------------------------------------------------
class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def _hostport(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r} is not HOST:PORT")
    return host, int(port)


def _agent(text: str) -> tuple[int, tuple[str, int]]:
    uav, sep, addr = text.partition("=")
    if not sep or not uav.strip().isdigit():
        raise argparse.ArgumentTypeError(f"{text!r} is not UAV=HOST:PORT")
    return int(uav), _hostport(addr)


def _nonneg(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v) or v < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a non-negative number")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m launcher.medium", description="Radio medium: relay heartbeats between agents with link faults.")
    p.add_argument("--listen", type=_hostport, default=DEFAULT_LISTEN, help="UDP address the agents send to (default %(default)s)")
    p.add_argument("--control", type=_hostport, default=DEFAULT_CONTROL,
                   help="JSON-lines TCP control address (default %(default)s); a non-loopback one needs --control-key")
    p.add_argument("--control-key", type=Path, default=None, metavar="FILE",
                   help="swarm key file: every request but status and ping must be signed with it")
    p.add_argument("--agent", type=_agent, action="append", default=[], required=True, metavar="UAV=HOST:PORT",
                   help="an agent's heartbeat address (repeatable, one per UAV)")
    p.add_argument("--latency", type=_nonneg, default=0.0, metavar="S", help="one-way delay of every link")
    p.add_argument("--jitter", type=_nonneg, default=0.0, metavar="S", help="uniform extra delay in [0, S]")
    p.add_argument("--loss", type=_nonneg, default=0.0, metavar="P", help="drop probability per link (0..1)")
    p.add_argument("--seed", type=int, default=None, help="seed of the loss and jitter draws")
    p.add_argument("--stats-file", type=Path, default=None, help="write the final status here as JSON on exit")
    p.add_argument("--scenario", type=Path, default=None, metavar="FILE",
                   help="apply this scenario's [radio.range], [radio.burst] and [radio.capacity] (the air)")
    p.add_argument("--no-sendmmsg", action="store_true",
                   help="a timer and a sendto per receiver instead of one sendmmsg per delivery millisecond")
    p.add_argument("--sitl-control", type=_hostport, default=None, metavar="HOST:PORT",
                   help="the sitl's control address: the air reads the vehicles' true positions there")
    return p


def parse(argv: list[str] | None) -> argparse.Namespace:
    p = build_parser()
    args = p.parse_args(argv)
    if args.loss > 1:
        p.error("--loss must be within [0, 1]")
    ids = [u for u, _ in args.agent]
    if len(set(ids)) != len(ids):
        p.error("--agent: a UAV is given twice")
    args.gate = None
    args.air_spec = None
    if args.scenario is not None:
        from agent.protocol.mission import MissionFileError
        from launcher.scenario import load_scenario  # the scenario's loader, its messages name file and field
        try:
            args.air_spec = load_scenario(args.scenario).radio
        except (MissionFileError, OSError) as exc:
            p.error(f"--scenario {exc}")
    if args.control_key is not None:
        try:
            args.gate = ControlGate(load_keys(args.control_key)[1])
        except KeyFileError as exc:
            p.error(f"--control-key {exc}")
    elif not is_loopback(args.control[0]):
        p.error(f"--control {args.control[0]}:{args.control[1]}: a non-loopback address needs --control-key")
    return args


async def run(args: argparse.Namespace) -> int:
    loop = asyncio.get_running_loop()
    radio = RadioModel(default=LinkConditions(args.latency, args.jitter, args.loss))
    if args.air_spec is not None:
        radio.air = args.air_spec.air([u for u, _ in args.agent], args.seed)
    medium = Medium(dict(args.agent), radio, args.seed, batch=not args.no_sendmmsg)
    try:
        transport, _ = await loop.create_datagram_endpoint(lambda: medium, local_addr=args.listen)
        medium.listen = tuple(transport.get_extra_info("sockname")[:2])
        server = await serve_control(medium, args.control[0], args.control[1], gate=args.gate)
    except OSError as exc:
        print(f"medium: cannot open {exc}", file=sys.stderr)
        return 1
    follow = None
    if args.sitl_control is not None and radio.air is not None:
        follow = asyncio.ensure_future(follow_sitl(medium, *args.sitl_control))
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    print(f"medium: heartbeats on udp {args.listen[0]}:{args.listen[1]}, control tcp {args.control[0]}:{args.control[1]}, "
          f"{len(medium.agents)} agents", file=sys.stderr, flush=True)
    await stop.wait()
    if follow is not None:
        follow.cancel()
    server.close()
    transport.close()
    if args.stats_file is not None:
        args.stats_file.write_text(json.dumps(medium.status(), indent=2) + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    return asyncio.run(run(parse(argv)))


if __name__ == "__main__":
    sys.exit(main())
