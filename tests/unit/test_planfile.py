"""Missions planned in a ground station: targets in lat/lon, and QGroundControl .plan files.

The plan below is written by hand the way QGroundControl 4.x saves one (Plan > Save): a
take-off, four waypoints, a loiter-turns item, a return-to-launch, and an exclusion circle.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from agent.missionfile import read_mission_file
from agent.protocol.mission import MissionFileError, parse_mission
from launcher.cli import run_virtual
from launcher.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]
HOME = (47.397742, 8.545594)
M_PER_DEG_LAT = 6_378_137.0 * math.pi / 180  # the mission frame's flat earth (mavkit.geo)


def north_east(n_m: float, e_m: float) -> list[float]:
    """The point n_m north and e_m east of HOME, in degrees."""
    return [HOME[0] + n_m / M_PER_DEG_LAT, HOME[1] + e_m / (M_PER_DEG_LAT * math.cos(math.radians(HOME[0])))]


def item(n: int, command: int, lat: float = 0.0, lon: float = 0.0, p3: float = 0.0, frame: int = 3) -> dict:
    return {"AMSLAltAboveTerrain": None, "Altitude": 30, "AltitudeMode": 1, "autoContinue": True, "command": command,
            "doJumpId": n, "frame": frame, "params": [0, 0, p3, None, lat, lon, 30], "type": "SimpleItem"}


def qgc_plan(items: list[dict] | None = None, circles: list | None = None, polygons: list | None = None) -> dict:
    return {
        "fileType": "Plan",
        "geoFence": {"circles": circles if circles is not None else [
            {"circle": {"center": north_east(-40, 60), "radius": 15}, "inclusion": False, "version": 1}],
            "polygons": polygons or [], "version": 2},
        "groundStation": "QGroundControl",
        "mission": {
            "cruiseSpeed": 15, "firmwareType": 3, "globalPlanAltitudeMode": 1, "hoverSpeed": 5,
            "items": items if items is not None else [
                item(1, 22, *HOME),                          # take-off: the swarm's own
                item(2, 16, *north_east(100, 0)),            # waypoints: hover targets
                item(3, 16, *north_east(0, 80)),
                item(4, 16, *north_east(-50, -50)),
                item(5, 16, *north_east(-50, 50)),
                item(6, 18, *north_east(60, 60), p3=-25),    # loiter turns, radius 25 m (negative: counter-clockwise)
                {"autoContinue": True, "command": 20, "doJumpId": 7, "frame": 2, "params": [0, 0, 0, 0, 0, 0, 0],
                 "type": "SimpleItem"},                       # RTL: the swarm's own
            ],
            "plannedHomePosition": [HOME[0], HOME[1], 488], "vehicleType": 2, "version": 2},
        "rallyPoints": {"points": [], "version": 2},
        "version": 1,
    }


UAVS = """
[[uavs]]
id = 514
home = [-20, -60]
target = 2

