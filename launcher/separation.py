"""True-position separation: every pair's closest approach, from the vehicles' own states.

UAVs close on each other at 10-14 m/s, so a 1 Hz sample can miss a near pass by ten metres,
and an agent's heartbeat table is only what that agent believes. The meter is fed the
vehicles' true positions instead: every physics step in virtual time, the sitl's state at
``REAL_RATE_HZ`` in real mode. Every vehicle in the air counts, whether its agent is lost,
frozen, crashed or cut off.

The rule: a pair counts once both are airborne (z > ``AIRBORNE_Z_M``) and it is on one layer
(|Δz| < ``layer_separation_m``); its separation is the horizontal distance.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

AIRBORNE_Z_M = 0.5  # above this a vehicle is in the air (take-off and landing included)
REAL_RATE_HZ = 10.0  # real mode: how often the sitl's state is read for separation


class SeparationMeter:
    """Per-pair closest approach over a run, updated from one array of positions at a time.

    For each pair it keeps the closest horizontal approach while on one layer and, for pairs
    never on one layer, the closest while both were airborne on different layers; an update
    is a few vectorized n×n operations.
    """

    def __init__(self, uavs: Sequence[int], layer_separation_m: float) -> None:
        self.uavs = sorted(uavs)
        self.index = {u: i for i, u in enumerate(self.uavs)}
        self.layer_separation_m = layer_separation_m
        n = len(self.uavs)
        self._same = np.full((n, n), np.inf)  # closest on one layer
        self._same_t = np.full((n, n), np.nan)
        self._any = np.full((n, n), np.inf)  # closest while both airborne, any layers
        self._any_t = np.full((n, n), np.nan)
        self._upper = np.triu(np.ones((n, n), dtype=bool), 1)
        self.samples = 0

    def positions(self) -> np.ndarray:
        """An (n, 3) array in this meter's UAV order, NaN where a vehicle is not there: fill and pass to ``observe``."""
        return np.full((len(self.uavs), 3), np.nan)

    def observe(self, t: float, xyz: np.ndarray) -> None:
        """One instant: ``xyz`` rows in ``self.uavs`` order (NaN rows: no vehicle)."""
        self.samples += 1
        with np.errstate(invalid="ignore"):
            up = xyz[:, 2] > AIRBORNE_Z_M
        if np.count_nonzero(up) < 2:
            return
        both = up[:, None] & up[None, :] & self._upper
        hd = np.hypot(xyz[:, None, 0] - xyz[None, :, 0], xyz[:, None, 1] - xyz[None, :, 1])
        with np.errstate(invalid="ignore"):
            layer = np.abs(xyz[:, None, 2] - xyz[None, :, 2]) < self.layer_separation_m
        self._keep(both & layer & (hd < self._same), hd, t, self._same, self._same_t)
        self._keep(both & (hd < self._any), hd, t, self._any, self._any_t)

    @staticmethod
    def _keep(better: np.ndarray, hd: np.ndarray, t: float, best: np.ndarray, when: np.ndarray) -> None:
        if better.any():
            best[better] = hd[better]
            when[better] = t

    def min_separation(self) -> tuple[float | None, list[dict[str, Any]]]:
        """The smallest same-layer distance of the run, and where (time and pair)."""
        if not np.isfinite(self._same).any():
            return None, []
        i, j = np.unravel_index(int(np.argmin(self._same)), self._same.shape)
        where = {"t": round(float(self._same_t[i, j]), 3), "uavs": [self.uavs[i], self.uavs[j]]}
        return round(float(self._same[i, j]), 3), [where]

    def closest_approach(self) -> list[dict[str, Any]]:
        """Every pair that was ever airborne together, closest first: its same-layer minimum if
        it was ever on one layer (``same_layer`` true), else its minimum across layers."""
        out = []
        for i, j in zip(*np.nonzero(np.isfinite(self._any)), strict=True):
            same = math.isfinite(self._same[i, j])
            d, t = (self._same[i, j], self._same_t[i, j]) if same else (self._any[i, j], self._any_t[i, j])
            out.append({"pair": [self.uavs[i], self.uavs[j]], "distance_m": round(float(d), 3),
                        "t": round(float(t), 3), "same_layer": same})
        return sorted(out, key=lambda a: (not a["same_layer"], a["distance_m"], a["pair"]))
