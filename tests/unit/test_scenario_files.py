"""Scenario and mission files: every shipped one loads; bad ones name the file, the field and the problem."""
from pathlib import Path

import pytest

from agent.protocol.mission import MissionFileError
from launcher.cli import main as launch
from launcher.scenario import load_scenario

CONFIGS = Path(__file__).resolve().parents[2] / "configs"

GOOD = """
name = "t"
duration_s = 60
[[targets]]
id = 0
priority = 1
points = [[0, 0]]
[[uavs]]
id = 1
home = [0, -40]
target = 0
"""


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.toml")), ids=lambda p: p.name)
def test_shipped_scenarios_load(path):
    scn = load_scenario(path)
    assert scn.mission_file.uavs and scn.mission_file.targets


@pytest.mark.parametrize(
    "edit,field,problem",
    [
        (lambda s: s.replace("priority = 1", "priority = 0"), "targets.0.priority", "greater than or equal to 1"),
        (lambda s: s.replace("target = 0", "target = 7"), "(top level)", "unknown target 7"),
        (lambda s: s + "\n[protocol]\nheartbeat_period_s = -1\n", "protocol.heartbeat_period_s", "greater than 0"),
        (lambda s: s + "\n[protocol]\nbogus = 1\n", "protocol.bogus", "Extra inputs"),
        (lambda s: s + '\n[[events]]\nat_s = 5\naction = "cut"\nuav = 99\n', "events.0", "unknown uav 99"),
        (lambda s: s + '\n[[events]]\nat_s = 5\naction = "explode"\n', "events.0", "action"),
        (lambda s: s + "\n[radio]\nloss = 2\n", "radio.loss", "less than or equal to 1"),
        (lambda s: s + '\n[[events]]\nat_s = 500\naction = "end"\n', "events.0.at_s", "after duration_s"),
    ],
)
def test_bad_files_name_file_field_and_problem(tmp_path, edit, field, problem):
    f = tmp_path / "bad.toml"
    f.write_text(edit(GOOD))
    with pytest.raises(MissionFileError) as err:
        load_scenario(f)
    msg = str(err.value)
    assert str(f) in msg and f"'{field}" in msg and problem in msg, msg


def test_not_toml_and_missing_file(tmp_path):
    f = tmp_path / "x.toml"
    f.write_text("name = [")
    with pytest.raises(MissionFileError, match="not valid TOML"):
        load_scenario(f)
    with pytest.raises(MissionFileError, match="file not found"):
        load_scenario(tmp_path / "nope.toml")


def test_uav_launch_exits_2_on_a_bad_file(tmp_path, capsys):
    f = tmp_path / "bad.toml"
    f.write_text(GOOD.replace("priority = 1", "priority = 0"))
    assert launch([str(f), "--virtual", "--out", str(tmp_path / "run")]) == 2
    assert "targets.0.priority" in capsys.readouterr().err
