"""The one rule for being cut off, and the answer to claims that we are lost (detection.py)."""
import numpy as np

from agent.protocol import heartbeat as hb
from agent.protocol.core import VehicleSample
from tests.unit.test_core import T0, kinds, pair


def _mark(agent, uav):
    """``agent`` holds ``uav`` lost (a false timeout of its own): its heartbeats now relay the mark."""
    agent.table.mark_lost(np.array([agent.table._slot[uav]]))


def _run(agents, t, until, step, deliver=lambda u, v: True, tamper=None):
    """Tick everyone every ``step`` until ``until``; ``deliver(u, v)`` says whether v hears u."""
    events = []
    while t < until:
        if tamper:
            tamper(agents, t)
        outs = {u: a.tick(t) for u, a in agents.items()}
        for u, out in outs.items():
            events += [(t, u, e) for e in out.events]
            for d in out.datagrams:
                for v in agents:
                    if v != u and deliver(u, v):
                        agents[v].receive(t, [d])
        for a in agents.values():
            a.update_vehicle(t, VehicleSample(a.sample.x, a.sample.y, 60.0))
        t += step
    return events, t


def test_one_observers_lost_mark_does_not_cut_off_a_healthy_uav():
    """UAV 2 holds UAV 1 lost (say a burst of losses on that one link) and relays the mark at
    the same GPS time UAV 3 echoes without it. UAV 1 is heard and echoed by UAV 3: it stays
    connected, keeps its target and answers the claim with a fresh heartbeat."""
    agents, cfg = pair()
    events, t = _run(agents, T0, T0 + 2 * cfg.lost_after_s, cfg.control_period_s)
    target = agents[1].target
    events, t = _run(agents, t, t + 3 * cfg.lost_after_s, cfg.control_period_s, tamper=lambda a, now: _mark(a[2], 1))
    assert not [e for _, u, e in events if u == 1 and e.kind == "self_cut_off"]
    assert not agents[1].cut_off and agents[1].target == target
    assert agents[1].counters["lost_claims_answered"] > 0


def test_a_uav_that_receives_but_cannot_send_cuts_itself_off():
    agents, cfg = pair()
    _, t = _run(agents, T0, T0 + 2 * cfg.lost_after_s, cfg.control_period_s)
    mute_at = t
    events, t = _run(agents, t, t + 3 * cfg.lost_after_s, cfg.control_period_s, deliver=lambda u, v: u != 1)
    cut = [(at, e) for at, u, e in events if u == 1 and e.kind == "self_cut_off"]
    assert cut and cut[0][1].fields["reason"] == "no_echo"
    # the last fresh echo came back at most one period after the radio went mute
    assert mute_at + cfg.lost_after_s - cfg.control_period_s < cut[0][0] <= mute_at + cfg.lost_after_s + cfg.heartbeat_period_s + cfg.control_period_s


def test_latency_beyond_half_delta_does_not_cut_anyone_off():
    """Latency 1.8 s, T = 1 s, Δ = 4 s: every echo is 2·1.8 + T old when it comes back, yet
    every heartbeat gets through: nobody is cut off (aged by stamp, all three would be)."""
    agents, cfg = pair()
    flight = []  # (due, receiver, datagram)
    t, step, latency = T0, cfg.control_period_s, 1.8
    while t < T0 + 8 * cfg.lost_after_s:
        for _due, v, d in [x for x in flight if x[0] <= t + 1e-9]:
            agents[v].receive(t, [d])
        flight = [x for x in flight if x[0] > t + 1e-9]
        for u, a in agents.items():
            out = a.tick(t)
            assert not kinds(out, "self_cut_off"), (u, t - T0)
            flight += [(t + latency, v, d) for d in out.datagrams for v in agents if v != u]
        t += step


def test_a_flood_of_lost_claims_answers_at_most_one_extra_heartbeat_per_half_period():
    agents, cfg = pair()
    _, t = _run(agents, T0, T0 + 2 * cfg.lost_after_s, cfg.control_period_s)
    a = agents[1]
    claim = agents[2].own_entry(t)
    others = agents[2].table.view.copy()
    others["status"][others["uav"] == 1] |= np.uint8(int(hb.Status.LOST))
    flood = hb.encode(2, 0, int(t * 1e6), claim, others, cfg.datagram_budget_bytes)
    sent = []
    end = t + 5 * cfg.heartbeat_period_s
    while t < end:
        for _ in range(4):
            for d in flood:
                a.receive(t, [d])
        scheduled = t >= a.next_hb
        sent.append((t, len(a.tick(t).datagrams), scheduled))
        t += cfg.control_period_s
    extras = [at for at, n, scheduled in sent if n and not scheduled]
    assert extras and np.diff(extras).min() >= cfg.heartbeat_period_s / 2 - 1e-9
    assert len(extras) <= 2 * 5
    assert a.counters["lost_claims_ignored"] > a.counters["lost_claims_answered"] > 0