[[uavs]]
id = 515
home = [20, -60]
target = 4
"""


def scenario(tmp_path: Path, plan: dict | None = None, table: str = "", name: str = "area.plan") -> Path:
    (tmp_path / name).write_text(json.dumps(plan or qgc_plan(), indent=4))
    path = tmp_path / "mission.toml"
    path.write_text(f'[plan]\nfile = "{name}"\n{table}\n{UAVS}')
    return path


def test_a_qgc_plan_becomes_targets_with_priorities_from_the_side_table(tmp_path: Path) -> None:
    mf = read_mission_file(scenario(tmp_path, table="priorities = { 2 = 1, 6 = 2 }\npatrol = [[4, 5]]"))
    t = {x.id: x for x in mf.targets}
    assert sorted(t) == [2, 3, 4, 6]  # QGC's item numbers; take-off and RTL left out; 5 is in 4's patrol
    assert (t[2].priority, t[3].priority, t[4].priority, t[6].priority) == (1, 3, 3, 2)
    assert [t[i].mode.value for i in (2, 3, 4, 6)] == ["hover", "hover", "patrol", "orbit"]
    assert t[2].points[0] == pytest.approx((0.0, 100.0), abs=0.01)
    assert t[3].points[0] == pytest.approx((80.0, 0.0), abs=0.01)
    assert [tuple(p) for p in t[4].points] == [pytest.approx((-50.0, -50.0), abs=0.01), pytest.approx((50.0, -50.0), abs=0.01)]
    assert t[6].points[0] == pytest.approx((60.0, 60.0), abs=0.01) and t[6].radius_m == 25.0
    assert (mf.origin.lat, mf.origin.lon, mf.origin.alt) == (HOME[0], HOME[1], 488.0)  # the plan's home
    (ob,) = mf.obstacles
    assert ob.center == pytest.approx((60.0, -40.0), abs=0.01) and ob.radius_m == 15


def test_an_origin_in_the_toml_wins_over_the_plans_home(tmp_path: Path) -> None:
    path = scenario(tmp_path)
    path.write_text(f"[origin]\nlat = {HOME[0]}\nlon = {north_east(0, 10)[1]}\n\n" + path.read_text())
    t = {x.id: x for x in read_mission_file(path).targets}
    assert t[2].points[0] == pytest.approx((-10.0, 100.0), abs=0.01)


@pytest.mark.parametrize("plan, table, fragment", [
    (qgc_plan(items=[item(1, 16, *north_east(10, 0)), {"type": "ComplexItem", "complexItemType": "survey", "doJumpId": 2}]),
     "", "mission item 2: a 'survey' item cannot be mapped"),
    (qgc_plan(items=[item(1, 16, *north_east(10, 0)), item(2, 177)]), "", "mission item 2: command 177 cannot be a target"),
    (qgc_plan(items=[item(1, 16, *north_east(10, 0)), item(2, 18, *north_east(0, 10))]), "", "radius 0"),
    (qgc_plan(items=[item(1, 16)]), "", "mission item 1: has no position"),
    (qgc_plan(items=[item(1, 22)]), "", "no waypoint or loiter item"),
    (qgc_plan(polygons=[{"inclusion": True, "polygon": [north_east(0, 0), north_east(9, 0), north_east(0, 9)], "version": 1}]),
     "", "polygons cannot be mapped"),
    (qgc_plan(circles=[{"circle": {"center": north_east(0, 0), "radius": 300}, "inclusion": True, "version": 1}]),
     "", "inclusion circle cannot be mapped"),
    (qgc_plan(), "priorities = { 9 = 1 }", "plan.priorities names item 9"),
    (qgc_plan(), "patrol = [[2, 6]]", "item 6 is no waypoint"),
    (qgc_plan(), "prio = 1", "field 'plan.prio'"),
    ({"fileType": "GeoFence"}, "", "not a QGroundControl plan"),
])
def test_what_cannot_be_mapped_is_an_error_naming_it(tmp_path: Path, plan: dict, table: str, fragment: str) -> None:
    with pytest.raises(MissionFileError, match=fragment):
        read_mission_file(scenario(tmp_path, plan, table))


def test_the_plan_file_is_found_beside_the_toml_or_named_when_missing(tmp_path: Path) -> None:
    path = scenario(tmp_path)
    path.write_text(path.read_text().replace("area.plan", "missing.plan"))
    with pytest.raises(MissionFileError, match=r"field 'plan.file': .*missing.plan: file not found"):
        read_mission_file(path)
    path.write_text(path.read_text().replace("missing.plan", "../area.plan"))
    with pytest.raises(MissionFileError, match="leaves the directory"):
        read_mission_file(path)


def test_targets_and_homes_in_lat_lon_beside_enu_metres() -> None:
    mf = parse_mission({
        "origin": {"lat": HOME[0], "lon": HOME[1]},
        "targets": [{"id": 0, "priority": 1, "latlon": [north_east(30, -20)]}, {"id": 1, "priority": 3, "points": [[5, 5]]},
                    {"id": 2, "priority": 3, "mode": "patrol", "latlon": [north_east(0, 0), north_east(0, 40)]}],
        "uavs": [{"id": 1, "home_latlon": north_east(-10, 0), "target": 0}, {"id": 2, "home": [3, -10], "target": 1}],
        "obstacles": [{"center_latlon": north_east(10, 10), "radius_m": 4}],
    })
    t = {x.id: x for x in mf.targets}
    assert t[0].points[0] == pytest.approx((-20.0, 30.0), abs=0.01) and t[1].points[0] == (5.0, 5.0)
    assert [tuple(p) for p in t[2].points] == [pytest.approx((0.0, 0.0), abs=0.01), pytest.approx((40.0, 0.0), abs=0.01)]
    assert mf.uavs[0].home == pytest.approx((0.0, -10.0), abs=0.01) and mf.uavs[1].home == (3.0, -10.0)
    assert mf.obstacles[0].center == pytest.approx((10.0, 10.0), abs=0.01)


@pytest.mark.parametrize("target, fragment", [
    ({"id": 0, "priority": 1, "latlon": [[47.4, 8.5]], "points": [[0, 0]]}, "targets.0': give points .* or latlon .*, not both"),
    ({"id": 0, "priority": 1, "latlon": [[95, 8.5]]}, "targets.0.latlon.0': .* not a latitude"),
    ({"id": 0, "priority": 1, "latlon": [[1.3, 103.78]]}, "km from the origin .* set \\[origin\\]"),
    ({"id": 0, "priority": 1, "latlon": [["47.4", 8.5]]}, "expected \\[lat, lon\\] in degrees"),
])
def test_bad_lat_lon_names_the_field(target: dict, fragment: str) -> None:
    with pytest.raises(MissionFileError, match=fragment):
        parse_mission({"origin": {"lat": HOME[0], "lon": HOME[1]}, "targets": [target], "uavs": [{"id": 1, "home": [0, 0]}]},
                      "m.toml")


def test_the_example_plan_scenario_flies_and_its_run_directory_reads_alone(tmp_path: Path) -> None:
    """configs/plan-4uav.toml: quick.toml's story on QGC-planned targets (T2 the high-priority one)."""
    summary = run_virtual(ROOT / "configs" / "plan-4uav.toml", tmp_path / "run", None, plots=False)
    assert summary["violations"] == []
    (loss,) = summary["losses"]
    assert loss["target"] == 2 and loss["replacement"] is not None and loss["replacement"]["target"] == 2
    again = load_scenario(tmp_path / "run" / "scenario.toml")  # the copy finds its plan beside it
    assert [t.id for t in again.mission_file.targets] == [2, 3, 4, 5]


