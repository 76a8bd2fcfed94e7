"""A spoofer on the radio network against a keyed swarm of real processes.

Three uav-agent processes with the swarm key fly three vehicles of one uav-sitl, whose
MAVLink links are signed. Once they hold their targets, a spoofer on loopback listens to
the heartbeats and, for several seconds, injects what would declare UAV 514 lost and
give the high-priority target to a UAV of its own: forged, unsigned, cross-key, replayed,
bit-flipped and re-stamped datagrams, a flood of forged IDs, and unsigned or wrongly
signed MAVLink commands (disarm, LAND) to 514's vehicle. The outcome must be the one of an
undisturbed run: every UAV on its target, nobody lost, no contention, no stranger in
any table, the vehicles flying in GUIDED; and the refusals are counted by reason.
"""
from __future__ import annotations

import os
import random
import socket
import struct
import threading
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.protocol import heartbeat as hb
from agent.protocol.auth import SwarmKeys, Tagger
from mavkit.keyfile import load_single_key
from mavkit.signing import enable_mavlink_signing
from tests.integration.swarmkit import poll, protocol_events, query, run_swarm

pytestmark = pytest.mark.integration

HB_PERIOD_S = 0.5
IDS = [514, 515, 516]
HOMES = [(0.0, 0.0), (8.0, 0.0), (16.0, 0.0)]
TARGETS = [(0, 1, (0, 12)), (1, 3, (8, 12)), (2, 3, (16, 12))]  # T0 is the high-priority target
ATTACK_S = 6.0
FAKE = 900

MISSION = f"""
name = "spoofer-test"
duration_s = 3600

[origin]
lat = 1.2966
lon = 103.7764
alt = 0.0

[mission]
altitude_m = 10.0

[protocol]
heartbeat_period_s = {HB_PERIOD_S}
lost_after_periods = 4
control_period_s = 0.1
safe_altitude_m = 20.0
safety_radius_m = 2.0
cruise_speed_mps = 8.0
conflict_time_interval_s = 1.0
""" + "".join(
    f"\n[[targets]]\nid = {tid}\npriority = {prio}\npoints = [[{x}, {y}]]\n" for tid, prio, (x, y) in TARGETS
) + "".join(
    f"\n[[uavs]]\nid = {uid}\nhome = [{hx}, {hy}]\ntarget = {i}\n" for i, (uid, (hx, hy)) in enumerate(zip(IDS, HOMES, strict=True))
)


def write_key(path: Path, key: bytes, key_id: int = 0) -> Path:
    path.write_text(f"{key_id} {key.hex()}\n")
    os.chmod(path, 0o600)
    return path


class Spoofer(threading.Thread):
    """Listens to the heartbeats and injects hostile ones, as an outsider without the key."""

    def __init__(self, port: int, key_id: int) -> None:
        super().__init__(daemon=True)
        self.port = port
        self.key_id = key_id
        self.stop = threading.Event()
        self.sent = 0
        self.heard: list[bytes] = []
        self.rng = random.Random(1)
        self.outsider = Tagger(SwarmKeys.single(os.urandom(32), key_id))
        self.rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        self.rx.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
        self.rx.bind(("127.255.255.255", port))
        self.rx.settimeout(0.02)
        self.tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.tx.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
        self.tx.bind(("127.0.0.1", 0))
        self.me = self.tx.getsockname()

    def send(self, data: bytes) -> None:
        self.tx.sendto(data, ("127.255.255.255", self.port))
        self.sent += 1

    def forged(self, sender: int, now_us: int, relayed: list[tuple[int, int, int]], tagger, key_id: int) -> bytes:
        """relayed: (uav, status, target); gps stamps just ahead of now, so they would win in fusion."""
        e = hb.empty_entries(1 + len(relayed))
        e["uav"] = [sender] + [u for u, _, _ in relayed]
        e["status"] = [0] + [s for _, s, _ in relayed]
        e["target"] = [0 if sender == FAKE else hb.NONE_ID] + [t for _, _, t in relayed]
        e["want"] = e["replacement"] = hb.NONE_ID
        e["mode"] = int(hb.Mode.ON_TARGET)
        e["gps_us"] = now_us + 500_000
        e["f"][:, 2] = 10.0
        return hb.encode(sender, self.rng.randrange(2**32), now_us, e[:1], e[1:], tagger=tagger, key_id=key_id)[0]

    def attack_once(self) -> None:
        now_us = int(time.time() * 1e6)
        lost = [(514, int(hb.Status.LOST), hb.NONE_ID)]
        claim = [(FAKE, 0, 0)]

        def random_tag(body: bytes) -> bytes:
            return os.urandom(hb.TAG_LEN)

        for sender, relayed in ((515, lost), (FAKE, lost + claim), (516, claim)):
            self.send(self.forged(sender, now_us, relayed, None, 0))  # unsigned
            self.send(self.forged(sender, now_us, relayed, random_tag, self.key_id))  # made-up tag
            self.send(self.forged(sender, now_us, relayed, self.outsider, self.key_id))  # another key, right ID
            self.send(self.forged(sender, now_us, relayed, self.outsider, (self.key_id + 1) % 256))
        if self.heard:
            real = self.rng.choice(self.heard[-20:])
            self.send(real)  # replay
            b = bytearray(real)
            b[hb.HEADER_LEN + 7] |= int(hb.Status.LOST)  # the own entry's status, tag kept
            self.send(bytes(b))
            b = bytearray(real)
            struct.pack_into("<Q", b, hb.HEADER_LEN - 8, now_us + 100_000)  # re-stamped sent_us, tag kept
            self.send(bytes(b))
        for _ in range(40):  # a flood of forged IDs
            self.send(self.forged(1000 + self.rng.randrange(60000), now_us, claim, random_tag, self.key_id))

    def run(self) -> None:
        while not self.stop.is_set():
            try:
                while True:
                    data, addr = self.rx.recvfrom(2048)
                    if addr != self.me and len(self.heard) < 5000:
                        self.heard.append(data)
            except (TimeoutError, BlockingIOError):
                pass
            self.attack_once()

    def close(self) -> None:
        self.rx.close()
        self.tx.close()


