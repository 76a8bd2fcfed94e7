"""uav-launch: run a scenario in virtual time (--virtual) or with real processes (default)."""
from __future__ import annotations

import argparse
import os
import shlex
import sys
import time
from pathlib import Path

from agent.protocol.mission import MissionFileError
from launcher.scenario import load_scenario

GCS_DEFAULT = "127.0.0.1:14550"  # where QGroundControl, Mission Planner and MAVProxy listen by default
GCS_ENV = "UAV_LAUNCH_GCS"  # the default of --gcs, e.g. "off" in a test suite or on a shared machine


def gcs_address(text: str) -> tuple[str, int] | None:
    """--gcs: HOST:PORT, or "off"."""
    if text.strip().lower() == "off":
        return None
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f'expected HOST:PORT or "off", got {text!r}')
    return host, int(port)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="uav-launch", description="Run a swarm scenario and write a run directory.")
    p.add_argument("scenario", type=Path, help="scenario TOML file (see configs/)")
    p.add_argument("--out", type=Path, default=None, help="run directory (default runs/<scenario>-<mode>)")
    p.add_argument("--virtual", action="store_true", help="run in virtual time (no processes, seconds of wall time)")
    p.add_argument("--seed", type=int, default=None, help="random seed of the radio (default: the scenario's)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--autopilot", choices=["sitl", "arducopter"], default="sitl",
                   help="real mode's vehicles: one uav-sitl (default) or one ArduCopter SITL process per UAV "
                        "(docs/ardupilot.md)")
    p.add_argument("--arducopter", type=Path, metavar="PATH",
                   help="the ArduCopter SITL binary (default: $UAV_ARDUCOPTER)")
    p.add_argument("--arducopter-defaults", type=Path, metavar="FILE",
                   help="its defaults file (default: copter.parm beside the binary)")
    p.add_argument("--sitl-options", metavar="OPTIONS", default="",
                   help='more uav-sitl options, one string after "=", e.g. --sitl-options="--arducopter-like '
                        '--ready-after-s 5 --gps-offset -1.2,-1.2,-2.2" (docs/sitl.md)')
    default_gcs = os.environ.get(GCS_ENV) or GCS_DEFAULT
    p.add_argument("--gcs", type=gcs_address, default=None, metavar="HOST:PORT|off",
                   help=f"real mode: every vehicle's MAVLink stream (all system IDs) to this UDP address, where a "
                        f"ground station listens; commands back must be signed with the run's vehicle.key "
                        f"(default {default_gcs}, from ${GCS_ENV} when set, else {GCS_DEFAULT})")
    return p


def run_virtual(scenario_path: Path, out: Path, seed: int | None, plots: bool = True) -> dict:
    from launcher.rundir import copy_scenario, write_run
    from launcher.summary import summarize
    from launcher.virtual import VirtualSwarm

    scn = load_scenario(scenario_path)
    t0 = time.perf_counter()
    swarm = VirtualSwarm(scn, seed)
    rec = swarm.run()
    wall = time.perf_counter() - t0
    summary = summarize(scn, "virtual", swarm.seed, rec.events, rec.telemetry, wall, separation=swarm.separation,
                        bandwidth=swarm.radio_summary())
    write_run(out, summary, rec.events, rec.telemetry)
    copy_scenario(scenario_path, out)  # uav-report re-renders from it, as in real mode
    if plots:
        from launcher.rundir import render_plots

        render_plots(out, scn)
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.gcs is None:  # not given: $UAV_LAUNCH_GCS, else where ground stations listen
        value = os.environ.get(GCS_ENV) or GCS_DEFAULT
        try:
            args.gcs = gcs_address(value)
        except argparse.ArgumentTypeError as exc:
            parser.error(f"${GCS_ENV}={value!r}: {exc}")
    mode = "virtual" if args.virtual else "real"
    if args.autopilot == "arducopter" and args.virtual:
        print("uav-launch: --autopilot arducopter flies real firmware: it cannot run with --virtual", file=sys.stderr)
        return 2
    sitl_options = shlex.split(args.sitl_options)
    if sitl_options and (args.virtual or args.autopilot != "sitl"):
        print("uav-launch: --sitl-options is for real mode's uav-sitl (not --virtual, not --autopilot arducopter)",
              file=sys.stderr)
        return 2
    out = args.out or Path("runs") / f"{args.scenario.stem}-{mode}"
    try:
        if args.virtual:
            summary = run_virtual(args.scenario, out, args.seed, not args.no_plots)
        else:
            from launcher.ardupilot import ArduPilotError, ArduPilotSetup
            from launcher.real import check_sitl_options, run_real
            from mavkit.errors import UsageError

            try:
                setup = (ArduPilotSetup.resolve(args.arducopter, args.arducopter_defaults)
                         if args.autopilot == "arducopter" else None)
                check_sitl_options(sitl_options, len(load_scenario(args.scenario).mission_file.uavs))
            except (ArduPilotError, UsageError) as err:
                print(f"uav-launch: {err}", file=sys.stderr)
                return 2
            summary = run_real(args.scenario, out, args.seed, not args.no_plots, arducopter=setup,
                               sitl_options=sitl_options, gcs=args.gcs)
    except MissionFileError as err:
        from launcher.demo import shipped_hint

        print(f"uav-launch: {err}{shipped_hint(args.scenario)}", file=sys.stderr)
        return 2
    from launcher.report import print_summary

    print_summary(summary, out)
    return 0 if not summary["violations"] else 1


if __name__ == "__main__":
    sys.exit(main())
