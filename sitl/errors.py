"""The simulator's errors: every one is a SitlError."""
from __future__ import annotations


class SitlError(Exception):
    """Root of the errors ``uav-sitl`` raises."""
