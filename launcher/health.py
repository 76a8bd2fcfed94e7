"""uav-health: is a swarm process alive and answering? For container healthchecks.

    uav-health udp:127.0.0.1:47001     an agent's status socket (JSON datagrams)
    uav-health tcp:127.0.0.1:5750      the sitl's control interface (JSON lines)
    uav-health tcp:127.0.0.1:47900     the radio medium's control interface

It sends ``{"op": "ping"}``, which every one of them answers without a key (a read-only
request, docs/security.md), and exits 0 on an ``"ok": true`` reply, 1 on no reply, a refusal
or garbage (one line on stderr says which), 2 on bad arguments. A reply means the process's
event loop is running, which is what an orchestrator's restart policy needs to know; a bare
``HOST:PORT`` is UDP, the agent's form.
"""
from __future__ import annotations

import argparse
import json
import socket
import sys
from typing import Any

EXIT_UNHEALTHY = 1
PING = json.dumps({"op": "ping"}).encode()


def parse_target(text: str) -> tuple[str, str, int]:
    """``[udp:|tcp:]HOST:PORT`` to (protocol, host, port); ValueError names what is wrong."""
    proto, _, rest = text.partition(":") if text.startswith(("udp:", "tcp:")) else ("udp", "", text)
    host, sep, port_s = rest.rpartition(":")
    if not sep or not host:
        raise ValueError(f"{text!r}: expected [udp:|tcp:]HOST:PORT")
    try:
        port = int(port_s)
    except ValueError:
        raise ValueError(f"{text!r}: port {port_s!r} is not a number") from None
    if not 1 <= port <= 65535:
        raise ValueError(f"{text!r}: port {port} out of range 1..65535")
    return proto, host, port


def ask_udp(host: str, port: int, timeout: float) -> bytes:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(timeout)
        s.connect((host, port))  # connected: an ICMP port-unreachable shows as a refusal at once
        s.send(PING)
        return s.recv(65536)


def ask_tcp(host: str, port: int, timeout: float) -> bytes:
    with socket.create_connection((host, port), timeout=timeout) as s:
        s.sendall(PING + b"\n")
        data = b""
        while not data.endswith(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
        return data


def probe(target: str, timeout: float) -> str | None:
    """None when the target answered ok, else why not (one line)."""
    proto, host, port = parse_target(target)
    try:
        data = (ask_tcp if proto == "tcp" else ask_udp)(host, port, timeout)
    except OSError as exc:  # refused, unreachable, timed out, name not known
        return f"{target}: no reply ({exc.strerror or exc})"
    try:
        reply: Any = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError):
        return f"{target}: the reply is not JSON ({data[:60]!r})"
    if not isinstance(reply, dict) or reply.get("ok") is not True:
        return f"{target}: not ok: {str(reply)[:200]}"
    return None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="uav-health", description=__doc__.splitlines()[0])
    p.add_argument("target", metavar="[udp:|tcp:]HOST:PORT",
                   help="an agent's status socket (udp, the default) or a sitl's or medium's control interface (tcp)")
    p.add_argument("--timeout", type=float, default=3.0, metavar="S", help="seconds to wait for the reply (default 3)")
    args = p.parse_args(argv)
    if not args.timeout > 0:
        p.error(f"--timeout {args.timeout:g}: must be a positive number of seconds")
    try:
        why = probe(args.target, args.timeout)
    except ValueError as exc:
        p.error(str(exc))
    if why is not None:
        print(f"uav-health: {why}", file=sys.stderr)
        return EXIT_UNHEALTHY
    return 0


if __name__ == "__main__":
    sys.exit(main())
