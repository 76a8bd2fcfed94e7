"""Full GUIDED flights by a pymavlink client over TCP and over UDP."""
from __future__ import annotations

import pytest
from sitl_helpers import MODES, Client, ground_distance_m, mavlink, mavutil, start_sitl

from mavkit.geo import Origin

pytestmark = pytest.mark.integration


@pytest.fixture
def sitl(tmp_path):
    server = start_sitl(tmp_path, count=2, ids=[14, 15])
    yield server
    server.stop()


def fly_mission(client: Client, home: tuple[float, float]) -> None:
    """Heartbeat, GUIDED, arm, take off to 60 m, fly 60 m north-east, RTL, land, disarm."""
    hb = client.wait_heartbeat()
    assert hb.type == mavlink.MAV_TYPE_QUADROTOR and hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert client.recv("GPS_RAW_INT", 5, lambda m: m.fix_type >= 3) is not None
    assert client.set_mode("GUIDED") == mavlink.MAV_RESULT_ACCEPTED
    assert client.recv("HEARTBEAT", 3, lambda m: m.custom_mode == 4) is not None
    assert client.arm() == mavlink.MAV_RESULT_ACCEPTED
    assert client.wait_armed(True, 3) is not None
    assert client.takeoff(60) == mavlink.MAV_RESULT_ACCEPTED
    assert client.wait_position(lambda m: m.relative_alt > 59_500, 20) is not None

    origin = Origin()
    lat, lon, _ = origin.to_global(home[0] + 42.0, home[1] + 42.0, 0.0)
    client.goto_global(lat, lon, 60)
    there = client.wait_position(lambda m: ground_distance_m(m.lat / 1e7, m.lon / 1e7, lat, lon) < 1.0, 20)
    assert there is not None, "never reached the point"
    assert abs(there.relative_alt - 60_000) < 1_000

    assert client.command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH) == mavlink.MAV_RESULT_ACCEPTED
    assert client.wait_armed(False, 40) is not None, "RTL did not land and disarm"
    final = client.position()
    home_lat, home_lon, _ = origin.to_global(*home, 0.0)
    assert ground_distance_m(final.lat / 1e7, final.lon / 1e7, home_lat, home_lon) < 1.0
    assert final.relative_alt == 0


def test_flight_over_tcp(sitl):
    client = Client(f"tcp:127.0.0.1:{sitl.tcp_port(1)}", 15)
    sitl.clients.append(client)
    fly_mission(client, home=(10.0, 0.0))


def test_flight_over_udp(sitl):
    client = Client(f"udpin:127.0.0.1:{sitl.udp_port(0)}", 14)
    sitl.clients.append(client)
    fly_mission(client, home=(0.0, 0.0))
    status = sitl.vehicle_status(14)
    assert status["client_connected"] and status["mode"] == "RTL" and not status["armed"]


def test_vehicles_are_independent(sitl):
    """Flying one vehicle leaves the other on the ground with its own system ID."""
    a = Client(f"tcp:127.0.0.1:{sitl.tcp_port(0)}", 14)
    b = Client(f"tcp:127.0.0.1:{sitl.tcp_port(1)}", 15)
    sitl.clients += [a, b]
    a.wait_heartbeat()
    b.wait_heartbeat()
    assert a.set_mode("GUIDED") == mavlink.MAV_RESULT_ACCEPTED
    assert a.arm() == mavlink.MAV_RESULT_ACCEPTED
    assert a.takeoff(10) == mavlink.MAV_RESULT_ACCEPTED
    assert a.wait_position(lambda m: m.relative_alt > 9_000, 15) is not None
    other = b.position()
    assert other.relative_alt == 0 and other.get_srcSystem() == 15
    assert sitl.vehicle_status(15)["mode"] == "STABILIZE"
    # the row of homes, 10 m apart along x (east)
    assert sitl.vehicle_status(15)["local"]["x"] == pytest.approx(10.0)

def test_mode_numbers_match_pymavlink_arducopter_table():
    for name, number in MODES.items():
        assert mavutil.mode_mapping_acm[number] == name
