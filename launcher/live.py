"""What the user sees while a real-mode run goes on: a live table on a terminal, log lines otherwise.

The view only renders what the launcher already polls (agents' status sockets, the medium's
status); it never asks anything itself, so it cannot slow the run down.
"""
from __future__ import annotations

import sys
import time
from typing import Any, TextIO

from rich.console import Console, Group
from rich.live import Live
from rich.progress import BarColumn, Progress, TextColumn
from rich.table import Table

LOG_EVERY_S = 10.0


def _fmt_target(v: Any) -> str:
    return "-" if v is None else f"T{v}"


def _link(uav: int, st: dict | None, radio: dict | None) -> str:
    """Radio and vehicle link of one UAV, as short words."""
    parts = []
    if radio is not None:
        if uav in radio.get("cut", []):
            parts.append("radio CUT")
        elif radio.get("partition"):
            group = next((i for i, g in enumerate(radio["partition"]) if uav in g), None)
            parts.append(f"group {group}" if group is not None else "radio ok")
        else:
            parts.append("radio ok")
    if st is not None:
        parts.append("vehicle ok" if st.get("vehicle_link", True) else "vehicle DOWN")
        if st.get("cut_off"):
            parts.append("self cut-off")
    return ", ".join(parts)


def table(uavs: list[int], statuses: dict[int, dict | None], radio: dict | None) -> Table:
    t = Table(expand=False)
    for col in ("UAV", "mode", "target", "want", "cost", "lost", "link"):
        t.add_column(col)
    for u in uavs:
        st = statuses.get(u)
        if st is None:
            t.add_row(str(u), "(not running)" if u not in statuses else "(no reply)", "", "", "", "", _link(u, None, radio))
            continue
        cost = st.get("cost")
        t.add_row(
            str(u), str(st.get("mode")), _fmt_target(st.get("target")), _fmt_target(st.get("want")),
            "-" if cost is None else f"{cost:.1f}", ",".join(map(str, st.get("lost", []))) or "-", _link(u, st, radio),
        )
    return t


class LiveView:
    """A rich live table plus a progress bar of scenario time; plain log lines without a terminal."""

    def __init__(self, name: str, duration_s: float, stream: TextIO | None = None, force_terminal: bool | None = None) -> None:
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty() if force_terminal is None else force_terminal
        self.name = name
        self.duration_s = duration_s
        self._last_log = -float("inf")
        self._live: Live | None = None
        self._progress = Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed:.0f}/{task.total:.0f} s"))
        self._task = self._progress.add_task(name, total=duration_s)

    def __enter__(self) -> LiveView:
        if self.tty:
            self._live = Live(console=Console(file=self.stream), refresh_per_second=2, transient=False)
            self._live.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._live is not None:
            self._live.__exit__(*exc)
            self._live = None

    def update(self, t: float, uavs: list[int], statuses: dict[int, dict | None], radio: dict | None, note: str = "") -> None:
        self._progress.update(self._task, completed=min(t, self.duration_s), description=f"{self.name} {note}".strip())
        if self._live is not None:
            self._live.update(Group(table(uavs, statuses, radio), self._progress))
            return
        now = time.monotonic()
        if now - self._last_log >= LOG_EVERY_S:
            self._last_log = now
            self.log(f"t={t:5.1f}s " + "; ".join(_line(u, statuses.get(u)) for u in uavs))

    def log(self, text: str) -> None:
        """A line for the log (above the table on a terminal)."""
        if self._live is not None:
            self._live.console.print(text)
        else:
            print(f"uav-launch: {text}", file=self.stream, flush=True)


def _line(uav: int, st: dict | None) -> str:
    if st is None:
        return f"{uav} -"
    lost = ",".join(map(str, st.get("lost", [])))
    return f"{uav} {st.get('mode')} {_fmt_target(st.get('target'))}" + (f" lost[{lost}]" if lost else "")
