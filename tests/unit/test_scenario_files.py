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


def test_too_little_slack_in_delta_is_warned_about_with_the_file_and_fields():
    import pytest as _pytest

    from launcher.scenario import SlackWarning
    from tests.unit.swarms import build

    # n = ⌊(4 − 1.5 − 0.2 − 0.2) / 1⌋ = 2
    with _pytest.warns(SlackWarning, match=r"<scenario>: fields 'radio.latency_s', 'radio.jitter_s', 'protocol': only 2 heartbeat"):
        build(uavs=[(1, (0.0, 0.0), 0)], targets=[(0, 1, (0.0, 0.0))], latency_s=1.5, jitter_s=0.2)
    with _pytest.warns(SlackWarning, match=r"events.0 \(latency\)"):
        build(uavs=[(1, (0.0, 0.0), 0)], targets=[(0, 1, (0.0, 0.0))],
              events=[{"at_s": 1.0, "action": "latency", "latency_s": 2.0}])
    import warnings as _warnings
    with _warnings.catch_warnings():
        _warnings.simplefilter("error", SlackWarning)  # n = ⌊(4 − 0.5 − 0.2) / 1⌋ = 3: fine
        build(uavs=[(1, (0.0, 0.0), 0)], targets=[(0, 1, (0.0, 0.0))], latency_s=0.5)


def test_expected_latency_enters_the_slack_of_a_deployment():
    from agent.protocol.config import ProtocolConfig

    assert ProtocolConfig().slack_heartbeats(0.0) == 3
    cfg = ProtocolConfig(expected_latency_s=1.0)
    assert cfg.slack_heartbeats(cfg.expected_latency_s) == 2
    assert "only 2 heartbeat(s)" in cfg.slack_warning(cfg.expected_latency_s)
