"""The protocol trusts only what it can check, keyed or not: listed IDs, sane numbers,
timely stamps, no revival by stale copies, duplicate IDs flagged (docs/security.md).

Virtual time, the core alone: three agents of one mission exchange heartbeats, and an
attacker's datagrams are handed to UAV 1's ``receive`` beside them.
"""
from __future__ import annotations

import os

import numpy as np
import pytest

from agent.protocol import heartbeat as hb
from agent.protocol.auth import OwnSends, SwarmKeys, Tagger, Verifier
from agent.protocol.core import Agent, VehicleSample
from agent.protocol.fusion import MAX_ABS, HeartbeatTable
from mavkit.control_auth import RequestVerifier, sign_request
from tests.unit.test_core import T0, exchange, pair
from tests.unit.wire import entries

US = 1_000_000


def settled(agents, cfg, keyed: SwarmKeys | None = None):
    """Run the three until every one holds its mission target and has heard the others for Δ."""
    t = T0
    while t < T0 + 3 * cfg.lost_after_s:
        exchange(agents, t)
        for a in agents.values():
            a.update_vehicle(t, VehicleSample(a.sample.x, a.sample.y, 60.0))
        t += cfg.control_period_s
    assert {u: a.target for u, a in agents.items()} == {1: 0, 2: 1, 3: 2}
    return t


def forged(sender, now, rows=(), stamp_s=None, **own):
    """One unsigned datagram "from" ``sender`` at ``now``; ``rows`` are (uav, status, target, gps_s)."""
    at = int((stamp_s if stamp_s is not None else now) * US)
    e = entries([sender], at, **own)
    others = hb.empty_entries(len(rows))
    for i, (uav, status, target, gps_s) in enumerate(rows):
        others[i] = entries([uav], int(gps_s * US), status=status, target=target)[0]
    return hb.encode(sender, 77, at, e, others)[0]


def run(agents, cfg, t, seconds, attack=None):
    """Exchange for ``seconds``; ``attack(now)`` gives datagrams for UAV 1 each tick. Returns events, t."""
    events = []
    end = t + seconds
    while t < end:
        outs = exchange(agents, t, alive=tuple(agents))
        events += [(u, e) for u, o in outs.items() for e in o.events]
        if attack is not None:
            agents[1].receive(t, attack(t))
        for a in agents.values():
            a.update_vehicle(t, VehicleSample(a.sample.x, a.sample.y, 60.0))
        t += cfg.control_period_s
    return events, t


def unchanged(agents):
    assert {u: a.target for u, a in agents.items()} == {1: 0, 2: 1, 3: 2}
    assert not any(a.cut_off or a.lost() for a in agents.values())
    assert all(a.mode() is hb.Mode.ON_TARGET or a.mode() is hb.Mode.TRANSIT for a in agents.values())


def test_a_phantom_id_holding_t0_at_cost_0_is_dropped_and_counted():
    agents, cfg = pair()
    t = settled(agents, cfg)
    events, t = run(agents, cfg, t, 3.0, lambda now: [forged(900, now, target=0), forged(2, now, [(901, 0, 0, now)])])
    unchanged(agents)
    assert not [e for u, e in events if e.kind in ("claim_yielded", "target_taken", "contention_entered")]
    c = agents[1].status()["counters"]
    assert c["dropped_unlisted"] > 0 and c["refused_unlisted_entries"] > 0
    assert agents[1].status()["peers"] == [2, 3]


def test_300_invented_ids_never_fill_the_table_nor_spread():
    agents, cfg = pair()
    t = settled(agents, cfg)
    rng = np.random.default_rng(1)
    flood = lambda now: [forged(int(u), now, [(int(u) + 1, 0, hb.NONE_ID, now)]) for u in rng.integers(1000, 60000, 300)]  # noqa: E731
    _, t = run(agents, cfg, t, 1.0, flood)
    _, t = run(agents, cfg, t, 1.0)
    assert all(a.table.n == 2 for a in agents.values())
    assert agents[1].status()["counters"]["dropped_unlisted"] >= 300
    unchanged(agents)


def test_the_table_holds_only_listed_ids_and_never_evicts_them():
    t = HeartbeatTable(1, 2, listed=[1, 2, 3])
    flips = t.merge(entries([4, 5, 6, 2], 10), 100)
    assert t.n == 1 and t.rejected_unlisted == 3 and t.get(2) is not None
    t.merge(entries([3], 20), 100)
    t.merge(entries([7, 8], 30), 100)
    assert t.n == 2 and sorted(t.view["uav"].tolist()) == [2, 3] and t.rejected_full == 0
    assert t.counters()["refused_unlisted_entries"] == 5
    assert flips is not None


