"""ArduCopter behaviours a client depends on, checked over a real TCP link."""
from __future__ import annotations

import socket
import time

import pytest
from sitl_helpers import Client, mavlink, start_sitl

pytestmark = pytest.mark.integration


@pytest.fixture
def sitl(tmp_path):
    server = start_sitl(tmp_path, count=1, ids=[7])
    yield server
    server.stop()


@pytest.fixture
def client(sitl):
    c = Client(f"tcp:127.0.0.1:{sitl.tcp_port()}", 7)
    sitl.clients.append(c)
    c.wait_heartbeat()
    return c


def test_not_ready_until_boot_delay(tmp_path):
    """GPS fix, EKF flags and arming all wait for the boot delay, like ArduCopter waiting for its EKF."""
    sitl = start_sitl(tmp_path, ids=[3], speedup=1.0, boot_delay=2.5)
    try:
        c = Client(f"tcp:127.0.0.1:{sitl.tcp_port()}", 3)
        sitl.clients.append(c)
        c.wait_heartbeat()
        gps = c.recv("GPS_RAW_INT")
        ekf = c.recv("EKF_STATUS_REPORT")
        assert gps.fix_type < mavlink.GPS_FIX_TYPE_2D_FIX and gps.time_usec == 0
        assert not ekf.flags & mavlink.EKF_POS_HORIZ_ABS and not ekf.flags & mavlink.EKF_PRED_POS_HORIZ_ABS
        assert c.set_mode("GUIDED") == mavlink.MAV_RESULT_ACCEPTED  # disarmed: any mode may be entered
        assert c.arm() == mavlink.MAV_RESULT_FAILED
        assert c.recv("STATUSTEXT", 2, lambda m: m.text.startswith("PreArm")) or any(
            t.startswith("PreArm") for t in c.texts)
        assert c.recv("GPS_RAW_INT", 5, lambda m: m.fix_type == 3) is not None
        ekf = c.recv("EKF_STATUS_REPORT", 3)
        assert ekf.flags & mavlink.EKF_POS_HORIZ_ABS and ekf.flags & mavlink.EKF_PRED_POS_HORIZ_ABS
        before = c.recv("SYSTEM_TIME").time_unix_usec
        assert abs(before / 1e6 - time.time()) < 2.0  # GPS time is the UTC wall clock
        assert c.arm() == mavlink.MAV_RESULT_ACCEPTED
        assert c.recv("SYSTEM_TIME").time_unix_usec > before
    finally:
        sitl.stop()


def test_arming_and_takeoff_rules(client):
    for mode in ("LAND", "BRAKE"):
        assert client.set_mode(mode) == mavlink.MAV_RESULT_ACCEPTED
        assert client.arm() == mavlink.MAV_RESULT_FAILED
    assert client.set_mode("STABILIZE") == mavlink.MAV_RESULT_ACCEPTED
    assert client.takeoff(10) == mavlink.MAV_RESULT_FAILED  # disarmed
    assert client.arm() == mavlink.MAV_RESULT_ACCEPTED
    assert client.takeoff(10) == mavlink.MAV_RESULT_FAILED  # armed, but not GUIDED
    assert client.set_mode("GUIDED") == mavlink.MAV_RESULT_ACCEPTED
    assert client.takeoff(10) == mavlink.MAV_RESULT_ACCEPTED
    assert client.wait_position(lambda m: m.relative_alt > 9_500, 10) is not None
    assert client.takeoff(20) == mavlink.MAV_RESULT_FAILED  # already flying


def test_targets_ignored_unless_guided_and_armed(sitl, client):
    client.goto_global(1.2970, 103.7770, 20)
    assert client.set_mode("GUIDED") == mavlink.MAV_RESULT_ACCEPTED
    client.goto_global(1.2970, 103.7770, 20)
    time.sleep(0.5)
    status = sitl.vehicle_status(7)
    assert status["local"] == {"x": 0.0, "y": 0.0, "z": 0.0} and not status["armed"]


def test_velocity_and_local_targets(sitl, client):
    assert client.set_mode("GUIDED") == mavlink.MAV_RESULT_ACCEPTED
    assert client.arm() == mavlink.MAV_RESULT_ACCEPTED
    assert client.takeoff(10) == mavlink.MAV_RESULT_ACCEPTED
    assert client.wait_position(lambda m: m.relative_alt > 9_800, 10) is not None
    # local NED position relative to home: 30 m north, 20 m east, 15 m up
    client.conn.mav.set_position_target_local_ned_send(
        0, 7, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b110111111000, 30, 20, -15, 0, 0, 0, 0, 0, 0, 0, 0)
    local = client.recv("LOCAL_POSITION_NED", 15,
                        lambda m: abs(m.x - 30) < 0.5 and abs(m.y - 20) < 0.5 and abs(m.z + 15) < 0.5)
    assert local is not None
    # velocity only: 3 m/s east
    client.conn.mav.set_position_target_global_int_send(
        0, 7, 1, mavlink.MAV_FRAME_GLOBAL_INT, 0b110111000111, 0, 0, 0, 0, 3, 0, 0, 0, 0, 0, 0)
    moving = client.recv("GLOBAL_POSITION_INT", 5, lambda m: abs(m.vy - 300) < 20 and abs(m.vx) < 20)
    assert moving is not None and abs(moving.vz) < 20


