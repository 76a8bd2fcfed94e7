"""The radio's link conditions, shared by the virtual-time swarm and the real radio medium.

Pure and seeded: given a sender and the other UAVs, it says who receives a datagram and
after what delay. Faults compose: a cut UAV neither sends nor receives; a partition lets
datagrams pass only inside a group; latency, jitter and loss apply per link, with per-UAV
overrides (the worse of the two ends counts).

The air itself (``Air``, from a scenario's ``[radio]`` sub-tables ``range``, ``burst`` and
``capacity``) adds what real radios do: links that exist only within range of the
vehicles' true positions, bursts of loss (Gilbert–Elliott), and one channel of limited
capacity shared by everyone in range. Without those tables nothing of it runs and the
random draws are the ones they always were (docs/launcher.md, Radio).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

_Z_1_PERCENT = 2.3263  # the standard normal's 99th percentile: a link gets through 1 % of the time there


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class RangeSpec(_Strict):
    """``[radio.range]``: who can hear whom, from the vehicles' true positions (3-D distance)."""

    model: Literal["disk", "log_distance"] = Field(
        "disk", description="disk: every datagram within range_m arrives, none beyond; log_distance: "
        "path loss 10·n·log10(d) with a seeded Gaussian fading term per datagram")
    range_m: float = Field(gt=0, le=100_000, description="disk radius; log_distance: where half the datagrams get through (m)")
    path_loss_exponent: float = Field(3.0, ge=1.5, le=6, description="n of the log-distance model (2 free space, 3-4 near ground)")
    fading_sigma_db: float = Field(4.0, ge=0, le=20, description="standard deviation of the fading term (dB); 0: a disk")

    def delivery_probability(self, d: np.ndarray) -> np.ndarray:
        """Chance a datagram sent over distance ``d`` (m) arrives, before any other loss."""
        if self.model == "disk" or self.fading_sigma_db == 0:
            return (d <= self.range_m).astype(float)
        margin_db = 10 * self.path_loss_exponent * np.log10(self.range_m / np.maximum(d, 1e-3))
        return 0.5 * (1 + _erf(margin_db / (self.fading_sigma_db * math.sqrt(2))))

    @property
    def hearing_m(self) -> float:
        """How far a transmission occupies the channel: the disk, or where 1 % still get through."""
        if self.model == "disk" or self.fading_sigma_db == 0:
            return self.range_m
        return self.range_m * 10 ** (_Z_1_PERCENT * self.fading_sigma_db / (10 * self.path_loss_exponent))


class BurstSpec(_Strict):
    """``[radio.burst]``: Gilbert–Elliott loss per directed link, a two-state chain in time."""

    mean_good_s: float = Field(8.0, gt=0, le=86_400, description="mean time a link stays in the good state (s)")
    mean_bad_s: float = Field(2.0, gt=0, le=86_400, description="mean length of a burst (s)")
    loss_good: float = Field(0.0, ge=0, le=1, description="loss probability in the good state")
    loss_bad: float = Field(1.0, ge=0, le=1, description="loss probability in a burst")

    @property
    def bad_fraction(self) -> float:
        """Long-run share of time a link is in a burst."""
        return self.mean_bad_s / (self.mean_good_s + self.mean_bad_s)

    @property
    def mean_loss(self) -> float:
        b = self.bad_fraction
        return (1 - b) * self.loss_good + b * self.loss_bad


class CapacitySpec(_Strict):
    """``[radio.capacity]``: one channel shared by every UAV within hearing of a sender."""

    bytes_per_s: float = Field(gt=0, le=1e9, description="air rate of the channel (bytes/s): 8000 for a 64 kbit/s SiK radio")
    overhead_bytes: int = Field(0, ge=0, le=10_000, description="air bytes per datagram besides its payload (preamble, MAC, FEC)")
    max_queue_s: float = Field(0.1, ge=0, le=60, description="a datagram that would wait longer for the channel is dropped "
                               "(0: drop whatever finds the channel busy; large: queue, i.e. delay)")


def _erf(x: np.ndarray) -> np.ndarray:
    """The error function, vectorised (math.erf is scalar-only; numpy has none)."""
    return np.vectorize(math.erf, otypes=[float])(x)


