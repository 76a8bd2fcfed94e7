"""Key files (swarm keys, MAVLink signing keys): read and check them (permissions, format, length), or make one.

Every problem is a :class:`KeyFileError` with a one-line message that never contains key
material.

Key file format: either exactly 32 raw bytes (key ID 0), or text with one key per line,
``ID HEX`` (ID 0..255, HEX 64 hex digits) or a lone ``HEX`` (ID 0) when the file holds a
single key; blank lines and ``#`` comments are ignored. The first key signs; every key in
the file (at most two) is accepted. The file must not be accessible to group or others.
"""
from __future__ import annotations

import os
import re
import stat
from pathlib import Path

KEY_LEN = 32
MAX_KEYS = 2
MAX_KEY_FILE_BYTES = 4096

_HEX_KEY = re.compile(rb"[0-9a-fA-F]{64}")
_HEX_ONLY = re.compile(rb"[0-9a-fA-F]*")
_TEXT_BYTES = bytes(range(0x20, 0x7F)) + b"\t\r\n"


class KeyFileError(ValueError):
    """A key file that cannot be used; the message names the file and the problem, never the key."""


def read_key_file(path: str | os.PathLike[str]) -> bytes:
    """The bytes of a key file after the checks every key file gets (regular file, mode, size)."""
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY)
    except FileNotFoundError:
        raise KeyFileError(f"{p}: cannot read: no such file") from None
    except IsADirectoryError:
        raise KeyFileError(f"{p}: is a directory, not a key file") from None
    except OSError as exc:
        raise KeyFileError(f"{p}: cannot open: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise KeyFileError(f"{p}: not a regular file")
        if st.st_mode & 0o077:
            raise KeyFileError(
                f"{p}: accessible to group or others (mode {stat.S_IMODE(st.st_mode):04o}); run chmod 600 {p}"
            )
        if st.st_size > MAX_KEY_FILE_BYTES:
            raise KeyFileError(f"{p}: {st.st_size} bytes is too large for a key file")
        data = b""
        while len(data) <= MAX_KEY_FILE_BYTES:
            chunk = os.read(fd, MAX_KEY_FILE_BYTES + 1 - len(data))
            if not chunk:
                break
            data += chunk
    except OSError as exc:
        raise KeyFileError(f"{p}: cannot read: {exc.strerror or exc}") from None
    finally:
        os.close(fd)
    if len(data) > MAX_KEY_FILE_BYTES:
        raise KeyFileError(f"{p}: too large for a key file")
    if not data:
        raise KeyFileError(f"{p}: file is empty")
    return data


def parse_keys(data: bytes, where: str = "key file") -> tuple[int, dict[int, bytes]]:
    """Parse key file contents (format in the module docstring): (signing key ID, every accepted key by ID)."""
    if len(data) == KEY_LEN and not _HEX_ONLY.fullmatch(data):
        return _checked(where, [(0, data, 0)])
    if data.translate(None, _TEXT_BYTES):
        raise KeyFileError(f"{where}: neither 32 raw bytes ({len(data)} bytes) nor a text key file")
    text = data.decode("ascii")
    found: list[tuple[int, bytes, int]] = []
    lines = [(n, line.split("#", 1)[0].split()) for n, line in enumerate(text.splitlines(), 1)]
    lines = [(n, words) for n, words in lines if words]
    if not lines:
        raise KeyFileError(f"{where}: no key in the file")
    for n, words in lines:
        if len(words) == 1 and len(lines) == 1:
            kid_s, hex_s = "0", words[0]
        elif len(words) == 2:
            kid_s, hex_s = words
        else:
            raise KeyFileError(f"{where}: line {n}: expected 'ID HEX' (key ID 0..255, 64 hex digits)")
        if not kid_s.isdigit() or not 0 <= int(kid_s) <= 255:
            raise KeyFileError(f"{where}: line {n}: key ID must be an integer 0..255")
        raw = hex_s.encode()
        if not _HEX_ONLY.fullmatch(raw):
            raise KeyFileError(f"{where}: line {n}: key is not hexadecimal")
        if not _HEX_KEY.fullmatch(raw):
            nbytes = len(raw) / 2
            shown = int(nbytes) if nbytes.is_integer() else nbytes
            raise KeyFileError(f"{where}: line {n}: wrong key length: {shown} bytes, expected {KEY_LEN} (64 hex digits)")
        found.append((int(kid_s), bytes.fromhex(hex_s), n))
    return _checked(where, found)


def _checked(where: str, found: list[tuple[int, bytes, int]]) -> tuple[int, dict[int, bytes]]:
    if len(found) > MAX_KEYS:
        raise KeyFileError(f"{where}: {len(found)} keys; at most {MAX_KEYS} (the current and the previous)")
    accepted: dict[int, bytes] = {}
    for kid, key, n in found:
        if kid in accepted:
            raise KeyFileError(f"{where}: line {n}: key ID {kid} appears twice")
        if len(key) != KEY_LEN:
            raise KeyFileError(f"{where}: wrong key length: {len(key)} bytes, expected {KEY_LEN}")
        if not any(key):
            raise KeyFileError(f"{where}: line {n}: the all-zero key is not a key")
        if key in accepted.values():
            raise KeyFileError(f"{where}: line {n}: the same key appears under two IDs")
        accepted[kid] = key
    return found[0][0], accepted


def load_keys(path: str | os.PathLike[str]) -> tuple[int, dict[int, bytes]]:
    """Read, check and parse a key file; KeyFileError on any problem."""
    return parse_keys(read_key_file(path), str(path))


def load_single_key(path: str | os.PathLike[str]) -> bytes:
    """A file holding exactly one 32-byte key (the MAVLink signing key), same format and checks."""
    signing_id, accepted = load_keys(path)
    if len(accepted) != 1:
        raise KeyFileError(f"{path}: holds {len(accepted)} keys; a MAVLink signing key file holds one")
    return accepted[signing_id]


def generate_key_file(path: str | os.PathLike[str], key_id: int = 0) -> None:
    """Write a fresh random key as ``ID HEX`` with mode 0600 (refuses to overwrite)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(f"{key_id} {os.urandom(KEY_LEN).hex()}\n")
