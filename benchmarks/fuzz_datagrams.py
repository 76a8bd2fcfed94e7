"""Seeded mutation run: hostile datagrams against a keyed agent must change nothing.

    .venv/bin/python benchmarks/fuzz_datagrams.py [--count 1000000] [--seed 1]
    .venv/bin/python benchmarks/fuzz_datagrams.py --atheris 200000   # coverage-guided, if atheris is installed

A three-UAV keyed swarm runs in virtual time until every UAV holds its target; then the
datagrams UAV 1 has not yet heard (authentic, fresh) and those it has heard (for replay)
are mutated ``--count`` times: bit flips, byte changes, truncation, extension, splices,
rewritten header fields and entries with the tag kept, re-signing under an outsider's
key, stripped tags, replays and random bytes. Each goes through ``Agent.receive``; the
state that matters (table rows, lost set, target, contention, who was heard and when) is
compared with the state before every 10 000 inputs and at the end. Exit 0 when nothing
was accepted and nothing changed, 1 otherwise (the first offending input is printed in
hex). The atheris mode feeds its inputs to the same agent, the bare decoder, and a
MAVLink parser with signing on.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import random
import struct
import sys
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

KEY = bytes(range(1, 33))
OUTSIDER = bytes(range(201, 233))
T0 = 1_700_000_000.0


def keyed_swarm():
    """(victim agent, now, fresh datagrams, heard datagrams, snapshot function)."""
    from agent.protocol.auth import SwarmKeys, Tagger, Verifier
    from agent.protocol.core import Agent, VehicleSample
    from agent.protocol.mission import Mission
    from launcher.scenario import scenario_from_dict

    scn = scenario_from_dict({
        "name": "fuzz", "duration_s": 60, "seed": 0,
        "protocol": {"cruise_speed_mps": 10.0, "avoidance_enabled": False},
        "targets": [{"id": t, "priority": t, "points": [[40.0 * (t - 1), 0.0]]} for t in (1, 2, 3)],
        "uavs": [{"id": u, "home": [40.0 * (u - 1), 0.0], "target": u} for u in (1, 2, 3)],
    })
    cfg, mission = scn.mission_file.protocol, Mission.from_file(scn.mission_file)
    keys = SwarmKeys.single(KEY, key_id=1)
    agents = {u: Agent(u, mission, cfg, Tagger(keys), Verifier.for_config(keys, cfg, u)) for u in (1, 2, 3)}
    for u, a in agents.items():
        a.update_vehicle(T0, VehicleSample(40.0 * (u - 1), 0.0, 30.0))
    now, heard, fresh = T0, [], []
    for step in range(50):
        now += cfg.control_period_s
        for u, a in agents.items():
            for d in a.tick(now).datagrams:
                for v, b in agents.items():
                    if v == u:
                        continue
                    if v == 1 and step >= 45:
                        fresh.append(d)
                        continue
                    b.receive(now, [d])
                    if v == 1:
                        heard.append(d)
    victim = agents[1]
    assert victim.table.n == 2 and victim.target == 1 and not victim.lost(), "swarm did not settle"

    def snapshot():
        r = victim.replacement
        return (victim.table.rows[: victim.table.n].tobytes(), victim.table.version, sorted(victim.lost()),
                victim.target, r.want, repr(r.contention), dict(victim.direct), victim.watch.last_heard_s,
                victim.table.echo_gps_us, dict(victim.watch.echoes), victim.counters["datagrams_fused"])

    return victim, now, fresh, heard, snapshot


class Mutator:
    def __init__(self, seed: int, fresh: list[bytes], heard: list[bytes]) -> None:
        from agent.protocol import heartbeat as hb
        from agent.protocol.auth import SwarmKeys, Tagger

        self.hb, self.rng, self.fresh, self.heard = hb, random.Random(seed), fresh, heard
        self.fresh_set = set(fresh)
        self.outsider = [Tagger(SwarmKeys.single(OUTSIDER, k)) for k in (0, 1, 2)]
        self.kinds = [self.flip, self.flip, self.set_byte, self.truncate, self.extend, self.splice,
                      self.header, self.entry, self.resign, self.unsigned, self.replay, self.noise]

    def __call__(self) -> tuple[str, bytes]:
        k = self.rng.choice(self.kinds)
        orig = self.rng.choice(self.fresh)
        out = k(bytearray(orig))
        if out in self.fresh_set:  # a mutation that gave back an authentic datagram: flip a bit instead
            return "flip", self.flip(bytearray(orig))
        return k.__name__, out

    def flip(self, b):
        for _ in range(self.rng.randint(1, 4)):
            i = self.rng.randrange(len(b) * 8)
            b[i >> 3] ^= 1 << (i & 7)
        return bytes(b)

    def set_byte(self, b):
        i = self.rng.randrange(len(b))
        b[i] = (b[i] + self.rng.randrange(1, 256)) & 0xFF
        return bytes(b)

    def truncate(self, b):
        return bytes(b[: self.rng.randrange(len(b))])

    def extend(self, b):
        return bytes(b) + self.rng.randbytes(self.rng.randint(1, 120))

    def splice(self, b):
        other = self.rng.choice(self.fresh + self.heard)
        i = self.rng.randrange(1, len(b))
        out = bytes(b[:i]) + other[i:]
        return out if out != bytes(b) else self.flip(b)

    def header(self, b):
        field = self.rng.choice([(3, "B"), (4, "B"), (6, "H"), (8, "H"), (10, "I"), (14, "Q")])
        off, fmt = field
        old = struct.unpack_from("<" + fmt, b, off)[0]
        new = old
        while new == old:
            new = self.rng.randrange(1 << (8 * struct.calcsize(fmt)))
            if fmt == "Q" and self.rng.random() < 0.8:  # mostly plausible times, near the real one
                new = (old + self.rng.randint(-5_000_000, 5_000_000)) & (2**64 - 1)
        struct.pack_into("<" + fmt, b, off, new)
        return bytes(b)

    def entry(self, b):
        hb = self.hb
        count = struct.unpack_from("<H", b, 8)[0]
        i = hb.HEADER_LEN + self.rng.randrange(count) * hb.ENTRY_LEN
        what = self.rng.randrange(3)
        if what == 0:
            b[i + 7] ^= int(hb.Status.LOST) | (int(hb.Status.CUT_OFF) if self.rng.random() < 0.3 else 0)
        elif what == 1:
            struct.pack_into("<H", b, i + 46, self.rng.choice([0, 1, 2, 3]))  # target
            b[i + 6] = int(hb.Mode.ON_TARGET)
        else:
            struct.pack_into("<Q", b, i + 36, struct.unpack_from("<Q", b, i + 36)[0] + self.rng.randint(1, 3_000_000))
        return bytes(b)

    def resign(self, b):
        hb = self.hb
        dg = hb.decode(bytes(b))
        e = dg.entries.copy()
        if self.rng.random() < 0.5:
            e["status"] |= int(hb.Status.LOST)
        if self.rng.random() < 0.5:
            e["target"] = 1
        e["gps_us"] += self.rng.randint(0, 1_500_000)
        h = dg.header
        tagger = self.rng.choice(self.outsider)
        return hb.encode(h.sender, h.seq + 1, h.sent_us + 1, e[:1], e[1:], tagger=tagger, key_id=tagger.key_id)[0]

    def unsigned(self, b):
        hb = self.hb
        body = bytearray(b[: -hb.TAG_LEN])
        body[3] = 0
        if self.rng.random() < 0.5:
            struct.pack_into("<I", body, 10, self.rng.randrange(2**32))
        return bytes(body)

    def replay(self, b):
        return self.rng.choice(self.heard)

    def noise(self, b):
        return self.rng.randbytes(self.rng.randint(0, 1500))


def run(count: int, seed: int) -> int:
    victim, now, fresh, heard, snapshot = keyed_swarm()
    mutate = Mutator(seed, fresh, heard)
    before = snapshot()
    kinds: Counter[str] = Counter()
    counters0 = Counter(victim.counters)
    t0 = time.perf_counter()
    for n in range(1, count + 1):
        kind, data = mutate()
        kinds[kind] += 1
        fused = victim.counters["datagrams_fused"]
        try:
            victim.receive(now, [data])
        except Exception as exc:
            print(f"input {n} ({kind}) raised {exc!r}: {data.hex()}")
            return 1
        if victim.counters["datagrams_fused"] != fused:
            print(f"input {n} ({kind}) was accepted: {data.hex()}")
            return 1
        if n % 10_000 == 0 and snapshot() != before:
            print(f"state changed by one of inputs {n - 9999}..{n}")
            return 1
    elapsed = time.perf_counter() - t0
    victim.tick(now)
    if snapshot() != before:
        print("state changed")
        return 1
    dropped = {k: v - counters0.get(k, 0) for k, v in victim.counters.items() if k.startswith("dropped_")}
    dropped = {k: v for k, v in sorted(dropped.items()) if v}
    print(f"{count} mutated datagrams (seed {seed}) in {elapsed:.1f} s ({elapsed / count * 1e6:.1f} µs each): "
          "none accepted, state unchanged")
    print("mutations:", dict(sorted(kinds.items())))
    print("refused by reason:", dropped)
    assert sum(dropped.values()) == count
    return 0


def run_atheris(runs: int) -> int:
    try:
        import atheris
    except ImportError:
        print("fuzz_datagrams: error: atheris is not installed", file=sys.stderr)
        return 2
    with atheris.instrument_imports():
        from agent.protocol import heartbeat as hb
        from mavkit.signing import enable_mavlink_signing
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    victim, now, _fresh, heard, snapshot = keyed_swarm()
    before = snapshot()
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    enable_mavlink_signing(parser, KEY, sign_outgoing=False)

    def one(data: bytes) -> None:
        with contextlib.suppress(hb.HeartbeatDecodeError):
            hb.decode(data)
        victim.receive(now, [data])
        if snapshot() != before:
            raise AssertionError(f"state changed by {data.hex()}")
        for m in parser.parse_buffer(data) or []:
            if m.get_type() != "BAD_DATA" and not m.get_signed() and not m.get_type().startswith("UNKNOWN"):
                raise AssertionError(f"unsigned MAVLink accepted: {data.hex()}")

    corpus = Path(os.environ.get("FUZZ_CORPUS", "/tmp/fuzz-datagrams-corpus"))
    corpus.mkdir(parents=True, exist_ok=True)
    for i, d in enumerate(heard[-16:]):  # heard ones only: a fresh authentic one would (rightly) be accepted
        (corpus / f"seed-{i}").write_bytes(d)
    atheris.Setup([sys.argv[0], f"-runs={runs}", "-max_len=1500", "-artifact_prefix=/tmp/fuzz-datagrams-", str(corpus)], one)
    atheris.Fuzz()
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--count", type=int, default=1_000_000)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--atheris", type=int, metavar="RUNS", help="coverage-guided fuzzing with atheris instead")
    args = p.parse_args(argv)
    if args.count < 1 or (args.atheris is not None and args.atheris < 1):
        print("fuzz_datagrams: error: counts must be positive", file=sys.stderr)
        return 2
    if args.atheris is not None:
        return run_atheris(args.atheris)
    return run(args.count, args.seed)


if __name__ == "__main__":
    sys.exit(main())
