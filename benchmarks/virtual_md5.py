"""Fingerprints of the virtual runs: md5 of events.jsonl and telemetry.csv.

A refactoring that must not change behaviour keeps these byte for byte. Runs the three
paper cases, the six-UAV experiment, the demo and a 100-UAV grid (about a minute), or the
scenarios named on the command line (paths, or ``grid-100``).

    .venv/bin/python benchmarks/virtual_md5.py [--fast]
"""
from __future__ import annotations

import hashlib
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from launcher.rundir import write_run  # noqa: E402
from launcher.scenario import load_scenario, scenario_from_dict  # noqa: E402
from launcher.virtual import VirtualSwarm  # noqa: E402

CASES = ["paper-case1", "paper-case2", "paper-case3", "experiment-6uav", "quick"]


def fingerprint(name: str) -> tuple[str, str]:
    if name.startswith("grid-"):
        from benchmarks.bench_core import big_swarm

        scn = scenario_from_dict(big_swarm(int(name.split("-")[1])))
    else:
        scn = load_scenario(ROOT / "configs" / f"{name}.toml")
    swarm = VirtualSwarm(scn)
    rec = swarm.run()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        write_run(out, {}, rec.events, rec.telemetry)
        return tuple(hashlib.md5((out / f).read_bytes()).hexdigest() for f in ("events.jsonl", "telemetry.csv"))  # type: ignore[return-value]


def main(argv: list[str]) -> None:
    names = [a for a in argv if not a.startswith("--")] or CASES + ([] if "--fast" in argv else ["grid-100"])
    for name in names:
        ev, tel = fingerprint(name)
        print(f"{name:18} events {ev}  telemetry {tel}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
