"""uav-demo: the short swarm demo, with no flags needed.

Runs configs/quick.toml with real processes (uav-sitl, the radio medium and four uav-agent
processes): one high-priority UAV is cut off, the nearest low-priority UAV takes its
target, the cut UAV reconnects and takes a free target, and everyone lands. The run
directory (summary, events, telemetry, plots) goes to runs/quick.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="uav-demo", description=__doc__.splitlines()[0])
    p.add_argument("--virtual", action="store_true", help="run in virtual time instead (a second of wall time)")
    p.add_argument("--scenario", type=Path, default=CONFIGS / "quick.toml",
                   help="scenario TOML file to fly instead (default: the packaged configs/quick.toml)")
    p.add_argument("--out", type=Path, default=Path("runs") / "quick", help="run directory (default runs/quick)")
    args = p.parse_args(argv)
    from launcher.cli import main as launch

    return launch([str(args.scenario), "--out", str(args.out), *(["--virtual"] if args.virtual else [])])


if __name__ == "__main__":
    sys.exit(main())
