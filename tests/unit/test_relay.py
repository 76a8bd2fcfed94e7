"""Budgeted heartbeats (agent/protocol/relay.py): rotation bound, news first, byte budget."""
from __future__ import annotations

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from agent.protocol import heartbeat as hb
from agent.protocol.config import ProtocolConfig
from agent.protocol.core import Agent, VehicleSample
from agent.protocol.mission import Mission
from agent.protocol.relay import RelaySchedule, entries_within
from tests.unit.swarms import build

T_US = 500_000


def table(n: int, period: int) -> np.ndarray:
    """n hovering UAVs whose entries all got newer this period (nothing unpredictable)."""
    e = hb.empty_entries(n)
    e["uav"] = np.arange(10, 10 + n)
    e["gps_us"] = 1_700_000_000_000_000 + period * T_US
    e["f"][:, hb.X] = np.arange(n) * 50.0
    e["target"] = np.arange(n)
    e["want"] = hb.NONE_ID
    e["replacement"] = hb.NONE_ID
    return e


def cfg(budget: int, k: int, **kw) -> ProtocolConfig:
    return ProtocolConfig(heartbeat_period_s=0.5, control_period_s=0.1, heartbeat_mode="budgeted",
                          heartbeat_budget_bytes=budget, relay_every_periods=k, **kw)


@given(n=st.integers(1, 120), k=st.integers(1, 6), budget=st.integers(128, 6000), tagged=st.booleans(),
       changes=st.lists(st.tuples(st.integers(0, 40), st.integers(0, 119)), max_size=30))
def test_every_entry_within_k_periods_and_the_budget_holds(n, k, budget, tagged, changes):
    sched = RelaySchedule(cfg(budget, k))
    room = entries_within(budget, 1400, tagged)
    last = {u: None for u in range(10, 10 + n)}
    worst = 0
    for period in range(40):
        view = table(n, period)
        for p, i in changes:  # some entries change mode now and then: news
            if p == period and i < n:
                view["mode"][i] = hb.Mode.CONTENDING
        chosen = sched.select(view, tagged)
        assert len(set(chosen.tolist())) == len(chosen) <= room
        own = table(1, period)
        own["uav"] = 1
        sent = hb.encode(1, 0, 0, own, view[chosen], 1400, (lambda b: b"\0" * hb.TAG_LEN) if tagged else None)
        assert sum(len(d) for d in sent) <= budget
        for u in view["uav"][chosen].tolist():
            if last[u] is not None:
                worst = max(worst, period - last[u])
            last[u] = period
    if room >= math.ceil(n / k):  # the budget holds the rotation: the bound of k periods holds
        assert worst <= k
        assert all(v is not None for v in last.values())
        assert sched.overdue == 0


def test_news_goes_first_and_a_predictable_entry_waits_its_turn():
    sched = RelaySchedule(cfg(budget=hb.HEADER_LEN + hb.ENTRY_LEN + 3 * hb.ENTRY_LEN, k=20))  # own entry and 3 others per period
    for p in range(12):  # settle: all 30 relayed once in periods 1-10, then six of them again
        sched.select(table(30, p), False)
    view = table(30, 12)
    view["status"][17] = hb.Status.LOST  # a LOST mark: news, at the same GPS time too
    view["f"][23, hb.X] += 40.0  # 40 m off its dead-reckoned (hovering) track: news
    last = {u: int(sched._turn_at[sched._slot[u]]) for u in view["uav"].tolist()}
    recent = [u for u, p in last.items() if p == max(last.values())]  # the three relayed last period
    for u in recent:
        view["f"][u - 10, hb.X] += 1.0  # 1 m: within the 5 m error, no news
    chosen = view["uav"][sched.select(view, False)].tolist()
    assert set(chosen[:2]) == {27, 33}  # the two with news first
    assert last[chosen[2]] == min(last.values())  # then one of the longest unrelayed
    assert not set(recent) & set(chosen)


