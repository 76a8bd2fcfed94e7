"""docs/protocol.md's rule table names real code: each rule's module and function exist, and
every module of the core is named by some rule, so a reader finds each rule by its name."""
from __future__ import annotations

import importlib
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
HEADING = "## Rules, and where each lives"
NOT_RULES = {"__init__", "errors", "events"}  # the core's plumbing: no rule lives there


def rule_rows() -> list[tuple[str, str, str]]:
    text = (ROOT / "docs" / "protocol.md").read_text()
    section = text.split(HEADING, 1)[1].split("\n## ", 1)[0]
    rows = []
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 4 and cells[2].startswith("`agent/"):
            rows.append((cells[0], cells[2].strip("`"), cells[3].strip("`")))
    return rows


def test_the_table_is_there_and_not_empty():
    assert len(rule_rows()) >= 20


def test_every_rule_names_a_module_and_function_that_exist():
    for rule, path, function in rule_rows():
        assert (ROOT / path).is_file(), f"{rule!r}: no file {path}"
        module = importlib.import_module(path.removesuffix(".py").replace("/", "."))
        obj = module
        for part in function.split("."):
            assert hasattr(obj, part), f"{rule!r}: {path} has no {function}"
            obj = getattr(obj, part)
        assert callable(obj), f"{rule!r}: {function} is not a function"


def test_every_core_module_holds_some_rule():
    named = {Path(path).stem for _, path, _ in rule_rows()}
    core = {p.stem for p in (ROOT / "agent" / "protocol").glob("*.py")} - NOT_RULES
    assert core <= named, f"core modules no rule names: {sorted(core - named)}"


def test_the_table_cells_are_well_formed():
    for rule, path, function in rule_rows():
        assert re.fullmatch(r"agent/protocol/\w+\.py", path), path
        assert re.fullmatch(r"[A-Za-z_][\w.]*", function), function
        assert rule
