"""Waypoint missions: routes pass their waypoints; .plan and .waypoints readers; bad files."""

import json
from functools import cache

import numpy as np
import pytest
from conftest import EXAMPLES

from uavfusion.frames import UavfusionError
from uavfusion.frames import earth as E
from uavfusion.pipeline.truth.flight import simulate
from uavfusion.pipeline.truth.spec import load_spec, spec_from_toml
from uavfusion.pipeline.truth.waypoints import read_plan, read_wpl

PLANE = """
name = "plane_route"
rate_hz = 100
earth = "{earth}"
[start]
lat_deg = 40.4
lon_deg = -3.6
alt_m = 600.0
speed_mps = 50.0
heading_deg = 0.0
[[segment]]
type = "straight"
duration_s = 5
[[segment]]
type = "waypoints"
bank_deg = 30
acceptance_m = 1.0
points = [[40.42, -3.6, 650.0], [40.43, -3.57, 700.0, 60.0], [40.41, -3.55, 650.0],
          [40.40, -3.59, 600.0, 50.0]]
[[segment]]
type = "straight"
duration_s = 5
"""


def closest_approach(truth, points):
    """Per waypoint, the smallest 3D distance (m) of the flight to it (between samples:
    to the chords next to the closest sample, 0.6 m long at 60 m/s and 100 Hz)."""
    lat, lon, h = np.radians(truth["lat"]), np.radians(truth["lon"]), truth["alt"]
    out = []
    for p in points:
        d = E.geodetic_to_ned(lat, lon, h, np.radians(p[0]), np.radians(p[1]), p[2])
        r = np.linalg.norm(d, axis=1)
        k = int(np.clip(np.argmin(r), 1, len(r) - 2))
        best = r[k]
        for a, b in ((d[k - 1], d[k]), (d[k], d[k + 1])):
            u = np.clip(-a @ (b - a) / max((b - a) @ (b - a), 1e-300), 0, 1)
            best = min(best, np.linalg.norm(a + u * (b - a)))
        out.append(best)
    return np.array(out)


@cache
def plane(earth):
    spec = spec_from_toml(PLANE.format(earth=earth), "plane.toml")
    return (spec, *simulate(spec))


@pytest.mark.parametrize("earth", ["flat", "wgs84"])
def test_fixed_wing_route_passes_each_waypoint(earth):
    spec, truth, _, _ = plane(earth)
    seg = spec.segments[1]
    miss = closest_approach(truth, seg.points)
    assert np.all(miss < seg.acceptance_m), miss
    # bank limited, coordinated, and the speeds of the legs are flown
    assert np.abs(truth["roll"]).max() <= np.radians(30) + 1e-7  # the RK4 attitude
    # coordinated (on WGS84 up to the Coriolis force, 5 mm/s^2)
    assert np.abs(truth["acc_y"]).max() < (1e-6 if earth == "flat" else 0.01)
    speed = np.linalg.norm(np.stack([truth[c] for c in ("vel_n", "vel_e", "vel_d")], 1), axis=1)
    assert speed.max() == pytest.approx(60.0, rel=1e-6)


def test_fixed_wing_route_in_wind_still_passes_each_waypoint():
    text = PLANE.format(earth="wgs84").replace("[[segment]]", "[wind]\nspeed_mps = 12.0\n"
                                               "from_deg = 300\nshear_exponent = 0.14\n"
                                               "ground_alt_m = 300.0\n\n[[segment]]", 1)
    spec = spec_from_toml(text, "plane_wind.toml")
    truth, _, _ = simulate(spec)
    miss = closest_approach(truth, spec.segments[1].points)
    assert np.all(miss < spec.segments[1].acceptance_m), miss
    # and it crabbed: heading and course part by up to asin(12 w(h) / 50)
    course = np.arctan2(truth["vel_e"], truth["vel_n"])
    crab = np.abs((course - truth["yaw"] + np.pi) % (2 * np.pi) - np.pi)
    assert crab.max() > np.arcsin(12.0 / 60.0)