def _agent_bytes(mode: str, n: int) -> int:
    """Bytes one UAV sends per period with n − 1 peers in its table."""
    scn = build(uavs=[(i + 1, (60.0 * i, 0.0), i) for i in range(n)], targets=[(i, 3, (60.0 * i, 0.0)) for i in range(n)],
                heartbeat_period_s=0.5, control_period_s=0.1, heartbeat_mode=mode, heartbeat_budget_bytes=1250,
                relay_every_periods=5)  # 23 others per period: all 99 within 5
    cfg_ = scn.mission_file.protocol
    mission = Mission.from_file(scn.mission_file)
    agents = [Agent(i + 1, mission, cfg_) for i in range(n)]
    t = 1_700_000_000.0
    for a in agents:
        a.update_vehicle(t, VehicleSample(0.0, 0.0, 0.0, airborne=False))
    sent = [d for a in agents for d in a.tick(t).datagrams]
    for a in agents:
        a.receive(t + 0.1, sent)
    return sum(len(d) for d in agents[0].tick(t + 0.5).datagrams)


def test_budgeted_mode_stays_within_its_budget_where_the_full_table_does_not():
    per = (1400 - hb.HEADER_LEN) // hb.ENTRY_LEN - 1  # others per datagram beside the own entry
    datagrams = math.ceil(99 / per)
    assert _agent_bytes("full", 100) == datagrams * (hb.HEADER_LEN + hb.ENTRY_LEN) + 99 * hb.ENTRY_LEN  # the paper's table: own entry in each
    assert _agent_bytes("budgeted", 100) <= 1250
    assert _agent_bytes("budgeted", 100) >= 1250 - hb.ENTRY_LEN  # filled: the spare room is not wasted


def test_a_budget_too_small_for_the_rotation_is_warned_about():
    import pytest

    from launcher.scenario import SlackWarning

    def scn(budget: int):
        return build(uavs=[(i + 1, (60.0 * i, 0.0), i) for i in range(30)], targets=[(i, 3, (60.0 * i, 0.0)) for i in range(30)],
                     heartbeat_period_s=0.5, control_period_s=0.1, heartbeat_mode="budgeted", heartbeat_budget_bytes=budget,
                     relay_every_periods=2)

    fit = (400 - hb.HEADER_LEN - hb.TAG_LEN - hb.ENTRY_LEN) // hb.ENTRY_LEN  # others beside the own entry, tagged
    with pytest.warns(SlackWarning, match=rf"'protocol.heartbeat_budget_bytes'.*holds {fit} others.*need 15.*every {math.ceil(29 / fit)} periods"):
        scn(400)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", SlackWarning)
        scn(hb.HEADER_LEN + hb.TAG_LEN + hb.ENTRY_LEN + 15 * hb.ENTRY_LEN)  # room for exactly 15 others, tagged


def test_relays_take_turns_in_different_periods():
    """Relays that start together do not all relay one UAV in the same period (its echoes would
    come k periods apart, and a lone UAV would find itself cut off)."""
    config = cfg(budget=22 + 50 + 3 * 50, k=5)
    periods = {}
    for relay in range(1, 21):
        sched = RelaySchedule(config, relay)
        for p in range(5):
            if 12 in table(15, p)["uav"][sched.select(table(15, p), False)].tolist():
                periods.setdefault(relay, p)
    assert len(set(periods.values())) >= 3


def test_news_does_not_line_the_rotation_up_across_relays():
    """A change every relay sees at once (a UAV arriving on target) is relayed by all of them in
    that period; their rotation turns of that UAV stay where they were, so its echoes keep coming."""
    config = cfg(budget=22 + 50 + 5 * 50, k=5)  # 14 others: 3 due per period, room for 2 more
    relays = [RelaySchedule(config, r) for r in range(1, 21)]
    for p in range(10):
        for sched in relays:
            sched.select(table(15, p), False)
    view = table(15, 10)
    view["mode"][2] = hb.Mode.ON_TARGET  # UAV 12 arrives: news for everyone
    for sched in relays:
        assert 12 in view["uav"][sched.select(view, False)].tolist()
    next_turn = {}
    for p in range(11, 17):
        later = table(15, p)
        later["mode"][2] = hb.Mode.ON_TARGET  # and stays there: no more news
        for r, sched in enumerate(relays):
            if 12 in later["uav"][sched.select(later, False)].tolist():
                next_turn.setdefault(r, p)
    assert len(next_turn) == len(relays)  # within k + 1 periods, every relay's turn came
    assert len(set(next_turn.values())) >= 3  # and the turns still spread over the periods
