"""uav-fault against a running real-mode swarm: a live cut changes the outcome, restore undoes it.

The swarm is configs/quick.toml without its scripted faults. Cutting the UAV on the
highest-priority target (``uav-fault --run RUN cut ID``) must make the others lose it and
one of them take its target; ``restore ID`` brings it back into the swarm. Bad arguments
exit 2 with a message; the vehicle-link fault reaches the sitl and the agent sees it.
"""
from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

pytestmark = [pytest.mark.integration, pytest.mark.slow(50)]  # one swarm flown through the module
BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parents[2]


def scenario_without_events(tmp_path: Path) -> Path:
    """quick.toml with no events and a long duration: the test decides when things happen."""
    text = (ROOT / "configs" / "quick.toml").read_text()
    head, _, _ = text.partition("[[events]]")
    head = re.sub(r"^duration_s\s*=.*$", "duration_s = 400", head, flags=re.M)
    assert tomllib.loads(head)["duration_s"] == 400
    path = tmp_path / "live.toml"
    path.write_text(head)
    return path


def fault(*args: str, timeout: float = 30) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / "uav-fault"), *args], capture_output=True, text=True, timeout=timeout)


def status(run: Path, uav: int) -> dict | None:
    info = json.loads((run / "control.json").read_text())
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(0.5)
        try:
            s.sendto(b'{"op":"status"}', ("127.0.0.1", info["agents"][str(uav)]["status"][1]))
            return json.loads(s.recvfrom(65536)[0])
        except OSError:
            return None


def poll(pred, timeout: float, what: str, proc: subprocess.Popen):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"uav-launch exited: {proc.communicate()}"
        value = pred()
        if value:
            return value
        time.sleep(0.3)
    raise AssertionError(f"{what}: not within {timeout} s")


