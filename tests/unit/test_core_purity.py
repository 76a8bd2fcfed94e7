"""The protocol core imports no clock, socket, event loop, thread or global randomness."""
import ast
from pathlib import Path

import pytest

CORE = ["heartbeat", "fusion", "detection", "replacement", "recovery", "mission", "core", "config", "avoidance"]
FORBIDDEN = {"asyncio", "socket", "time", "random", "threading", "selectors", "uvloop", "datetime", "os", "subprocess"}
ROOT = Path(__file__).resolve().parents[2] / "agent"


def imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("module", CORE)
def test_core_module_is_pure(module):
    path = ROOT / f"{module}.py"
    if not path.exists():
        pytest.skip(f"agent/{module}.py not written yet")
    bad = imported_modules(path) & FORBIDDEN
    assert not bad, f"agent/{module}.py imports {bad}"


def test_numpy_randomness_is_not_used_unseeded_in_the_core():
    for module in CORE:
        path = ROOT / f"{module}.py"
        if path.exists():
            src = path.read_text()
            assert "np.random." not in src.replace("np.random.Generator", ""), module
