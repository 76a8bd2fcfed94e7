"""The radio's link conditions, shared by the virtual-time swarm and the real radio medium.

Pure and seeded: given a sender and the other UAVs, it says who receives a datagram and
after what delay. Faults compose: a cut UAV neither sends nor receives; a partition lets
datagrams pass only inside a group; latency, jitter and loss apply per link, with per-UAV
overrides (the worse of the two ends counts).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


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

    def deliveries(self, sender: int, receivers: list[int], rng: np.random.Generator) -> list[tuple[int, float]]:
        """(receiver, delay_s) for each UAV that gets this datagram."""
        got, delays = self.deliveries_array(sender, np.asarray(receivers, dtype=np.int64), rng)
        return list(zip(got.tolist(), delays.tolist(), strict=True))

    def deliveries_array(self, sender: int, receivers: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Vectorized form: the receivers that get the datagram and their delays.

        Draws one loss and one jitter number per candidate link, in receiver order, so a
        run is reproducible from its seed whatever the faults.
        """
        ok = receivers != sender
        if self.cut:
            if sender in self.cut:
                return receivers[:0], np.empty(0)
            ok &= ~np.isin(receivers, list(self.cut))
        if self.groups is not None:
            ok &= np.array([self.connected(sender, int(r)) for r in receivers], dtype=bool)
        cand = receivers[ok]
        lat: np.ndarray | float  # per receiver, or one value for all
        jit: np.ndarray | float
        loss: np.ndarray | float
        if self.per_uav:
            conds = [self.link(sender, int(r)) for r in cand.tolist()]
            lat = np.array([c.latency_s for c in conds])
            jit = np.array([c.jitter_s for c in conds])
            loss = np.array([c.loss for c in conds])
        else:
            c = self.default
            lat, jit, loss = c.latency_s, c.jitter_s, c.loss
        u_loss = rng.random(len(cand))
        u_jit = rng.random(len(cand))
        keep = u_loss >= loss
        delays = (lat + u_jit * jit) * np.ones(len(cand))
        return cand[keep], delays[keep]

    def describe(self) -> dict:
        return {
            "default": vars(self.default),
            "per_uav": {str(k): vars(v) for k, v in self.per_uav.items()},
            "cut": sorted(self.cut),
            "partition": [sorted(g) for g in self.groups] if self.groups else None,
        }
