"""The launcher's errors: every one is a LauncherError."""
from __future__ import annotations


class LauncherError(Exception):
    """Root of the errors the launcher, the medium and ``uav-fault`` raise."""
