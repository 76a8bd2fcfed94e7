"""Lemmas 4.3.2-4.3.4 and Theorem 4.3.1 over random swarms in virtual time.

Swarms are random in size, layout, priorities, latency (up to 3T), jitter and loss (up to
30 %); faults stop at FAULTS_END so the steady state can be judged afterwards.
"""
from __future__ import annotations

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from launcher.virtual import VirtualSwarm
from tests.unit.swarms import build, holders

HIGH, LOW = 1, 3
CUT_AT, FAULTS_END, END = 40.0, 110.0, 260.0


@st.composite
def swarms(draw):
    n = draw(st.integers(3, 7))
    cells = draw(st.lists(st.tuples(st.integers(-5, 5), st.integers(-5, 5)), min_size=n, max_size=n, unique=True))
    points = [(40.0 * a, 40.0 * b) for a, b in cells]
    prios = draw(st.lists(st.sampled_from([HIGH, LOW]), min_size=n, max_size=n))
    prios[0], prios[1] = HIGH, LOW  # a high target to vacate and someone who may take it
    ids = draw(st.lists(st.integers(1, 900), min_size=n, max_size=n, unique=True))
    latency = draw(st.floats(0.0, 3.0))
    jitter = draw(st.floats(0.0, 0.5))
    loss = draw(st.sampled_from([0.0, 0.0, 0.1, 0.3]))
    restore = draw(st.booleans())
    seed = draw(st.integers(0, 2**16))
    events = [
        {"at_s": CUT_AT, "action": "cut", "uav": ids[0]},
        {"at_s": FAULTS_END, "action": "latency", "latency_s": 0.02, "jitter_s": 0.0},
        {"at_s": FAULTS_END, "action": "loss", "loss": 0.0},
    ]
    if restore:
        events.append({"at_s": FAULTS_END + 10, "action": "restore", "uav": ids[0]})
    scn = build(
        uavs=[(ids[i], points[i], i) for i in range(n)],
        targets=[(i, prios[i], points[i]) for i in range(n)],
        events=events,
        duration_s=END,
        latency_s=latency,
        jitter_s=jitter,
        loss=loss,
        seed=seed,
    )
    return scn, ids, prios, restore


def check_steady_state(sw, prios, victim, restored):
    """Theorem 4.3.1 with the uniqueness rule: one holder per target, no high target empty while someone could go."""
    h = holders(sw)
    for t, us in h.items():
        assert len(us) == 1, f"target {t} held by {us}"
    live = [u for uid, u in sw.uavs.items() if not u.agent.cut_off and (restored or uid != victim)]
    for t, p in enumerate(prios):
        if p == HIGH and t not in h:
            eligible = [u.uav for u in live if u.agent.target is None or prios[u.agent.target] > p]
            assert not eligible, f"high target {t} empty while {eligible} could take it"


# benchmarks/soak_guarantees.sh runs this with thousands of swarms
@settings(deadline=None, suppress_health_check=[HealthCheck.too_slow])  # examples: the profile (tests/conftest.py)
@given(swarms())
def test_contention_guarantees_on_random_swarms(case):
    scn, ids, prios, restore = case
    victim = ids[0]
    sw = VirtualSwarm(scn)
    last_cost: dict[tuple[int, int], float] = {}

    def watch(s):
        for uav, u in s.uavs.items():
            c = u.agent.replacement.contention
            if c is not None:
                key = (uav, c.target, c.entered_at)  # one contention episode
                # Lemma 4.3.2: within one contention, the cost never rises
                assert c.cost <= last_cost.get(key, c.cost), f"cost of {uav} rose"
                last_cost[key] = c.cost

    rec = sw.run(on_tick=watch)
    # Lemma 4.3.3: someone went to the vacated high-priority target
    taken = [e for e in rec.events if e.get("kind") == "target_taken" and e.get("target") == 0 and e["uav"] != victim]
    assert taken, "nobody took the vacated target"
    check_steady_state(sw, prios, victim, restore)