class Air:
    """Range, bursts and the shared channel, over the vehicles' positions.

    Draws come from a generator of its own, seeded from the run's seed, so switching the
    air on or off leaves the link conditions' loss and jitter draws as they were.
    """

    def __init__(self, uavs: list[int], seed: int | None, range_: RangeSpec | None = None,
                 burst: BurstSpec | None = None, capacity: CapacitySpec | None = None) -> None:
        self.uavs = list(uavs)
        self.index = {u: i for i, u in enumerate(self.uavs)}
        self._lut = np.full(max(self.uavs, default=0) + 1, -1, dtype=np.int64)  # UAV ID -> row, one numpy lookup
        self._lut[self.uavs] = np.arange(len(self.uavs))
        self.range, self.burst, self.capacity = range_, burst, capacity
        self.rng = np.random.default_rng([0xA1, 0 if seed is None else seed])
        n = len(self.uavs)
        self.pos = np.zeros((n, 3))
        self.bad = np.zeros((n, n), dtype=bool)  # Gilbert–Elliott state of the link (sender, receiver)
        self.bad_since = np.full((n, n), -math.inf)  # when each link's state was last drawn
        self.busy_until = np.full(n, -math.inf)  # the channel as each UAV hears it
        self.airtime_s = np.zeros(n)  # channel time each UAV heard occupied
        self.counters: dict[str, int] = {"out_of_range": 0, "burst_lost": 0, "channel_full": 0, "queued": 0}
        self.queue_delay_max_s = 0.0

    def set_positions(self, uavs: list[int] | np.ndarray, xyz: np.ndarray) -> None:
        """The vehicles' true positions (m, mission frame), one row per UAV of ``uavs``."""
        self.pos[self.rows(np.asarray(uavs, dtype=np.int64))] = xyz

    def rows(self, receivers: np.ndarray) -> np.ndarray:
        """The rows of these UAV IDs in the air's arrays."""
        return self._lut[receivers]

    def distances(self, sender: int, receivers: np.ndarray) -> np.ndarray:
        d = self.pos[self.rows(receivers)] - self.pos[self.index[sender]]
        return np.sqrt(np.einsum("ij,ij->i", d, d))

    def in_range(self, sender: int, receivers: np.ndarray) -> np.ndarray:
        """Which receivers get the datagram as far as distance goes (a seeded draw per link)."""
        if self.range is None:
            return np.ones(len(receivers), dtype=bool)
        p = self.range.delivery_probability(self.distances(sender, receivers))
        if self.range.model == "disk" or self.range.fading_sigma_db == 0:
            ok = p > 0
        else:
            ok = self.rng.random(len(receivers)) < p
        self.counters["out_of_range"] += int(len(ok) - ok.sum())
        return ok

    def burst_ok(self, sender: int, receivers: np.ndarray, now: float) -> np.ndarray:
        """Advance each link's good/bad chain to ``now`` exactly and draw its loss."""
        if self.burst is None:
            return np.ones(len(receivers), dtype=bool)
        b = self.burst
        i = self.index[sender]
        js = self.rows(receivers)
        rate = 1 / b.mean_good_s + 1 / b.mean_bad_s
        dt = now - self.bad_since[i, js]
        settle = 1 - np.exp(-rate * np.where(np.isfinite(dt), np.maximum(dt, 0.0), math.inf))
        was_bad = self.bad[i, js]
        # P(bad at now | state then) for a two-state chain: π_B·settle, or 1 − π_G·settle
        p_bad = np.where(was_bad, 1 - (1 - b.bad_fraction) * settle, b.bad_fraction * settle)
        bad = self.rng.random(len(js)) < p_bad
        self.bad[i, js], self.bad_since[i, js] = bad, now
        ok = self.rng.random(len(js)) >= np.where(bad, b.loss_bad, b.loss_good)
        self.counters["burst_lost"] += int(len(ok) - ok.sum())
        return ok

    def channel(self, sender: int, now: float, nbytes: int) -> float | None:
        """Wait before the datagram is on the air (s) plus its airtime, or None: the channel is full.

        Carrier sense at the sender: it transmits once the channel it hears is free, and its
        transmission then occupies the channel of every UAV within hearing (hidden terminals
        and collisions are not modelled).
        """
        if self.capacity is None:
            return 0.0
        c = self.capacity
        i = self.index[sender]
        start = max(now, float(self.busy_until[i]))
        wait = start - now
        if wait > c.max_queue_s + 1e-12:
            self.counters["channel_full"] += 1
            return None
        if wait > 0:
            self.counters["queued"] += 1
            self.queue_delay_max_s = max(self.queue_delay_max_s, wait)
        air = (nbytes + c.overhead_bytes) / c.bytes_per_s
        hear = self._hearing(i)
        self.busy_until[hear] = np.maximum(self.busy_until[hear], start + air)
        self.airtime_s[hear] += air
        return wait + air

    def _hearing(self, i: int) -> np.ndarray:
        """Indices of the UAVs whose channel a transmission by UAV index ``i`` occupies (itself included)."""
        if self.range is None:
            return np.arange(len(self.uavs))
        d = np.sqrt(((self.pos - self.pos[i]) ** 2).sum(axis=1))
        return np.flatnonzero(d <= self.range.hearing_m)

    def links(self) -> np.ndarray:
        """Adjacency of the UAVs now (True: a datagram gets through at least half the time)."""
        if self.range is None:
            adj = np.ones((len(self.uavs), len(self.uavs)), dtype=bool)
            np.fill_diagonal(adj, False)
            return adj
        return range_adjacency(self.range, self.pos)

    def describe(self, duration_s: float | None = None) -> dict:
        out: dict = {"counters": dict(self.counters), "queue_delay_max_s": round(self.queue_delay_max_s, 6)}
        if self.capacity is not None and duration_s:
            util = self.airtime_s / duration_s
            out["utilisation"] = {"mean": round(float(util.mean()), 4), "max": round(float(util.max()), 4)}
        return out


