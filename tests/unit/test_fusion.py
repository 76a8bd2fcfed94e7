"""Algorithm 1: the newest GPS time wins per UAV; own entry stays own; LOST marks travel and clear."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.protocol.fusion import HeartbeatTable
from agent.protocol.heartbeat import NONE_ID, Status, empty_entries

FAR = 10**15


def e(uav, gps, x=0.0, status=0):
    r = empty_entries(1)
    r["uav"], r["gps_us"], r["status"] = uav, gps, status
    r["target"] = r["want"] = NONE_ID
    r["f"][0, 0] = x
    return r


def cat(*rows):
    return np.concatenate(rows)


@pytest.mark.parametrize("lost_elsewhere", [False, True])
def test_a_forged_future_entry_in_a_batch_does_not_hide_a_fresh_one(lost_elsewhere):
    t = HeartbeatTable(1, 16)
    t.merge(cat(e(5, 10), e(6, 10, status=Status.LOST if lost_elsewhere else 0)), FAR, unique=True)
    # one tick's batch: a relay stamped far in the future, and UAV 5's own fresh entry
    t.merge(cat(e(5, 10**9, x=9.0), e(5, 50, x=5.0), e(6, 10)), max_gps_us=100)
    assert int(t.get(5)["gps_us"]) == 50 and t.get(5)["f"][0] == 5.0


def test_newest_gps_time_wins_whatever_the_order():
    t = HeartbeatTable(1, 16)
    t.merge(cat(e(2, 200, x=2.0)), FAR)
    t.merge(cat(e(2, 100, x=1.0)), FAR)  # older, relayed late
    assert t.get(2)["f"][0] == 2.0
    t.merge(cat(e(2, 300, x=3.0)), FAR)
    assert t.get(2)["f"][0] == 3.0


def test_own_entry_is_never_taken_from_others():
    t = HeartbeatTable(1, 16)
    t.merge(cat(e(1, 10**12, x=9.0), e(2, 5)), FAR)
    assert t.get(1) is None and t.get(2) is not None


def test_relayed_entry_keeps_an_unheard_uav_known():
    t = HeartbeatTable(1, 16)
    t.merge(cat(e(2, 100), e(3, 90)), FAR)  # UAV 2 relays what it heard from 3
    assert t.get(3)["gps_us"] == 90


def test_lost_mark_travels_at_equal_time_and_fresher_news_clears_it():
    t = HeartbeatTable(1, 16)
    t.merge(cat(e(3, 90)), FAR)
    t.merge(cat(e(2, 100), e(3, 90, status=Status.LOST)), FAR)
    assert t.get(3)["status"] & Status.LOST
    t.merge(cat(e(3, 80)), FAR)  # older news does not clear
    assert t.get(3)["status"] & Status.LOST
    t.merge(cat(e(3, 91)), FAR)
    assert not t.get(3)["status"] & Status.LOST


def test_entries_from_the_future_are_ignored():
    t = HeartbeatTable(1, 16)
    t.merge(cat(e(2, 100), e(3, 5000)), max_gps_us=1000)
    assert t.get(3) is None and t.get(2) is not None


def test_table_is_bounded():
    t = HeartbeatTable(1, 4)
    t.merge(cat(*[e(u, 10) for u in range(2, 50)]), FAR)
    assert t.n == 4 and t.rejected_full == 44


entry_st = st.tuples(st.integers(2, 8), st.integers(1, 30), st.booleans())


@settings(max_examples=2 * settings.default.max_examples, deadline=None)
@given(st.lists(st.lists(entry_st, min_size=1, max_size=6), min_size=1, max_size=6))
def test_batch_fusion_equals_one_datagram_at_a_time(datagrams):
    """Fusion is order-free: a whole batch fuses to the same table as sequential merges."""
    def rows(dg):
        return cat(*[e(u, g, x=float(g), status=Status.LOST if lost else 0) for u, g, lost in dg])

    seq = HeartbeatTable(1, 16)
    for dg in datagrams:
        seq.merge(rows(dg), FAR)
    batch = HeartbeatTable(1, 16)
    batch.merge(cat(*[rows(dg) for dg in datagrams]), FAR)
    for uav in range(2, 9):
        a, b = seq.get(uav), batch.get(uav)
        assert (a is None) == (b is None)
        if a is not None:
            assert a["gps_us"] == b["gps_us"] and (a["status"] & 1) == (b["status"] & 1)
            # the newest time wins, and LOST is set iff some entry at that time carried it
            newest = max(g for dg in datagrams for u, g, _ in dg if u == uav)
            lost = any(lost for dg in datagrams for u, g, lost in dg if u == uav and g == newest)
            assert a["gps_us"] == newest and bool(a["status"] & 1) == lost


def reference_merge(model: dict, own: int, capacity: int, entries: list, max_gps: int) -> set:
    """Algorithm 1 written plainly over a dict {uav: (gps, lost)}; returns the UAVs whose LOST bit flipped.

    A full table keeps the lowest of a datagram's unseen IDs.
    """
    for uav in sorted({u for u, g, _ in entries if g <= max_gps and u not in model}):
        if len(model) - 1 < capacity:
            model[uav] = (0, False)
    flipped = set()
    for uav, gps, lost in entries:
        if gps > max_gps or uav not in model:
            continue
        cur, was = model[uav]
        if gps > cur:
            model[uav] = (gps, lost)
        elif gps == cur and lost and not was:
            model[uav] = (cur, True)
        if uav != own and model[uav][1] != was:
            flipped.add(uav)
    return flipped


# UAV 1 is the table's own; times straddle the future limit; some datagrams repeat a UAV
datagram_st = st.lists(st.tuples(st.integers(1, 9), st.integers(0, 12), st.booleans()), min_size=1, max_size=8)


@settings(max_examples=3 * settings.default.max_examples, deadline=None)
@given(st.lists(datagram_st, min_size=1, max_size=8), st.integers(2, 9), st.integers(6, 12))
def test_merge_matches_algorithm_1_written_plainly(datagrams, capacity, max_gps):
    """Every path of the merge (fresh, stale, unseen, future, full, LOST at equal time) keeps Algorithm 1."""
    table = HeartbeatTable(1, capacity)
    model = {1: (0, False)}
    for dg in datagrams:
        unique = len({u for u, _, _ in dg}) == len(dg)
        rows = cat(*[e(u, g, x=float(g), status=Status.LOST if lost else 0) for u, g, lost in dg])
        slots, _ = table.merge(rows, max_gps, unique=unique)
        # a batch (repeats allowed) fuses like its entries one at a time: future ones are
        # ignored before the newest per UAV is taken
        want = reference_merge(model, 1, capacity, dg if unique else _newest([x for x in dg if x[1] <= max_gps]), max_gps)
        assert set(table.rows["uav"][slots].tolist()) == want
    for uav in range(2, 10):
        row = table.get(uav)
        assert (row is None) == (uav not in model)
        if row is not None:
            assert (int(row["gps_us"]), bool(row["status"] & Status.LOST)) == model[uav]
            assert row["f"][0] == float(row["gps_us"]) or row["gps_us"] == 0
    assert table.echo_gps_us == model[1][0]


def _newest(dg: list) -> list:
    """A batch's reduction: per UAV the newest time, LOST if any entry at that time carries it."""
    best: dict = {}
    for uav, gps, lost in dg:
        g, was_lost = best.get(uav, (-1, False))
        best[uav] = (gps, lost) if gps > g else (g, was_lost or lost) if gps == g else (g, was_lost)
    return [(u, g, is_lost) for u, (g, is_lost) in best.items()]
