"""Wire format: round trips, splitting, and refusal of every kind of bad datagram."""
import contextlib
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.protocol import heartbeat as hb
from tests.unit import wire


def entries(ids, gps=1_000_000):
    """Entries whose seven numbers all differ, so a field read from the wrong place shows."""
    return wire.entries(ids, gps, f=np.arange(7))


def test_round_trip_keeps_every_field():
    own = entries([514], 123)
    own["valency"], own["total"], own["mode"], own["status"] = 5, 6, hb.Mode.CONTENDING, hb.Status.LOST
    own["replacement"], own["target"], own["want"] = 515, 1, 2
    own["f"] = [1.5, -2.5, 60.0, 0.1, 0.2, -0.3, 42.0]
    others = entries([515, 516], 99)
    [data] = hb.encode(514, 7, 555, own, others)
    dg = hb.decode(data)
    assert dg.header.sender == 514 and dg.header.seq == 7 and dg.header.sent_us == 555 and dg.header.count == 3
    assert dg.entries[0].tobytes() == own[0].tobytes()
    assert list(dg.entries["uav"]) == [514, 515, 516]


def test_large_table_is_split_with_own_entry_first_in_each():
    own = entries([600])
    others = entries(list(range(1, 80)))
    dgs = hb.encode(600, 0, 0, own, others, budget_bytes=1400)
    per = hb.max_entries(1400) - 1
    assert len(dgs) == -(-79 // per)
    seen = []
    for k, data in enumerate(dgs):
        assert len(data) <= 1400
        dg = hb.decode(data)
        assert dg.entries["uav"][0] == 600
        assert dg.header.seq == k
        seen += list(dg.entries["uav"][1:])
    assert seen == list(range(1, 80))


def _valid():
    return hb.encode(514, 0, 0, entries([514]), entries([515]))[0]


@pytest.mark.parametrize(
    "mutate,reason",
    [
        (lambda d: d[:10], "truncated"),
        (lambda d: b"XX" + d[2:], "malformed"),
        (lambda d: d[:2] + bytes([9]) + d[3:], "unknown_version"),
        (lambda d: d[:-1], "malformed"),
        (lambda d: d + b"\0" * 50, "malformed"),
        (lambda d: d[:3] + bytes([0x80]) + d[4:], "malformed"),
        (lambda d: d + b"\0" * 2000, "oversize"),
    ],
)
def test_bad_datagrams_are_refused_with_a_reason(mutate, reason):
    with pytest.raises(hb.HeartbeatDecodeError) as err:
        hb.decode(mutate(_valid()))
    assert err.value.reason == reason


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
def test_non_finite_numbers_are_refused(value):
    own = entries([514])
    own["f"][0, 3] = value
    data = hb.encode(514, 0, 0, own, entries([]))[0]
    with pytest.raises(hb.HeartbeatDecodeError, match="non-finite"):
        hb.decode(data)


def test_first_entry_must_be_the_sender():
    data = bytearray(_valid())
    struct.pack_into("<H", data, 6, 777)  # header sender field
    with pytest.raises(hb.HeartbeatDecodeError, match="sender"):
        hb.decode(bytes(data))


@settings(max_examples=3 * settings.default.max_examples, deadline=None)
@given(st.binary(max_size=1500))
def test_random_bytes_raise_only_the_typed_error(data):
    try:
        dg = hb.decode(data)
    except hb.HeartbeatDecodeError:
        return
    assert np.isfinite(dg.entries["f"]).all()


@settings(max_examples=3 * settings.default.max_examples, deadline=None)
@given(st.integers(0, 200), st.integers(0, 255), st.integers(0, 7))
def test_single_bit_flips_never_escape_as_other_errors(pos, byte, bit):
    data = bytearray(_valid())
    data[pos % len(data)] ^= 1 << bit
    with contextlib.suppress(hb.HeartbeatDecodeError):
        hb.decode(bytes(data))


def _verdict(data):
    try:
        dg = hb.decode(data)
    except hb.HeartbeatDecodeError as err:
        return err.reason
    return dg.header, dg.entries.tobytes(), bytes(dg.signed), dg.tag


def _flip(data: bytes, pos: int, bit: int) -> bytes:
    b = bytearray(data)
    b[pos % len(b)] ^= 1 << bit
    return bytes(b)


def _repeat_id(data: bytes) -> bytes:
    b = bytearray(data)
    b[hb.HEADER_LEN + 2 * hb.ENTRY_LEN : hb.HEADER_LEN + 2 * hb.ENTRY_LEN + 2] = b[hb.HEADER_LEN + hb.ENTRY_LEN : hb.HEADER_LEN + hb.ENTRY_LEN + 2]
    return bytes(b)


def _not_led_by_sender(data: bytes) -> bytes:
    b = bytearray(data)
    struct.pack_into("<H", b, hb.HEADER_LEN, 999)
    return bytes(b)


def _reserved_id(data: bytes, k: int) -> bytes:
    b = bytearray(data)
    struct.pack_into("<H", b, hb.HEADER_LEN + (k % 4) * hb.ENTRY_LEN, hb.NONE_ID)
    return bytes(b)


_GOOD = [hb.encode(s, s, 10 * s, entries([s]), entries([s + 100, s + 200, s + 300]))[0] for s in range(1, 9)]
_BAD_NAN = bytearray(_GOOD[0])
struct.pack_into("<f", _BAD_NAN, hb.HEADER_LEN + 8, float("nan"))


@settings(max_examples=3 * settings.default.max_examples, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 7), st.sampled_from(["ok", "flip", "nan", "repeat", "cut", "reserved", "unled"]),
                          st.integers(0, 300), st.integers(0, 7)), max_size=12))
def test_a_batch_decodes_like_each_datagram_alone(plan):
    batch = []
    for k, how, pos, bit in plan:
        d = _GOOD[k]
        batch.append({"ok": d, "flip": _flip(d, pos, bit), "nan": bytes(_BAD_NAN), "repeat": _repeat_id(d), "cut": d[: pos % len(d)],
                      "reserved": _reserved_id(d, pos), "unled": _not_led_by_sender(d)}[how])
    alone = [_verdict(d) for d in batch]
    out = hb.decode_many(batch)
    good = out.datagrams()
    assert [(dg.header, dg.entries.tobytes(), bytes(dg.signed), dg.tag) for dg in good] == [v for v in alone if not isinstance(v, str)]
    assert out.senders == [dg.header.sender for dg in good] and out.counts == [dg.header.count for dg in good]
    assert out.entries.tobytes() == b"".join(dg.entries.tobytes() for dg in good)
    assert sorted(out.refused) == sorted(v for v in alone if isinstance(v, str))
    # the same batch as the transport's batched read hands it over: views into one buffer
    stride = 1500
    buf = bytearray(stride * len(batch))
    for i, d in enumerate(batch):
        buf[i * stride : i * stride + len(d)] = d
    viewed = hb.decode_many([memoryview(buf)[i * stride : i * stride + len(d)] for i, d in enumerate(batch)])
    assert (viewed.senders, viewed.counts, viewed.refused) == (out.senders, out.counts, out.refused)
    assert viewed.entries.tobytes() == out.entries.tobytes()
    assert [(dg.header, bytes(dg.signed), dg.tag) for dg in viewed.datagrams()] == [(dg.header, bytes(dg.signed), dg.tag) for dg in good]