def hop_counts(adjacency: np.ndarray, source: int) -> np.ndarray:
    """Fewest hops from index ``source`` to every index over ``adjacency`` (-1: unreachable)."""
    hops = np.full(len(adjacency), -1, dtype=np.int64)
    hops[source] = 0
    frontier = np.array([source])
    h = 0
    while len(frontier):
        h += 1
        nxt = np.flatnonzero(adjacency[frontier].any(axis=0) & (hops < 0))
        hops[nxt] = h
        frontier = nxt
    return hops


def range_adjacency(spec: RangeSpec, xyz: np.ndarray) -> np.ndarray:
    """Who hears whom at these positions: a link where a datagram gets through at least half the time."""
    d = np.sqrt(((xyz[:, None, :] - xyz[None, :, :]) ** 2).sum(axis=2))
    adj = spec.delivery_probability(d.ravel()).reshape(d.shape) >= 0.5
    np.fill_diagonal(adj, False)
    return adj


class BandwidthMeter:
    """Bytes each UAV put on the air, per UAV-second, for the summary's bandwidth figures."""

    def __init__(self) -> None:
        self.bins: dict[tuple[int, int], int] = {}

    def sent(self, uav: int, t: float, nbytes: int) -> None:
        key = (uav, math.floor(t))
        self.bins[key] = self.bins.get(key, 0) + nbytes

    def summary(self, uavs: list[int], duration_s: float) -> dict:
        """Mean and p99 over all UAV-seconds of the run (a silent second counts as 0 bytes)."""
        seconds = max(1, math.floor(duration_s))
        per = np.zeros((len(uavs), seconds))
        row = {u: k for k, u in enumerate(uavs)}
        for (u, s), n in self.bins.items():
            if u in row and 0 <= s < seconds:
                per[row[u], s] += n
        return {
            "bytes_per_uav_s_mean": round(float(per.mean()), 1),
            "bytes_per_uav_s_p99": round(float(np.percentile(per, 99)), 1),
            "bytes_total": int(sum(self.bins.values())),
        }


@dataclass
class LinkConditions:
    latency_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0


