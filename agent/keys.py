"""The swarm's heartbeat keys, read from a key file (format and checks in ``mavkit.keyfile``)."""
from __future__ import annotations

import os

from agent.protocol.auth import SwarmKeys
from mavkit import keyfile


def load_key_file(path: str | os.PathLike[str]) -> SwarmKeys:
    """Read, check and parse a swarm key file; ``mavkit.keyfile.KeyFileError`` on any problem."""
    return SwarmKeys(*keyfile.load_keys(path))


def parse_keys(data: bytes, where: str = "key file") -> SwarmKeys:
    """Swarm keys from a key file's contents."""
    return SwarmKeys(*keyfile.parse_keys(data, where))
