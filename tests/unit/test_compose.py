"""docker-compose.yml without a Docker engine: valid against the Compose specification's JSON
schema, and every service's command accepted by our own command-line parsers.

The schema is the one docker-compose 1.29.2 ships (compose/config/compose_spec.json); it is
fetched from PyPI with ``pip download`` into a cache directory on first use and never
committed here. Paths under /app (the image's working directory) are read from this checkout.
"""
from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

jsonschema = pytest.importorskip("jsonschema")
yaml = pytest.importorskip("yaml")

ROOT = Path(__file__).resolve().parents[2]
WHEEL = "docker_compose-1.29.2-py2.py3-none-any.whl"
SCHEMA_IN_WHEEL = "compose/config/compose_spec.json"


@pytest.fixture(scope="module")
def schema(pytestconfig) -> dict:
    cache = Path(pytestconfig.cache.mkdir("compose-spec"))
    wheel = cache / WHEEL
    if not wheel.exists():
        r = subprocess.run([sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:", "docker-compose==1.29.2",
                            "-d", str(cache)], capture_output=True, text=True, timeout=180)
        if r.returncode != 0 or not wheel.exists():
            pytest.skip(f"cannot download the Compose schema from PyPI: {r.stderr.strip()[-200:]}")
    with zipfile.ZipFile(wheel) as z:
        return json.loads(z.read(SCHEMA_IN_WHEEL))


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def local(argv: list[str]) -> list[str]:
    """The command as it would run in the image, with /app paths pointing at this checkout."""
    return [a.replace("/app/configs", str(ROOT / "configs")) for a in argv]


def option(argv: list[str], name: str) -> str:
    return next(a.split("=", 1)[1] for a in argv if a.startswith(name + "="))


def test_valid_against_the_compose_schema(schema, compose) -> None:
    jsonschema.Draft7Validator(schema).validate(compose)


def test_image_runs_as_non_root() -> None:
    text = (ROOT / "Dockerfile").read_text()
    users = [line.split()[1] for line in text.splitlines() if line.startswith("USER ")]
    assert users and users[-1] not in ("root", "0")
    assert "pip install ." in text


def test_sitl_command_parses(compose) -> None:
    from sitl.cli import build_parser, config_from_args

    argv = compose["services"]["sitl"]["command"]
    assert argv[0] == "uav-sitl"
    config = config_from_args(build_parser().parse_args(argv[1:]))
    assert len(config.vehicles) == len(agent_services(compose))


def test_medium_command_parses(compose) -> None:
    from launcher.medium import parse

    argv = compose["services"]["medium"]["command"]
    assert argv[:3] == ["python", "-m", "launcher.medium"]
    args = parse(argv[3:])
    agents = agent_services(compose)
    assert {u: f"{h}:{p}" for u, (h, p) in args.agent} == {u: option(a, "--bind") for u, a in agents.items()}


def agent_services(compose: dict) -> dict[int, list[str]]:
    out = {}
    for name, svc in compose["services"].items():
        if name.startswith("uav-"):
            argv = svc["command"]
            assert argv[0] == "uav-agent"
            out[int(option(argv, "--id"))] = argv
            assert name == f"uav-{option(argv, '--id')}"
    return out


def test_agent_commands_parse_and_agree_with_the_scenario(compose) -> None:
    from agent.cli import parse_options
    from launcher.medium import sysid_map
    from launcher.scenario import load_scenario

    agents = agent_services(compose)
    sitl = compose["services"]["sitl"]["command"]
    medium = compose["services"]["medium"]["command"]
    scn = None
    for uav, argv in agents.items():
        args, opts = parse_options(local(argv[1:]))
        assert opts.uav_id == uav and opts.peers.mode == "unicast"
        scn = scn or load_scenario(local([option(argv, "--mission")])[0])
        ip = option(argv, "--bind").split(":")[0]
        svc = compose["services"][f"uav-{uav}"]
        assert svc["networks"]["swarm"]["ipv4_address"] == ip
        assert option(argv, "--peers") == f"{compose['services']['medium']['networks']['swarm']['ipv4_address']}:{option(medium, '--listen').split(':')[1]}"
    assert scn is not None
    uavs = [u.id for u in scn.mission_file.uavs]
    assert sorted(agents) == sorted(uavs)
    ids = sysid_map(uavs)
    assert option(sitl, "--ids") == ",".join(str(ids[u]) for u in uavs)
    homes = ";".join(f"{u.home[0]:g},{u.home[1]:g}" for u in scn.mission_file.uavs)
    assert option(sitl, "--homes") == homes
    base = int(option(sitl, "--base-port"))
    sitl_ip = compose["services"]["sitl"]["networks"]["swarm"]["ipv4_address"]
    for i, u in enumerate(uavs):
        assert option(agents[u], "--mavlink") == f"tcp:{sitl_ip}:{base + 10 * i}"


def test_docker_build_context_installs(tmp_path: Path) -> None:
    """The files the Dockerfile copies (minus .dockerignore) are enough to build the package."""
    import shutil

    copies = [line.split()[1:-1] for line in (ROOT / "Dockerfile").read_text().splitlines() if line.startswith("COPY ")]
    ctx = tmp_path / "ctx"
    ctx.mkdir()
    for names in copies:
        for name in names:
            src = ROOT / name
            if src.is_dir():
                shutil.copytree(src, ctx / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
            else:
                shutil.copy(src, ctx / name)
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path / "dist"), str(ctx)],
                       capture_output=True, text=True, timeout=300)
    if r.returncode != 0 and ("NewConnectionError" in r.stderr or "No matching distribution" in r.stderr):
        pytest.skip("no package index for the build backend")
    assert r.returncode == 0, r.stderr[-2000:]
    (wheel,) = (tmp_path / "dist").glob("uav_swarm-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        entry = next(n for n in names if n.endswith("entry_points.txt"))
        scripts = z.read(entry).decode()
    assert {"agent/cli.py", "sitl/cli.py", "launcher/medium.py", "launcher/real.py"} <= names
    for script in ("uav-agent", "uav-sitl", "uav-launch", "uav-fault"):
        assert script in scripts