def test_params_list_read_set(client):
    client.conn.mav.param_request_list_send(7, 1)
    seen = {}
    while (m := client.recv("PARAM_VALUE", 2)) is not None:
        seen[m.param_id] = m
        if len(seen) == m.param_count:
            break
    for name in ("WPNAV_SPEED", "RTL_ALT", "FS_GCS_ENABLE", "FS_GCS_TIMEOUT", "SYSID_THISMAV"):
        assert name in seen
    assert seen["SYSID_THISMAV"].param_value == 7
    assert seen["RTL_ALT"].param_value == 1500
    reply = client.param_set("RTL_ALT", 3000)
    assert reply is not None and reply.param_value == 3000
    client.conn.mav.param_request_read_send(7, 1, b"RTL_ALT", -1)
    assert client.recv("PARAM_VALUE", 2, lambda m: m.param_id == "RTL_ALT").param_value == 3000


def test_unknown_command_is_unsupported(client):
    assert client.command(mavlink.MAV_CMD_DO_DIGICAM_CONTROL, 1) == mavlink.MAV_RESULT_UNSUPPORTED
    assert client.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 12345) == mavlink.MAV_RESULT_FAILED  # no such mode


def test_message_rates_follow_requests(client):
    def count(msg_type: str, seconds: float) -> int:
        n, end = 0, time.monotonic() + seconds
        while time.monotonic() < end:
            if client.recv(msg_type, end - time.monotonic()) is not None:
                n += 1
        return n

    attitude = mavlink.MAVLINK_MSG_ID_ATTITUDE
    assert client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, -1) == mavlink.MAV_RESULT_ACCEPTED
    client.recv("ATTITUDE", 0.3)  # drain what was already on the way
    assert count("ATTITUDE", 0.5) == 0
    # 2 Hz of simulated time at speed-up 10 is 20 per wall second
    assert client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, 500_000) == mavlink.MAV_RESULT_ACCEPTED
    assert count("ATTITUDE", 1.0) >= 10
    client.conn.mav.request_data_stream_send(7, 1, mavlink.MAV_DATA_STREAM_POSITION, 0, 0)
    client.recv("GLOBAL_POSITION_INT", 0.3)
    assert count("GLOBAL_POSITION_INT", 0.5) == 0
    client.conn.mav.request_data_stream_send(7, 1, mavlink.MAV_DATA_STREAM_POSITION, 1, 1)
    assert client.recv("GLOBAL_POSITION_INT", 2) is not None
    assert client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION) == 0
    assert client.recv("HOME_POSITION", 2) is not None
    assert client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 9999) == mavlink.MAV_RESULT_FAILED


def test_garbled_bytes_are_counted_and_harmless(sitl, client):
    with socket.create_connection(("127.0.0.1", sitl.tcp_port())) as raw:
        raw.sendall(b"\x00garbage\xff" * 50 + b"\xfd\x09\x00\x00\x00" + bytes(range(40)))
        raw.sendall(bytes(200))
        time.sleep(0.3)
    assert sitl.vehicle_status(7)["garbled_bytes"] >= 500
    assert client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HEARTBEAT) == 0
    assert sitl.proc.poll() is None


def test_control_rejects_bad_requests(sitl):
    assert sitl.control({"op": "fault", "uav": 99, "cut": True}) == {"ok": False, "error": "no vehicle with system ID 99"}
    assert not sitl.control({"op": "fault", "uav": 7, "loss": 2})["ok"]
    assert not sitl.control({"op": "nope"})["ok"]
    assert not sitl.control({"op": "fault", "uav": 7, "cut": "yes"})["ok"]
    with socket.create_connection(("127.0.0.1", sitl.control_port)) as raw:
        raw.sendall(b"{not json\n")
        assert b'"ok": false' in raw.recv(4096)
    assert sitl.control({"op": "status"})["vehicles"][0]["faults"] == {"latency_s": 0.0, "loss": 0.0, "cut": False}


def _self_connected_socket() -> socket.socket:
    """A TCP socket connected to itself, as a poll of a port nobody listens on can end up."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.connect(s.getsockname())
    return s


def test_a_control_request_that_reaches_itself_is_refused_not_answered(monkeypatch):
    import sitl.control as control

    monkeypatch.setattr(control.socket, "create_connection", lambda *a, **k: _self_connected_socket())
    with pytest.raises(ConnectionRefusedError, match="reached itself"):
        control.request_sync("127.0.0.1", 1, {"op": "ping"})
