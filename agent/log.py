"""structlog set-up for uav-agent: one line per record, JSON by default when not on a terminal.

Every record carries ``ts`` (UTC, ISO 8601), ``level``, ``event`` and the agent's ``uav``.
Protocol events from the core are logged with ``src="protocol"`` and the Event's
``to_dict()`` fields verbatim (``t`` is the GPS time of the event), so a launcher can parse
them back into events::

    {"event": "lost", "t": 1700000123.5, "kind": "lost", "uav": 514, "subject": 515, ..., "src": "protocol"}
"""
from __future__ import annotations

import json
import logging as _stdlib_logging
import sys
from typing import IO, Any

import structlog

LEVELS = ("debug", "info", "warning", "error")


def _json_default(obj: Any) -> Any:
    item = getattr(obj, "item", None)  # numpy scalars
    if callable(item):
        try:
            return item()
        except (TypeError, ValueError):
            pass
    tolist = getattr(obj, "tolist", None)
    if callable(tolist):
        return tolist()
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    return str(obj)


def _dumps(obj: Any, **kw: Any) -> str:
    return json.dumps(obj, default=_json_default, separators=(",", ":"))


class _LineLogger:
    """Writes one rendered line and flushes it (a reader tails the log live)."""

    def __init__(self, stream: IO[str]) -> None:
        self.stream = stream

    def msg(self, message: str) -> None:
        try:
            self.stream.write(message + "\n")
            self.stream.flush()
        except (OSError, ValueError):
            pass  # a closed stderr must not stop the agent

    debug = info = warning = error = critical = exception = log = msg


def configure(fmt: str | None = None, level: str = "info", stream: IO[str] | None = None) -> None:
    """``fmt``: "json", "console" or None (JSON unless ``stream`` is a terminal)."""
    stream = stream if stream is not None else sys.stderr
    if fmt is None:
        fmt = "console" if getattr(stream, "isatty", lambda: False)() else "json"
    renderer: Any
    if fmt == "json":
        renderer = structlog.processors.JSONRenderer(serializer=_dumps)
    else:
        renderer = structlog.dev.ConsoleRenderer(colors=getattr(stream, "isatty", lambda: False)())
    structlog.configure(
        processors=[
            structlog.contextvars.merge_contextvars,
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True, key="ts"),
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(getattr(_stdlib_logging, level.upper())),
        logger_factory=lambda *a: _LineLogger(stream),
        cache_logger_on_first_use=False,
    )


def get_logger(**bind: Any) -> Any:
    return structlog.get_logger().bind(**bind)


def log_event(log: Any, event: Any) -> None:
    """One line for one core ``Event``: ``event`` is its kind, then its ``to_dict()`` verbatim."""
    fields = dict(event.to_dict())
    fields.pop("event", None)  # the key is the kind's
    log.info(event.kind, **fields, src="protocol")
