"""A flight by an independently written client: MAVSDK (its C++ core, not pymavlink).

MAVSDK knows ArduCopter by HEARTBEAT autopilot type and speaks its dialect of the
protocol: GUIDED shows as OFFBOARD, takeoff switches to GUIDED by itself, and
``goto_location`` sends the position target the way it does to real ArduPilot.
"""
from __future__ import annotations

import asyncio

import pytest
from sitl_helpers import ground_distance_m, start_sitl

mavsdk = pytest.importorskip("mavsdk.asyncio")
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode  # noqa: E402

pytestmark = pytest.mark.integration


async def first(stream, cond=lambda _: True, timeout: float = 15.0):
    """The first item of an async stream satisfying ``cond``."""

    async def scan():
        async for item in stream:
            if cond(item):
                return item

    return await asyncio.wait_for(scan(), timeout)


async def test_mavsdk_connects_arms_takes_off_and_flies_to_a_point(tmp_path):
    sitl = start_sitl(tmp_path, ids=[9])
    try:
        config = mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION)
        async with mavsdk.Mavsdk(config) as drone:
            await drone.add_any_connection(f"tcpout://127.0.0.1:{sitl.tcp_port()}")
            system = await drone.first_autopilot(timeout_s=10.0)
            assert system is not None and await system.get_system_id() == 9
            telemetry, action = TelemetryAsync(system), ActionAsync(system)
            await telemetry.set_rate_position(5.0)
            start = await first(telemetry.subscribe_position())
            assert start.latitude_deg == pytest.approx(1.2966) and start.relative_altitude_m == 0.0
            await first(telemetry.subscribe_health(), lambda h: h.is_armable and h.is_global_position_ok)

            await action.set_takeoff_altitude(20.0)
            await action.arm()
            await action.takeoff()
            assert await first(telemetry.subscribe_flight_mode()) == FlightMode.OFFBOARD  # ArduCopter GUIDED
            up = await first(telemetry.subscribe_position(), lambda p: p.relative_altitude_m > 19.5)

            lat, lon = up.latitude_deg + 0.0004, up.longitude_deg - 0.0002
            await action.goto_location(lat, lon, up.absolute_altitude_m, 0.0)
            there = await first(telemetry.subscribe_position(),
                                lambda p: ground_distance_m(p.latitude_deg, p.longitude_deg, lat, lon) < 1.0)
            assert there.relative_altitude_m == pytest.approx(up.relative_altitude_m, abs=1.0)
        status = sitl.vehicle_status(9)
        assert status["armed"] and status["mode"] == "GUIDED" and status["garbled_bytes"] == 0
    finally:
        sitl.stop()
