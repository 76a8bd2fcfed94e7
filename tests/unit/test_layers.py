"""The layers hold: the import contracts in pyproject.toml pass on the tree, and each one fails
when a module breaks it.

The contracts are import-linter's, run as the ``lint-imports`` command on a copy of the
packages: the copy gets one deliberate bad import per contract, so a contract that could not
fail (a misspelt module, a package that moved) fails this test instead of passing silently.
"""
from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ["agent", "sitl", "launcher", "mavkit"]
LINT = Path(sys.executable).with_name("lint-imports")
CONTRACTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]

# One bad import per contract, by contract name: (module file to append to, the import).
BREAKS = {
    "the protocol core is pure": ("agent/protocol/fusion.py", "import socket"),
    "the simulator never imports": ("sitl/model.py", "import agent.protocol.heartbeat"),
    "the agent never imports the launcher": ("agent/daemon.py", "import launcher.radio"),
    "mavkit, shared by agent and simulator": ("mavkit/net.py", "import sitl.model"),
}


def lint(tree: Path) -> subprocess.CompletedProcess[str]:
    config = tree / "pyproject.toml"
    shutil.copyfile(ROOT / "pyproject.toml", config)
    return subprocess.run([str(LINT), str(config), "--no-cache"], cwd=tree, capture_output=True, text=True,
                          env={"PYTHONPATH": str(tree), "PATH": "/usr/bin:/bin"}, timeout=120)


def copy_tree(tmp_path: Path) -> Path:
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    return tmp_path


def test_every_contract_has_a_deliberate_break():
    names = [c["name"] for c in CONTRACTS]
    assert len(names) == len(BREAKS)
    for key in BREAKS:
        assert sum(n.startswith(key) for n in names) == 1, key


def test_the_tree_keeps_every_contract(tmp_path):
    done = lint(copy_tree(tmp_path))
    assert done.returncode == 0, done.stdout + done.stderr
    assert f"{len(CONTRACTS)} kept, 0 broken" in done.stdout


@pytest.mark.parametrize("contract", sorted(BREAKS))
def test_a_bad_import_breaks_its_contract(tmp_path, contract):
    tree = copy_tree(tmp_path)
    module, line = BREAKS[contract]
    with (tree / module).open("a") as f:
        f.write(f"\n{line}  # deliberately against the layers\n")
    done = lint(tree)
    assert done.returncode != 0
    assert f"{len(CONTRACTS) - 1} kept, 1 broken" in done.stdout, done.stdout
    broken = done.stdout.split("Broken contracts", 1)[1]
    assert contract in broken
