"""Procedures: sequences of waits, run by a sans-IO owner that is fed the time.

A procedure is a generator that yields a :class:`Wait` (a condition and a deadline) and
is resumed, with True when the condition held or False when the deadline passed, by its
owner's ``advance(now)``. The vehicle's bring-up reads in the order it happens this way,
and needs no event loop: the owner decides when time passes.
"""
from __future__ import annotations

from collections.abc import Callable, Generator
from dataclasses import dataclass
from typing import Generic, TypeVar

T = TypeVar("T")
EARLY_S = 1e-6  # a timer may fire this early: its deadline counts as reached


@dataclass(frozen=True)
class Wait:
    """What a procedure waits for: ``until()`` true, or ``deadline`` passed (None: no deadline)."""

    until: Callable[[], bool]
    deadline: float | None = None


Steps = Generator[Wait, bool, T]  # sent True when the condition held, False on the deadline


def never() -> bool:
    """The condition of a plain sleep."""
    return False


class Procedure(Generic[T]):
    """A generator of :class:`Wait` run to its end by ``VehicleState.poll``; runs to its first wait at once."""

    def __init__(self, name: str, steps: Steps[T]) -> None:
        self.name = name
        self._steps = steps
        self._wait: Wait | None = None
        self.done = False
        self.result: T | None = None
        self.error: Exception | None = None
        self._resume(None)

    @property
    def deadline(self) -> float | None:
        return None if self._wait is None else self._wait.deadline

    def advance(self, now: float) -> bool:
        """Resume if the wait is over; whether it was."""
        wait = self._wait
        if self.done or wait is None:
            return False
        if wait.until():
            self._resume(True)
        elif wait.deadline is not None and now + EARLY_S >= wait.deadline:
            self._resume(False)
        else:
            return False
        return True

    def cancel(self) -> None:
        """Stop it where it waits; its ``finally`` clauses run."""
        if not self.done:
            self.done = True
            self._steps.close()

    def _resume(self, value: bool | None) -> None:
        try:
            self._wait = self._steps.send(value)  # type: ignore[arg-type]  # None starts it
        except StopIteration as stop:
            self.done, self.result = True, stop.value
        except Exception as exc:  # kept for the state to judge
            self.done, self.error = True, exc
