"""What authentication costs per heartbeat datagram, and a bounded flood of a real keyed agent.

    .venv/bin/python benchmarks/bench_security.py [--repeat 20000]
    .venv/bin/python benchmarks/bench_security.py --flood 1000000 [--rate 40000]

``--flood N`` starts uav-sitl (MAVLink signing on) and three keyed uav-agent processes on
loopback (unicast), records real heartbeats of 515 and 516, then sends UAV 514's heartbeat
port N hostile datagrams at ``--rate`` per second: forged (unsigned, made-up tags, an
outsider's key under the right and a wrong key ID, the +1.9 s LOST claim, phantom IDs on
T0), replays of the recorded heartbeats as they are and re-stamped or with the LOST bit
set (tag kept), and malformed ones (truncated, bit-flipped, random bytes). It samples the
agent's CPU time and RSS from /proc during the flood. Exit 0 when none was accepted (514
fused no more datagrams than 515 and 516 sent it), nothing changed (every target, mode,
peer list; no lost, cut-off, contention or duplicate-ID event anywhere) and no UAV was
falsely held lost; 1 otherwise.

Reports, in µs per datagram (median of batches of 1000), for a minimal datagram (one
entry) and a full one (1400-byte budget): the tag check alone (HMAC-SHA256 + constant-time
compare), the whole verifier (tag + replay window), the tagger, and Agent.receive with
and without the verifier on the same stream (the difference is what the check adds to
intake). Also the MAVLink 2 signature check on a COMMAND_LONG. Target: the tag check adds
at most 5 µs per datagram.
"""
from __future__ import annotations

import argparse
import contextlib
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


# -- a bounded flood of a real keyed agent -------------------------------------------------
FLOOD_IDS = (514, 515, 516)
SPACING_M = 45  # homes and targets beyond the 36 m contact distance, so the swarm settles on its points
FLOOD_SCENARIO = """
name = "flood"
duration_s = 3600
[origin]
lat = 1.2966
lon = 103.7764
alt = 0.0
[mission]
altitude_m = 10.0
[protocol]
heartbeat_period_s = 0.5
control_period_s = 0.1
safe_altitude_m = 20.0
cruise_speed_mps = 8.0
""" + "".join(f"\n[[targets]]\nid = {i}\npriority = {1 if i == 0 else 3}\npoints = [[{SPACING_M * i}, 8]]\n" for i in range(3)) + "".join(
    f"\n[[uavs]]\nid = {u}\nhome = [{SPACING_M * i}, 0]\ntarget = {i}\n" for i, u in enumerate(FLOOD_IDS))
BAD_EVENTS = {"lost", "self_cut_off", "contention_entered", "target_taken", "claim_yielded", "duplicate_id", "suspected"}


def _free_udp() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _status(port: int) -> dict | None:
    import json
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(0.5)
        try:
            s.sendto(b'{"op":"status"}', ("127.0.0.1", port))
            return json.loads(s.recvfrom(65536)[0])
        except (OSError, ValueError):
            return None


def _steady(ports: dict[int, int]) -> dict[int, dict] | None:
    st = {u: _status(p) for u, p in ports.items()}
    for i, u in enumerate(FLOOD_IDS):
        s = st[u]
        if s is None or s["target"] != i or s["mode"] not in ("TRANSIT", "ON_TARGET") or s["lost"] or s["cut_off"] \
                or s["vehicle"]["phase"] != "flying" or len(s["peers"]) != 2:
            return None
    return st  # type: ignore[return-value]


