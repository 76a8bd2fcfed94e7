"""The Agent state machine fed by hand: detection timing, clearing, cut-off, link staleness."""
import pytest

from agent.protocol import heartbeat as hb
from agent.protocol.core import Agent, VehicleSample
from agent.protocol.mission import Mission
from tests.unit.swarms import build

T0 = 1_700_000_000.0


def pair(**protocol):
    scn = build(uavs=[(1, (0.0, 0.0), 0), (2, (100.0, 0.0), 1), (3, (0.0, 100.0), 2)], targets=[(0, 1, (0.0, 0.0)), (1, 3, (100.0, 0.0)), (2, 3, (0.0, 100.0))], **protocol)
    m = Mission.from_file(scn.mission_file)
    cfg = scn.mission_file.protocol
    agents = {u: Agent(u, m, cfg) for u in (1, 2, 3)}
    for u, a in agents.items():
        x, y = m.homes[u]
        a.update_vehicle(T0, VehicleSample(x, y, 60.0))
    return agents, cfg


def exchange(agents, now, alive=(1, 2, 3)):
    outs = {u: agents[u].tick(now) for u in alive}
    for u, out in outs.items():
        for d in out.datagrams:
            for v in alive:
                if v != u:
                    agents[v].receive(now, [d])
    return outs


def kinds(out, kind):
    return [e for e in out.events if e.kind == kind]


def test_a_silent_uav_is_suspected_after_delta_not_before():
    agents, cfg = pair()
    T, delta = cfg.heartbeat_period_s, cfg.lost_after_s
    t = T0
    for _ in range(3):
        exchange(agents, t)
        t += T
    last_heard = t - T
    events = []
    while t < last_heard + delta + 2 * T:
        for u in (2, 3):
            agents[u].update_vehicle(t, VehicleSample(0, 0, 60))
        outs = exchange(agents, t, alive=(2, 3))
        events += [(t, e) for e in outs[2].events if e.kind == "suspected"]
        t += cfg.control_period_s
    assert events, "UAV 1 never suspected"
    first = events[0][0]
    assert last_heard + delta < first <= last_heard + delta + T
    assert 1 in agents[2].lost() and 1 in agents[3].lost()


def test_fusion_is_due_on_every_tick_that_decides_a_timeout():
    """A shell that hands over its heartbeats less often than it ticks does so when
    ``fusion_due``: it must hold on each tick that suspects a UAV or finds us cut off, and
    the timeout deadline must have passed by then, while it stays ahead as long as
    heartbeats keep coming. UAV 1's clock runs 0.3 s ahead of the others', so the entries
    it holds go stale before it notices it hears nobody: two timeouts on two ticks."""
    agents, cfg = pair()
    ahead = {1: 0.3, 2: 0.0, 3: 0.0}
    t, step = T0, cfg.control_period_s
    passed_in_steady, decided, foretold = [], {1: [], 2: []}, {1: [], 2: []}
    while t < T0 + 10 * cfg.heartbeat_period_s + 3 * cfg.lost_after_s:
        silent = t >= T0 + 10 * cfg.heartbeat_period_s  # from then on UAV 1 hears nobody and nobody hears it
        outs = {}
        for u, a in agents.items():
            now = t + ahead[u]
            a.update_vehicle(now, VehicleSample(a.sample.x, a.sample.y, 60.0))
            timeout = a.deadlines().timeout
            due = (a.fusion_due(now), timeout is not None and now >= timeout)
            outs[u] = out = a.tick(now)
            if not silent:
                passed_in_steady.append(due[1])
            elif u in decided:
                for e in out.events:
                    if e.kind in ("suspected", "self_cut_off"):
                        decided[u].append(e.kind)
                        foretold[u].append(due)
        for u, out in outs.items():
            for d in out.datagrams:
                for v in agents:
                    if v != u and not (silent and 1 in (u, v)):
                        agents[v].receive(t + ahead[v], [d])
        t += step
    assert not any(passed_in_steady)
    assert set(decided[1]) == {"suspected", "self_cut_off"} and "suspected" in decided[2], decided
    assert all(all(d) for d in foretold[1] + foretold[2]), foretold


def test_fusion_falls_due_twice_a_period_and_a_status_query_changes_nothing():
    agents, cfg = pair()
    a = agents[1]
    assert a.fusion_due(T0)
    a.tick(T0)
    every = cfg.heartbeat_period_s / 2 - cfg.control_period_s / 10
    assert not a.fusion_due(T0 + every - 0.01) and a.fusion_due(T0 + every)
    assert a.deadlines().fusion == pytest.approx(T0 + every)
    assert a.next_deadline() == min(t for t in a.deadlines() if t is not None)
    before = (a.status(), a.fusion_due(T0 + 0.1), a.deadlines())
    assert (a.status(), a.fusion_due(T0 + 0.1), a.deadlines()) == before


