"""uav-launch: run a scenario in virtual time (--virtual) or with real processes (default)."""
from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

from agent.protocol.mission import MissionFileError
from launcher.scenario import load_scenario


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="uav-launch", description="Run a swarm scenario and write a run directory.")
    p.add_argument("scenario", type=Path, help="scenario TOML file (see configs/)")
    p.add_argument("--out", type=Path, default=None, help="run directory (default runs/<scenario>-<mode>)")
    p.add_argument("--virtual", action="store_true", help="run in virtual time (no processes, seconds of wall time)")
    p.add_argument("--seed", type=int, default=None, help="random seed of the radio (default: the scenario's)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    return p


def run_virtual(scenario_path: Path, out: Path, seed: int | None, plots: bool = True) -> dict:
    from launcher.rundir import write_run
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
    shutil.copyfile(scenario_path, out / "scenario.toml")  # uav-report re-renders from it, as in real mode
    if plots:
        from launcher.plots import render_all

        render_all(out, scn)
    return summary


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    mode = "virtual" if args.virtual else "real"
    out = args.out or Path("runs") / f"{args.scenario.stem}-{mode}"
    try:
        if args.virtual:
            summary = run_virtual(args.scenario, out, args.seed, not args.no_plots)
        else:
            from launcher.real import run_real

            summary = run_real(args.scenario, out, args.seed, not args.no_plots)
    except MissionFileError as err:
        print(f"uav-launch: {err}", file=sys.stderr)
        return 2
    from launcher.report import print_summary

    print_summary(summary, out)
    return 0 if not summary["violations"] else 1


if __name__ == "__main__":
    sys.exit(main())