@settings(max_examples=max(1, settings.default.max_examples // 4), deadline=None)
@given(st.lists(st.integers(1, 60000), min_size=2, max_size=2, unique=True), st.floats(0.0, 0.4), st.integers(0, 1000))
def test_equal_costs_smallest_id_goes_first(pair, latency, seed):
    """Lemma 4.3.4: two mirror-image contenders, exactly equal costs: the smaller ID takes it."""
    a, b = pair
    holder = 60001
    scn = build(
        uavs=[(holder, (0.0, 120.0), 0), (a, (-60.0, 0.0), 1), (b, (60.0, 0.0), 2)],
        targets=[(0, HIGH, (0.0, 120.0)), (1, LOW, (-60.0, 0.0)), (2, LOW, (60.0, 0.0))],
        events=[{"at_s": 40.0, "action": "cut", "uav": holder}],
        duration_s=100.0,
        latency_s=latency,
        seed=seed,
    )
    rec = VirtualSwarm(scn).run()
    takers = [e["uav"] for e in rec.events if e.get("kind") == "target_taken" and e.get("target") == 0]
    assert takers == [min(a, b)]
    waits = [e["uav"] for e in rec.events if e.get("kind") == "conflict_wait"]
    assert waits == [max(a, b)]
    withdrawn = {e["uav"] for e in rec.events if e.get("kind") == "contention_withdrawn" and e.get("target") == 0}
    assert withdrawn == {max(a, b)}


def test_latency_can_make_two_winners_and_the_larger_cost_id_yields():
    """The gap of Lemma 4.3.3 case ii, found and closed: both arrive before hearing the other."""
    scn = build(
        uavs=[(900, (0.0, 200.0), 0), (5, (0.0, 0.0), 1), (7, (4.0, 1.0), 2)],
        targets=[(0, HIGH, (0.0, 200.0)), (1, LOW, (0.0, 0.0)), (2, LOW, (4.0, 1.0))],
        events=[{"at_s": 40.0, "action": "cut", "uav": 900}],
        duration_s=160.0,
        latency_s=2.9,
        distance_tolerance_m=10.0,
    )
    sw = VirtualSwarm(scn)
    rec = sw.run()
    takes = [e for e in rec.events if e.get("kind") == "target_taken" and e.get("target") == 0]
    assert {e["uav"] for e in takes} == {5, 7}, "expected both contenders to believe they won"
    loser = max(takes, key=lambda e: (e["cost"], e["uav"]))["uav"]
    keeper = ({5, 7} - {loser}).pop()
    yields = [e for e in rec.events if e.get("kind") == "claim_yielded"]
    assert [e["uav"] for e in yields] == [loser]
    h = holders(sw)
    assert h[0] == [keeper]
    assert sorted(u for us in h.values() for u in us) == [5, 7], "the yielder recovered to a free target"


def test_partition_heal_restores_one_holder_per_target():
    """Each side of a partition refills the other side's high target; after healing one yields."""
    uavs = [(1, (-100.0, 100.0), 0), (2, (-100.0, 0.0), 1), (3, (100.0, 100.0), 2), (4, (100.0, 0.0), 3)]
    targets = [(0, HIGH, (-100.0, 100.0)), (1, LOW, (-100.0, 0.0)), (2, HIGH, (100.0, 100.0)), (3, LOW, (100.0, 0.0))]
    scn = build(
        uavs=uavs,
        targets=targets,
        events=[{"at_s": 40.0, "action": "partition", "groups": [[1, 2], [3, 4]]}, {"at_s": 120.0, "action": "heal"}],
        duration_s=260.0,
    )
    sw = VirtualSwarm(scn)
    rec = sw.run()
    during = [e for e in rec.events if e.get("kind") == "target_taken" and 40 < e["t"] < 120]
    assert {(e["uav"], e["target"]) for e in during} == {(2, 2), (4, 0)}
    h = holders(sw)
    assert all(len(v) == 1 for v in h.values()), h
    assert set(h) == {0, 1, 2, 3}
    assert h[0] == [1] and h[2] == [3], "the original holders (cost 0) keep their targets"
