"""Heartbeat authentication, replay windows, key files, MAVLink signing and hostile input."""
from __future__ import annotations

import contextlib
import os
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.keys import load_key_file
from agent.protocol import heartbeat as hb
from agent.protocol.auth import SwarmKeys, Tagger, Verifier
from agent.protocol.core import Agent, VehicleSample
from agent.protocol.mission import Mission
from mavkit.keyfile import KeyFileError, generate_key_file, load_single_key
from mavkit.signing import MAVLINK_EPOCH_UNIX_S, enable_mavlink_signing, mavlink_signing_status, mavlink_timestamp
from tests.unit.swarms import build
from tests.unit.wire import T0, entries, signed

KEY_A = bytes(range(1, 33))
KEY_B = bytes(range(101, 133))
KEY_X = bytes(range(201, 233))  # an outsider's key
HYP = settings(max_examples=settings.default.max_examples * 150 // 100, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def verifier(keys=None, **kw):
    return Verifier(keys or SwarmKeys.single(KEY_A), **kw)


# -- tags ---------------------------------------------------------------------------------


def test_tag_is_truncated_hmac_sha256_over_header_and_entries():
    import hashlib
    import hmac

    [data] = signed(SwarmKeys.single(KEY_A))
    dg = hb.decode(data)
    assert dg.tag == hmac.new(KEY_A, data[: -hb.TAG_LEN], hashlib.sha256).digest()[:16]
    assert dg.signed == data[: -hb.TAG_LEN]


def test_authentic_datagram_is_accepted_and_each_forgery_has_its_reason():
    keys = SwarmKeys.single(KEY_A, key_id=3)
    [data] = signed(keys)
    assert hb.decode(data).header.key_id == 3
    assert verifier(keys)(hb.decode(data), T0) is None
    assert verifier(keys)(hb.decode(signed(None)[0]), T0) == "unsigned"
    assert verifier(keys)(hb.decode(signed(SwarmKeys.single(KEY_A, key_id=4))[0]), T0) == "unknown_key"
    assert verifier(keys)(hb.decode(signed(SwarmKeys.single(KEY_X, key_id=3))[0]), T0) == "bad_tag"
    flipped = bytearray(data)
    flipped[30] ^= 1
    assert verifier(keys)(hb.decode(bytes(flipped)), T0) == "bad_tag"


def test_rollover_accepts_current_and_previous_key_and_signs_with_the_first():
    both = SwarmKeys(1, {1: KEY_A, 2: KEY_B})  # phase 1: accept both, sign with the old one
    new_only = SwarmKeys.single(KEY_B, key_id=2)
    assert Tagger(both).key_id == 1
    v = verifier(both)
    assert v(hb.decode(signed(SwarmKeys.single(KEY_A, 1), sender=1)[0]), T0) is None
    assert v(hb.decode(signed(new_only, sender=2)[0]), T0) is None
    assert verifier(new_only)(hb.decode(signed(both, sender=3)[0]), T0) == "unknown_key"


# -- replay window ------------------------------------------------------------------------


def test_replay_is_refused_and_a_split_table_is_not():
    keys = SwarmKeys.single(KEY_A)
    v = verifier(keys)
    dgs = signed(keys, others=range(100, 160))  # 60 relayed entries: several datagrams, one sent_us
    assert len(dgs) > 1
    decoded = [hb.decode(d) for d in dgs]
    assert len({d.header.sent_us for d in decoded}) == 1
    for d in reversed(decoded):  # reordered inside the burst: still fine
        assert v(d, T0) is None
    for d in decoded:
        assert v(d, T0 + 0.1) == "replay"


def test_own_datagrams_get_no_window():
    keys = SwarmKeys.single(KEY_A)
    v = verifier(keys, own_id=7)
    assert v(hb.decode(signed(keys, sender=7)[0]), T0) == "own" and v.senders == 0


def test_sender_restart_resets_seq_and_is_accepted():
    keys = SwarmKeys.single(KEY_A)
    v = verifier(keys)
    assert v(hb.decode(signed(keys, seq=500, sent_s=T0)[0]), T0) is None
    assert v(hb.decode(signed(keys, seq=0, sent_s=T0 + 1.0)[0]), T0 + 1.0) is None


def test_reordered_beyond_window_far_future_and_stale_are_refused():
    keys = SwarmKeys.single(KEY_A)
    v = verifier(keys, reorder_s=1.0, future_s=2.0, max_age_s=4.0)
    assert v(hb.decode(signed(keys, seq=10, sent_s=T0 + 3)[0]), T0 + 3) is None
    assert v(hb.decode(signed(keys, seq=5, sent_s=T0 + 2.5)[0]), T0 + 3) is None  # within the window
    assert v(hb.decode(signed(keys, seq=4, sent_s=T0 + 1.5)[0]), T0 + 3) == "replay"  # beyond it
    assert v(hb.decode(signed(keys, sender=8, sent_s=T0 + 6)[0]), T0 + 3) == "future"
    assert v(hb.decode(signed(keys, sender=9, sent_s=T0 - 2)[0]), T0 + 3) == "replay"  # older than max age
    assert v.senders == 1


def test_forgeries_never_move_the_window():
    keys = SwarmKeys.single(KEY_A)
    v = verifier(keys)
    assert v(hb.decode(signed(keys, seq=1, sent_s=T0)[0]), T0) is None
    # far ahead (inside the future bound), but under the wrong key: must not push the window past T0 + 1
    assert v(hb.decode(signed(SwarmKeys.single(KEY_X), seq=2, sent_s=T0 + 1.9)[0]), T0) == "bad_tag"
    assert v(hb.decode(signed(SwarmKeys.single(KEY_X), sender=99, sent_s=T0)[0]), T0) == "bad_tag"
    assert v.senders == 1
    assert v(hb.decode(signed(keys, seq=2, sent_s=T0 + 0.2)[0]), T0 + 0.2) is None


def test_window_memory_is_bounded_per_sender_and_in_senders():
    keys = SwarmKeys.single(KEY_A)
    v = verifier(keys, max_senders=4, per_sender=8, max_age_s=4.0)
    for k in range(200):
        assert v(hb.decode(signed(keys, seq=k, sent_s=T0)[0]), T0) is None
    w = v._windows[7]
    assert len(w.seen) <= 8
    assert v(hb.decode(signed(keys, seq=3, sent_s=T0)[0]), T0) == "replay"  # below the raised floor
    for s in range(8, 11):
        assert v(hb.decode(signed(keys, sender=s, sent_s=T0)[0]), T0) is None
    assert v(hb.decode(signed(keys, sender=20, sent_s=T0)[0]), T0) == "peers_full"
    later = T0 + 5.0  # every known sender silent for longer than max age: the oldest may go
    assert v(hb.decode(signed(keys, sender=20, sent_s=later)[0]), later) is None
    assert v.senders == 4 and v.evicted == 1


def test_for_config_sizes_the_window_from_the_protocol():
    cfg = build([(1, (0, 0), 1)], [(1, 1, (0, 0))]).mission_file.protocol
    v = Verifier.for_config(SwarmKeys.single(KEY_A), cfg)
    assert v.max_senders == cfg.max_swarm_size
    assert v.future_us == int(cfg.max_clock_skew_s * 1e6)
    assert v.reorder_us == int(cfg.heartbeat_period_s * 1e6)


# -- key files ----------------------------------------------------------------------------


def write(tmp_path, data, mode=0o600, name="swarm.key"):
    p = tmp_path / name
    p.write_bytes(data)
    os.chmod(p, mode)
    return p


def test_key_file_formats(tmp_path):
    assert load_key_file(write(tmp_path, KEY_A)).signing_key == KEY_A
    k = load_key_file(write(tmp_path, (KEY_A.hex() + "\n").encode()))
    assert (k.signing_id, k.signing_key) == (0, KEY_A)
    k = load_key_file(write(tmp_path, f"# rollover\n7 {KEY_B.hex()}\n6 {KEY_A.hex()}  # old\n".encode()))
    assert k.signing_id == 7 and k.accepted == {7: KEY_B, 6: KEY_A}
    assert KEY_A.hex() not in repr(k) and KEY_A.hex() not in str(k)


@pytest.mark.parametrize(
    "data,mode,message",
    [
        (KEY_A, 0o644, "accessible to group or others (mode 0644)"),
        (KEY_A, 0o640, "accessible to group or others"),
        (b"", 0o600, "file is empty"),
        (KEY_A[:16].hex().encode(), 0o600, "wrong key length: 16 bytes, expected 32"),
        ((KEY_A + b"\x01").hex().encode(), 0o600, "wrong key length: 33 bytes"),
        (KEY_A[:31], 0o600, "neither 32 raw bytes (31 bytes)"),
        (b"zz" * 32, 0o600, "not hexadecimal"),
        (f"1 {KEY_A.hex()}\n1 {KEY_B.hex()}\n".encode(), 0o600, "key ID 1 appears twice"),
        (f"300 {KEY_A.hex()}\n".encode(), 0o600, "key ID must be an integer 0..255"),
        (f"1 {KEY_A.hex()}\n2 {KEY_B.hex()}\n3 {KEY_X.hex()}\n".encode(), 0o600, "3 keys; at most 2"),
        (f"{KEY_A.hex()}\n{KEY_B.hex()}\n".encode(), 0o600, "expected 'ID HEX'"),
        (("00" * 32).encode(), 0o600, "all-zero key"),
        (b"# nothing\n", 0o600, "no key in the file"),
    ],
)
def test_bad_key_files_give_a_clear_error_without_the_key(tmp_path, data, mode, message):
    p = write(tmp_path, data, mode)
    with pytest.raises(KeyFileError) as err:
        load_key_file(p)
    assert message in str(err.value) and str(p) in str(err.value)
    for key in (KEY_A, KEY_B, KEY_X):
        assert key.hex() not in str(err.value) and key[:8].hex() not in str(err.value)


def test_missing_and_directory_key_files(tmp_path):
    with pytest.raises(KeyFileError, match="no such file"):
        load_key_file(tmp_path / "nope")
    with pytest.raises(KeyFileError, match="directory"):
        load_key_file(tmp_path)


def test_generated_key_file_loads_and_is_private(tmp_path):
    p = tmp_path / "new.key"
    generate_key_file(p, key_id=5)
    assert os.stat(p).st_mode & 0o777 == 0o600
    assert load_key_file(p).signing_id == 5
    with pytest.raises(FileExistsError):
        generate_key_file(p)


def test_vehicle_key_file_holds_exactly_one_key(tmp_path):
    assert load_single_key(write(tmp_path, KEY_A)) == KEY_A
    with pytest.raises(KeyFileError, match="holds 2 keys"):
        load_single_key(write(tmp_path, f"1 {KEY_A.hex()}\n2 {KEY_B.hex()}\n".encode()))


# -- a keyed swarm and hostile input --------------------------------------------------------

UAVS = [(1, (0.0, 0.0), 1), (2, (40.0, 0.0), 2), (3, (80.0, 0.0), 3)]
TARGETS = [(1, 1, (0.0, 0.0)), (2, 2, (40.0, 0.0)), (3, 3, (80.0, 0.0))]


class KeyedSwarm:
    """Three agents with the swarm key, hovering on their targets, datagrams delivered by hand."""

    def __init__(self, keys: SwarmKeys) -> None:
        scn = build(UAVS, TARGETS)
        mission = Mission.from_file(scn.mission_file)
        self.cfg = scn.mission_file.protocol
        self.agents = {
            u: Agent(u, mission, self.cfg, tagger=Tagger(keys), verifier=Verifier.for_config(keys, self.cfg, u))
            for u, _, _ in UAVS
        }
        for u, home, _ in UAVS:
            self.agents[u].update_vehicle(T0, VehicleSample(home[0], home[1], 0.0, airborne=False))  # a swarm starting together keeps its targets
        self.now = T0
        self.history: list[bytes] = []  # every datagram delivered to UAV 1
        self.pending: list[bytes] = []  # fresh datagrams for UAV 1, not yet delivered

    def run(self, seconds: float, deliver_to_1: bool = True) -> None:
        dt = self.cfg.control_period_s
        for _ in range(round(seconds / dt)):
            self.now += dt
            for u, a in self.agents.items():
                out = a.tick(self.now)
                for d in out.datagrams:
                    for v, b in self.agents.items():
                        if v == u:
                            continue
                        if v == 1 and not deliver_to_1:
                            self.pending.append(d)
                        else:
                            b.receive(self.now, [d])
                            if v == 1:
                                self.history.append(d)


def snapshot(a: Agent):
    r = a.replacement
    return (
        a.table.rows[: a.table.n].tobytes(),
        a.table.n,
        a.table.version,
        sorted(a.lost()),
        a.target,
        r.want,
        None if r.contention is None else repr(r.contention),
        dict(a.direct),
        a.watch.last_heard_s,
        a.table.echo_gps_us,
        dict(a.watch.echoes),
        a.counters["datagrams_fused"],
    )


_SWARM: KeyedSwarm | None = None


def swarm() -> KeyedSwarm:
    global _SWARM
    if _SWARM is None:
        s = KeyedSwarm(SwarmKeys.single(KEY_A, key_id=1))
        s.run(8.0)
        s.run(1.0, deliver_to_1=False)  # fresh, never-delivered datagrams to mutate
        assert s.agents[1].table.n == 2 and not s.agents[1].lost()
        assert {u: a.target for u, a in s.agents.items()} == {1: 1, 2: 2, 3: 3}
        _SWARM = s
    return _SWARM


def hostile_entries(draw_ids, gps_us):
    """Entries that would hurt if believed: UAV 1 and 2 LOST, a stranger holding target 1."""
    e = entries(draw_ids, gps_us, status=int(hb.Status.LOST), target=1)
    return e


def assert_refused(data: bytes, now: float | None = None) -> None:
    s = swarm()
    a = s.agents[1]
    before = snapshot(a)
    a.receive(s.now if now is None else now, [data])
    a.tick(s.now)
    assert snapshot(a) == before


def test_the_fresh_datagrams_would_be_accepted_and_change_state():
    s = swarm()
    v = Verifier.for_config(SwarmKeys.single(KEY_A, key_id=1), s.cfg)
    assert s.pending and all(v(hb.decode(d), s.now) is None for d in s.pending)
    control = KeyedSwarm(SwarmKeys.single(KEY_A, key_id=1))  # the check below would see a change
    control.run(3.0)
    control.run(0.4, deliver_to_1=False)
    a = control.agents[1]
    before = snapshot(a)
    a.receive(control.now, [control.pending[-1]])
    assert snapshot(a) != before


@HYP
@given(st.data())
def test_bit_flipped_truncated_or_extended_datagrams_change_nothing(data):
    s = swarm()
    orig = data.draw(st.sampled_from(s.pending))
    kind = data.draw(st.sampled_from(["flip", "truncate", "extend", "splice"]))
    b = bytearray(orig)
    if kind == "flip":
        for i in data.draw(st.lists(st.integers(0, len(b) * 8 - 1), min_size=1, max_size=8, unique=True)):
            b[i // 8] ^= 1 << (i % 8)
    elif kind == "truncate":
        b = b[: data.draw(st.integers(0, len(b) - 1))]
    elif kind == "extend":
        b += data.draw(st.binary(min_size=1, max_size=200))
    else:
        i = data.draw(st.integers(0, len(b) - 1))
        b[i:] = data.draw(st.binary(min_size=1, max_size=len(b) - i))
    if bytes(b) == orig:
        return
    assert_refused(bytes(b))


@HYP
@given(st.data())
def test_replayed_datagrams_change_nothing(data):
    s = swarm()
    old = data.draw(st.sampled_from(s.history))
    assert_refused(old)


@HYP
@given(
    sender=st.sampled_from([2, 3, 9, 500]),
    key_id=st.integers(0, 255),
    key=st.sampled_from([KEY_X, KEY_B, None]),
    ahead_s=st.floats(-3.0, 3.0),
    subjects=st.lists(st.sampled_from([1, 2, 3, 9, 77]), min_size=0, max_size=4, unique=True),
    tag=st.binary(min_size=16, max_size=16),
)
def test_forged_and_cross_key_datagrams_change_nothing(sender, key_id, key, ahead_s, subjects, tag):
    s = swarm()
    t_us = int((s.now + ahead_s) * 1e6)
    own = hostile_entries([sender], t_us)
    others = hostile_entries([u for u in subjects if u != sender], t_us)
    if key is None:  # no key at all: a random tag, or none
        tagger = (lambda body: tag) if tag[0] & 1 else None
    else:
        tagger = Tagger(SwarmKeys.single(key, key_id))
    for d in hb.encode(sender, 0, t_us, own, others, tagger=tagger, key_id=key_id):
        assert_refused(d)


@HYP
@given(st.binary(min_size=0, max_size=1500))
def test_random_bytes_change_nothing(data):
    assert_refused(data)


def test_refusals_are_counted_by_reason():
    s = swarm()
    a = s.agents[1]
    before = dict(a.counters)
    a.receive(s.now, [s.history[-1]])
    a.receive(s.now, signed(None, sender=2)[:1])
    a.receive(s.now, signed(SwarmKeys.single(KEY_X, key_id=1), sender=2)[:1])
    a.receive(s.now, [b"\0" * 10])
    a.receive(s.now, [b"\0" * 2000])
    grew = {k: a.counters[k] - before.get(k, 0) for k in a.counters if a.counters[k] != before.get(k, 0)}
    for reason in ("replay", "unsigned", "bad_tag", "truncated", "oversize"):
        assert grew[f"dropped_{reason}"] >= 1, grew
    assert "dropped_replay" in a.status()["counters"]


def test_a_valid_datagram_after_a_flood_of_forgeries_is_still_fused():
    s = KeyedSwarm(SwarmKeys.single(KEY_A))
    s.run(3.0)
    a = s.agents[1]
    forged = SwarmKeys.single(KEY_X)
    for k in range(300):  # forged IDs and far-ahead timestamps, none with the key
        a.receive(s.now, signed(forged, sender=1000 + k, sent_s=s.now + 1.5, status=int(hb.Status.LOST))[:1])
        a.receive(s.now, signed(forged, sender=2, seq=10**6 + k, sent_s=s.now + 1.5)[:1])
    assert a.verifier.senders == 2 and a.table.n == 2
    fused = a.counters["datagrams_fused"]
    s.run(1.0)
    assert a.counters["datagrams_fused"] > fused and not a.lost()


def test_future_stamped_relayed_entries_are_dropped_inside_a_valid_datagram():
    keys = SwarmKeys.single(KEY_A)
    s = KeyedSwarm(keys)
    s.run(2.0)
    a = s.agents[1]
    far = s.now + s.cfg.max_clock_skew_s + 5.0
    own = entries([3], int(s.now * 1e6))
    relayed = entries([2, 44], int(far * 1e6), status=int(hb.Status.LOST), target=1)
    row2 = a.table.get(2).tobytes()
    [d] = hb.encode(3, 10**6, int(s.now * 1e6), own, relayed, tagger=Tagger(keys))
    a.receive(s.now, [d])
    assert a.verifier._windows[3].newest_us == int(s.now * 1e6)  # the datagram itself was good
    assert a.table.get(2).tobytes() == row2 and a.table.get(44) is None and not a.lost()


def test_a_member_flooding_forged_ids_is_bounded_by_max_swarm_size():
    keys = SwarmKeys.single(KEY_A)
    scn = build(UAVS, TARGETS, max_swarm_size=16)
    cfg = scn.mission_file.protocol
    a = Agent(1, Mission.from_file(scn.mission_file), cfg, Tagger(keys), Verifier.for_config(keys, cfg))
    for k in range(2000):
        a.receive(T0, signed(keys, sender=100 + k, sent_s=T0, others=[5000 + k])[:1])
    assert a.table.n <= 16 and a.verifier.senders <= 16
    assert a.counters["dropped_peers_full"] > 0


# -- fuzzing the decoder and the MAVLink intake ----------------------------------------------


@settings(max_examples=3 * settings.default.max_examples, deadline=None)
@given(st.binary(max_size=3000), st.integers(128, 65000))
def test_decoder_raises_only_its_own_error(data, budget):
    try:
        dg = hb.decode(data, budget)
    except hb.HeartbeatDecodeError as err:
        assert err.reason in {"oversize", "truncated", "malformed", "unknown_version"}
    else:
        assert dg.header.count == len(dg.entries)


def _header_with(data: bytes) -> bytes:
    """Bytes that pass the magic and version so the fuzzer gets past the first checks."""
    return struct.pack("<2sB", hb.MAGIC, hb.VERSION) + data


@settings(max_examples=3 * settings.default.max_examples, deadline=None)
@given(st.binary(max_size=1400))
def test_decoder_past_the_magic_raises_only_its_own_error(data):
    with contextlib.suppress(hb.HeartbeatDecodeError):
        hb.decode(_header_with(data))


def mav_pair(key_tx, key_rx, t=lambda: T0):
    tx = mavlink.MAVLink(None, srcSystem=200, srcComponent=191)
    rx = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    rx.robust_parsing = True
    if key_tx is not None:
        enable_mavlink_signing(tx, key_tx, clock=t)
    if key_rx is not None:
        enable_mavlink_signing(rx, key_rx, clock=t)
    return tx, rx


def cmd(tx):
    return tx.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(tx)


def parsed(rx, data):
    return [m for m in (rx.parse_buffer(data) or []) if m.get_type() != "BAD_DATA"]


def test_mavlink_signing_accepts_signed_and_refuses_unsigned_forged_and_replayed():
    tx, rx = mav_pair(KEY_A, KEY_A)
    first = cmd(tx)
    [m] = parsed(rx, first)
    assert m.get_signed() and m.get_type() == "COMMAND_LONG"
    assert parsed(rx, first) == []  # replay
    _, plain = mav_pair(None, None)
    assert parsed(rx, cmd(plain)) == []  # unsigned
    outsider, _ = mav_pair(KEY_X, None)
    assert parsed(rx, cmd(outsider)) == []  # other key
    bad = bytearray(cmd(tx))
    bad[-1] ^= 1
    assert parsed(rx, bytes(bad)) == []
    st_ = mavlink_signing_status(rx)
    assert st_["good"] == 1 and st_["unsigned"] >= 1 and st_["forged"] >= 2 and st_["replayed"] >= 1


def test_mavlink_forgery_with_a_far_future_timestamp_does_not_block_the_real_sender():
    tx, rx = mav_pair(KEY_A, KEY_A)
    assert len(parsed(rx, cmd(tx))) == 1
    outsider, _ = mav_pair(KEY_X, None, t=lambda: T0 + 10**6)  # same link and source IDs as the real sender
    assert parsed(rx, cmd(outsider)) == []
    assert len(parsed(rx, cmd(tx))) == 1  # pymavlink's own check would have moved the stream here


def test_mavlink_timestamps_follow_the_clock_in_10us_units_since_2015():
    assert mavlink_timestamp(MAVLINK_EPOCH_UNIX_S + 1.0) == 100_000
    clock = [T0]
    tx, _ = mav_pair(KEY_A, None, t=lambda: clock[0])
    frame = cmd(tx)
    ts = int.from_bytes(frame[-12:-6], "little")
    assert ts == mavlink_timestamp(T0)
    clock[0] -= 100  # the clock stepping back never makes timestamps go back
    assert int.from_bytes(cmd(tx)[-12:-6], "little") > ts


@settings(max_examples=2 * settings.default.max_examples, deadline=None)
@given(st.lists(st.binary(max_size=300), max_size=6))
def test_mavlink_intake_with_signing_survives_garbage(chunks):
    tx, rx = mav_pair(KEY_A, KEY_A)
    good = cmd(tx)
    for c in chunks:
        for m in rx.parse_buffer(c) or []:
            assert m.get_type() == "BAD_DATA" or m.get_signed() or m.get_type().startswith("UNKNOWN")
    rx.buf, rx.buf_index = bytearray(), 0
    rx.expected_length = mavlink.HEADER_LEN_V1 + 2
    assert any(m.get_type() == "COMMAND_LONG" for m in rx.parse_buffer(good) or [])


@settings(max_examples=2 * settings.default.max_examples, deadline=None)
@given(st.lists(st.binary(max_size=400), max_size=5), st.booleans())
def test_vehicle_driver_intake_never_raises(chunks, keyed):
    from agent.vehicle.driver import ConnectionSpec, VehicleDriver
    from mavkit.geo import Origin

    d = VehicleDriver(ConnectionSpec("udpin", "127.0.0.1", 0), Origin(), takeoff_altitude_m=20.0)
    if keyed:
        enable_mavlink_signing(d.mav, KEY_A)
    autopilot = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    hbeat = autopilot.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0).pack(autopilot)
    for c in chunks:
        d._on_bytes(c)
        d._on_bytes(hbeat + c)
    if keyed:  # an unsigned autopilot is never taken for the vehicle
        assert d.target_system is None


# -- the simulated autopilot with a signing key -------------------------------------------


def sitl_link(key):
    import asyncio
    import random

    from sitl.link import VehicleLink
    from sitl.vehicle import Vehicle, VehicleConfig

    loop = asyncio.new_event_loop()
    vehicle = Vehicle(VehicleConfig(5, (0.0, 0.0), boot_delay_s=0.1), lambda t=None: int(T0 * 1e6))
    link = VehicleLink(vehicle, loop, random.Random(0), lambda: int(T0 * 1e6), lambda: 1.0)
    if key is not None:
        enable_mavlink_signing(vehicle.mav, key)
        link.signing_key = key
    return link, loop


def sitl_cmd(mav):
    return mav.command_long_encode(5, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                   0, 0, 0, 0, 0, 0).pack(mav)


def test_sitl_with_a_key_refuses_unsigned_forged_and_replayed_commands_and_signs_replies():
    link, loop = sitl_link(KEY_A)
    try:
        gcs = mavlink.MAVLink(None, srcSystem=200, srcComponent=191)
        enable_mavlink_signing(gcs, KEY_A)
        outsider = mavlink.MAVLink(None, srcSystem=200, srcComponent=191)
        enable_mavlink_signing(outsider, KEY_X)
        plain = mavlink.MAVLink(None, srcSystem=200, srcComponent=191)
        good = sitl_cmd(gcs)
        link.receive("a", good)
        assert link.rx_messages == 1
        link.receive("a", good)  # replay on the same connection
        link.receive("b", good)  # and over a fresh one
        link.receive("b", sitl_cmd(plain))
        link.receive("b", sitl_cmd(outsider))
        assert link.rx_messages == 1 and link.signature_rejected == 4
        link.receive("b", sitl_cmd(gcs))
        assert link.rx_messages == 2 and link.status()["signing"] is True
        got = []
        link._deliver = lambda packets: got.extend(packets)
        link.vehicle.outbox.append(link.vehicle.mav.heartbeat_encode(2, 3, 0, 0, 0))
        link.flush()
        rx = mavlink.MAVLink(None)
        enable_mavlink_signing(rx, KEY_A, sign_outgoing=False)
        assert got and all(m.get_signed() for m in rx.parse_buffer(b"".join(got)))
    finally:
        loop.close()


def test_sitl_without_a_key_accepts_unsigned_commands():
    link, loop = sitl_link(None)
    try:
        link.receive("a", sitl_cmd(mavlink.MAVLink(None, srcSystem=200, srcComponent=191)))
        assert link.rx_messages == 1 and link.signature_rejected == 0
    finally:
        loop.close()


def test_sitl_and_agent_cli_refuse_bad_signing_key_files(tmp_path):
    from sitl.cli import main as sitl_main

    bad = write(tmp_path, KEY_A, mode=0o644)
    assert sitl_main(["--signing-key", str(bad), "--control", "off"]) == 2
    short = write(tmp_path, KEY_A[:16].hex().encode(), name="short.key")
    assert sitl_main(["--signing-key", str(short), "--control", "off"]) == 2
    assert sitl_main(["--signing-key", str(tmp_path / "missing.key"), "--control", "off"]) == 2


@pytest.mark.parametrize(
    "option,data,mode,message",
    [
        ("--key-file", None, 0o600, "--key-file {p}: cannot read: no such file"),
        ("--key-file", KEY_A, 0o644, "--key-file {p}: accessible to group or others (mode 0644)"),
        ("--key-file", KEY_A[:16].hex().encode(), 0o600, "wrong key length: 16 bytes, expected 32"),
        ("--vehicle-key-file", f"1 {KEY_A.hex()}\n2 {KEY_B.hex()}\n".encode(), 0o600, "holds 2 keys"),
        ("--vehicle-key-file", KEY_A, 0o604, "--vehicle-key-file {p}: accessible to group or others"),
    ],
)
def test_agent_cli_key_file_errors_exit_2(tmp_path, capsys, option, data, mode, message):
    from agent.cli import main as agent_main

    p = tmp_path / "k" if data is None else write(tmp_path, data, mode)
    rc = agent_main(["--id", "1", "--mavlink", "tcp:127.0.0.1:5760", "--mission", str(tmp_path / "m.toml"), option, str(p)])
    err = capsys.readouterr().err
    assert rc == 2 and message.format(p=p) in err and len(err.strip().splitlines()) == 1
    assert KEY_A.hex() not in err


def test_batch_intake_verifies_each_datagram():
    s = KeyedSwarm(SwarmKeys.single(KEY_A, key_id=1))
    s.run(3.0)
    s.run(0.4, deliver_to_1=False)
    a = s.agents[1]
    forged = signed(SwarmKeys.single(KEY_X, key_id=1), sender=2, sent_s=s.now, status=int(hb.Status.LOST))[0]
    fused = a.counters["datagrams_fused"]
    a.receive(s.now, [forged, s.history[-1], signed(None, sender=900, sent_s=s.now)[0], s.pending[-1]])
    assert a.counters["datagrams_fused"] == fused + 1
    assert a.table.get(900) is None and not a.lost()
