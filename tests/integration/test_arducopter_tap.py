"""The ArduCopter backend's own links, without the firmware: the tap's mode switch and the
pilots' transmitters.

The tap (launcher.ardupilot.VehicleTap) is pointed at a uav-sitl vehicle's TCP port, which
speaks the same MAVLink: ``set_mode`` must send a DO_SET_MODE the vehicle carries out, wait
for its COMMAND_ACK and its HEARTBEAT with the new mode, and name a refusal. The transmitters
must send the firmware's RC input frame (8 little-endian PWM values), the throttle down for
arming and at mid once a pilot's switch is coming.
"""
from __future__ import annotations

import socket
import struct
import subprocess
import sys
from pathlib import Path

import pytest

from launcher.ardupilot import STICKS_PWM, Transmitters, VehicleTap
from mavkit.geo import Origin
from mavkit.modes import CopterMode
from sitl.control import request_sync
from tests.conftest import free_udp_port
from tests.integration.swarmkit import free_port_block, poll

pytestmark = [pytest.mark.integration]
BIN = Path(sys.executable).parent


def test_the_taps_mode_switch_is_carried_out_and_a_refusal_is_named(tmp_path: Path) -> None:
    base, control = free_port_block(1), free_udp_port()
    sitl = subprocess.Popen([str(BIN / "uav-sitl"), "--count", "1", "--ids", "7", "--homes", "0,0",
                             "--origin", "1.2966,103.7764,0", "--boot-delay", "0.5", "--base-port", str(base),
                             "--no-udp", "--control", f"127.0.0.1:{control}", "--mode-heartbeat"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    tap = VehicleTap(7, base, Origin(1.2966, 103.7764, 0.0), tmp_path / "vehicle-7.tlog")
    try:
        tap.start()
        poll(lambda: tap.snapshot().heard_at is not None, 30, "the tap hears the vehicle", [sitl])
        assert tap.set_mode(CopterMode.LOITER) is None
        st = request_sync("127.0.0.1", control, {"op": "status"})
        assert [v["mode"] for v in st["vehicles"]] == ["LOITER"] and tap.snapshot().mode == CopterMode.LOITER
        error = tap.set_mode(CopterMode.FLIP)  # a mode uav-sitl does not fly
        assert error is not None and "vehicle 7: FLIP" in error, error
        assert request_sync("127.0.0.1", control, {"op": "status"})["vehicles"][0]["mode"] == "LOITER"
    finally:
        tap.stop()
        sitl.terminate()
        sitl.wait(10)


def test_the_transmitters_arm_with_the_throttle_down_and_centre_it_for_a_switch() -> None:
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
        s.settimeout(5.0)
    sticks = Transmitters([s.getsockname()[1] for s in socks])
    sticks.start()
    try:
        for s in socks:  # ArduCopter 4.8 arms only with the throttle at the bottom; the mode channel as booted
            assert struct.unpack("<8H", s.recv(64)) == STICKS_PWM and STICKS_PWM[2] == 1000 and STICKS_PWM[4] == 1000
        sticks.centre_throttle(1)  # sent at once, then every frame: the last of three is the new one
        assert [struct.unpack("<8H", socks[1].recv(64)) for _ in range(3)][-1] == (1500, 1500, 1500, 1500, 1000, 1000, 1000, 1000)
        assert all(struct.unpack("<8H", socks[0].recv(64))[2] == 1000 for _ in range(3))  # the other pilot's stays down
    finally:
        sticks.stop()
        for s in socks:
            s.close()