@dataclass
class RadioModel:
    default: LinkConditions = field(default_factory=LinkConditions)
    per_uav: dict[int, LinkConditions] = field(default_factory=dict)
    cut: set[int] = field(default_factory=set)
    groups: list[set[int]] | None = None
    air: Air | None = None  # range, bursts and the shared channel: only with a scenario's [radio] sub-tables

    # -- faults, as uav-fault names them --------------------------------------
    def cut_uav(self, uav: int) -> None:
        self.cut.add(uav)

    def restore_uav(self, uav: int) -> None:
        self.cut.discard(uav)

    def set_latency(self, latency_s: float, jitter_s: float = 0.0, uav: int | None = None) -> None:
        c = self._conditions(uav)
        c.latency_s, c.jitter_s = latency_s, jitter_s

    def set_loss(self, loss: float, uav: int | None = None) -> None:
        self._conditions(uav).loss = loss

    def partition(self, groups: list[list[int]]) -> None:
        self.groups = [set(g) for g in groups]

    def heal(self) -> None:
        self.groups = None

    def _conditions(self, uav: int | None) -> LinkConditions:
        if uav is None:
            return self.default
        return self.per_uav.setdefault(uav, LinkConditions(self.default.latency_s, self.default.jitter_s, self.default.loss))

    # -- delivery ------------------------------------------------------------
    def connected(self, a: int, b: int) -> bool:
        if a in self.cut or b in self.cut:
            return False
        if self.groups is None:
            return True
        return any(a in g and b in g for g in self.groups) or (not any(a in g for g in self.groups) and not any(b in g for g in self.groups))

    def link(self, a: int, b: int) -> LinkConditions:
        ca, cb = self.per_uav.get(a, self.default), self.per_uav.get(b, self.default)
        return LinkConditions(max(ca.latency_s, cb.latency_s), max(ca.jitter_s, cb.jitter_s), max(ca.loss, cb.loss))

    def deliveries(self, sender: int, receivers: list[int], rng: np.random.Generator, now: float = 0.0,
                   nbytes: int = 0) -> list[tuple[int, float]]:
        """(receiver, delay_s) for each UAV that gets this datagram."""
        got, delays = self.deliveries_array(sender, np.asarray(receivers, dtype=np.int64), rng, now, nbytes)
        return list(zip(got.tolist(), delays.tolist(), strict=True))

    def deliveries_array(self, sender: int, receivers: np.ndarray, rng: np.random.Generator, now: float = 0.0,
                         nbytes: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Vectorized form: the receivers that get the datagram and their delays.

        Draws one loss and one jitter number per candidate link, in receiver order, so a
        run is reproducible from its seed whatever the faults. ``now`` (s, any clock that
        only increases) and ``nbytes`` matter only to the air (``Air``): bursts and the channel.
        """
        ok = receivers != sender
        if self.cut:
            if sender in self.cut:
                return receivers[:0], np.empty(0)
            ok &= ~np.isin(receivers, list(self.cut))
        if self.air is not None:
            return self._through_air(sender, receivers[ok], rng, now, nbytes)
        if self.groups is not None:
            ok &= np.array([self.connected(sender, int(r)) for r in receivers], dtype=bool)
        return self._conditions_draw(sender, receivers[ok], rng)

    def _through_air(self, sender: int, receivers: np.ndarray, rng: np.random.Generator, now: float,
                     nbytes: int) -> tuple[np.ndarray, np.ndarray]:
        """The air's path: the channel first (nobody hears a datagram that never went out),
        then partitions, range, bursts, and the link conditions as without the air."""
        air = self.air
        assert air is not None
        on_air = air.channel(sender, now, nbytes)
        if on_air is None or not len(receivers):
            return receivers[:0], np.empty(0)
        if self.groups is not None:
            receivers = receivers[np.array([self.connected(sender, int(r)) for r in receivers], dtype=bool)]
        receivers = receivers[air.in_range(sender, receivers)]
        receivers = receivers[air.burst_ok(sender, receivers, now)]
        got, delays = self._conditions_draw(sender, receivers, rng)
        return got, delays + on_air

    def _conditions_draw(self, sender: int, cand: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Loss and latency + jitter of the link conditions, one draw of each per candidate."""
        if self.per_uav:
            conds = [self.link(sender, int(r)) for r in cand.tolist()]
            lat: np.ndarray | float = np.array([c.latency_s for c in conds])
            jit: np.ndarray | float = np.array([c.jitter_s for c in conds])
            loss: np.ndarray | float = np.array([c.loss for c in conds])
        else:
            c = self.default
            lat, jit, loss = c.latency_s, c.jitter_s, c.loss
        u_loss = rng.random(len(cand))
        u_jit = rng.random(len(cand))
        keep = u_loss >= loss
        delays = (lat + u_jit * jit) * np.ones(len(cand))
        return cand[keep], delays[keep]

    def describe(self) -> dict:
        out = {
            "default": vars(self.default),
            "per_uav": {str(k): vars(v) for k, v in self.per_uav.items()},
            "cut": sorted(self.cut),
            "partition": [sorted(g) for g in self.groups] if self.groups else None,
        }
        if self.air is not None:
            out["air"] = self.air.describe()
        return out
