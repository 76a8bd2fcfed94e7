"""Keys on by default for uav-agent: where the key comes from, and the status socket's bind rule."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from agent.cli import parse_options
from agent.keys import KEY_ENV, find_key_file, generate_key_file
from mavkit.errors import UsageError
from tests.unit.test_agent_options import GOOD, run


@pytest.mark.parametrize("where", [":47514", "*:47514", "0.0.0.0:47514", "10.1.2.3:47514"])
def test_status_never_binds_beyond_loopback_without_a_key(tmp_path: Path, capsys: pytest.CaptureFixture[str], where: str) -> None:
    code, err = run(tmp_path, capsys, "--status", where, "--key-file", "off")
    assert code == 2 and "not loopback" in err and "--key-file" in err


def test_status_beyond_loopback_with_a_key(tmp_path: Path) -> None:
    key = tmp_path / "swarm.key"
    generate_key_file(key, 3)
    (tmp_path / "m.toml").write_text(GOOD)
    _, opts = parse_options(["--id", "514", "--mavlink", "tcp:127.0.0.1:9", "--mission", str(tmp_path / "m.toml"),
                             "--status", "0.0.0.0:47514", "--key-file", str(key)])
    assert opts.swarm_keys is not None and opts.swarm_keys.signing_id == 3 and opts.key_source == "--key-file"


def test_the_key_comes_from_the_option_the_variable_then_the_standard_paths(tmp_path: Path) -> None:
    std = tmp_path / "etc.key"
    home = tmp_path / "home.key"
    assert find_key_file(None, {}, (std, home)) == (None, "none")
    generate_key_file(home)
    assert find_key_file(None, {}, (std, home)) == (home, "standard path")
    generate_key_file(std)
    assert find_key_file(None, {}, (std, home)) == (std, "standard path")
    assert find_key_file(None, {KEY_ENV: "/k"}, (std, home)) == (Path("/k"), f"${KEY_ENV}")
    assert find_key_file("/x", {KEY_ENV: "/k"}, (std, home)) == (Path("/x"), "--key-file")
    assert find_key_file("off", {KEY_ENV: "/k"}, (std, home)) == (None, "none")


def test_a_broken_key_from_the_variable_is_an_error_not_no_key(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    key = tmp_path / "open.key"
    generate_key_file(key)
    os.chmod(key, 0o644)
    monkeypatch.setenv(KEY_ENV, str(key))
    (tmp_path / "m.toml").write_text(GOOD)
    with pytest.raises(UsageError, match="accessible to group or others"):
        parse_options(["--id", "514", "--mavlink", "tcp:127.0.0.1:9", "--mission", str(tmp_path / "m.toml")])
