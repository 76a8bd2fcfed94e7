"""The ``uav-sitl`` process: N vehicles, their endpoints, one physics loop.

Port scheme, after ArduPilot SITL's ``-I`` instances: vehicle i (0-based, in the order
given) serves TCP on ``base_port + 10*i`` and streams UDP to ``out_host:out_base_port +
10*i``. Simulation time advances in fixed steps of ``1/rate`` s; GPS time is the UTC
wall clock at start plus simulation time, so it is monotonic and, at speed-up 1, the
wall clock itself, as a real GPS would give.
"""
from __future__ import annotations

import asyncio
import ipaddress
import logging
import random
import time
from dataclasses import dataclass, field
from pathlib import Path

from mavkit.geo import Origin
from sitl.link import TcpClient, TlogWriter, UdpEndpoint, VehicleLink
from sitl.vehicle import Vehicle, VehicleConfig

log = logging.getLogger("sitl.server")
MAX_CATCH_UP_STEPS = 5


@dataclass
class ServerConfig:
    vehicles: list[VehicleConfig]
    origin: Origin = field(default_factory=Origin)
    bind: str = "127.0.0.1"
    base_port: int = 5760
    out_host: str | None = "127.0.0.1"  # None: no UDP stream
    out_base_port: int = 14550
    rate_hz: float = 50.0
    speedup: float = 1.0
    control: tuple[str, int] | None = ("127.0.0.1", 5750)
    tlog_dir: Path | None = None
    seed: int | None = None
    signing_key: bytes | None = None  # MAVLink 2 signing: sign telemetry, accept only signed commands
    gcs: tuple[str, int] | None = None  # every vehicle's UDP stream to this one address (a ground station)

    def tcp_port(self, index: int) -> int:
        return self.base_port + 10 * index

    def udp_bind(self) -> str:
        """Where the vehicles' UDP sockets bind: ``bind``, unless a ground station elsewhere
        must be reached from a loopback-bound socket, which the kernel refuses."""
        if self.gcs is not None and _is_loopback(self.bind) and not _is_loopback(self.gcs[0]):
            return "0.0.0.0"
        return self.bind

    def udp_out(self, index: int) -> tuple[str, int] | None:
        """Where vehicle ``index`` streams: the ground station's one port, else the port scheme's own."""
        if self.gcs is not None:
            return self.gcs
        return None if self.out_host is None else (self.out_host, self.out_base_port + 10 * index)


class Swarm:
    """All vehicles of one process, on one clock."""

    def __init__(self, config: ServerConfig) -> None:
        self.config = config
        self.sim_time = 0.0
        self.start_unix = time.time()
        self.links: list[VehicleLink] = []
        self._servers: list[asyncio.AbstractServer] = []
        self._udp: list[asyncio.DatagramTransport] = []
        self.steps = 0

    def gps_us(self, sim_time: float | None = None) -> int:
        """UTC µs of a simulation instant (now by default): the protocol clock of every vehicle."""
        t = self.sim_time if sim_time is None else sim_time
        return int((self.start_unix + t) * 1e6)

    def by_sysid(self, sysid: int) -> VehicleLink | None:
        return next((link for link in self.links if link.vehicle.sysid == sysid), None)

    async def start(self) -> None:
        """Open every vehicle's endpoints; raises OSError when a port is taken."""
        loop = asyncio.get_running_loop()
        rng = random.Random(self.config.seed)
        for index, vcfg in enumerate(self.config.vehicles):
            vehicle = Vehicle(vcfg, self.gps_us)
            tlog = None
            if self.config.tlog_dir is not None:
                tlog = TlogWriter(self.config.tlog_dir / f"vehicle-{vcfg.sysid}.tlog")
            link = VehicleLink(vehicle, loop, random.Random(rng.random()), self.gps_us, lambda: self.sim_time, tlog)
            if self.config.signing_key is not None:
                from mavkit.signing import enable_mavlink_signing
                enable_mavlink_signing(vehicle.mav, self.config.signing_key)
                link.signing_key = self.config.signing_key
            self.links.append(link)
            await self._open_endpoints(loop, index, link)

    async def _open_endpoints(self, loop: asyncio.AbstractEventLoop, index: int, link: VehicleLink) -> None:
        cfg = self.config
        port = cfg.tcp_port(index)
        server = await loop.create_server(lambda: TcpClient(link), cfg.bind, port, reuse_address=True)
        self._servers.append(server)
        link.tcp_port = server.sockets[0].getsockname()[1]
        out = cfg.udp_out(index)
        if out is not None:
            transport, _ = await loop.create_datagram_endpoint(lambda: UdpEndpoint(link), local_addr=(cfg.udp_bind(), 0))
            self._udp.append(transport)
            link.udp = transport
            link.udp_peers.append(out)
            link.udp_local = transport.get_extra_info("sockname")[:2]
        log.info("vehicle %d: TCP %s:%d, UDP stream to %s (from %s)", link.vehicle.sysid, cfg.bind, link.tcp_port,
                 _hostport(out) if out else "none", _hostport(link.udp_local) if link.udp_local else "-")

    def step(self, dt: float) -> None:
        """One physics step of every vehicle, then whatever telemetry is due."""
        self.sim_time += dt
        self.steps += 1
        now = self.sim_time
        for link in self.links:
            vehicle = link.vehicle
            try:
                vehicle.tick(now, dt)
                vehicle.due(now)
            except Exception:
                log.exception("vehicle %d: step failed", vehicle.sysid)
                vehicle.outbox.clear()
            link.flush()

    async def run(self, stop: asyncio.Event) -> None:
        """Step in real time (times the speed-up) until ``stop`` is set."""
        loop = asyncio.get_running_loop()
        dt = 1.0 / self.config.rate_hz
        speedup = self.config.speedup
        wall0 = loop.time()
        flush_at = wall0 + 1.0
        while not stop.is_set():
            target = (loop.time() - wall0) * speedup
            for _ in range(MAX_CATCH_UP_STEPS):
                if self.sim_time + dt > target + 1e-9:
                    break
                self.step(dt)
            if target - self.sim_time > dt:  # too far behind: let time jump rather than spiral
                self.sim_time = target - dt
            wake = wall0 + (self.sim_time + dt) / speedup
            if loop.time() >= flush_at:
                self._flush_tlogs()
                flush_at = loop.time() + 1.0
            await asyncio.sleep(max(0.0, wake - loop.time()))

    def _flush_tlogs(self) -> None:
        for link in self.links:
            if link.tlog:
                link.tlog.flush()

    async def close(self) -> None:
        for server in self._servers:
            server.close()
        for link in self.links:
            for transport in list(link.tcp_clients):
                transport.close()
        for endpoint in self._udp:
            endpoint.close()
        for server in self._servers:
            await server.wait_closed()
        for link in self.links:
            if link.tlog:
                link.tlog.close()

    def status(self) -> dict[str, object]:
        return {
            "ok": True,
            "time_unix_us": self.gps_us(),
            "sim_time_s": round(self.sim_time, 3),
            "vehicles": [link.status() for link in self.links],
        }


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def _hostport(addr: tuple[str, int]) -> str:
    """HOST:PORT, the way the command line spells an address, for the start-up log line."""
    return f"{addr[0]}:{addr[1]}"
