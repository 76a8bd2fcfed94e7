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

HERE = Path(__file__).resolve().parent
DEMO = "quick.toml"


def configs_dir() -> Path | None:
    """Where the shipped scenarios are: ``launcher/configs`` in an installed package (the wheel
    maps the checkout's ``configs/`` there), else ``configs/`` of the checkout this module runs
    from (an editable install). A ``configs`` directory beside an installed package is somebody
    else's, so the checkout is recognised by its pyproject.toml."""
    for where in (HERE / "configs", HERE.parent / "configs"):
        if (where / DEMO).is_file() and (where == HERE / "configs" or (HERE.parent / "pyproject.toml").is_file()):
            return where
    return None


def shipped_hint(path: Path) -> str:
    """For a scenario file that is not there: the shipped one of that name, if any. After a
    plain install ``configs/paper-case1.toml`` exists only inside the package."""
    where = configs_dir()
    if path.exists() or where is None or not (where / path.name).is_file():
        return ""
    return f" (a scenario of that name ships with the package: {where / path.name})"


def resolve_scenario(given: Path | None) -> Path:
    """The scenario to fly. A missing one is refused here, before the launcher starts, so the
    message names this command and the fix rather than ``uav-launch`` and a site-packages path."""
    if given is not None:
        if not given.is_file():
            raise FileNotFoundError(f"--scenario {given}: file not found")
        return given
    where = configs_dir()
    if where is None:
        raise FileNotFoundError(f"the demo scenario {DEMO} is not installed with the package (expected in {HERE / 'configs'}); "
                                "reinstall it with `pip install .` from a checkout or from a wheel built there, or pass --scenario PATH")
    return where / DEMO


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="uav-demo", description=__doc__.splitlines()[0])
    p.add_argument("--virtual", action="store_true", help="run in virtual time instead (a second of wall time)")
    p.add_argument("--scenario", type=Path, default=None, metavar="TOML",
                   help=f"the scenario to fly (default: {DEMO}, shipped with the package)")
    p.add_argument("--out", type=Path, default=Path("runs") / "quick", metavar="DIR",
                   help="the run directory: summary, events, telemetry, logs, plots (default: runs/quick)")
    args = p.parse_args(argv)
    try:
        scenario = resolve_scenario(args.scenario)
    except FileNotFoundError as e:
        p.error(str(e))  # exit 2
    from launcher.cli import main as launch

    return launch([str(scenario), "--out", str(args.out), *(["--virtual"] if args.virtual else [])])


if __name__ == "__main__":
    sys.exit(main())
