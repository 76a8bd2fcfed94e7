"""Command-line messages and exit codes a user meets first: uav-report, uav-demo, uav-fault."""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from launcher import demo, report
from tests.conftest import free_udp_port

BIN = Path(sys.executable).parent


def summary(violations: list[str], restored_at_s: float | None) -> dict:
    """A run's summary.json as summarize() writes it, with one loss."""
    return {
        "scenario": "t", "mode": "virtual", "seed": 1, "duration_s": 100.0, "final_assignment": {"0": 2},
        "losses": [{"uav": 2, "target": 0, "cut_at_s": 20.0, "restored_at_s": restored_at_s, "detected_at_s": {},
                    "replacement": None, "recovery": None}],
        "min_separation_m": 12.0, "violations": violations,
    }


def write_run(tmp_path: Path, **kw) -> Path:
    (tmp_path / "summary.json").write_text(json.dumps(summary(**kw)))
    return tmp_path


def test_report_of_a_missing_directory_says_so(capsys) -> None:
    assert report.main(["/nonexistent/run"]) == 2
    err = capsys.readouterr().err
    assert "/nonexistent/run: no such directory" in err and "this directory" not in err


def test_report_of_a_directory_without_summary_says_what_it_is(tmp_path: Path, capsys) -> None:
    assert report.main([str(tmp_path)]) == 2
    assert "no summary.json in this directory (not a uav-launch run directory" in capsys.readouterr().err


def test_report_exits_1_on_violations_as_uav_launch_does(tmp_path: Path, capsys) -> None:
    assert report.main([str(write_run(tmp_path, violations=["T0 unserved for 30 s"], restored_at_s=75.0)), "--no-plots"]) == 1
    out = capsys.readouterr().out
    assert "T0 unserved for 30 s" in out
    assert "restored at 75.0 s" in " ".join(out.split())  # the unit, not a bare 75.0


def test_report_exits_0_without_violations_and_names_a_loss_never_restored(tmp_path: Path, capsys) -> None:
    assert report.main([str(write_run(tmp_path, violations=[], restored_at_s=None)), "--no-plots"]) == 0
    assert "never restored" in " ".join(capsys.readouterr().out.split())


@pytest.mark.parametrize("main, option", [(report.main, "run_dir"), (demo.main, "--scenario"), (demo.main, "--out")])
def test_every_argument_has_help(main, option: str, capsys) -> None:
    with pytest.raises(SystemExit):
        main(["--help"])
    lines = capsys.readouterr().out.splitlines()
    line = next(i for i, text in enumerate(lines) if text.strip().startswith(option))
    rest = re.sub(r"^ [A-Z_]+", "", lines[line].strip()[len(option):])  # drop the metavar
    described = rest.strip() or lines[line + 1].strip()
    assert described and not described.startswith("-"), lines[line:line + 2]


def test_fault_without_a_swarm_suggests_run() -> None:
    port = free_udp_port()  # nothing listens on TCP there either, most likely; a reply would fail the test loudly
    r = subprocess.run([str(BIN / "uav-fault"), "--control", f"127.0.0.1:{port}", "status"], capture_output=True,
                       text=True, timeout=30)
    assert r.returncode == 1
    assert f"cannot reach the medium at 127.0.0.1:{port}" in r.stderr and "--run RUN_DIR" in r.stderr


def test_fault_on_a_run_that_has_ended_says_so(tmp_path: Path) -> None:
    port = free_udp_port()
    (tmp_path / "control.json").write_text(json.dumps({"medium": {"control": ["127.0.0.1", port]}}))
    r = subprocess.run([str(BIN / "uav-fault"), "--run", str(tmp_path), "status"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 1
    assert f"cannot reach the medium at 127.0.0.1:{port}" in r.stderr and "has that run ended?" in r.stderr


def test_a_bad_gcs_default_from_the_environment_is_a_usage_error(monkeypatch, capsys) -> None:
    from launcher import cli

    monkeypatch.setenv("UAV_LAUNCH_GCS", "bogus")
    with pytest.raises(SystemExit) as exc:
        cli.main([str(Path(__file__).resolve().parents[2] / "configs" / "quick.toml")])
    assert exc.value.code == 2 and "$UAV_LAUNCH_GCS='bogus'" in capsys.readouterr().err
