"""The real-mode launcher's own control interface: faults only the launcher can make.

A companion-computer fault (freeze, thaw, crash) is a signal to an agent process, and only
the launcher owns those processes (and can start a crashed one again), so ``uav-fault``
reaches it here, as it reaches the medium and the sitl on theirs: JSON lines over TCP, one
reply line per request, every reply has ``ok``::

    {"op": "ping"}      {"op": "status"}
    {"op": "freeze", "uav": 515}    {"op": "thaw", "uav": 515}
    {"op": "crash", "uav": 515, "restart_after_s": 10}
    {"op": "rc_mode", "uav": 515, "mode": "LOITER"}    # ArduCopter SITL runs: the tap sets the mode
    {"op": "note", "event": {"kind": "fault", "action": "cut", "uav": 515}}   # shown as an event line

Requests are served by a thread but carried out by the launcher's own loop (``serve``), so
no process is signalled from two threads and each fault is recorded on the scenario clock.
A state-changing request carries the run's swarm-key tag (``mavkit.control_auth``), as on
the medium's and the sitl's sockets: one that does not, or a replay, is refused and counted
(``status``'s ``control``).
"""
from __future__ import annotations

import json
import queue
import socketserver
import threading
from collections.abc import Callable
from typing import Any

from mavkit.control_auth import ControlGate

DEFAULT_CONTROL = ("127.0.0.1", 47901)
REPLY_TIMEOUT_S = 5.0

Handler = Callable[[dict[str, Any]], dict[str, Any]]


class _Pending:
    """One request waiting for the launcher's loop, and the reply it gets."""

    def __init__(self, req: Any) -> None:
        self.req = req
        self.reply: dict[str, Any] | None = None
        self.done = threading.Event()


class _LineHandler(socketserver.StreamRequestHandler):
    server: _Server

    def handle(self) -> None:
        for line in self.rfile:
            if not line.strip():
                continue
            try:
                req = json.loads(line)
            except json.JSONDecodeError as exc:
                reply: dict[str, Any] = {"ok": False, "error": f"not JSON: {exc}"}
            else:
                reply = self.server.control.submit(req)
            self.wfile.write(json.dumps(reply).encode() + b"\n")


class _Server(socketserver.ThreadingTCPServer):
    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, addr: tuple[str, int], control: LauncherControl) -> None:
        self.control = control
        super().__init__(addr, _LineHandler)


class LauncherControl:
    """The control server; ``serve(handler)`` from the launcher's loop carries requests out."""

    def __init__(self, host: str, port: int, accepted: dict[int, bytes] | None = None) -> None:
        self.gate = ControlGate(accepted)  # no key: every request passes (a keyless swarm on loopback)
        self._queue: queue.Queue[_Pending] = queue.Queue()
        self._server = _Server((host, port), self)
        self.address = self._server.server_address[:2]
        self._thread = threading.Thread(target=self._server.serve_forever, name="launcher-control", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        while not self._queue.empty():  # nobody will serve these any more
            p = self._queue.get_nowait()
            p.reply = {"ok": False, "error": "the launcher is stopping"}
            p.done.set()

    def submit(self, req: Any) -> dict[str, Any]:
        """From a connection's thread: queue the request and wait for the loop's reply."""
        if not isinstance(req, dict):
            return {"ok": False, "error": "a request is a JSON object with an 'op'"}
        refused = self.gate.refusal(req)
        if refused is not None:
            return {"ok": False, "error": f"refused: {refused} (sign with the run's swarm.key)"}
        p = _Pending(req)
        self._queue.put(p)
        if not p.done.wait(REPLY_TIMEOUT_S) or p.reply is None:
            return {"ok": False, "error": "the launcher did not answer in time"}
        return p.reply

    def serve(self, handler: Handler) -> None:
        """From the launcher's loop: carry out every queued request now."""
        while True:
            try:
                p = self._queue.get_nowait()
            except queue.Empty:
                return
            try:
                p.reply = handler(p.req)
            except (ValueError, KeyError, TypeError) as exc:
                p.reply = {"ok": False, "error": str(exc)}
            p.done.set()