@pytest.mark.parametrize("how", ["direct", "relayed"])
def test_forged_lost_about_us_stamped_ahead_never_cuts_us_off(how):
    """The issue's attack: "from 515", an entry about 514 marked LOST, stamped now + 1.9 s;
    with Δ = 2 s the stamp is within the skew bound. 1 answers the claims and stays."""
    agents, cfg = pair(heartbeat_period_s=0.5, lost_after_periods=4)
    t = settled(agents, cfg)

    def attack(now):
        lie = [(1, int(hb.Status.LOST), hb.NONE_ID, now + 1.9)]
        if how == "direct":
            return [forged(2, now, lie)]
        agents[3].receive(now, [forged(2, now, lie)])  # told to 3 only: 3 relays it (or not) to 1
        return []

    events, t = run(agents, cfg, t, 3 * cfg.lost_after_s, attack)
    assert {u: a.target for u, a in agents.items()} == {1: 0, 2: 1, 3: 2}
    assert not [e for u, e in events if e.kind in ("self_cut_off", "target_taken", "claim_yielded")]
    assert not agents[1].cut_off and agents[1].mode() is hb.Mode.ON_TARGET
    # a copy of our entry we never sent is no claim to answer; counted
    assert agents[1].status()["counters"]["foreign_echoes"] > 0
    # the forger spoke as 2: 2 sees its own entry, as relayed back, stamped as it never did
    assert agents[2].twin is not None


def test_a_stale_relayed_copy_never_revives_an_old_claim():
    agents, cfg = pair()
    t = settled(agents, cfg)
    old = agents[1].table.get(3).copy()
    _, t = run({1: agents[1], 2: agents[2]}, cfg, t, cfg.lost_after_s + 1.0)  # 3 falls silent
    assert agents[1].lost() == {3}
    stale = old.copy()
    stale["status"] = 0
    for gps in (int(old["gps_us"]), int(old["gps_us"]) - 1_000_000):
        stale["gps_us"] = gps
        e = entries([2], int(t * US))
        dg = hb.encode(2, 999, int(t * US), e, np.array([stale]))[0]
        agents[1].receive(t, [dg])
        agents[1].tick(t)
        assert agents[1].lost() == {3}
        assert agents[1].table.get(3)["status"] & hb.Status.LOST


def test_far_stamps_id_0_and_absurd_numbers_are_refused_and_counted():
    agents, cfg = pair()
    t = settled(agents, cfg)
    hour = 3600.0
    a = agents[1]
    a.receive(t, [forged(2, t, [(3, 0, 0, t + hour)])])
    a.receive(t, [forged(0, t, target=0)])
    a.receive(t, [forged(2, t, [(0, 0, 0, t)])])
    big = hb.empty_entries(1)
    dg = forged(2, t + 0.05, [(3, 0, 0, t + 0.05)])
    b = bytearray(dg)
    off = hb.HEADER_LEN + hb.ENTRY_LEN + hb.ENTRY_DTYPE.fields["f"][1]
    b[off : off + 4] = np.float32(1e38).tobytes()
    a.receive(t, [bytes(b)])
    c = a.status()["counters"]
    assert c["refused_future_entries"] >= 1 and c["dropped_unlisted"] >= 1
    assert c["refused_unlisted_entries"] >= 1 and c["refused_absurd_entries"] >= 1
    assert abs(float(a.table.get(3)["f"][0])) < MAX_ABS
    assert len(big) == 1
    _, t = run(agents, cfg, t, 1.0)
    unchanged(agents)


def test_an_hour_old_entry_never_creates_a_row():
    table = HeartbeatTable(1, 8, listed=[1, 2, 3])
    now = int(T0 * US)
    table.merge(entries([2], now - 3600 * US), now + US, now_us=now, min_new_gps_us=now - 120 * US)
    assert table.n == 0 and table.rejected_stale == 1


def twin_of(agents, cfg, uav=1):
    """A second agent with ``uav``'s ID, at another place, as a second uav-agent --id would be."""
    m, a = agents[uav].mission, agents[uav]
    twin = Agent(uav, m, cfg, tagger=a.tagger, verifier=None if a.verifier is None else Verifier.for_config(a.verifier.keys, cfg, uav))
    twin.update_vehicle(T0, VehicleSample(50.0, 50.0, 60.0))
    return twin


