"""Process supervision for the real-mode launcher: start children, notice crashes, stop them all.

Every child runs in its own session (its own process group), so a Ctrl-C on the terminal
reaches only the launcher, which then stops the children in a known order: SIGTERM to each
group, a bounded wait, then SIGKILL to whatever is left. ``stop_all`` runs from ``finally``
blocks and from ``atexit``, so no path out of the launcher leaves a child behind; on Linux
each child also gets SIGTERM from the kernel if the launcher is killed outright.
"""
from __future__ import annotations

import atexit
import contextlib
import os
import random
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

# Linux: a child asks the kernel for SIGTERM when the launcher dies, even by SIGKILL (which no
# finally block sees), then becomes the real command by exec. A shim instead of preexec_fn,
# because the live view runs a thread and forking with a preexec_fn is unsafe then.
_DEATH_SIGNAL_SHIM = (
    "import ctypes, os, signal, sys\n"
    "ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM), 0, 0, 0)\n"
    "if os.getppid() != int(sys.argv[1]): sys.exit(1)\n"
    "os.execvp(sys.argv[2], sys.argv[2:])\n"
)


@dataclass
class Child:
    name: str
    proc: subprocess.Popen[bytes]
    expected_exit: bool = False
    argv: list[str] = field(default_factory=list)  # the command line as asked for (before the shim), to restart it
    log_path: Path | None = None
    env: dict | None = None
    cwd: Path | None = None  # its working directory (ArduCopter SITL writes its eeprom and logs there)

    @property
    def pid(self) -> int:
        return self.proc.pid


class ChildCrashed(RuntimeError):
    """A child that should still be running has exited; the run cannot go on."""


class Supervisor:
    """Owns the launcher's children; stopping is idempotent and always bounded in time."""

    def __init__(self, term_timeout_s: float = 5.0) -> None:
        self.children: list[Child] = []
        self.term_timeout_s = term_timeout_s
        atexit.register(self.stop_all)

    def spawn(self, name: str, argv: list[str], log_path: Path | None = None, env: dict | None = None,
              cwd: Path | None = None) -> Child:
        """Start ``argv`` in a new session with stdout/stderr to ``log_path`` (or /dev/null)."""
        run = [sys.executable, "-c", _DEATH_SIGNAL_SHIM, str(os.getpid()), *argv] if sys.platform.startswith("linux") else argv
        # the child writes to its own copy of the descriptor: ours is closed once it has started
        with open(log_path or os.devnull, "ab", buffering=0) as out:
            proc = subprocess.Popen(run, stdin=subprocess.DEVNULL, stdout=out, stderr=out, start_new_session=True, env=env,
                                    cwd=cwd)
        child = Child(name, proc, argv=list(argv), log_path=log_path, env=env, cwd=cwd)
        self.children.append(child)
        return child

    def pause(self, child: Child) -> None:
        """SIGSTOP to the child's group: a hung process, whose sockets still queue what arrives."""
        _signal_group(child.proc, signal.SIGSTOP)

    def resume(self, child: Child) -> None:
        _signal_group(child.proc, signal.SIGCONT)

    def kill(self, child: Child) -> None:
        """SIGKILL to the child's group, as a crash: no handler runs, nothing is cleaned up."""
        child.expected_exit = True
        _signal_group(child.proc, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            child.proc.wait(5.0)

    def restart(self, child: Child) -> Child:
        """The same command line again (same log, appended to), as a new child."""
        return self.spawn(child.name, child.argv, child.log_path, child.env, child.cwd)

    def crashed(self) -> list[Child]:
        """Children that have exited although nobody asked them to."""
        return [c for c in self.children if not c.expected_exit and c.proc.poll() is not None]

    def check(self) -> None:
        dead = self.crashed()
        if dead:
            c = dead[0]
            raise ChildCrashed(f"{c.name} (pid {c.pid}) exited with code {c.proc.returncode}")

    def stop(self, children: list[Child]) -> None:
        """SIGTERM each process group, wait up to the timeout, then SIGKILL the rest."""
        for c in children:
            c.expected_exit = True
            _signal_group(c.proc, signal.SIGTERM)
            _signal_group(c.proc, signal.SIGCONT)  # a paused (frozen) child can only act on SIGTERM once it runs
        deadline = time.monotonic() + self.term_timeout_s
        for c in children:
            with contextlib.suppress(subprocess.TimeoutExpired):
                c.proc.wait(max(0.0, deadline - time.monotonic()))
        for c in children:
            # the group too: a child's own children must not outlive it
            _signal_group(c.proc, signal.SIGKILL)
            if c.proc.poll() is None:
                c.proc.wait(5.0)

    def stop_all(self) -> None:
        """Stop every child, newest first (agents before the medium and the sitl)."""
        self.stop(list(reversed(self.children)))


def _signal_group(proc: subprocess.Popen[bytes], sig: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, sig)


def port_free(port: int, kind: int, host: str = "127.0.0.1") -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def free_port(kind: int = socket.SOCK_DGRAM, taken: set[int] | None = None) -> int:
    """A loopback port free for both TCP and UDP, not in ``taken`` (which it joins)."""
    taken = taken if taken is not None else set()
    for _ in range(500):
        p = random.randrange(20000, 60000)
        if p not in taken and port_free(p, socket.SOCK_STREAM) and port_free(p, socket.SOCK_DGRAM):
            taken.add(p)
            return p
    raise RuntimeError("no free loopback port")


def free_port_block(n: int, step: int, taken: set[int]) -> int:
    """A base port b with b, b+step, ... b+(n-1)*step free (the sitl's TCP scheme)."""
    for _ in range(500):
        base = random.randrange(20000, 60000 - n * step)
        ports = [base + i * step for i in range(n)]
        if not taken.intersection(ports) and all(port_free(p, socket.SOCK_STREAM) for p in ports):
            taken.update(ports)
            return base
    raise RuntimeError("no free block of loopback ports")


def prefer_port(port: int, taken: set[int]) -> int:
    """``port`` if it is free (so the documented defaults work), else any free port."""
    if port not in taken and port_free(port, socket.SOCK_STREAM) and port_free(port, socket.SOCK_DGRAM):
        taken.add(port)
        return port
    return free_port(taken=taken)
