"""Event times of real-mode runs: each agent's GPS clock is converted with its own measured offset.

ArduCopter SITL's GPS time is its start time truncated to the second plus simulated time: it
lags the wall clock by 1-2.5 s, and two vehicles started on either side of a second boundary
disagree by about 1 s. An agent stamps its protocol events with its vehicle's GPS time; the
launcher must not take that for the wall clock, or a loss detected 2 s after a cut reads as
detected after 0.6 s (an early loss) and the detection bound checks nothing. The logs here are
written by the agent's own logger (agent.log), so ``ts`` is its wall clock as in a real run.
"""
from __future__ import annotations

import io
import time
from pathlib import Path

import structlog

from agent import log as agent_log
from agent.protocol.events import Event, EventKind
from launcher.real import parse_agent_log


def _write_log(path: Path, uav: int, gps_minus_wall_s: float, events: list[tuple[EventKind, dict]]) -> list[float]:
    """One agent's log: each event stamped with a GPS clock ``gps_minus_wall_s`` off the wall clock."""
    stream = io.StringIO()
    before = structlog.get_config()
    agent_log.configure("json", stream=stream)
    log = agent_log.get_logger(uav=uav)
    walls = []
    for kind, fields in events:
        wall = time.time()
        walls.append(wall)
        agent_log.log_event(log, Event(wall + gps_minus_wall_s, kind, uav, fields))
        log.info("vehicle_statustext", src="vehicle", text="not an event")  # lines without t are no clock sample
        time.sleep(0.01)
    structlog.configure(**before)
    path.write_text(stream.getvalue())
    return walls


def test_each_agents_events_convert_with_its_own_clock_offset(tmp_path: Path) -> None:
    t0 = time.time()
    lost = [(EventKind.SUSPECTED, {"subject": 2}), (EventKind.LOST, {"subject": 2, "via": "timeout"})]
    late = _write_log(tmp_path / "agent-1.log", 1, -1.04, lost)  # the firmware's lag, as measured
    later = _write_log(tmp_path / "agent-3.log", 3, -2.03, lost)  # started in the next second: 1 s more
    for path, walls, offset in ((tmp_path / "agent-1.log", late, -1.04), (tmp_path / "agent-3.log", later, -2.03)):
        events, measured = parse_agent_log(path, t0)
        assert measured is not None and abs(measured - offset) < 0.01
        assert [e["kind"] for e in events] == ["suspected", "lost"]
        for ev, wall in zip(events, walls, strict=True):
            assert abs(ev["t"] - (wall - t0)) < 0.01, (path.name, ev, wall - t0)
        assert "ts" not in events[0] and events[1]["subject"] == 2


def test_a_log_without_wall_clock_stamps_keeps_its_gps_times(tmp_path: Path) -> None:
    path = tmp_path / "agent-1.log"
    path.write_text('{"t": 1000.5, "kind": "lost", "uav": 1, "subject": 2, "src": "protocol"}\nnot json\n')
    events, measured = parse_agent_log(path, 1000.0)
    assert measured is None and events == [{"t": 0.5, "kind": "lost", "uav": 1, "subject": 2}]

