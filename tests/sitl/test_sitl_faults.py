"""Link faults through the control interface, the GCS failsafe, tlogs and the command line."""
from __future__ import annotations

import subprocess
import sys
import time

import pytest
from sitl_helpers import REPO, Client, mavlink, start_sitl

from sitl.cli import main

pytestmark = pytest.mark.integration


def airborne(sitl, sysid: int, alt: float = 10.0) -> Client:
    client = Client(f"tcp:127.0.0.1:{sitl.tcp_port(sitl.ids.index(sysid))}", sysid)
    sitl.clients.append(client)
    client.wait_heartbeat()
    assert client.set_mode("GUIDED") == mavlink.MAV_RESULT_ACCEPTED
    assert client.arm() == mavlink.MAV_RESULT_ACCEPTED
    assert client.takeoff(alt) == mavlink.MAV_RESULT_ACCEPTED
    assert client.wait_position(lambda m: m.relative_alt > (alt - 0.5) * 1000, 15) is not None
    return client


def test_cut_stops_telemetry_and_commands_restore_brings_them_back(tmp_path):
    sitl = start_sitl(tmp_path, count=2, ids=[21, 22])
    try:
        client = Client(f"tcp:127.0.0.1:{sitl.tcp_port(0)}", 21)
        sitl.clients.append(client)
        client.wait_heartbeat()
        reply = sitl.control({"op": "fault", "uav": 21, "cut": True})
        assert reply["ok"] and reply["faults"]["21"]["cut"] is True
        client.recv("HEARTBEAT", 0.2)  # whatever was already in flight
        assert client.recv(["HEARTBEAT", "GLOBAL_POSITION_INT"], 1.5) is None
        assert client.set_mode("GUIDED") is None  # the command never arrives, so no ACK
        assert sitl.vehicle_status(21)["mode"] == "STABILIZE"
        status = sitl.control({"op": "status"})["vehicles"]
        assert status[1]["faults"]["cut"] is False  # the other vehicle's link is untouched
        assert sitl.control({"op": "fault", "uav": 21, "restore": True})["faults"]["21"] == {
            "latency_s": 0.0, "loss": 0.0, "cut": False}
        assert client.wait_heartbeat(3) is not None
        assert client.set_mode("GUIDED") == mavlink.MAV_RESULT_ACCEPTED
    finally:
        sitl.stop()


def test_latency_and_loss(tmp_path):
    sitl = start_sitl(tmp_path, ids=[23])
    try:
        client = Client(f"tcp:127.0.0.1:{sitl.tcp_port()}", 23)
        sitl.clients.append(client)
        client.wait_heartbeat()
        assert sitl.control({"op": "fault", "uav": 23, "latency_s": 0.4})["ok"]
        client.recv("HEARTBEAT", 0.5)
        start = time.monotonic()
        assert client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HEARTBEAT) == 0
        assert time.monotonic() - start >= 0.8  # 0.4 s each way
        assert sitl.control({"op": "fault", "uav": 23, "latency_s": 0, "loss": 0.5})["ok"]
        client.recv("HEARTBEAT", 0.5)
        received = sum(client.recv("GLOBAL_POSITION_INT", 0.3) is not None for _ in range(1))
        before = sitl.vehicle_status(23)["dropped"]
        time.sleep(1.0)
        after = sitl.vehicle_status(23)
        assert after["dropped"] - before > 20 and after["tx_messages"] > 0 and received >= 0
    finally:
        sitl.stop()


def test_companion_failsafe_lands_after_timeout(tmp_path):
    """FS_GCS_ENABLE=5 (Land): the GCS named by MAV_GCS_SYSID goes silent, the vehicle lands and disarms."""
    sitl = start_sitl(tmp_path, ids=[31], params={"FS_GCS_ENABLE": 5, "FS_GCS_TIMEOUT": 3, "MAV_GCS_SYSID": 250})
    try:
        client = airborne(sitl, 31)
        client.heartbeat()  # the client is system 250: its HEARTBEATs feed the failsafe
        time.sleep(0.1)
        assert sitl.control({"op": "fault", "uav": 31, "cut": True})["ok"]
        assert sitl.vehicle_status(31)["mode"] == "GUIDED"
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and sitl.vehicle_status(31)["mode"] == "GUIDED":
            time.sleep(0.05)
        status = sitl.vehicle_status(31)
        assert status["mode"] == "LAND" and status["failsafe"]
        assert sitl.control({"op": "fault", "uav": 31, "restore": True})["ok"]
        assert client.recv("HEARTBEAT", 3, lambda m: m.custom_mode == 9) is not None  # LAND, seen by the client
        assert client.wait_armed(False, 10) is not None
    finally:
        sitl.stop()