def test_copter_mission_passes_each_waypoint_within_its_acceptance_radius():
    spec = load_spec(EXAMPLES / "copter_mission.toml")
    truth, _, prof = simulate(spec)
    seg = next(s for s in spec.segments if s.type == "waypoints")
    assert seg.acceptance_m == 2.0  # from the plan's NAV_WAYPOINT param2
    miss = closest_approach(truth, seg.points)
    assert np.all(miss < 0.1), miss  # well inside 2 m: the copter stops on each
    # acceleration-limited legs: at most accel_mps2 horizontally
    a = prof["a_n"]
    assert np.hypot(a[:, 0], a[:, 1]).max() <= seg.accel_mps2 * (1 + 1e-6)
    # it faces each leg before flying it
    v = np.hypot(truth["vel_n"], truth["vel_e"])
    fast = v > 3.0
    course = np.arctan2(truth["vel_e"][fast], truth["vel_n"][fast])
    err = (course - truth["yaw"][fast] + np.pi) % (2 * np.pi) - np.pi
    seg_i = spec.segments.index(seg)
    in_route = prof["segment"][fast] == seg_i
    assert np.abs(err[in_route]).max() < 1e-3


def test_plan_and_waypoints_files_give_the_same_route():
    plan, acc = read_plan(EXAMPLES / "copter_mission.plan", 0.0)
    wpl, acc2 = read_wpl(EXAMPLES / "copter_mission.waypoints", 0.0)
    assert acc == acc2 == 2.0
    plan = np.array(plan)
    wpl = np.array(wpl)
    # the plan lands at home, the ArduPilot file returns to launch: same ground track
    np.testing.assert_allclose(plan[:, :3], wpl[:, :3], atol=1e-6)
    assert plan[0, 2] == 488.0 + 30  # relative altitudes become AMSL
    assert plan[-1, 2] == 488.0  # landed


def test_the_route_file_is_part_of_the_trajectory_id(tmp_path):
    spec_text = (EXAMPLES / "copter_mission.toml").read_text()
    (tmp_path / "m.toml").write_text(spec_text)
    plan = json.loads((EXAMPLES / "copter_mission.plan").read_text())
    (tmp_path / "copter_mission.plan").write_text(json.dumps(plan))
    a = load_spec(tmp_path / "m.toml")
    assert "file" not in a.to_toml() and "points = " in a.to_toml()
    assert a.traj_id == load_spec(EXAMPLES / "copter_mission.toml").traj_id
    plan["mission"]["items"][2]["params"][6] = 35
    (tmp_path / "copter_mission.plan").write_text(json.dumps(plan))
    assert load_spec(tmp_path / "m.toml").traj_id != a.traj_id


def _plan(tmp_path, edit):
    plan = json.loads((EXAMPLES / "copter_mission.plan").read_text())
    edit(plan)
    f = tmp_path / "bad.plan"
    f.write_text(json.dumps(plan))
    return f


@pytest.mark.parametrize("edit, expect", [
    (lambda p: p["mission"]["items"][2].update(command=206),
     r"bad.plan: mission.items\[2\] \(`command`\): unsupported command 206"),
    (lambda p: p["mission"]["items"][3].update(frame=10),
     r"bad.plan: mission.items\[3\] \(`frame`\): unsupported frame 10"),
    (lambda p: p["mission"]["items"][2]["params"].__setitem__(4, None),
     r"bad.plan: mission.items\[2\] \(`params`\): latitude missing"),
    (lambda p: p["mission"]["items"][4].update(type="ComplexItem"),
     r"bad.plan: mission.items\[4\] \(`type`\): only SimpleItem"),
    (lambda p: p["mission"].pop("plannedHomePosition"),
     r"bad.plan: `mission.plannedHomePosition` must be"),
    (lambda p: p["mission"]["items"][1]["params"].__setitem__(1, 0),
     r"bad.plan: mission.items\[1\] \(`params`\): change_speed needs a speed"),
])
def test_bad_plan_files_give_one_line_naming_file_and_field(tmp_path, edit, expect):
    f = _plan(tmp_path, edit)
    with pytest.raises(UavfusionError, match=expect) as e:
        read_plan(f, 0.0)
    assert "\n" not in str(e.value)


