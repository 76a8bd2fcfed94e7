"""uav-fault: change the radio or a vehicle link of a running swarm.

    uav-fault cut 515                      uav-fault restore 515
    uav-fault latency 200ms --jitter 50ms --uav 514
    uav-fault loss 0.3 [--uav 514]         uav-fault partition 514,515,516 517,520,521
    uav-fault heal                         uav-fault vehicle-link cut|restore 515
    uav-fault freeze 515                   uav-fault thaw 515
    uav-fault crash 515 [--restart-after 10]
    uav-fault rc-mode LOITER 515           uav-fault battery 14 515
    uav-fault gps-degrade 515 [--fix 2] [--eph 8] [--ekf-bad]
    uav-fault stop --hold | --land         (every agent: hold, or land, where it is)
    uav-fault status

Radio faults go to the medium's control interface, vehicle-link faults and the vehicle's
own events (a pilot's RC mode switch, the battery's charge, the GPS) to the sitl's (on a run
of ArduCopter SITL an RC mode switch goes to the launcher, whose tap sets the mode, and the
other sitl controls are refused, exit 2), and
companion-computer faults (freeze, thaw, crash: signals to an agent process) to the
launcher's, which owns the agent processes. Where they are: ``--run RUN_DIR`` (the
``control.json`` that ``uav-launch`` writes there), or ``--control HOST:PORT`` /
``--sitl-control HOST:PORT`` / ``--launcher-control HOST:PORT``, by default the medium's
127.0.0.1:47900, the sitl's 127.0.0.1:5750 and the launcher's 127.0.0.1:47901 (which
``uav-launch`` takes when they are free).

Every request that changes state is signed with the swarm key (``mavkit.control_auth``):
``--key-file FILE``, else the run directory's ``swarm.key``. ``stop`` goes to every agent's
status socket (control.json's ``agents``, or ``--agent HOST:PORT`` each) as a signed
``{"op": "stop", "action": "hold" | "land"}``; it succeeds when every agent confirmed.

The scenario files' events are these same actions; ``event_request`` and ``event_record``
turn one into its control request and its record in ``events.jsonl``, for the launcher and
this command alike. Exit codes: 0 done, 1 a control interface cannot be reached or refused,
2 bad arguments (unknown UAV, bad value).
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import re
import socket
import sys
import time
from pathlib import Path
from typing import Any

from launcher.control import DEFAULT_CONTROL as LAUNCHER_DEFAULT
from launcher.medium import DEFAULT_CONTROL, sysid_map
from launcher.scenario import (
    BatteryEvent,
    CrashEvent,
    CutEvent,
    FreezeEvent,
    GpsDegradeEvent,
    HealEvent,
    InsertEvent,
    LatencyEvent,
    LossEvent,
    PartitionEvent,
    RcModeEvent,
    VehicleLinkEvent,
)
from mavkit.control_auth import SimpleKeys, signed_now
from mavkit.errors import UsageError
from mavkit.keyfile import KeyFileError, load_keys
from sitl.control import request_sync

EXIT_FAILED = 1
EXIT_USAGE = 2
SITL_DEFAULT = ("127.0.0.1", 5750)


# -- shared with the launcher: one event, one request, one record -----------------------
def event_request(e: Any, sysids: dict[int, int]) -> tuple[str, dict]:
    """("medium" | "sitl" | "launcher", the JSON request) that carries out a fault event."""
    if isinstance(e, CutEvent):
        return "medium", {"op": e.action, "uav": e.uav}
    if isinstance(e, LatencyEvent):
        return "medium", {"op": "latency", "latency_s": e.latency_s, "jitter_s": e.jitter_s, "uav": e.uav}
    if isinstance(e, LossEvent):
        return "medium", {"op": "loss", "loss": e.loss, "uav": e.uav}
    if isinstance(e, PartitionEvent):
        return "medium", {"op": "partition", "groups": e.groups}
    if isinstance(e, HealEvent):
        return "medium", {"op": "heal"}
    if isinstance(e, VehicleLinkEvent):
        req: dict[str, Any] = {"op": "fault", "uav": sysids[e.uav]}
        req.update({"cut": True} if e.state == "cut" else {"restore": True})
        return "sitl", req
    if isinstance(e, RcModeEvent):
        return "sitl", {"op": "rc_mode", "uav": sysids[e.uav], "mode": e.mode}
    if isinstance(e, BatteryEvent):
        return "sitl", {"op": "battery", "uav": sysids[e.uav], "remaining_pct": e.remaining_pct}
    if isinstance(e, GpsDegradeEvent):
        return "sitl", {"op": "gps", "uav": sysids[e.uav], "fix_type": e.fix_type, "eph_m": e.eph_m, "ekf_ok": e.ekf_ok}
    if isinstance(e, FreezeEvent):
        return "launcher", {"op": e.action, "uav": e.uav}
    if isinstance(e, CrashEvent):
        return "launcher", {"op": "crash", "uav": e.uav, "restart_after_s": e.restart_after_s}
    raise ValueError(f"{e.action} is not a fault")


def event_record(e: Any) -> dict[str, Any]:
    """The ``events.jsonl`` record of an event, with the fields the virtual swarm writes."""
    rec: dict[str, Any] = {"t": 0.0, "kind": "fault", "action": e.action}
    if isinstance(e, CutEvent | InsertEvent | FreezeEvent):
        rec["uav"] = e.uav
    elif isinstance(e, CrashEvent):
        rec["uav"] = e.uav
        if e.restart_after_s is not None:
            rec["restart_after_s"] = e.restart_after_s
    elif isinstance(e, LatencyEvent):
        rec.update(latency_s=e.latency_s, jitter_s=e.jitter_s, uav=e.uav)
    elif isinstance(e, LossEvent):
        rec.update(loss=e.loss, uav=e.uav)
    elif isinstance(e, PartitionEvent):
        rec["groups"] = e.groups
    elif isinstance(e, VehicleLinkEvent):
        rec.update(uav=e.uav, state=e.state)
    elif isinstance(e, RcModeEvent):
        rec.update(uav=e.uav, mode=e.mode)
    elif isinstance(e, BatteryEvent):
        rec.update(uav=e.uav, remaining_pct=e.remaining_pct)
    elif isinstance(e, GpsDegradeEvent):
        rec.update(uav=e.uav, fix_type=e.fix_type, eph_m=e.eph_m, ekf_ok=e.ekf_ok)
    return rec


# -- argument types ----------------------------------------------------------------------
def _time_span(text: str, what: str, example: str, limit_s: float) -> float:
    """``200ms``, ``0.2s`` or ``0.2`` (seconds) to seconds, at most ``limit_s``."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*(ms|s)?\s*", text)
    if not m:
        raise argparse.ArgumentTypeError(f"{text!r} is not a {what} (e.g. {example})")
    v = float(m.group(1)) / (1000.0 if m.group(2) == "ms" else 1.0)
    if v > limit_s:
        raise argparse.ArgumentTypeError(f"{text!r}: at most {limit_s:g} s")
    return v


