"""Command-line parsing into a server configuration: ports, IDs, homes, scenario files."""
from __future__ import annotations

import json

import pytest

from sitl.cli import UsageError, build_parser, config_from_args


def config(*argv: str):
    return config_from_args(build_parser().parse_args(list(argv)))


def test_defaults_follow_the_port_scheme():
    cfg = config("--count", "3")
    assert [v.sysid for v in cfg.vehicles] == [1, 2, 3]
    assert [v.home for v in cfg.vehicles] == [(0.0, 0.0), (10.0, 0.0), (20.0, 0.0)]
    assert [cfg.tcp_port(i) for i in range(3)] == [5760, 5770, 5780]
    assert cfg.udp_out(2) == ("127.0.0.1", 14570)
    assert cfg.control == ("127.0.0.1", 5750) and cfg.vehicles[0].boot_delay_s == 3.0


def test_ids_homes_params_and_shifted_ports():
    cfg = config("--ids", "14,15", "--homes", "1,2;3,4", "--base-port", "6000", "--out-host", "127.0.0.2",
                 "--param", "fs_gcs_enable=5", "--no-udp", "--control", "off")
    assert [(v.sysid, v.home) for v in cfg.vehicles] == [(14, (1.0, 2.0)), (15, (3.0, 4.0))]
    assert cfg.tcp_port(1) == 6010 and cfg.udp_out(0) is None and cfg.control is None
    assert cfg.vehicles[1].params == {"FS_GCS_ENABLE": 5.0}


def test_scenario_file_gives_origin_ids_and_homes(tmp_path):
    path = tmp_path / "scenario.json"
    path.write_text(json.dumps({"origin": [47.4, 8.5, 400], "vehicles": [{"id": 7, "home": [5, -5]}]}))
    cfg = config("--scenario", str(path))
    assert cfg.origin.lat == 47.4 and cfg.vehicles[0].origin.alt == 400
    assert [(v.sysid, v.home) for v in cfg.vehicles] == [(7, (5.0, -5.0))]
    path.write_text("{broken")
    with pytest.raises(UsageError, match="--scenario"):
        config("--scenario", str(path))


def test_arducopter_habits_are_options():
    plain = config("--count", "2").vehicles[0]
    assert plain.zero_position_before_fix and not plain.heartbeat_on_mode_change
    assert not (plain.boot_banner or plain.timesync or plain.unsolicited_params or plain.gps_whole_second)
    assert plain.ready_s == 3.0
    like = config("--count", "2", "--arducopter-like", "--gps-offset", "0.2,0.9").vehicles
    assert all(v.heartbeat_on_mode_change and v.boot_banner and v.timesync and v.unsolicited_params and v.gps_whole_second for v in like)
    assert [v.ready_s for v in like] == [40.0, 40.0] and [v.gps_offset_s for v in like] == [0.2, 0.9]
    off = config("--mode-heartbeat", "--position-before-fix", "--ready-after-s", "12", "--gps-offset", "-1.5")
    v = off.vehicles[0]
    assert v.heartbeat_on_mode_change and not v.zero_position_before_fix and v.ready_s == 12.0
    assert v.gps_offset_s == -1.5
    with pytest.raises(UsageError, match="--gps-offset"):
        config("--count", "3", "--gps-offset", "1,2")


def test_scenario_toml_gives_origin_homes_and_the_launchers_system_ids(tmp_path):
    """`uav-sitl --scenario configs/x.toml` used to want JSON; every other scenario is TOML."""
    path = tmp_path / "six.toml"
    path.write_text('[origin]\nlat = 47.4\nlon = 8.5\n\n'
                    '[[uavs]]\nid = 514\nhome = [0, -10]\n\n[[uavs]]\nid = 515\nhome = [20, -10]\n')
    cfg = config("--scenario", str(path))
    assert cfg.origin.lat == 47.4 and cfg.origin.lon == 8.5
    assert [(v.sysid, v.home) for v in cfg.vehicles] == [(1, (0.0, -10.0)), (2, (20.0, -10.0))]  # as launcher.medium.sysid_map
    path.write_text("[[uavs]]\nid = 7\n")
    with pytest.raises(UsageError, match=r"--scenario .*uavs\.0\.home"):
        config("--scenario", str(path))
    path.write_text("uavs = [")
    with pytest.raises(UsageError, match="not valid TOML"):
        config("--scenario", str(path))


