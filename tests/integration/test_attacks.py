"""Every attack of the secure-by-default issue against real processes, keyed and not.

One swarm from the default ``uav-launch`` set-up (real mode: a swarm key and a vehicle
signing key per run, signed control sockets), shared by the attacks; each attack sends
what an outsider on the network could, then checks that every UAV still holds its target
in its mode, that the right counter moved and that the attack shows in the log. A second,
small swarm of agents started with ``--key-file off`` (unicast, so an attack can reach one
agent only) holds the rules that protect an unkeyed agent: unlisted IDs, no revival of
stale claims, duplicate IDs, and no cut-off from others' LOST claims. The last test is the
swarm-wide ``uav-fault stop``: every agent holds, then lands, where it is.
"""
from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import free_udp_port
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.protocol import heartbeat as hb
from agent.protocol.auth import SwarmKeys, Tagger
from mavkit.control_auth import SimpleKeys, signed_now
from mavkit.keyfile import load_keys
from sitl.control import request_sync
from tests.integration.swarmkit import _reap, free_port_block, poll, port_is_free

pytestmark = [pytest.mark.integration, pytest.mark.slow(60)]
BIN = Path(sys.executable).parent
IDS = [514, 515, 516]
# 45 m apart, beyond the 36 m contact distance of two 15 m safety radii plus margins: a UAV
# that gave a target back (a forged LOST believed for a moment) flies home to its own
# between two hovering neighbours instead of being held off by both.
HOMES = [(0.0, 0.0), (45.0, 0.0), (90.0, 0.0)]
TARGETS = [(0, 1, (0.0, 8.0)), (1, 3, (45.0, 8.0)), (2, 3, (90.0, 8.0))]  # 514 holds the priority-1 T0
US = 1_000_000
SETTLE_S = 60.0

SCENARIO = """
name = "attacks"
description = "Three UAVs; 514 holds the priority-1 T0."
duration_s = 900
seed = 1

[origin]
lat = 1.2966
lon = 103.7764
alt = 0.0

[mission]
altitude_m = 10.0

[protocol]
heartbeat_period_s = 0.5
control_period_s = 0.1
safe_altitude_m = 20.0
cruise_speed_mps = 8.0

[radio]
latency_s = 0.01
jitter_s = 0.005
""" + "".join(
    f"\n[[targets]]\nid = {tid}\npriority = {prio}\npoints = [[{x}, {y}]]\n" for tid, prio, (x, y) in TARGETS
) + "".join(
    f"\n[[uavs]]\nid = {u}\nhome = [{hx}, {hy}]\ntarget = {i}\n" for i, (u, (hx, hy)) in enumerate(zip(IDS, HOMES, strict=True))
)


# -- what an attacker sends ------------------------------------------------------------
def entry(uav: int, gps_us: int, *, status: int = 0, target: int = hb.NONE_ID, cost: float = 5.0,
          xyz: tuple[float, float, float] = (0.0, 0.0, 10.0), mode: int = int(hb.Mode.ON_TARGET)) -> np.ndarray:
    e = hb.empty_entries(1)
    e["uav"], e["status"], e["target"], e["mode"], e["gps_us"] = uav, status, target, mode, gps_us
    e["want"] = e["replacement"] = hb.NONE_ID
    e["f"][0, :3] = xyz
    e["f"][0, hb.COST] = cost
    return e


def like(uav: int, gps_us: int, **kw: Any) -> np.ndarray:
    """A UAV's entry as it would send it while on its target: the lie hides in plain sight."""
    i = IDS.index(uav) if uav in IDS else 0
    x, y = TARGETS[i][2]
    return entry(uav, gps_us, target=TARGETS[i][0] if uav in IDS else 0, xyz=(x, y, 10.0), **kw)