@pytest.fixture(scope="module")
def swarm(tmp_path_factory):
    """One swarm for the module; the tests run in file order and the last one stops it."""
    tmp_path = tmp_path_factory.mktemp("fault")
    run = tmp_path / "run"
    proc = subprocess.Popen([str(BIN / "uav-launch"), str(scenario_without_events(tmp_path)), "--out", str(run), "--no-plots"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        poll(lambda: (run / "control.json").exists() and all(status(run, u) for u in (1, 2, 3, 4)), 60, "agents up", proc)
        yield proc, run
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()


def fault_in_process(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str]:
    """launcher.fault.main, the console script's body, in this process: its exit code and stderr."""
    from launcher.fault import main

    try:
        code = main(list(args))
    except SystemExit as exc:  # argparse's own errors
        code = exc.code if isinstance(exc.code, int) else 1
    return code, capsys.readouterr().err


def test_bad_arguments_exit_2(swarm, capsys: pytest.CaptureFixture[str]) -> None:
    """In-process: each case is a usage error found before anything is sent (the script's
    exit code itself is seen by the other tests here)."""
    _proc, run = swarm
    for args, msg in [
        (["cut", "9"], "unknown UAV 9"),
        (["loss", "1.5"], "within [0, 1]"),
        (["latency", "fast"], "not a duration"),
        (["partition", "1,2"], "at least two groups"),
        (["partition", "1,2", "2,3"], "more than one group"),
        (["vehicle-link", "bend", "2"], "invalid choice"),
        (["explode"], "invalid choice"),
        ([], "required"),
    ]:
        code, err = fault_in_process(capsys, "--run", str(run), *args)
        assert code == 2, (args, err)
        assert msg in err, (args, err)
    r = fault("--run", str(run / "nowhere"), "heal")
    assert r.returncode == 2 and "control.json" in r.stderr


def test_vehicle_link_fault_reaches_the_sitl(swarm) -> None:
    proc, run = swarm
    # cut a flying vehicle: a cut during arming is a different story (see the closing note)
    poll(lambda: all((s := status(run, u)) and s["mode"] == "ON_TARGET" for u in (1, 2, 3, 4)), 90, "all on target", proc)
    r = fault("--run", str(run), "vehicle-link", "cut", "4", "--json")
    assert r.returncode == 0, r.stderr
    sysid = json.loads((run / "control.json").read_text())["sysids"]["4"]
    assert json.loads(r.stdout)["faults"][str(sysid)]["cut"] is True
    assert "vehicle link UAV 4: CUT" in fault("--run", str(run), "status").stdout
    poll(lambda: (status(run, 4) or {}).get("vehicle_link") is False, 30, "agent 4 sees its vehicle link down", proc)
    assert fault("--run", str(run), "vehicle-link", "restore", "4").returncode == 0
    poll(lambda: (status(run, 4) or {}).get("vehicle_link") is True, 30, "agent 4's vehicle link back", proc)


def roles() -> tuple[int, int, list[int]]:
    """From quick.toml: the UAV on the highest-priority target, that target, and the others."""
    from launcher.scenario import load_scenario

    mf = load_scenario(ROOT / "configs" / "quick.toml").mission_file
    prio = {t.id: t.priority for t in mf.targets}
    victim = min((u for u in mf.uavs if u.target is not None), key=lambda u: prio[u.target])
    return victim.id, victim.target, [u.id for u in mf.uavs if u.id != victim.id]


def test_live_cut_and_restore_change_the_outcome(swarm) -> None:
    proc, run = swarm
    victim, target, others = roles()

    def on_target() -> bool:
        return all((s := status(run, u)) and s["mode"] == "ON_TARGET" for u in [victim, *others])

    try:
        poll(on_target, 90, "all on target", proc)
    except AssertionError as err:
        seen = {u: {k: (status(run, u) or {}).get(k) for k in ("mode", "target", "want", "cut_off", "lost", "vehicle_link")} for u in [victim, *others]}
        raise AssertionError(f"{err}; agents: {seen}") from None
    assert status(run, victim)["target"] == target

    r = fault("--run", str(run), "cut", str(victim))
    assert r.returncode == 0, r.stderr
    assert f"radio cut: {victim}" in r.stdout

    def lost_by_all() -> bool:
        return all(victim in (status(run, u) or {}).get("lost", []) for u in others)

    poll(lost_by_all, 15, f"{victim} lost by the others", proc)
    taker = poll(lambda: next((u for u in others if (status(run, u) or {}).get("target") == target), None), 60, f"T{target} taken over", proc)
    assert status(run, victim)["mode"] == "SAFE_HOLD" or status(run, victim)["cut_off"]

    st = fault("--run", str(run), "status")
    assert st.returncode == 0 and f"radio cut: {victim}" in st.stdout

    r = fault("--run", str(run), "restore", str(victim))
    assert r.returncode == 0, r.stderr
    poll(lambda: all(victim not in (status(run, u) or {"lost": [victim]})["lost"] for u in others), 15, f"{victim} back", proc)
    poll(lambda: (s := status(run, victim)) and s["mode"] != "SAFE_HOLD" and not s["cut_off"], 20, f"{victim} reconnected", proc)
    assert status(run, taker)["target"] == target  # the replacement keeps the target

    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=30)
    events = [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines()]
    live = [(e["action"], e.get("uav"), e.get("state")) for e in events if e.get("kind") == "fault"]
    # the radio faults of this test, in order (the shared swarm may carry an earlier test's vehicle-link faults)
    assert [f for f in live if f[0] in ("cut", "restore")] == [("cut", victim, None), ("restore", victim, None)]
    assert all(e["source"] == "uav-fault" for e in events if e.get("kind") == "fault")
    assert any(e["kind"] == "target_taken" and e["uav"] == taker and e["target"] == target for e in events)


def test_unreachable_swarm_exits_1(tmp_path: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    r = fault("--control", f"127.0.0.1:{port}", "heal")
    assert r.returncode == 1 and "cannot reach the medium" in r.stderr