class _Sampler:
    """CPU seconds and RSS of one process from /proc, every ``period_s``, in a thread."""

    def __init__(self, pid: int, period_s: float = 0.25) -> None:
        import threading

        self.pid, self.period_s = pid, period_s
        self.rss_kb: list[int] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def cpu_s(self) -> float:
        fields = Path(f"/proc/{self.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def _run(self) -> None:
        while not self.stop.wait(self.period_s):
            for line in Path(f"/proc/{self.pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    self.rss_kb.append(int(line.split()[1]))


def _attack_pool(heard: list[bytes], n: int = 4000) -> list[bytes]:
    """Forged, replayed and malformed datagrams to cycle through."""
    import random
    import struct

    rng = random.Random(1)
    outsider = [Tagger(SwarmKeys.single(bytes(range(101, 133)), k)) for k in (0, 1)]
    pool: list[bytes] = []
    while len(pool) < n:
        t = int(time.time() * 1e6)
        kind = len(pool) % 8
        if kind < 3:  # forged: the LOST claim, a phantom on T0, with no tag / a made-up tag / an outsider's key
            e = hb.empty_entries(2)
            e["uav"] = [515, 514] if kind != 1 else [1 + rng.randrange(400), 514]
            e["status"] = [0, int(hb.Status.LOST)]
            e["target"] = [0, hb.NONE_ID]
            e["want"] = e["replacement"] = hb.NONE_ID
            e["gps_us"] = [t, t + 1_900_000]
            tagger = [None, lambda b: os.urandom(hb.TAG_LEN), outsider[rng.randrange(2)]][rng.randrange(3)]
            pool.append(hb.encode(int(e["uav"][0]), rng.randrange(2**32), t, e[:1], e[1:], tagger=tagger,
                                    key_id=getattr(tagger, "key_id", 1))[0])
        elif kind < 6 and heard:  # replays: as recorded, LOST bit set, re-stamped (tag kept)
            b = bytearray(rng.choice(heard))
            if kind == 4:
                b[hb.HEADER_LEN + 7] |= int(hb.Status.LOST)
            elif kind == 5:
                struct.pack_into("<Q", b, hb.HEADER_LEN - 8, t + rng.randrange(2_000_000))
            pool.append(bytes(b))
        else:  # malformed: truncated, bit-flipped, noise
            b = bytearray(rng.choice(heard)) if heard else bytearray(rng.randbytes(120))
            if kind == 6:
                b = b[: rng.randrange(len(b))]
            else:
                i = rng.randrange(len(b) * 8)
                b[i >> 3] ^= 1 << (i & 7)
            pool.append(bytes(b) if rng.random() < 0.9 else rng.randbytes(rng.randrange(1, 1500)))
    return pool


def run_flood(count: int, rate: float) -> int:
    """The flood benchmark (module docstring); prints its figures, exit 0 when nothing passed."""
    import socket
    import subprocess
    import tempfile

    from mavkit.keyfile import generate_key_file

    bin_dir = Path(sys.executable).parent
    tmp = Path(tempfile.mkdtemp(prefix="uav-flood-"))
    (tmp / "mission.toml").write_text(FLOOD_SCENARIO)
    for name in ("swarm.key", "vehicle.key"):
        generate_key_file(tmp / name, 1)
    hb_ports = {u: _free_udp() for u in FLOOD_IDS}
    st_ports = {u: _free_udp() for u in FLOOD_IDS}
    rec = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rec.bind(("127.0.0.1", 0))
    rec.settimeout(0.05)
    base = 20000 + (os.getpid() % 2000) * 10
    procs = [subprocess.Popen([str(bin_dir / "uav-sitl"), "--ids", "1,2,3", "--homes", ";".join(f"{SPACING_M * i},0" for i in range(3)), "--origin",
                               "1.2966,103.7764,0", "--boot-delay", "1", "--base-port", str(base), "--no-udp", "--control",
                               "off", "--param", "FS_GCS_ENABLE=0", "--signing-key", str(tmp / "vehicle.key")],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        time.sleep(1.5)
        for i, u in enumerate(FLOOD_IDS):
            peers = [f"127.0.0.1:{hb_ports[p]}" for p in FLOOD_IDS if p != u] + ([f"127.0.0.1:{rec.getsockname()[1]}"] if u != 514 else [])
            procs.append(subprocess.Popen(
                [str(bin_dir / "uav-agent"), "--id", str(u), "--mavlink", f"tcp:127.0.0.1:{base + 10 * i}", "--mission",
                 str(tmp / "mission.toml"), "--peers", ",".join(peers), "--bind", f"127.0.0.1:{hb_ports[u]}", "--status",
                 f"127.0.0.1:{st_ports[u]}", "--log-format", "json", "--log-file", str(tmp / f"agent-{u}.log"),
                 "--key-file", str(tmp / "swarm.key"), "--vehicle-key-file", str(tmp / "vehicle.key")],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        deadline = time.monotonic() + 90
        while (before := _steady(st_ports)) is None:
            if time.monotonic() > deadline:
                print("flood: the swarm did not settle", file=sys.stderr)
                return 1
            time.sleep(0.3)
        heard: list[bytes] = []
        while len(heard) < 40:
            with contextlib.suppress(OSError):
                heard.append(rec.recvfrom(2048)[0])
        pool = _attack_pool(heard)
        marks = {u: (tmp / f"agent-{u}.log").stat().st_size for u in FLOOD_IDS}
        sampler = _Sampler(before[514]["daemon"]["pid"])
        cpu0, t0 = sampler.cpu_s(), time.perf_counter()
        sampler.thread.start()
        _send_flood(pool, count, rate, ("127.0.0.1", hb_ports[514]))
        wall = time.perf_counter() - t0
        time.sleep(1.0)  # what is queued is read and judged
        cpu = sampler.cpu_s() - cpu0
        sampler.stop.set()
        after = _steady(st_ports)
        if after is None:
            raw = {u: _status(p) for u, p in st_ports.items()}
            print("flood: after:", {u: r and (r["mode"], r["target"], r["lost"], r["cut_off"]) for u, r in raw.items()}, file=sys.stderr)
            for u in FLOOD_IDS:
                with (tmp / f"agent-{u}.log").open() as f:
                    f.seek(marks[u])
                    print(u, [ln[:160] for ln in f if '"src":"protocol"' in ln][:6], file=sys.stderr)
        return _flood_report(count, wall, cpu, sampler.rss_kb, before, after, tmp, marks)
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
        rec.close()


def _send_flood(pool: list[bytes], count: int, rate: float, to: tuple[str, int]) -> None:
    """``count`` datagrams from the pool at ``rate`` per second, paced in slices of 1 ms."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        start, sent, n = time.perf_counter(), 0, len(pool)
        while sent < count:
            due = min(count, int((time.perf_counter() - start) * rate) + 64)
            while sent < due:
                s.sendto(pool[sent % n], to)
                sent += 1
            time.sleep(0.001)


def _flood_report(count: int, wall: float, cpu: float, rss_kb: list[int], before: dict, after: dict | None,
                  tmp: Path, marks: dict[int, int]) -> int:
    import json

    if after is None:
        print("flood: the swarm changed (a target, mode, peer list, lost or cut-off)", file=sys.stderr)
        return 1
    c0, c1 = before[514]["counters"], after[514]["counters"]
    delta = {k: c1.get(k, 0) - c0.get(k, 0) for k in c1 if c1.get(k, 0) != c0.get(k, 0)}
    real = sum(after[u]["counters"]["datagrams_out"] - before[u]["counters"]["datagrams_out"] for u in (515, 516))
    accepted = max(0, delta.get("datagrams_fused", 0) - real)
    refused = {k: v for k, v in delta.items() if k.startswith(("dropped_", "refused_")) and k != "dropped_own"}
    kernel = after[514]["transport"].get("kernel_drops", 0) - before[514]["transport"].get("kernel_drops", 0)
    bad = []
    for u in FLOOD_IDS:
        with (tmp / f"agent-{u}.log").open() as f:
            f.seek(marks[u])
            bad += [(u, r["event"]) for r in map(json.loads, (ln for ln in f if ln.startswith("{"))) if r.get("event") in BAD_EVENTS]
    same = all(after[u]["target"] == before[u]["target"] for u in FLOOD_IDS)
    print(f"flood: {count} datagrams in {wall:.1f} s ({count / wall:.0f}/s) at UAV 514; read {delta.get('datagrams_in', 0)}, "
          f"kernel drops {kernel}; fused {delta.get('datagrams_fused', 0)} (515 and 516 sent {real}): {accepted} accepted")
    print(f"refused by reason: {dict(sorted(refused.items()))}")
    print(f"agent 514 during the flood: CPU {cpu:.2f} s ({100 * cpu / wall:.0f} % of one core), "
          f"RSS {min(rss_kb, default=0) / 1024:.1f}-{max(rss_kb, default=0) / 1024:.1f} MiB")
    print(f"state: targets {'unchanged' if same else 'CHANGED'}, events {bad or 'none'}, lost {[after[u]['lost'] for u in FLOOD_IDS]}")
    return 0 if accepted == 0 and same and not bad and sum(refused.values()) > 0 else 1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=20000)
    p.add_argument("--flood", type=int, default=None, metavar="N", help="flood a real keyed agent with N datagrams")
    p.add_argument("--rate", type=float, default=40000.0, help="flood datagrams per second (default 40000)")
    args = p.parse_args(argv)
    if args.flood is not None:
        return run_flood(args.flood, args.rate)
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