def mavlink_attack(port: int, key: bytes) -> None:
    """Unsigned and wrongly signed disarm and LAND commands to a vehicle, on a second TCP client."""
    for signing_key in (None, key):
        mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        if signing_key is not None:
            enable_mavlink_signing(mav, signing_key)
        frames = [
            mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0).pack(mav),
            mav.command_long_encode(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 9, 0, 0, 0, 0, 0).pack(mav),
            mav.set_mode_encode(1, 1, 9).pack(mav),
        ]
        with socket.create_connection(("127.0.0.1", port), timeout=2) as s:
            for f in frames * 3:
                s.sendall(f)
            time.sleep(0.2)


@pytest.fixture
def keyed_swarm(tmp_path: Path):
    mission = tmp_path / "mission.toml"
    mission.write_text(MISSION)
    swarm_key = write_key(tmp_path / "swarm.key", os.urandom(32), key_id=3)
    vehicle_key = write_key(tmp_path / "vehicle.key", os.urandom(32))
    with run_swarm(tmp_path, mission, IDS, HOMES, sitl_args=["--signing-key", str(vehicle_key)],
                   agent_args=["--key-file", str(swarm_key), "--vehicle-key-file", str(vehicle_key)]) as sw:
        sw["vehicle_key"] = vehicle_key
        yield sw


def steady(status: dict[int, int]):
    st = {uid: query(port) for uid, port in status.items()}
    if any(s is None for s in st.values()):
        return None
    ok = all(
        s["mode"] == "ON_TARGET" and s["target"] == i and s["vehicle"]["phase"] == "flying"
        and s["peers"] == sorted(set(IDS) - {uid}) and not s["lost"]
        for i, (uid, s) in enumerate((u, st[u]) for u in IDS)
    )
    return st if ok else None


@pytest.mark.slow(25)
def test_spoofer_changes_nothing(keyed_swarm) -> None:
    agents, status, logs = keyed_swarm["agents"], keyed_swarm["status"], keyed_swarm["logs"]
    procs = list(agents.values())
    poll(lambda: steady(status), 120, "keyed swarm on its targets over signed vehicle links", procs)
    time.sleep(2 * HB_PERIOD_S)  # the spoofer gets real heartbeats to replay
    n_events = {uid: len(protocol_events(logs[uid])) for uid in IDS}

    spoofer = Spoofer(keyed_swarm["hb_port"], key_id=3)
    spoofer.start()
    try:
        mavlink_attack(keyed_swarm["base"], load_single_key(keyed_swarm["vehicle_key"])[::-1])
        time.sleep(ATTACK_S)
    finally:
        spoofer.stop.set()
        spoofer.join(5)
        spoofer.close()
    assert spoofer.sent > 1000 and spoofer.heard

    time.sleep(HB_PERIOD_S)
    st = steady(status)
    assert st is not None, {u: query(p) for u, p in status.items()}
    for uid in IDS:
        s = st[uid]
        c = s["counters"]
        for reason in ("unsigned", "bad_tag", "unknown_key", "replay"):
            assert c.get(f"dropped_{reason}", 0) > 0, (uid, reason, c)
        assert s["security"]["heartbeats"]["senders"] == len(IDS) - 1
        assert s["vehicle"]["armed"] and s["vehicle"]["mode"] == "GUIDED" and s["vehicle"]["position"][2] > 7.0
        assert s["security"]["vehicle_signing"]["good"] > 0
        new = protocol_events(logs[uid])[n_events[uid]:]
        bad = [e for e in new if e.get("event", e.get("kind")) in
               {"lost", "suspected", "target_taken", "contention_entered", "self_cut_off", "recovery_started"}]
        assert not bad, (uid, bad)
    log_text = "".join(logs[u].read_text() for u in IDS)
    assert keyed_swarm["vehicle_key"].read_text().split()[1] not in log_text
