"""Heartbeat entries and datagrams built for tests, signed or not."""
from __future__ import annotations

import numpy as np

from agent.protocol import heartbeat as hb
from agent.protocol.auth import Tagger

T0 = 1_700_000_000.0  # a GPS time, s


def entries(ids, gps_us=1_000_000, status=0, target=hb.NONE_ID, f=None):
    """Entries for ``ids``, all stamped ``gps_us``, nobody replaced or wanted; ``f`` the
    seven numbers (x, y, z, vx, vy, vz, cost) of every row, zeros by default."""
    e = hb.empty_entries(len(ids))
    e["uav"] = ids
    e["gps_us"] = gps_us
    e["status"] = status
    e["target"] = target
    e["want"] = e["replacement"] = hb.NONE_ID
    if f is not None:
        e["f"] = np.asarray(f, dtype=np.float32)
    return e


def signed(keys, sender=7, seq=0, sent_s=T0, others=(), gps_s=None, **kw):
    """The datagrams of ``sender``'s table (its own entry and ``others``), tagged with
    ``keys`` unless None."""
    t_us = int(sent_s * 1e6)
    own = entries([sender], int((gps_s or sent_s) * 1e6), **kw)
    oth = entries(list(others), int((gps_s or sent_s) * 1e6)) if others else hb.empty_entries(0)
    tagger = Tagger(keys) if keys is not None else None
    return hb.encode(sender, seq, t_us, own, oth, tagger=tagger, key_id=tagger.key_id if tagger else 0)