def test_bad_waypoints_files_and_specs(tmp_path):
    good = (EXAMPLES / "copter_mission.waypoints").read_text().splitlines()
    cases = [
        (["QGC WPL 100", *good[1:]], r"bad.waypoints: line 1 must be `QGC WPL 110`"),
        ([*good[:3], "3\t0\t3\t16\t0\t2\t0\t0\t47.39\t8.54\t30", *good[4:]],
         r"bad.waypoints: line 4: expected 12 fields"),
        ([*good[:3], good[3].replace("\t16\t", "\t16x\t"), *good[4:]],
         r"bad.waypoints: line 4: a field is not a number"),
        ([*good[:3], good[3].replace("\t3\t16\t", "\t3\t183\t"), *good[4:]],
         r"bad.waypoints: line 4 \(`command`\): unsupported command 183"),
    ]
    f = tmp_path / "bad.waypoints"
    for lines, expect in cases:
        f.write_text("\n".join(lines) + "\n")
        with pytest.raises(UavfusionError, match=expect):
            read_wpl(f, 0.0)
    spec = PLANE.format(earth="flat")
    with pytest.raises(UavfusionError, match=r"`points` in segment 1 \(waypoints\) of p.toml: "
                       r"waypoint 1 must be"):
        spec_from_toml(spec.replace("[40.43, -3.57, 700.0, 60.0]", "[40.43, -3.57]"), "p.toml")
    with pytest.raises(UavfusionError, match=r"bad.kml: `file` must be a QGroundControl"):
        spec_from_toml(spec.replace("points = [[40.42", 'file = "bad.kml"\nx = [[40.42'),
                       str(tmp_path / "p.toml"))
    with pytest.raises(UavfusionError, match=r"waypoint 0 lies inside the turn"):
        simulate(spec_from_toml(spec.replace("[[40.42, -3.6, 650.0]", "[[40.4, -3.598, 600.0]"),
                                "p.toml"))


def test_change_speed_keeps_its_mavlink_meanings_and_land_goes_to_the_ground(tmp_path):
    # DO_CHANGE_SPEED (178): param2 -1 "no change", -2 "the default"; param1 2/3 are climb
    # and descent speeds, not the legs'; a LAND item's altitude is ignored by the autopilots
    # (they land on the ground): the route ends at the home altitude
    lines = ["QGC WPL 110",
             "0\t1\t0\t16\t0\t0\t0\t0\t47.3977\t8.5456\t488.0\t1",
             "1\t0\t3\t22\t0\t0\t0\t0\t0\t0\t30\t1",
             "2\t0\t3\t178\t1\t6\t-1\t0\t0\t0\t0\t1",
             "3\t0\t3\t16\t0\t2\t0\t0\t47.3987799\t8.5456000\t30\t1",
             "4\t0\t3\t178\t1\t-1\t-1\t0\t0\t0\t0\t1",
             "5\t0\t3\t178\t2\t3\t-1\t0\t0\t0\t0\t1",
             "6\t0\t3\t16\t0\t2\t0\t0\t47.3987799\t8.5475876\t40\t1",
             "7\t0\t0\t21\t0\t0\t0\t0\t47.3987799\t8.5475876\t0\t1"]
    f = tmp_path / "m.waypoints"
    f.write_text("\n".join(lines) + "\n")
    points, _ = read_wpl(f, 0.0)
    speeds = [p[3] for p in points]
    assert speeds[-3:] == [6.0, 6.0, 6.0]  # -1 kept 6 m/s, the climb speed did not apply
    assert points[-1][2] == 488.0  # landed at home's altitude, not at 0 m MSL
    lines[4] = "4\t0\t3\t178\t1\t-2\t-1\t0\t0\t0\t0\t1"
    f.write_text("\n".join(lines) + "\n")
    assert read_wpl(f, 0.0)[0][-1][3] == 0.0  # -2: back to the default (the segment's)