def test_the_mission_ends_at_the_time_given_and_at_once_without_one():
    agents, _cfg = pair()
    a, b = agents[1], agents[2]
    a.tick(T0)
    a.end_mission(T0, at=T0 + 1.0)
    assert a.deadlines().mission_end == T0 + 1.0
    assert not kinds(a.tick(T0 + 0.8), "rtl") and a.mode() is not hb.Mode.RTL
    assert kinds(a.tick(T0 + 1.0), "rtl") and a.mode() is hb.Mode.RTL
    b.end_mission(T0)
    assert b.mode() is hb.Mode.RTL and kinds(b.tick(T0), "rtl")


def test_one_datagram_is_a_batch_of_one():
    agents, _ = pair()
    with pytest.raises(TypeError):
        agents[1].receive(T0, agents[2].tick(T0).datagrams[0])


def test_fresh_information_clears_a_suspicion():
    agents, cfg = pair()
    t = T0
    exchange(agents, t)
    t += cfg.lost_after_s + 1.0
    exchange(agents, t, alive=(2, 3))
    assert 1 in agents[2].lost()
    agents[1].update_vehicle(t, VehicleSample(0, 0, 60))
    out = agents[1].tick(t)
    for d in out.datagrams:
        agents[2].receive(t, [d])
    assert 1 not in agents[2].lost()
    assert kinds(agents[2].tick(t), "cleared")


def test_a_uav_that_hears_nobody_for_delta_cuts_itself_off_and_climbs():
    agents, cfg = pair()
    t = T0
    exchange(agents, t)
    a = agents[1]
    t += cfg.lost_after_s + cfg.control_period_s
    out = a.tick(t)
    assert kinds(out, "self_cut_off") and a.cut_off and a.target is None
    assert out.setpoint.z == cfg.safe_altitude_m
    assert a.own_entry(t)["status"][0] & hb.Status.CUT_OFF


def test_a_down_vehicle_link_freezes_the_own_entry_time():
    agents, _cfg = pair()
    a = agents[1]
    a.tick(T0)
    a.set_vehicle_link(T0 + 0.5, False)
    e = a.own_entry(T0 + 3.0)
    assert e["gps_us"][0] == int(T0 * 1e6)
    assert e["status"][0] & hb.Status.LINK_STALE


def test_batch_receive_fuses_like_one_at_a_time():
    agents, _cfg = pair()
    datas = [d for u in (2, 3) for d in agents[u].tick(T0).datagrams] + [b"garbage"]
    one, many = agents[1], pair()[0][1]
    for d in datas:
        one.receive(T0, [d])
    many.receive(T0, datas)
    assert one.table.view.tobytes() == many.table.view.tobytes()
    assert one.counters == many.counters


@pytest.mark.parametrize("extra", [[], [b"garbage"]], ids=["clean", "with-garbage"])
@pytest.mark.parametrize("senders", [(2,), (2, 3)], ids=["one", "two"])
def test_a_batch_of_views_is_not_kept_once_fused(senders, extra):
    """The daemon hands the core views into a read buffer that its next read overwrites:
    whatever path a batch takes (one datagram, a clean batch, one checked datagram by
    datagram), the table must hold copies."""
    agents, _ = pair()
    datas = [d for u in senders for d in agents[u].tick(T0).datagrams] + extra
    stride = 2048
    buf = bytearray(stride * len(datas))
    for i, d in enumerate(datas):
        buf[i * stride : i * stride + len(d)] = d
    views = [memoryview(buf)[i * stride : i * stride + len(d)] for i, d in enumerate(datas)]
    a = agents[1]
    a.receive(T0, views)
    fused = a.table.view.tobytes()
    assert fused != pair()[0][1].table.view.tobytes()  # something was fused
    buf[:] = bytes(range(256)) * (len(buf) // 256)  # the next read
    assert a.table.view.tobytes() == fused


@pytest.mark.parametrize("bad", [b"", b"UH", bytes(2000)])
def test_garbage_is_counted_and_changes_nothing(bad):
    agents, _ = pair()
    a = agents[1]
    before = a.table.view.tobytes()
    a.receive(T0, [bad])
    assert a.table.view.tobytes() == before
    assert sum(v for k, v in a.counters.items() if k.startswith("dropped_")) == 1


def test_the_fusion_period_is_the_configs():
    agents, cfg = pair(fusion_period_s=0.0)
    a = agents[1]
    a.tick(T0)
    assert cfg.fusion_every_s == 0.0 and a.fusion_due(T0 + cfg.control_period_s)
    assert pair()[1].fusion_every_s == cfg.heartbeat_period_s / 2


def test_status_before_any_vehicle_report_says_no_vehicle_link_and_ground():
    """An agent whose vehicle never answered must not report a live link and a UAV in transit."""
    scn = build(uavs=[(1, (0.0, 0.0), 0)], targets=[(0, 1, (50.0, 0.0))])
    a = Agent(1, Mission.from_file(scn.mission_file), scn.mission_file.protocol)
    a.tick(T0)
    st = a.status()
    assert (st["vehicle_link"], st["mode"]) == (False, "GROUND")
    a.update_vehicle(T0 + 0.1, VehicleSample(0.0, 0.0, 60.0))
    st = a.status()
    assert st["vehicle_link"] is True and st["mode"] != "GROUND"  # airborne at 60 m: flying, whatever its target
