"""The swarm's heartbeat keys: where an agent finds its key file, reading it (format and
checks in ``mavkit.keyfile``), and signing control requests with it.

An agent takes its key from, in this order: ``--key-file``, ``$UAV_SWARM_KEY_FILE``,
``/etc/uav-swarm/swarm.key``, ``~/.config/uav-swarm/swarm.key`` (``KEY_PATHS``). A key file
found there but unusable is an error, never a silent fall-back to no key.
"""
from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from agent.protocol.auth import SwarmKeys
from mavkit import control_auth, keyfile

KEY_ENV = "UAV_SWARM_KEY_FILE"
KEY_PATHS = (Path("/etc/uav-swarm/swarm.key"), Path("~/.config/uav-swarm/swarm.key"))


def load_key_file(path: str | os.PathLike[str]) -> SwarmKeys:
    """Read, check and parse a swarm key file; ``mavkit.keyfile.KeyFileError`` on any problem."""
    return SwarmKeys(*keyfile.load_keys(path))


def parse_keys(data: bytes, where: str = "key file") -> SwarmKeys:
    """Swarm keys from a key file's contents."""
    return SwarmKeys(*keyfile.parse_keys(data, where))


def find_key_file(explicit: str | None, env: Mapping[str, str] | None = None,
                  standard: tuple[Path, ...] = KEY_PATHS) -> tuple[Path | None, str]:
    """The key file to use and where it came from ('--key-file', the variable, 'standard
    path', or (None, 'none')). ``--key-file off`` asks for no key at all."""
    environ: Mapping[str, str] = os.environ if env is None else env
    if explicit is not None:
        return (None, "none") if explicit.lower() == "off" else (Path(explicit), "--key-file")
    if environ.get(KEY_ENV):
        return Path(environ[KEY_ENV]), f"${KEY_ENV}"
    for p in standard:
        p = p.expanduser()
        if p.exists():
            return p, "standard path"
    return None, "none"


def signed_request(keys: SwarmKeys | None, req: dict[str, Any]) -> dict[str, Any]:
    """A control request as a client sends it: tagged with the wall clock and a fresh nonce
    when there is a key, as it is otherwise."""
    return control_auth.signed_now(keys, req)


generate_key_file = keyfile.generate_key_file
