"""Errors every command line of the project shares."""
from __future__ import annotations


class UsageError(ValueError):
    """A command line that cannot be used: the message says which option and why; the command exits 2."""


class ControlError(ValueError):
    """A control request (uav-sitl's or the medium's JSON lines) that cannot be carried out; its text goes back to the client."""
