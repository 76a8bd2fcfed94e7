"""The protocol core's errors: every one is a ProtocolError."""
from __future__ import annotations


class ProtocolError(Exception):
    """Root of the errors the core raises."""