def test_a_mission_planner_waypoints_file_is_read_as_a_plan(tmp_path: Path) -> None:
    """Mission Planner saves QGC WPL 110 text: line 0 is home, the rest items by index."""
    rows = [(0, 1, 0, 16, 0, *HOME, 488), (1, 0, 3, 22, 0, *HOME, 30), (2, 0, 3, 16, 0, *north_east(100, 0), 30),
            (3, 0, 3, 18, 30, *north_east(0, 80), 30), (4, 0, 3, 20, 0, 0.0, 0.0, 0)]
    lines = ["QGC WPL 110"] + ["\t".join(str(v) for v in (i, cur, frame, cmd, 0, 0, p3, 0, lat, lon, alt, 1))
                               for i, cur, frame, cmd, p3, lat, lon, alt in rows]
    (tmp_path / "area.waypoints").write_text("\n".join(lines) + "\n")
    path = tmp_path / "mission.toml"
    path.write_text('[plan]\nfile = "area.waypoints"\npriorities = { 2 = 1 }\n' + UAVS.replace("target = 4", "target = 3"))
    mf = read_mission_file(path)
    t = {x.id: x for x in mf.targets}
    assert sorted(t) == [2, 3] and t[2].priority == 1 and t[3].priority == 3
    assert t[2].points[0] == pytest.approx((0.0, 100.0), abs=0.01)
    assert t[3].mode.value == "orbit" and t[3].radius_m == 30.0
    assert (mf.origin.lat, mf.origin.lon, mf.origin.alt) == (HOME[0], HOME[1], 488.0)
    (tmp_path / "area.waypoints").write_text("QGC WPL 110\n1\t0\t3\n")
    with pytest.raises(MissionFileError, match="line 2: expected 12 tab-separated fields"):
        read_mission_file(path)