@pytest.mark.parametrize("keyed", [False, True])
def test_a_twin_is_flagged_at_once_and_claims_stop_until_released(keyed):
    keys = SwarmKeys.single(os.urandom(32), 2) if keyed else None
    agents, cfg = pair()
    if keys is not None:
        for u, a in agents.items():
            a.tagger, a.verifier = Tagger(keys), Verifier.for_config(keys, cfg, u)
    t = settled(agents, cfg)
    twin = twin_of(agents, cfg)
    flagged = None
    started = t
    while t < started + 2.0 and flagged is None:
        for d in twin.tick(t).datagrams:
            for v in (1, 2, 3):
                agents[v].receive(t, [d])
        outs = exchange(agents, t)
        ev = [e for e in outs[1].events if e.kind == "duplicate_id"]
        if ev:
            flagged = t
        t += cfg.control_period_s
    assert flagged is not None and flagged - started <= cfg.heartbeat_period_s + cfg.control_period_s
    st = agents[1].status()
    assert st["duplicate_id"] is not None and st["counters"]["duplicate_id"] >= 1
    assert agents[1].target == 0  # keeps its target
    # claims nothing new: T0 is given up by nobody, but a free better target would not be taken
    agents[1].target = None
    agents[1].tracker = None
    _, t = run(agents, cfg, t, 2.0)
    assert agents[1].target is None
    assert agents[1].release_claims(t)
    events, t = run(agents, cfg, t, 10.0)
    assert agents[1].target == 0, [e for u, e in events if u == 1]


@pytest.mark.parametrize("keyed", [False, True])
def test_own_loopback_echoes_and_replays_never_look_like_a_twin(keyed):
    keys = SwarmKeys.single(os.urandom(32), 2) if keyed else None
    agents, cfg = pair()
    if keys is not None:
        for u, a in agents.items():
            a.tagger, a.verifier = Tagger(keys), Verifier.for_config(keys, cfg, u)
    t = T0
    mine = []
    while t < T0 + 4 * cfg.lost_after_s:
        outs = exchange(agents, t)
        mine += outs[1].datagrams
        agents[1].receive(t, outs[1].datagrams)  # our broadcast looped back
        if mine:
            agents[1].receive(t, [mine[0], mine[len(mine) // 2]])  # replays, old and recent
        for a in agents.values():
            a.update_vehicle(t, VehicleSample(a.sample.x, a.sample.y, 60.0))
        t += cfg.control_period_s
    assert agents[1].twin is None and "duplicate_id" not in agents[1].counters
    assert agents[1].counters["dropped_own"] > 0
    unchanged(agents)


def test_own_sends_tells_ours_from_a_twins():
    own = OwnSends(6.5)
    now = int(T0 * US)
    e = entries([1], now)
    [dg] = hb.encode(1, 5, now, e, hb.empty_entries(0))
    own.sent(now, [dg])
    assert not own.foreign_datagram(hb.decode(dg), now)
    [other] = hb.encode(1, 6, now, e, hb.empty_entries(0))
    assert own.foreign_datagram(hb.decode(other), now)
    moved = entries([1], now, f=[1, 0, 0, 0, 0, 0, 0])
    [moved_dg] = hb.encode(1, 5, now, moved, hb.empty_entries(0))
    assert own.foreign_datagram(hb.decode(moved_dg), now)
    [old] = hb.encode(1, 1, now - 10 * US, e, hb.empty_entries(0))
    assert not own.foreign_datagram(hb.decode(old), now)  # before what we remember: a replay
    assert not own.foreign_stamp(now, now) and own.foreign_stamp(now + 1, now)


def test_signed_control_requests_refuse_replays_and_strangers():
    keys = SwarmKeys.single(os.urandom(32), 4)
    v = RequestVerifier(keys.accepted)
    req = sign_request(keys, {"op": "rtl"}, 1000.0, "n1")
    assert v.check(req, 1000.5) is None
    assert v.check(req, 1001.0) == "replay"
    assert v.check({"op": "rtl"}, 1000.0) == "unsigned"
    assert v.check({**req, "op": "stop"}, 1000.0) == "bad_tag"
    assert v.check(sign_request(keys, {"op": "rtl"}, 900.0, "n2"), 1000.0) == "stale"
    other = SwarmKeys.single(os.urandom(32), 5)
    assert v.check(sign_request(other, {"op": "rtl"}, 1000.0, "n3"), 1000.0) == "unknown_key"
    assert v.check(sign_request(SwarmKeys.single(os.urandom(32), 4), {"op": "rtl"}, 1000.0, "n4"), 1000.0) == "bad_tag"