def datagram(own: np.ndarray, others: list[np.ndarray], tagger: Any = None, key_id: int = 0, sent_us: int | None = None) -> bytes:
    rest = np.concatenate(others) if others else hb.empty_entries(0)
    sent = int(time.time() * US) if sent_us is None else sent_us
    return hb.encode(int(own["uav"][0]), int.from_bytes(os.urandom(4), "little"), sent, own, rest, tagger=tagger,
                     key_id=key_id)[0]


def bad_tag(body: bytes) -> bytes:
    return os.urandom(hb.TAG_LEN)


def now_us() -> int:
    return int(time.time() * US)


def send(addr: tuple[str, int], datas: list[bytes], spread_s: float = 0.0) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for d in datas:
            s.sendto(d, addr)
            if spread_s:
                time.sleep(spread_s / len(datas))


def status(addr: tuple[str, int], req: dict | None = None, timeout: float = 0.5) -> dict | None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(timeout)
        try:
            s.sendto(json.dumps(req or {"op": "status"}).encode(), addr)
            return json.loads(s.recvfrom(65536)[0])
        except (OSError, ValueError):
            return None


# -- the swarms ------------------------------------------------------------------------
class Swarm:
    """Addresses, logs and the checks every attack ends with."""

    def __init__(self, name: str, hb: dict[int, tuple[str, int]], st: dict[int, tuple[str, int]], logs: dict[int, Path]) -> None:
        self.name, self.hb, self.st, self.logs = name, hb, st, logs
        self.marks: dict[int, int] = {}
        self.run: Path | None = None
        self.keys: SimpleKeys | None = None
        self.info: dict[str, Any] = {}

    def statuses(self) -> dict[int, dict | None]:
        return {u: status(self.st[u]) for u in IDS}

    def steady(self) -> dict[int, dict] | None:
        """Every UAV flying to or on its own target, hearing the others, nobody lost or cut off."""
        st = self.statuses()
        for i, u in enumerate(IDS):
            s = st[u]
            if s is None or not (s["mode"] in ("TRANSIT", "ON_TARGET") and s["target"] == i and not s["cut_off"] and not s["lost"]
                                 and s["peers"] == [p for p in IDS if p != u] and s["vehicle"]["phase"] == "flying"
                                 and s["duplicate_id"] is None and s["daemon"]["stopped"] is None):
                return None
        return st  # type: ignore[return-value]

    def mark(self) -> dict[int, dict]:
        """Before an attack: the log offsets, and the swarm as it must stay."""
        st = poll(self.steady, 15, f"{self.name} swarm steady before the attack")
        self.marks = {u: self.logs[u].stat().st_size for u in IDS}
        return st

    def log_since(self, uav: int) -> list[dict]:
        with self.logs[uav].open() as f:
            f.seek(self.marks.get(uav, 0))
            return [json.loads(line) for line in f if line.startswith("{")]

    def refused_in_log(self, uav: int, counter: str) -> bool:
        return any(r.get("event") == "input_refused" and r.get("moved", {}).get(counter) for r in self.log_since(uav))

    def after(self, before: dict[int, dict], uav: int, counter: str, at_least: int = 1) -> dict[int, dict]:
        """The checks after an attack: unchanged swarm, the counter moved, the log says so."""
        def moved() -> dict[int, dict] | None:
            st = self.steady()
            if st is None or st[uav]["counters"].get(counter, 0) - before[uav]["counters"].get(counter, 0) < at_least:
                return None
            return st if self.refused_in_log(uav, counter) else None

        try:
            return poll(moved, 4, f"{counter} on {uav}, the swarm unchanged, the log told")
        except AssertionError:
            st = self.statuses()
            raise AssertionError({u: None if s is None else (s["mode"], s["target"], s["cut_off"], s["lost"],
                                                            s["counters"]) for u, s in st.items()}) from None


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()


