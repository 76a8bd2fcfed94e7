"""`uav-launch SCENARIO --virtual` end to end, plots included, against an older commit's code.

Both trees run the same command with this venv's interpreter, alternating, on the same
machine at the same time, so load from elsewhere falls on both alike. The old tree is the
given commit's files (``git archive``) put first on ``PYTHONPATH``. Each run's wall time is
split into the part before the plots (imports, the virtual run, summary, run directory) and
the plots (the run directory's PNGs written after ``summary.json``); the command's CPU time
(user + system) is printed too, since on a shared machine it varies far less than wall time.

    .venv/bin/python benchmarks/bench_launch_virtual.py --old 495c9d1 --runs 3
    .venv/bin/python benchmarks/bench_launch_virtual.py --old 495c9d1 --scenario configs/quick.toml
    .venv/bin/python benchmarks/bench_launch_virtual.py --old 495c9d1 --plots-only --runs 5

``--plots-only`` renders one run directory's four PNGs with each tree's ``render_all``, in
a process of its own each time, and reports the CPU time of the rendering alone (imports
apart), which a loaded machine disturbs least.
"""
from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PNGS = ("paths_2d.png", "paths_3d.png", "separation.png", "timeline.png")


def export(commit: str, into: Path) -> Path:
    """The commit's tree as plain files."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", commit], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def one_run(tree: Path, scenario: Path, out: Path) -> tuple[float, float, float]:
    """(wall time of the whole command, of which the plots, CPU time of the command), seconds."""
    env = {**os.environ, "PYTHONPATH": str(tree), "UAV_LAUNCH_GCS": "off"}
    code = f"import sys; sys.path.insert(0, {str(tree)!r}); from launcher.cli import main; sys.exit(main())"
    t0, cpu0 = time.time(), _children_cpu()
    r = subprocess.run([sys.executable, "-c", code, str(scenario), "--virtual", "--out", str(out)], env=env, cwd=tree,
                       capture_output=True, text=True)
    wall, cpu = time.time() - t0, _children_cpu() - cpu0
    if r.returncode not in (0, 1):
        raise SystemExit(f"{tree}: exit {r.returncode}\n{r.stderr}")
    summary_at = (out / "summary.json").stat().st_mtime
    plots_end = max((out / n).stat().st_mtime for n in PNGS)
    return wall, plots_end - summary_at, cpu


RENDER = """
import sys, time
sys.path.insert(0, sys.argv[1])
from pathlib import Path
c0 = time.process_time()
from launcher.plots import render_all
from launcher.scenario import load_scenario
c1, w1 = time.process_time(), time.perf_counter()
render_all(Path(sys.argv[2]), load_scenario(sys.argv[3]))
print(time.process_time() - c1, time.perf_counter() - w1, c1 - c0)
"""


def plots_only(trees: dict[str, Path], scenario: Path, runs: int, tmp: Path) -> None:
    """CPU and wall time of render_all alone, each tree in turn, on one run directory."""
    run_dir = tmp / "shared"
    one_run(trees["new"], scenario, run_dir)
    got: dict[str, list[tuple[float, ...]]] = {n: [] for n in trees}
    for k in range(runs):
        for name, tree in trees.items():
            r = subprocess.run([sys.executable, "-c", RENDER, str(tree), str(run_dir), str(scenario)], cwd=tree,
                               capture_output=True, text=True, check=True)
            got[name].append(tuple(float(v) for v in r.stdout.split()))
            cpu, wall, imp = got[name][-1]
            print(f"run {k + 1} {name}: render_all {cpu:.2f} s CPU, {wall:.2f} s wall (imports {imp:.2f} s CPU)", flush=True)
    med = {n: (statistics.median(x[0] for x in v), statistics.median(x[1] for x in v)) for n, v in got.items()}
    for n, (cpu, wall) in med.items():
        print(f"{n}: median render_all {cpu:.2f} s CPU, {wall:.2f} s wall")
    print(f"speed-up of render_all: {med['old'][0] / med['new'][0]:.2f}x CPU, {med['old'][1] / med['new'][1]:.2f}x wall")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--old", required=True, help="the commit to compare with (e.g. the branch's base)")
    p.add_argument("--scenario", type=Path, default=ROOT / "configs" / "paper-case1.toml")
    p.add_argument("--runs", type=int, default=3, help="runs of each tree, alternating (default 3)")
    p.add_argument("--plots-only", action="store_true", help="time render_all alone on one run directory")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "old").mkdir()
        trees = {"old": export(args.old, Path(tmp) / "old"), "new": ROOT}
        if args.plots_only:
            plots_only(trees, args.scenario.resolve(), args.runs, Path(tmp))
            return 0
        times: dict[str, list[tuple[float, float, float]]] = {"old": [], "new": []}
        for k in range(args.runs):
            for name, tree in trees.items():
                times[name].append(one_run(tree, args.scenario.resolve(), Path(tmp) / f"{name}-{k}"))
                w, pl, cpu = times[name][-1]
                print(f"run {k + 1} {name}: {w:.2f} s wall (plots {pl:.2f} s), {cpu:.2f} s CPU", flush=True)
    med = {n: tuple(statistics.median(x[i] for x in ts) for i in range(3)) for n, ts in times.items()}
    for n, (w, pl, cpu) in med.items():
        print(f"{n}: median {w:.2f} s wall, plots {pl:.2f} s, before the plots {w - pl:.2f} s; {cpu:.2f} s CPU")
    o, n_ = med["old"], med["new"]
    print(f"speed-up: whole command {o[0] / n_[0]:.2f}x wall, {o[2] / n_[2]:.2f}x CPU; plots {o[1] / max(n_[1], 1e-9):.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