def test_the_repositorys_scenarios_load_in_the_sitl():
    from pathlib import Path

    cfg = config("--scenario", str(Path(__file__).resolve().parents[2] / "configs" / "experiment-6uav.toml"))
    assert [v.sysid for v in cfg.vehicles] == [1, 2, 3, 4, 5, 6]


def test_gcs_sends_every_vehicles_stream_to_one_port():
    cfg = config("--count", "3", "--gcs", "127.0.0.1:14551")
    assert [cfg.udp_out(i) for i in range(3)] == [("127.0.0.1", 14551)] * 3
    for bad in ("14550", "127.0.0.1:0", "127.0.0.1:x"):
        with pytest.raises(UsageError, match="--gcs"):
            config("--gcs", bad)
    with pytest.raises(UsageError, match="--no-udp"):
        config("--gcs", "127.0.0.1:14550", "--no-udp")


def test_help_shows_defaults_and_no_raw_markup(capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "``" not in text and "`" not in text
    for default in ("(default 127.0.0.1)", "(default 5760)", "(default 14550)", "(default 127.0.0.1:5750)", "(default 50)"):
        assert default in text


def test_sys_status_says_the_fence_is_healthy():
    """MAVProxy said "fence breach" at connect: SYS_STATUS had no geofence health bit."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from sitl.vehicle import Vehicle, VehicleConfig

    m = Vehicle(VehicleConfig(1, (0.0, 0.0)), lambda t: int(t * 1e6)).msg_sys_status()
    assert m.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_GEOFENCE
    assert not m.onboard_control_sensors_present & mavlink.MAV_SYS_STATUS_GEOFENCE  # no fence is claimed either


def test_a_scenario_with_a_qgc_plan_flies_from_the_plans_home():
    """No [origin] in configs/plan-4uav.toml: the agents take the plan's planned home, and so must the sitl."""
    from pathlib import Path

    cfg = config("--scenario", str(Path(__file__).resolve().parents[2] / "configs" / "plan-4uav.toml"))
    assert (cfg.origin.lat, cfg.origin.lon, cfg.origin.alt) == (47.397742, 8.545594, 488.0)
    assert [v.home for v in cfg.vehicles] == [pytest.approx((x, -30.0), abs=0.01) for x in (-60, -20, 20, 60)]


def test_a_gcs_on_another_host_is_reached_from_a_socket_that_can_reach_it():
    """A UDP socket bound to 127.0.0.1 cannot send to another host; a loopback GCS keeps the loopback bind."""
    assert config("--gcs", "127.0.0.1:14550").udp_bind() == "127.0.0.1"
    assert config("--gcs", "192.0.2.7:14550").udp_bind() == "0.0.0.0"
    assert config("--gcs", "192.0.2.7:14550", "--bind", "10.0.0.2").udp_bind() == "10.0.0.2"
    assert config("--count", "2").udp_bind() == "127.0.0.1"


def test_a_scenario_with_mission_planner_waypoints_flies_from_its_home_line(tmp_path):
    (tmp_path / "a.waypoints").write_text("QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t47.39\t8.54\t488\t1\n"
                                          "1\t0\t3\t16\t0\t0\t0\t0\t47.391\t8.54\t30\t1\n")
    (tmp_path / "m.toml").write_text('[plan]\nfile = "a.waypoints"\n\n[[uavs]]\nid = 1\nhome = [0, 0]\n')
    cfg = config("--scenario", str(tmp_path / "m.toml"))
    assert (cfg.origin.lat, cfg.origin.lon, cfg.origin.alt) == (47.39, 8.54, 488.0)