@contextlib.contextmanager
def launched(tmp: Path) -> Iterator[tuple[Swarm, subprocess.Popen]]:
    """uav-launch, real mode, as a user starts it: keys, signing and signed control by default."""
    (tmp / "scenario.toml").write_text(SCENARIO)
    run = tmp / "run"
    proc = subprocess.Popen([str(BIN / "uav-launch"), str(tmp / "scenario.toml"), "--out", str(run), "--no-plots"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        poll(lambda: (run / "control.json").exists(), 30, "control.json", [proc])
        info = json.loads((run / "control.json").read_text())
        sw = Swarm("keyed", {u: tuple(info["agents"][str(u)]["heartbeat"]) for u in IDS},  # type: ignore[misc]
                   {u: tuple(info["agents"][str(u)]["status"]) for u in IDS},  # type: ignore[misc]
                   {u: run / f"agent-{u}.log" for u in IDS})
        sw.run, sw.info, sw.keys = run, info, SimpleKeys(*load_keys(run / "swarm.key"))
        yield sw, proc
    finally:
        _stop(proc)


@contextlib.contextmanager
def unkeyed(tmp: Path) -> Iterator[tuple[Swarm, list[subprocess.Popen]]]:
    """uav-sitl and three ``--key-file off`` agents, each on its own unicast port."""
    (tmp / "mission.toml").write_text(SCENARIO)
    base = free_port_block(len(IDS))
    hb_ports = {u: free_udp_port() for u in IDS}
    st_ports = {u: free_udp_port() for u in IDS}
    with open(tmp / "sitl.log", "w") as sitl_log:
        sitl = subprocess.Popen(
            [str(BIN / "uav-sitl"), "--ids", "1,2,3", "--homes", ";".join(f"{x},{y}" for x, y in HOMES),
             "--origin", "1.2966,103.7764,0", "--boot-delay", "1", "--base-port", str(base), "--no-udp",
             "--control", "off", "--param", "FS_GCS_ENABLE=0"], stdout=subprocess.DEVNULL, stderr=sitl_log)
    agents: list[subprocess.Popen] = []
    try:
        poll(lambda: not port_is_free(base + 10 * (len(IDS) - 1)), 30, "sitl listening", [sitl])
        for i, u in enumerate(IDS):
            peers = ",".join(f"127.0.0.1:{hb_ports[p]}" for p in IDS if p != u)
            agents.append(subprocess.Popen(
                [str(BIN / "uav-agent"), "--id", str(u), "--mavlink", f"tcp:127.0.0.1:{base + 10 * i}",
                 "--mission", str(tmp / "mission.toml"), "--peers", peers, "--bind", f"127.0.0.1:{hb_ports[u]}",
                 "--status", f"127.0.0.1:{st_ports[u]}", "--log-format", "json", "--log-file", str(tmp / f"agent-{u}.log"),
                 "--key-file", "off"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        yield Swarm("unkeyed", {u: ("127.0.0.1", p) for u, p in hb_ports.items()},
                    {u: ("127.0.0.1", p) for u, p in st_ports.items()}, {u: tmp / f"agent-{u}.log" for u in IDS}), agents
    finally:
        for p in agents:
            p.terminate()
        _reap(agents)
        sitl.terminate()
        _reap([sitl])


@pytest.fixture(scope="module")
def swarms(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Swarm]]:
    """Both swarms, started together so they settle in the same seconds."""
    with launched(tmp_path_factory.mktemp("keyed")) as (keyed, proc), unkeyed(tmp_path_factory.mktemp("open")) as (plain, procs):
        poll(keyed.steady, SETTLE_S, "keyed swarm on its targets", [proc])
        poll(plain.steady, SETTLE_S, "unkeyed swarm on its targets", procs)
        st = keyed.steady()
        assert st is not None and all(s["security"]["authenticated"] for s in st.values())
        assert all(s["security"]["vehicle_signing"]["good"] > 0 for s in st.values())
        yield {"keyed": keyed, "plain": plain}


@pytest.fixture
def keyed(swarms: dict[str, Swarm]) -> Swarm:
    return swarms["keyed"]


@pytest.fixture
def plain(swarms: dict[str, Swarm]) -> Swarm:
    return swarms["plain"]


OLD_US = 20 * US  # the impersonated sender's own entry is this old: a relayed copy of it is no twin of that UAV


def lost_claim(sender: int, tagger: Any = None, key_id: int = 0) -> bytes:
    """'514 is LOST', stamped now + 1.9 s (inside the 2 s skew bound), from a listed peer."""
    t = now_us()
    return datagram(like(sender, t - OLD_US), [entry(514, t + 1_900_000, status=int(hb.Status.LOST))], tagger, key_id)


# -- the keyed swarm, as uav-launch makes it --------------------------------------------
def test_forged_lost_claim_direct(keyed: Swarm) -> None:
    before = keyed.mark()
    send(keyed.hb[514], [lost_claim(515) for _ in range(3)], spread_s=1.0)
    keyed.after(before, 514, "dropped_unsigned", 3)


def test_forged_lost_claim_relayed(keyed: Swarm) -> None:
    before = keyed.mark()
    send(keyed.hb[515], [lost_claim(516) for _ in range(3)], spread_s=1.0)  # to 515 only, to be relayed
    keyed.after(before, 515, "dropped_unsigned", 3)


def test_phantom_holding_t0_at_cost_0(keyed: Swarm) -> None:
    before = keyed.mark()
    t = now_us()
    send(keyed.hb[514], [datagram(entry(1, t, target=0, cost=0.0), [], bad_tag, key_id=0) for _ in range(3)], spread_s=0.5)
    keyed.after(before, 514, "dropped_bad_tag", 3)


def test_300_invented_ids(keyed: Swarm) -> None:
    before = keyed.mark()
    outsider = Tagger(SwarmKeys.single(os.urandom(32), 7))
    t = now_us()
    datas = [datagram(entry(2000 + k, t, target=k % 3, cost=0.0), [], outsider, key_id=7) for k in range(300)]
    for u in IDS:
        send(keyed.hb[u], datas)
    st = keyed.after(before, 514, "dropped_unknown_key", 300)
    assert all(s["peers"] == [p for p in IDS if p != u] for u, s in st.items())


def test_unsigned_control_requests_and_replays(keyed: Swarm) -> None:
    before = keyed.mark()
    reply = status(keyed.st[514], {"op": "rtl"})
    assert reply is not None and not reply["ok"] and "unsigned" in reply["error"]
    signed = signed_now(keyed.keys, {"op": "release"})
    assert (status(keyed.st[514], signed) or {}).get("ok")
    again = status(keyed.st[514], signed)  # the same signed request, replayed
    assert again is not None and not again["ok"] and "replay" in again["error"]
    st = poll(keyed.steady, 3, "swarm unchanged")
    control = st[514]["security"]["control"]
    assert control["refused_unsigned"] - before[514]["security"]["control"].get("refused_unsigned", 0) == 1
    assert control["refused_replay"] - before[514]["security"]["control"].get("refused_replay", 0) == 1
    assert not st[514]["daemon"]["rtl_commanded"]
    refused = [r for r in keyed.log_since(514) if r.get("event") == "control_refused"]
    assert [r["reason"] for r in refused] == ["unsigned", "replay"]
    # the medium's and the sitl's control sockets: unsigned refused, a replayed signed request refused
    for part, req in (("medium", {"op": "loss", "loss": 0.0}), ("sitl", {"op": "fault", "uav": 1, "restore": True})):
        host, port = keyed.info[part]["control"]
        assert "unsigned" in request_sync(host, port, {**req, "op": req["op"]})["error"]
        signed = signed_now(keyed.keys, req)
        assert request_sync(host, port, signed)["ok"]
        assert "replay" in request_sync(host, port, signed)["error"]
        counts = request_sync(host, port, {"op": "status"})["control"]
        assert counts["signed"] and counts["refused_unsigned"] >= 1 and counts["refused_replay"] >= 1


def test_twin_agent_with_our_id_and_the_key(keyed: Swarm) -> None:
    """A second uav-agent --id 514 with the run's key, on a vehicle of its own (an agent
    without a vehicle sends nothing), heard by 514 directly."""
    assert keyed.run is not None
    before = keyed.mark()
    base = free_port_block(1)
    sitl = subprocess.Popen([str(BIN / "uav-sitl"), "--ids", "1", "--homes", "0,-20", "--origin", "1.2966,103.7764,0",
                             "--boot-delay", "0.3", "--base-port", str(base), "--no-udp", "--control", "off"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    twin = None
    try:
        poll(lambda: not port_is_free(base), 15, "twin's sitl listening", [sitl])
        twin = subprocess.Popen(
            [str(BIN / "uav-agent"), "--id", "514", "--mavlink", f"tcp:127.0.0.1:{base}", "--clock-wait", "0.2",
             "--mission", str(keyed.run / "scenario.toml"), "--peers", f"{keyed.hb[514][0]}:{keyed.hb[514][1]}",
             "--bind", f"127.0.0.1:{free_udp_port()}", "--key-file", str(keyed.run / "swarm.key"),
             "--log-format", "json", "--log-file", str(keyed.run.parent / "twin.log")],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        t0 = time.monotonic()
        st = poll(lambda: (s := status(keyed.st[514])) and s["duplicate_id"] and s, 10, "514 flags its twin", [twin])
        flagged_s = time.monotonic() - t0
    finally:
        for p in (twin, sitl):
            if p is not None:
                p.terminate()
                _reap([p])
    assert st["target"] == 0 and st["mode"] in ("TRANSIT", "ON_TARGET") and st["counters"]["duplicate_id"] > before[514]["counters"].get("duplicate_id", 0)
    assert any(r.get("event") == "duplicate_id" for r in keyed.log_since(514))
    assert flagged_s < 8.0
    time.sleep(1.0)  # the twin's last datagram is in
    assert (status(keyed.st[514], signed_now(keyed.keys, {"op": "release"})) or {}).get("ok")
    poll(keyed.steady, 3, "claims released, swarm unchanged")


def test_unsigned_set_mode_land_on_the_vehicle_port(keyed: Swarm) -> None:
    before = keyed.mark()
    sysid = keyed.info["sysids"]["514"]
    port = keyed.info["sitl"]["base_port"] + 10 * IDS.index(514)
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    frames = [mav.command_long_encode(sysid, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 9, 0, 0, 0, 0, 0).pack(mav),
              mav.set_mode_encode(sysid, 1, 9).pack(mav)]
    host, ctl = keyed.info["sitl"]["control"]
    rejected = next(v for v in request_sync(host, ctl, {"op": "status"})["vehicles"] if v["sysid"] == sysid)["signature_rejected"]
    with socket.create_connection(("127.0.0.1", port), timeout=2) as s:
        for f in frames * 3:
            s.sendall(f)
        time.sleep(0.5)
    v = next(v for v in request_sync(host, ctl, {"op": "status"})["vehicles"] if v["sysid"] == sysid)
    assert v["signature_rejected"] >= rejected + 6 and v["mode"] == "GUIDED" and v["armed"]
    assert keyed.run is not None and "frame without a good signature refused" in (keyed.run / "sitl.log").read_text()
    st = poll(keyed.steady, 3, "swarm unchanged")
    assert st[514]["vehicle"]["mode"] == "GUIDED" and st[514]["target"] == before[514]["target"]


def test_far_stamps_id_0_and_absurd_positions(keyed: Swarm) -> None:
    before = keyed.mark()
    wrong = Tagger(SwarmKeys.single(os.urandom(32), keyed.keys.signing_id if keyed.keys else 0))
    t = now_us()
    odd = [entry(516, t + 3600 * US), entry(516, t - 3600 * US), entry(0, t, target=0, cost=0.0),
           entry(516, t, xyz=(1e38, -1e38, 1e38))]
    send(keyed.hb[514], [datagram(like(515, t), [e], wrong, key_id=wrong.key_id) for e in odd])
    keyed.after(before, 514, "dropped_bad_tag", 4)


# -- the unkeyed swarm: the rules that hold without a key ------------------------------
def quiet_echoes(swarm: Swarm, for_s: float) -> bool:
    """514's count of copies of its entry that it never sent has not moved for ``for_s``."""
    first = (status(swarm.st[514]) or {}).get("counters", {}).get("foreign_echoes")
    time.sleep(for_s)
    return first is not None and (status(swarm.st[514]) or {}).get("counters", {}).get("foreign_echoes") == first


def test_unkeyed_forged_lost_claims_never_cut_off(plain: Swarm) -> None:
    before = plain.mark()
    send(plain.hb[514], [lost_claim(515) for _ in range(3)], spread_s=1.0)
    plain.after(before, 514, "foreign_echoes", 3)
    assert not any(r.get("event") in ("self_cut_off", "claim_yielded") for r in plain.log_since(514))
    # sent to 515 only: 515 (and 516, from it) believe the lie and may contend T0 until 514's
    # own entry is newer than the forged stamp; 514 is never cut off and keeps T0. Once the
    # forged stamp has passed, the copies relayed back are an entry of ours we never sent:
    # the duplicate-ID hold (docs/security.md), released by the operator.
    before = plain.mark()
    send(plain.hb[515], [lost_claim(516) for _ in range(3)], spread_s=1.0)
    for _ in range(30):
        s = status(plain.st[514])
        assert s is not None and s["target"] == 0 and not s["cut_off"] and s["mode"] in ("TRANSIT", "ON_TARGET"), s
        time.sleep(0.1)
    assert s["counters"].get("foreign_echoes", 0) > before[514]["counters"].get("foreign_echoes", 0)
    poll(lambda: quiet_echoes(plain, 2.0), 15, "the forged copies no longer relayed")  # a loaded machine relays late
    assert (status(plain.st[514], {"op": "release"}) or {}).get("ok")
    poll(plain.steady, 10, "the lie outlived, the swarm back as it was")
    assert not any(r.get("event") in ("self_cut_off", "claim_yielded", "target_taken") for r in plain.log_since(514))


def test_unkeyed_unlisted_ids(plain: Swarm) -> None:
    before = plain.mark()
    t = now_us()
    send(plain.hb[514], [datagram(entry(1, t, target=0, cost=0.0), []) for _ in range(3)])  # a phantom on T0
    datas = [datagram(like(515, now_us() - OLD_US), [entry(2000 + k, now_us(), target=0, cost=0.0) for k in range(j, j + 20)])
             for j in range(0, 300, 20)]  # 300 invented IDs, relayed by "515"
    send(plain.hb[514], datas)
    plain.after(before, 514, "dropped_unlisted", 3)
    st = plain.after(before, 514, "refused_unlisted_entries", 300)
    assert st[514]["peers"] == [515, 516]
    assert not any(r.get("event") == "claim_yielded" for r in plain.log_since(514))


def test_unkeyed_stale_copies_never_revive_a_claim(plain: Swarm) -> None:
    before = plain.mark()
    t = now_us()
    on_t0 = datagram(like(516, t - OLD_US), [entry(515, t - 3 * US, target=0, cost=0.0)])  # a stale copy: 515 on T0
    lost = datagram(like(515, t - OLD_US), [entry(516, t - 3 * US, status=int(hb.Status.LOST))])  # and 516 lost
    send(plain.hb[514], [on_t0, lost] * 3)
    time.sleep(0.5)
    st = poll(plain.steady, 3, "unchanged")
    assert st[514]["counters"]["datagrams_fused"] > before[514]["counters"]["datagrams_fused"]
    assert not any(r.get("event") in ("claim_yielded", "lost", "self_cut_off") for r in plain.log_since(514))


def test_unkeyed_duplicate_id(plain: Swarm) -> None:
    before = plain.mark()
    t = now_us()
    send(plain.hb[514], [datagram(like(514, t), [])])
    st = poll(lambda: (s := status(plain.st[514])) and s["duplicate_id"] and s, 3, "514 flags the forged twin")
    assert st["target"] == 0 and st["mode"] in ("TRANSIT", "ON_TARGET")
    assert st["counters"]["duplicate_id"] > before[514]["counters"].get("duplicate_id", 0)
    assert any(r.get("event") == "duplicate_id" for r in plain.log_since(514))
    assert (status(plain.st[514], {"op": "release"}) or {}).get("ok")  # keyless: loopback only, no tag
    poll(plain.steady, 3, "released, unchanged")


def test_unkeyed_far_stamps_id_0_and_absurd_positions(plain: Swarm) -> None:
    before = plain.mark()
    t = now_us()
    odd = [entry(516, t + 3600 * US), entry(0, t, target=0, cost=0.0), entry(516, t, xyz=(1e38, -1e38, 1e38))]
    send(plain.hb[514], [datagram(like(515, t - OLD_US), [e]) for e in odd for _ in range(3)])
    for counter in ("refused_future_entries", "refused_unlisted_entries", "refused_absurd_entries"):
        plain.after(before, 514, counter)
    send(plain.hb[514], [datagram(like(515, now_us() - OLD_US), [entry(516, now_us() - 3600 * US, target=0, cost=0.0)])])
    st = poll(plain.steady, 3, "an hour-old entry changes nothing")
    assert st[514]["peers"] == [515, 516]


# -- last: the swarm-wide stop -----------------------------------------------------------
def sitl_positions(sw: Swarm) -> dict[int, tuple[float, float, float]]:
    host, port = sw.info["sitl"]["control"]
    by = {v["sysid"]: v["local"] for v in request_sync(host, port, {"op": "status"})["vehicles"]}
    return {u: (by[sw.info["sysids"][str(u)]]["x"], by[sw.info["sysids"][str(u)]]["y"], by[sw.info["sysids"][str(u)]]["z"])
            for u in IDS}


def test_uav_fault_stop_holds_then_lands_every_agent_where_it_is(keyed: Swarm) -> None:
    keyed.mark()
    done = subprocess.run([str(BIN / "uav-fault"), "--run", str(keyed.run), "stop", "--hold"],
                          capture_output=True, text=True, timeout=20)
    assert done.returncode == 0, done.stderr
    held = sitl_positions(keyed)
    st = keyed.statuses()
    assert all(s and s["daemon"]["stopped"] == "hold" for s in st.values()), st
    time.sleep(2.0)
    for u, (x, y, z) in sitl_positions(keyed).items():
        hx, hy, hz = held[u]
        assert abs(x - hx) < 1.0 and abs(y - hy) < 1.0 and abs(z - hz) < 1.0, (u, held[u], (x, y, z))
    assert all(any(r.get("event") == "swarm_stop" and r["action"] == "hold" for r in keyed.log_since(u)) for u in IDS)
    done = subprocess.run([str(BIN / "uav-fault"), "--run", str(keyed.run), "stop", "--land"],
                          capture_output=True, text=True, timeout=20)
    assert done.returncode == 0, done.stderr
    poll(lambda: all(p[2] < held[u][2] - 2.0 for u, p in sitl_positions(keyed).items()), 10, "every vehicle descends")
    for u, (x, y, _) in sitl_positions(keyed).items():
        assert abs(x - held[u][0]) < 1.5 and abs(y - held[u][1]) < 1.5, (u, held[u], (x, y))
    assert all((status(keyed.st[u]) or {}).get("daemon", {}).get("stopped") == "land" for u in IDS)
