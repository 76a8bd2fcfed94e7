"""What authentication costs per heartbeat datagram.

    .venv/bin/python benchmarks/bench_security.py [--repeat 20000]

Reports, in µs per datagram (median of batches of 1000), for a minimal datagram (one
entry) and a full one (1400-byte budget): the tag check alone (HMAC-SHA256 + constant-time
compare), the whole verifier (tag + replay window), the tagger, and Agent.receive with
and without the verifier on the same stream (the difference is what the check adds to
intake). Also the MAVLink 2 signature check on a COMMAND_LONG. Target: the tag check adds
at most 5 µs per datagram.
"""
from __future__ import annotations

import argparse
import hmac
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from agent.protocol import heartbeat as hb  # noqa: E402
from agent.protocol.auth import SwarmKeys, Tagger, Verifier  # noqa: E402
from agent.protocol.core import Agent  # noqa: E402
from agent.protocol.mission import Mission  # noqa: E402
from launcher.scenario import load_scenario  # noqa: E402
from mavkit.signing import enable_mavlink_signing  # noqa: E402

KEYS = SwarmKeys.single(bytes(range(1, 33)), key_id=1)
NOW_S = 1_700_000_000.0


def stream(n_entries: int, count: int, sender: int = 7) -> list[bytes]:
    """``count`` authentic datagrams of one sender, consecutive seq, distinct UAVs known after the first."""
    tagger = Tagger(KEYS)
    out = []
    for k in range(count):
        e = hb.empty_entries(n_entries)
        e["uav"] = [sender, *range(100, 100 + n_entries - 1)]
        e["gps_us"] = int(NOW_S * 1e6) + k
        e["target"] = e["want"] = e["replacement"] = hb.NONE_ID
        t_us = int(NOW_S * 1e6) + k * 10
        out += hb.encode(sender, k, t_us, e[:1], e[1:], tagger=tagger, key_id=tagger.key_id)
    return out


def per_item_us(fn, items, batch: int = 1000) -> float:
    samples = []
    for i in range(0, len(items) - batch + 1, batch):
        chunk = items[i : i + batch]
        t0 = time.perf_counter()
        for x in chunk:
            fn(x)
        samples.append((time.perf_counter() - t0) / len(chunk) * 1e6)
    return statistics.median(samples)


def bench_size(n_entries: int, repeat: int) -> dict[str, float]:
    datas = stream(n_entries, repeat)
    decoded = [hb.decode(d) for d in datas]
    key = KEYS.signing_key

    def tag_check(dg):
        return hmac.compare_digest(hmac.digest(key, dg.signed, "sha256")[: hb.TAG_LEN], dg.tag)

    v = Verifier(KEYS, per_sender=64, max_age_s=10.0)
    tagger = Tagger(KEYS)
    out = {
        "bytes": len(datas[0]),
        "tag_check_us": per_item_us(tag_check, decoded),
        "verifier_us": per_item_us(lambda dg: v(dg, NOW_S), decoded),
        "tagger_us": per_item_us(tagger, [dg.signed for dg in decoded]),
    }
    scn = load_scenario(ROOT / "configs" / "paper-case1.toml")
    mission, cfg = Mission.from_file(scn.mission_file), scn.mission_file.protocol
    for name, verifier in (("receive_plain_us", None), ("receive_verified_us", Verifier.for_config(KEYS, cfg))):
        a = Agent(9999, mission, cfg, verifier=verifier)
        a.receive(NOW_S, datas[:1])
        out[name] = per_item_us(lambda d, a=a: a.receive(NOW_S, [d]), datas[1:])
        assert not any(k.startswith("dropped_") for k in a.counters), a.counters
    out["receive_added_us"] = out["receive_verified_us"] - out["receive_plain_us"]
    return out


def bench_mavlink(repeat: int) -> float:
    key = bytes(range(1, 33))
    tx = mavlink.MAVLink(None, srcSystem=200, srcComponent=191)
    enable_mavlink_signing(tx, key)
    frames = [tx.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(tx) for _ in range(repeat)]
    rx = mavlink.MAVLink(None)
    enable_mavlink_signing(rx, key, sign_outgoing=False)
    plain = mavlink.MAVLink(None)
    unsigned = [bytes(f) for f in frames]
    t_signed = per_item_us(lambda f: rx.parse_buffer(f), frames)
    assert rx.signing.goodsig_count > 0 and rx.signing.badsig_count == 0 and rx.signing.reject_count == 0
    t_plain = per_item_us(lambda f: plain.parse_buffer(f), unsigned)
    return t_signed - t_plain


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=20000)
    args = p.parse_args(argv)
    if args.repeat < 1000:
        print("bench_security: error: --repeat must be at least 1000", file=sys.stderr)
        return 2
    print(f"python {sys.version.split()[0]}, load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    for label, n in (("1 entry", 1), ("full 1400-byte budget", hb.max_entries(1400))):
        r = bench_size(n, args.repeat)
        print(f"{label} ({r['bytes']} B): tag check {r['tag_check_us']:.2f} µs, verifier {r['verifier_us']:.2f} µs, "
              f"tagger {r['tagger_us']:.2f} µs; Agent.receive {r['receive_plain_us']:.2f} -> "
              f"{r['receive_verified_us']:.2f} µs (+{r['receive_added_us']:.2f} µs)")
    print(f"MAVLink 2 signature check adds {bench_mavlink(min(args.repeat, 20000)):.2f} µs per COMMAND_LONG")
    return 0


if __name__ == "__main__":
    sys.exit(main())