def duration(text: str) -> float:
    """A latency or jitter: ``200ms``, ``0.2s`` or ``0.2`` (seconds), at most 10 s."""
    return _time_span(text, "duration", "200ms, 0.2s", 10.0)


def _within(text: str, lo: float, hi: float, lo_open: bool = False, unit: str = "") -> float:
    """A finite number in [lo, hi] (or (lo, hi] when ``lo_open``), else a usage error that says which."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(v) and (lo < v if lo_open else lo <= v) and v <= hi):
        raise argparse.ArgumentTypeError(f"{text!r} must be within {'(' if lo_open else '['}{lo:g}, {hi:g}]{unit}")
    return v


def probability(text: str) -> float:
    return _within(text, 0.0, 1.0)


def seconds(text: str) -> float:
    """A delay in seconds (``10``, ``10s``, ``500ms``), at most an hour."""
    return _time_span(text, "delay", "10, 10s", 3600.0)


def uav_id(text: str) -> int:
    if not text.strip().isdigit():
        raise argparse.ArgumentTypeError(f"{text!r} is not a UAV ID")
    return int(text)


def group(text: str) -> list[int]:
    try:
        ids = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of UAV IDs") from None
    if not ids:
        raise argparse.ArgumentTypeError("empty group")
    return ids


def hostport(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"{text!r} is not HOST:PORT")
    return host, int(port)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    where = _Parser(add_help=False)
    where.add_argument("--run", type=Path, default=argparse.SUPPRESS, metavar="RUN_DIR", help="a uav-launch run directory (its control.json)")
    where.add_argument("--control", type=hostport, default=argparse.SUPPRESS, metavar="HOST:PORT", help="the medium's control interface")
    where.add_argument("--sitl-control", type=hostport, default=argparse.SUPPRESS, metavar="HOST:PORT", help="the sitl's control interface")
    where.add_argument("--launcher-control", type=hostport, default=argparse.SUPPRESS, metavar="HOST:PORT",
                       help="uav-launch's control interface (freeze, thaw, crash)")
    where.add_argument("--json", action="store_true", default=argparse.SUPPRESS, help="print the reply as JSON")
    where.add_argument("--key-file", type=Path, default=argparse.SUPPRESS, metavar="FILE",
                       help="the swarm key that signs requests (default: RUN_DIR/swarm.key)")
    p = _Parser(prog="uav-fault", description="Inject radio and vehicle-link faults into a running swarm.", parents=[where])
    sub = p.add_subparsers(dest="action", required=True, parser_class=_Parser)
    for name in ("cut", "restore"):
        s = sub.add_parser(name, parents=[where], help=f"{name} one UAV's radio (both directions)")
        s.add_argument("uav", type=uav_id)
    s = sub.add_parser("latency", parents=[where], help="one-way delay of every link, or of one UAV's links")
    s.add_argument("latency_s", type=duration, metavar="LATENCY")
    s.add_argument("--jitter", dest="jitter_s", type=duration, default=0.0)
    s.add_argument("--uav", type=uav_id, default=None)
    s = sub.add_parser("loss", parents=[where], help="drop probability of every link, or of one UAV's links")
    s.add_argument("loss", type=probability)
    s.add_argument("--uav", type=uav_id, default=None)
    s = sub.add_parser("partition", parents=[where], help="split the swarm into groups: 514,515 516,517")
    s.add_argument("groups", type=group, nargs="+", metavar="GROUP")
    sub.add_parser("heal", parents=[where], help="end a partition")
    s = sub.add_parser("vehicle-link", parents=[where], help="cut or restore the link between a UAV's agent and its vehicle")
    s.add_argument("state", choices=("cut", "restore"))
    s.add_argument("uav", type=uav_id)
    for name, what in (("freeze", "pause one UAV's agent (SIGSTOP), as a hung companion computer"),
                       ("thaw", "resume a frozen agent (SIGCONT)")):
        s = sub.add_parser(name, parents=[where], help=what)
        s.add_argument("uav", type=uav_id)
    s = sub.add_parser("crash", parents=[where], help="kill one UAV's agent (SIGKILL), optionally starting it again")
    s.add_argument("uav", type=uav_id)
    s.add_argument("--restart-after", dest="restart_after_s", type=seconds, default=None, metavar="S",
                   help="start the same agent again S seconds later")
    s = sub.add_parser("stop", parents=[where], help="every agent holds, or lands, where its vehicle is (signed)")
    how = s.add_mutually_exclusive_group(required=True)
    how.add_argument("--hold", dest="stop_action", action="store_const", const="hold")
    how.add_argument("--land", dest="stop_action", action="store_const", const="land")
    s.add_argument("--agent", dest="agents", type=hostport, action="append", default=None, metavar="HOST:PORT",
                   help="an agent's status socket (repeatable; default: every agent of --run)")
    s = sub.add_parser("rc-mode", parents=[where], help="a pilot's RC mode switch on one UAV's vehicle")
    s.add_argument("mode", type=str.upper, choices=("GUIDED", "LOITER", "POSHOLD", "ALT_HOLD", "STABILIZE", "BRAKE", "LAND"))
    s.add_argument("uav", type=uav_id)
    s = sub.add_parser("battery", parents=[where], help="the charge left on one UAV's battery, percent")
    s.add_argument("remaining_pct", type=percent, metavar="PERCENT")
    s.add_argument("uav", type=uav_id)
    s = sub.add_parser("gps-degrade", parents=[where], help="what one UAV's GPS and EKF report from now on")
    s.add_argument("uav", type=uav_id)
    s.add_argument("--fix", dest="fix_type", type=int, choices=range(7), default=3, metavar="0-6")
    s.add_argument("--eph", dest="eph_m", type=accuracy, default=1.2, metavar="M", help="horizontal accuracy, metres")
    s.add_argument("--ekf-bad", dest="ekf_ok", action="store_false", help="the EKF loses its absolute position")
    sub.add_parser("status", parents=[where], help="what is in force")
    return p


def accuracy(text: str) -> float:
    """A horizontal accuracy in metres: above 0, at most 650 (GPS_RAW_INT's eph range)."""
    return _within(text, 0.0, 650.0, lo_open=True, unit=" m")


def percent(text: str) -> float:
    return _within(text, 0.0, 100.0)


# -- the command ------------------------------------------------------------------------
Address = tuple[str, int]


def _endpoints(args: argparse.Namespace) -> tuple[dict[str, Address], Path | None]:
    """Where the medium, the sitl and the launcher listen: flags, else control.json, else defaults."""
    given = {"medium": getattr(args, "control", None), "sitl": getattr(args, "sitl_control", None),
             "launcher": getattr(args, "launcher_control", None)}
    run = getattr(args, "run", None)
    if run is not None:
        f = run / "control.json"
        try:
            info = json.loads(f.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise UsageError(f"--run {run}: cannot read {f}: {exc}") from None
        for part in given:
            if given[part] is None and part in info:
                given[part] = tuple(info[part]["control"])
    defaults = {"medium": DEFAULT_CONTROL, "sitl": SITL_DEFAULT, "launcher": LAUNCHER_DEFAULT}
    return {part: given[part] or defaults[part] for part in given}, run


def _keys(args: argparse.Namespace, run_dir: Path | None) -> SimpleKeys | None:
    """The swarm key that signs: --key-file, else the run's swarm.key, else none (a keyless swarm)."""
    path = getattr(args, "key_file", None)
    if path is None and run_dir is not None and (run_dir / "swarm.key").exists():
        path = run_dir / "swarm.key"
    if path is None:
        return None
    try:
        return SimpleKeys(*load_keys(path))
    except KeyFileError as exc:
        raise UsageError(f"--key-file {exc}") from None


def _call(where: tuple[str, int], what: str, req: dict, keys: SimpleKeys | None = None) -> dict:
    if req.get("op") not in ("status", "ping"):
        req = signed_now(keys, req)
    try:
        reply = request_sync(where[0], where[1], req, timeout=5.0)
    except (OSError, ValueError) as exc:
        raise ConnectionError(f"cannot reach the {what} at {where[0]}:{where[1]}: {exc}") from None
    if not reply.get("ok"):
        raise ConnectionError(f"the {what} refused {req['op']}: {reply.get('error')}")
    return reply


def _check_uavs(args: argparse.Namespace, known: list[int]) -> None:
    named = [u for g in args.groups for u in g] if args.action == "partition" else [getattr(args, "uav", None)]
    for u in named:
        if u is not None and u not in known:
            raise UsageError(f"unknown UAV {u} (this swarm has {', '.join(map(str, known))})")
    if args.action == "partition" and len(set(named)) != len(named):
        raise UsageError("partition: a UAV is in more than one group")
    if args.action == "partition" and len(args.groups) < 2:
        raise UsageError("partition: give at least two groups")


def _event(args: argparse.Namespace):
    a = args.action
    if a in ("cut", "restore"):
        return CutEvent(at_s=0, action=a, uav=args.uav)
    if a == "latency":
        return LatencyEvent(at_s=0, action=a, latency_s=args.latency_s, jitter_s=args.jitter_s, uav=args.uav)
    if a == "loss":
        return LossEvent(at_s=0, action=a, loss=args.loss, uav=args.uav)
    if a == "partition":
        return PartitionEvent(at_s=0, action=a, groups=args.groups)
    if a == "heal":
        return HealEvent(at_s=0, action=a)
    if a in ("freeze", "thaw"):
        return FreezeEvent(at_s=0, action=a, uav=args.uav)
    if a == "crash":
        return CrashEvent(at_s=0, action=a, uav=args.uav, restart_after_s=args.restart_after_s)
    if a == "rc-mode":
        return RcModeEvent(at_s=0, action=a, uav=args.uav, mode=args.mode)
    if a == "battery":
        return BatteryEvent(at_s=0, action=a, uav=args.uav, remaining_pct=args.remaining_pct)
    if a == "gps-degrade":
        return GpsDegradeEvent(at_s=0, action=a, uav=args.uav, fix_type=args.fix_type, eph_m=args.eph_m, ekf_ok=args.ekf_ok)
    return VehicleLinkEvent(at_s=0, action=a, state=args.state, uav=args.uav)


def _status(medium: dict, sitl: dict | None, uavs: list[int]) -> str:
    r = medium["radio"]
    lines = [f"radio default: latency {r['default']['latency_s'] * 1000:.0f} ms, jitter {r['default']['jitter_s'] * 1000:.0f} ms, loss {r['default']['loss']}"]
    for u, c in r["per_uav"].items():
        lines.append(f"radio UAV {u}: latency {c['latency_s'] * 1000:.0f} ms, jitter {c['jitter_s'] * 1000:.0f} ms, loss {c['loss']}")
    lines.append(f"radio cut: {', '.join(map(str, r['cut'])) or 'none'}")
    lines.append(f"partition: {' | '.join(','.join(map(str, g)) for g in r['partition']) if r['partition'] else 'none'}")
    if sitl is not None:
        by_sysid = {v["sysid"]: v for v in sitl["vehicles"]}
        for u, sid in sysid_map(uavs).items():
            f = by_sysid.get(sid, {}).get("faults")
            if f and (f.get("cut") or f.get("latency_s") or f.get("loss")):
                lines.append(f"vehicle link UAV {u}: {'CUT' if f.get('cut') else ''} latency {f.get('latency_s', 0)} s loss {f.get('loss', 0)}".replace("  ", " "))
    c = medium.get("counters", {})
    lines.append(f"medium: {c.get('datagrams_in', 0)} in, {c.get('delivered', 0)} delivered, {c.get('blocked', 0)} blocked, {c.get('garbage', 0)} garbage")
    return "\n".join(lines)


def _journal(run: Path | None, e: Any) -> None:
    """Note a live fault in the run directory, so the launcher puts it in events.jsonl."""
    if run is None:
        return
    rec = event_record(e)
    rec["unix"] = time.time()
    try:
        with (run / "faults.jsonl").open("a") as f:
            f.write(json.dumps(rec) + "\n")
    except OSError:
        pass


NOTE_TIMEOUT_S = 3.0  # the launcher serves requests from its loop, which polls every 0.1 s


def _note(launcher: Address, e: Any, keys: SimpleKeys | None) -> None:
    """Tell the launcher what was done, so its event lines show it beside the scenario's.
    Best effort: the fault is in force whether or not a launcher is there to show it."""
    with contextlib.suppress(OSError, ValueError):
        request_sync(launcher[0], launcher[1], signed_now(keys, {"op": "note", "event": event_record(e)}),
                     timeout=NOTE_TIMEOUT_S)


STOP_TRIES = 5
STOP_REPLY_S = 0.5


def _agents(args: argparse.Namespace, run_dir: Path | None) -> dict[str, Address]:
    """Every agent's status socket: --agent, else control.json's agents."""
    if args.agents:
        return {f"{h}:{p}": (h, p) for h, p in args.agents}
    if run_dir is None:
        raise UsageError("stop: give --run RUN_DIR or --agent HOST:PORT for each agent")
    info = json.loads((run_dir / "control.json").read_text())
    return {u: (a["status"][0], int(a["status"][1])) for u, a in info.get("agents", {}).items()}


def stop_agent(where: Address, action: str, keys: SimpleKeys | None) -> dict | None:
    """One agent's confirmed stop, or None. Each try is signed anew (a fresh nonce), since a
    retry of the same request would be refused as a replay if the first one arrived."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(STOP_REPLY_S)
        for _ in range(STOP_TRIES):
            req = signed_now(keys, {"op": "stop", "action": action})
            try:
                s.sendto(json.dumps(req).encode(), where)
                reply = json.loads(s.recvfrom(65536)[0])
            except (OSError, ValueError):
                continue
            if reply.get("ok") or "refused" in str(reply.get("error", "")):
                return reply
    return None


def swarm_stop(args: argparse.Namespace, run_dir: Path | None) -> str:
    """Send the signed stop to every agent; ConnectionError unless every one confirmed."""
    keys = _keys(args, run_dir)
    replies = {u: stop_agent(at, args.stop_action, keys) for u, at in _agents(args, run_dir).items()}
    failed = {u: (r or {}).get("error", "no reply") for u, r in replies.items() if not (r and r.get("ok"))}
    if getattr(args, "json", False) and not failed:
        return json.dumps(replies)
    if failed:
        raise ConnectionError(f"stop --{args.stop_action}: not confirmed by " + ", ".join(f"{u} ({e})" for u, e in failed.items()))
    return f"stop --{args.stop_action}: confirmed by {', '.join(replies)}"


def _hint(args: argparse.Namespace, run_dir: Path | None) -> str:
    """What to try when the swarm cannot be reached at the default addresses."""
    if run_dir is not None:
        return " (has that run ended?)"
    return (" (is a swarm running? give its run directory, --run RUN_DIR, and uav-fault reads every "
            "address from its control.json)")


def run(args: argparse.Namespace) -> str:
    at, run_dir = _endpoints(args)
    try:
        return _run(args, at, run_dir)
    except ConnectionError as exc:
        if "cannot reach" in str(exc):
            raise ConnectionError(f"{exc}{_hint(args, run_dir)}") from None
        raise


SITL_ONLY = ("vehicle-link", "battery", "gps-degrade")  # uav-sitl controls ArduCopter SITL has no counterpart for


def fault_request(e: Any, sysids: dict[int, int], arducopter: bool) -> tuple[str, dict]:
    """event_request for the run's autopilot: on ArduCopter SITL a pilot's switch goes to the
    launcher, whose tap sets the firmware's mode (the launcher's ``rc_mode``)."""
    if arducopter and isinstance(e, RcModeEvent):
        return "launcher", {"op": "rc_mode", "uav": e.uav, "mode": e.mode}
    return event_request(e, sysids)


def _flies_arducopter(run_dir: Path | None) -> bool:
    """The run (control.json) flies ArduCopter SITL processes, not uav-sitl."""
    if run_dir is None:
        return False
    try:
        return "arducopter" in json.loads((run_dir / "control.json").read_text())
    except (OSError, json.JSONDecodeError):
        return False


def _run(args: argparse.Namespace, at: dict[str, Address], run_dir: Path | None) -> str:
    if args.action == "stop":
        return swarm_stop(args, run_dir)
    arducopter = _flies_arducopter(run_dir)
    if arducopter and args.action in SITL_ONLY:
        raise UsageError(f"{args.action}: a control of uav-sitl; run {run_dir} flies ArduCopter SITL, "
                         f"which has none (docs/ardupilot.md)")
    medium_at, sitl_at = at["medium"], at["sitl"]
    status = _call(medium_at, "medium", {"op": "status"})
    uavs = [int(u) for u in status["uavs"]]
    if args.action == "status":
        try:
            sitl = request_sync(sitl_at[0], sitl_at[1], {"op": "status"}, timeout=5.0)
        except (OSError, ValueError):
            sitl = None
        return json.dumps({"medium": status, "sitl": sitl}) if getattr(args, "json", False) else _status(status, sitl, uavs)
    _check_uavs(args, uavs)
    e = _event(args)
    target, req = fault_request(e, sysid_map(uavs), arducopter)
    keys = _keys(args, run_dir)
    reply = _call(at[target], target, req, keys)
    _journal(run_dir, e)
    if target != "launcher":  # the launcher logs its own (companion) faults already
        _note(at["launcher"], e, keys)
    if getattr(args, "json", False):
        return json.dumps(reply)
    if target == "medium":
        return _status(reply, None, uavs)
    if target == "launcher" and not isinstance(e, RcModeEvent):
        return f"agent of UAV {e.uav}: {e.action}" + (f", restart in {e.restart_after_s:g} s" if getattr(e, "restart_after_s", None) is not None else "")
    if isinstance(e, VehicleLinkEvent):
        return f"vehicle link of UAV {e.uav}: {e.state}"
    return f"vehicle of UAV {e.uav}: {e.action} " + " ".join(f"{k}={v}" for k, v in e.model_dump(exclude={"at_s", "action", "uav"}).items())


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        print(run(args))
    except UsageError as exc:
        print(f"uav-fault: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except ConnectionError as exc:
        print(f"uav-fault: {exc}", file=sys.stderr)
        return EXIT_FAILED
    return 0


if __name__ == "__main__":
    sys.exit(main())
