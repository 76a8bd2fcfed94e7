"""uav-report RUN_DIR: render a run's plots again and print its summary as a table."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from rich.console import Console
from rich.table import Table


def print_summary(summary: dict, run_dir: Path | None = None, console: Console | None = None) -> None:
    c = console or Console()
    head = f"[bold]{summary['scenario']}[/] ({summary['mode']}, seed {summary['seed']}, {summary['duration_s']:.0f} s"
    if "wall_time_s" in summary:
        head += f", {summary['wall_time_s']:.1f} s wall"
    c.print(head + ")")
    t = Table(title="Final assignment")
    t.add_column("target")
    t.add_column("UAV")
    for tgt, uav in summary["final_assignment"].items():
        t.add_row(f"T{tgt}", "-" if uav is None else str(uav))
    c.print(t)
    for L in summary["losses"]:
        restored = "never restored" if L["restored_at_s"] is None else f"restored at {L['restored_at_s']} s"
        lt = Table(title=f"Loss of UAV {L['uav']} (target {L['target']}) cut at {L['cut_at_s']} s, {restored}")
        lt.add_column("what")
        lt.add_column("value")
        det = L["detected_at_s"]
        if det:
            lt.add_row("detected by (after the cut)", ", ".join(f"{k} +{v - L['cut_at_s']:.1f} s" for k, v in sorted(det.items())))
        r = L["replacement"]
        lt.add_row("replacement", "none" if r is None else f"UAV {r['uav']} -> T{r['target']} decided {r['decided_at_s']:.1f} s, arrived {r['arrived_at_s']:.1f} s")
        rc = L["recovery"]
        lt.add_row("recovery", "none" if rc is None else f"T{rc['target']} at {rc['arrived_at_s']:.1f} s")
        c.print(lt)
    c.print(f"min same-layer separation: {summary['min_separation_m']} m")
    if summary["violations"]:
        c.print("[bold red]violations:[/]")
        for v in summary["violations"]:
            c.print(f"  - {v}")
    else:
        c.print("[green]no violations[/]")
    if run_dir is not None:
        c.print(f"run directory: {run_dir}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="uav-report", description="Render a run directory's plots and print its summary. "
                                "Exit codes as uav-launch's: 0 no violations, 1 violations, 2 no run directory.")
    p.add_argument("run_dir", type=Path, help="a run directory that uav-launch wrote (its summary.json)")
    p.add_argument("--no-plots", action="store_true", help="print the summary only, leave the PNG plots as they are")
    args = p.parse_args(argv)
    f = args.run_dir / "summary.json"
    if not args.run_dir.is_dir():
        print(f"uav-report: {args.run_dir}: no such directory (give a run directory of uav-launch, e.g. runs/quick)",
              file=sys.stderr)
        return 2
    if not f.exists():
        print(f"uav-report: {args.run_dir}: no summary.json in this directory (not a uav-launch run directory, "
              "or a run that did not finish)", file=sys.stderr)
        return 2
    summary = json.loads(f.read_text())
    if not args.no_plots:
        from launcher.rundir import render_plots
        from launcher.scenario import load_scenario

        scn_file = args.run_dir / "scenario.toml"
        render_plots(args.run_dir, load_scenario(scn_file) if scn_file.exists() else None)
    print_summary(summary, args.run_dir)
    return 1 if summary.get("violations") else 0  # as uav-launch exited on the same run


if __name__ == "__main__":
    sys.exit(main())