def test_failsafe_rtl_via_param_set_and_silent_when_disabled(tmp_path):
    sitl = start_sitl(tmp_path, count=2, ids=[32, 33])
    try:
        a = airborne(sitl, 32)
        airborne(sitl, 33)  # FS_GCS_ENABLE stays 0 on this one
        assert a.param_set("FS_GCS_ENABLE", 1).param_value == 1
        assert a.param_set("FS_GCS_TIMEOUT", 2).param_value == 2
        time.sleep(0.4)  # 4 simulated seconds: commands are no HEARTBEAT, and 255 is not heard
        assert sitl.vehicle_status(32)["mode"] == "GUIDED"
        assert a.param_set("MAV_GCS_SYSID", 250).param_value == 250
        a.heartbeat()  # the first HEARTBEAT from MAV_GCS_SYSID arms the failsafe
        time.sleep(0.1)
        assert sitl.vehicle_status(32)["mode"] == "GUIDED"
        sitl.control({"op": "fault", "cut": True})  # every vehicle's link
        time.sleep(0.8)  # 8 simulated seconds
        assert sitl.vehicle_status(32)["mode"] == "RTL"
        assert sitl.vehicle_status(33)["mode"] == "GUIDED"
    finally:
        sitl.stop()


def test_tlog_is_readable_by_mavlogdump(tmp_path):
    tlogs = tmp_path / "tlogs"
    sitl = start_sitl(tmp_path, count=2, ids=[41, 42], extra=["--tlog-dir", str(tlogs)])
    client = Client(f"tcp:127.0.0.1:{sitl.tcp_port()}", 41)
    sitl.clients.append(client)
    client.wait_heartbeat()
    assert client.set_mode("GUIDED") == mavlink.MAV_RESULT_ACCEPTED
    assert client.recv("HEARTBEAT", 3, lambda m: m.custom_mode == 4) is not None
    assert sitl.stop() == 0
    path = tlogs / "vehicle-41.tlog"
    assert path.exists() and (tlogs / "vehicle-42.tlog").exists()
    dump = subprocess.run([sys.executable, str(REPO / ".venv/bin/mavlogdump.py"), "--types",
                           "HEARTBEAT,COMMAND_LONG,COMMAND_ACK", str(path)],
                          capture_output=True, text=True, timeout=60)
    assert dump.returncode == 0, dump.stderr
    assert "HEARTBEAT" in dump.stdout and "custom_mode : 4" in dump.stdout
    assert "COMMAND_LONG" in dump.stdout  # what the client sent is logged too
    assert "COMMAND_ACK" in dump.stdout


@pytest.mark.parametrize("argv, words", [
    (["--ids", "300"], "1..255"),
    (["--count", "2", "--ids", "1,2,3"], "do not agree"),
    (["--homes", "0,0;x,y"], "--homes"),
    (["--origin", "1,2"], "--origin"),
    (["--param", "NOPE=1"], "NAME=VALUE"),
    (["--control", "nowhere"], "--control"),
    (["--base-port", "65530", "--count", "3"], "65535"),
    (["--rate", "0"], "--rate"),
])
def test_bad_arguments_exit_2_with_a_message(argv, words, capsys):
    assert main(argv) == 2
    assert words in capsys.readouterr().err


def test_port_in_use_exits_2(tmp_path):
    sitl = start_sitl(tmp_path, ids=[51])
    try:
        proc = subprocess.run([sys.executable, "-m", "sitl", "--base-port", str(sitl.tcp_port()), "--control", "off"],
                              cwd=REPO, capture_output=True, text=True, timeout=20)
        assert proc.returncode == 2 and "cannot open" in proc.stderr
    finally:
        sitl.stop()
