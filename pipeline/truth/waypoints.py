"""Waypoint missions: reading QGroundControl ``.plan`` and ArduPilot ``.waypoints`` files, and
placing a route's geodetic waypoints in the planner's local-level coordinates.

Both readers give the route as ``[lat_deg, lon_deg, alt_m, speed_mps]`` rows (altitudes above
mean sea level, speed 0 for "the segment's speed") and the mission's acceptance radius (m,
None when the file gives none).  Supported mission items: ``NAV_WAYPOINT`` (16),
``NAV_LOITER_TIME`` (19, flown as a waypoint), ``NAV_RETURN_TO_LAUNCH`` (20),
``NAV_LAND`` (21), ``NAV_TAKEOFF`` (22) and ``DO_CHANGE_SPEED`` (178), in the frames
``GLOBAL`` (0, 5) and ``GLOBAL_RELATIVE_ALT`` (3, 6).  Anything else is an error naming the
file, the item and the field.
"""

import json
import math
from pathlib import Path

import numpy as np

from uavfusion.frames import UavfusionError
from uavfusion.frames import earth as E
from uavfusion.frames.attitude import wrap_pi

NAV = {16: "waypoint", 19: "loiter_time", 20: "return_to_launch", 21: "land", 22: "takeoff"}
CHANGE_SPEED = 178
FRAMES = {0: "absolute", 5: "absolute", 3: "relative", 6: "relative"}


def _items_to_points(items, home, path):
    """``items``: ``(label, command, frame, params[7])``; ``home``: ``(lat, lon, alt)``."""
    points, speed, acceptance = [], 0.0, None
    here = list(home)
    supported = ", ".join(f"{k} {v}" for k, v in {**NAV, CHANGE_SPEED: "change_speed"}.items())
    for label, cmd, frame, p in items:
        if cmd == CHANGE_SPEED:
            # param1: speed type (0 airspeed, 1 ground speed; 2, 3 climb / descent speed,
            # which a route of horizontal legs does not use); param2: the speed, -1 "no
            # change", -2 "back to the default"
            if p[0] is not None and int(p[0]) in (2, 3):
                continue
            if p[1] is not None and float(p[1]) in (-1.0, -2.0):
                speed = 0.0 if float(p[1]) == -2.0 else speed
                continue
            if p[1] is None or not p[1] > 0:
                raise UavfusionError(f"{path}: {label} (`params`): change_speed needs a speed "
                                     f"> 0 (or -1: no change, -2: default) in param2, got "
                                     f"{p[1]!r}")
            speed = float(p[1])
            continue
        if cmd not in NAV:
            raise UavfusionError(f"{path}: {label} (`command`): unsupported command {cmd} "
                                 f"(supported: {supported})")
        if cmd == 20:
            points.append([home[0], home[1], here[2], speed])
            points.append([home[0], home[1], home[2], speed])
            here = list(home)
            continue
        if frame not in FRAMES:
            raise UavfusionError(f"{path}: {label} (`frame`): unsupported frame {frame} "
                                 "(supported: 0, 5 absolute; 3, 6 relative to home)")
        for j, name in ((4, "latitude"), (5, "longitude"), (6, "altitude")):
            if p[j] is None or not math.isfinite(float(p[j])):
                raise UavfusionError(f"{path}: {label} (`params`): {name} missing or not a "
                                     f"number: {p[j]!r}")
        lat, lon, alt = float(p[4]), float(p[5]), float(p[6])
        if lat == 0.0 and lon == 0.0:  # takeoff and land may leave the position out
            lat, lon = here[0], here[1]
        if not (-90 <= lat <= 90 and -180 <= lon <= 360):
            raise UavfusionError(f"{path}: {label} (`params`): latitude/longitude out of range:"
                                 f" {lat}, {lon}")
        if FRAMES[frame] == "relative":
            alt += home[2]
        if cmd == 21:  # the autopilots land on the ground whatever the item's altitude
            alt = home[2]
        if cmd == 22 and (lat, lon) != (here[0], here[1]):
            points.append([here[0], here[1], alt, speed])  # climb first, then fly
        if cmd == 21:
            points.append([lat, lon, here[2], speed])  # fly there, then descend
        if cmd == 16 and p[1] is not None and float(p[1]) > 0:
            acceptance = float(p[1]) if acceptance is None else min(acceptance, float(p[1]))
        points.append([lat, lon, alt, speed])
        here = [lat, lon, alt]
    if not points:
        raise UavfusionError(f"{path}: no waypoints in the mission")
    return points, acceptance


def read_plan(path, start_alt_m):
    """Read a QGroundControl ``.plan`` (JSON): ``mission.items`` of ``SimpleItem``s and
    ``mission.plannedHomePosition`` (lat, lon, alt AMSL; the start altitude when absent)."""
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise UavfusionError(f"{path}: no such mission file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise UavfusionError(f"{path}: not valid JSON ({exc})") from None
    mission = data.get("mission") if isinstance(data, dict) else None
    if not isinstance(mission, dict) or not isinstance(mission.get("items"), list):
        raise UavfusionError(f"{path}: `mission.items` missing: not a QGroundControl plan")
    home = mission.get("plannedHomePosition")
    if not (isinstance(home, list) and len(home) >= 3):
        raise UavfusionError(f"{path}: `mission.plannedHomePosition` must be [lat, lon, alt]")
    home = (float(home[0]), float(home[1]),
            float(home[2]) if home[2] is not None else float(start_alt_m))
    items = []
    for j, it in enumerate(mission["items"]):
        label = f"mission.items[{j}]"
        if not isinstance(it, dict):
            raise UavfusionError(f"{path}: {label} must be an object")
        if it.get("type") != "SimpleItem":
            raise UavfusionError(f"{path}: {label} (`type`): only SimpleItem is supported, got "
                                 f"{it.get('type')!r} (expand surveys into waypoints in QGC)")
        for key in ("command", "params"):
            if key not in it:
                raise UavfusionError(f"{path}: {label}: missing `{key}`")
        p = it["params"]
        if not (isinstance(p, list) and len(p) == 7):
            raise UavfusionError(f"{path}: {label} (`params`): must be 7 numbers, got {p!r}")
        items.append((label, int(it["command"]), int(it.get("frame", 3)), p))
    return _items_to_points(items, home, path)


def read_wpl(path, start_alt_m):
    """Read an ArduPilot/MAVLink ``QGC WPL 110`` text file: a header line, then
    ``seq current frame command p1 p2 p3 p4 lat lon alt autocontinue`` per line, the first
    row (seq 0) being home."""
    try:
        lines = Path(path).read_text().splitlines()
    except FileNotFoundError:
        raise UavfusionError(f"{path}: no such mission file") from None
    except UnicodeDecodeError:
        raise UavfusionError(f"{path}: not a text file") from None
    if not lines or not lines[0].startswith("QGC WPL 110"):
        raise UavfusionError(f"{path}: line 1 must be `QGC WPL 110`, got "
                             f"{lines[0][:40] if lines else ''!r}")
    rows = []
    for n, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        f = line.split()
        if len(f) != 12:
            raise UavfusionError(f"{path}: line {n}: expected 12 fields (seq current frame "
                                 f"command p1-p4 lat lon alt autocontinue), got {len(f)}")
        try:
            rows.append((f"line {n}", int(f[2]), int(f[3]), [float(x) for x in f[4:11]]))
        except ValueError:
            raise UavfusionError(f"{path}: line {n}: a field is not a number: {line!r}") \
                from None
    if not rows:
        raise UavfusionError(f"{path}: no home row and no waypoints")
    _, _, _, hp = rows[0]
    home = (hp[4], hp[5], hp[6] if hp[6] != 0 else float(start_alt_m))
    items = [(label, cmd, frame, p) for label, frame, cmd, p in rows[1:]]
    return _items_to_points(items, home, path)


def read_mission(path, start_alt_m):
    """Points and acceptance radius of a ``.plan`` or ``.waypoints`` file (by suffix)."""
    path = Path(path)
    if path.suffix == ".plan":
        return read_plan(path, start_alt_m)
    if path.suffix in (".waypoints", ".txt"):
        return read_wpl(path, start_alt_m)
    raise UavfusionError(f"{path}: `file` must be a QGroundControl .plan or an ArduPilot "
                         f".waypoints file, got suffix {path.suffix!r}")


def leg_vectors(start, points, flat):
    """Each leg's displacement (m) in the local-level NED frame the flight integrates in.

    Parameters
    ----------
    start : (lat_rad, lon_rad, h_m) the route's first point of departure.
    points : ndarray (k, >=3) waypoints ``lat_deg, lon_deg, alt_m``.
    flat : bool
        On a flat Earth the legs are differences of the waypoints' NED coordinates in the
        start's tangent plane (the truth's own mapping); on WGS84 the latitude and longitude
        differences times the meridian and prime-vertical radii at each leg's middle, so a
        constant local-level velocity lands on the next waypoint (to ~1e-4 of the leg).

    Returns
    -------
    ndarray (k, 3)
        North, east, down of leg j, from waypoint j - 1 (the start for j = 0) to waypoint j.
    """
    pts = np.asarray(points, float)[:, :3]
    lat = np.concatenate([[start[0]], np.radians(pts[:, 0])])
    lon = np.concatenate([[start[1]], np.radians(pts[:, 1])])
    h = np.concatenate([[start[2]], pts[:, 2]])
    if flat:
        ned = E.geodetic_to_ned(lat, lon, h, start[0], start[1], start[2])
        return np.diff(ned, axis=0)
    mid, hm = 0.5 * (lat[1:] + lat[:-1]), 0.5 * (h[1:] + h[:-1])
    r_n, r_e = E.radii(mid)
    dlon = wrap_pi(np.diff(lon))
    return np.stack([np.diff(lat) * (r_n + hm), dlon * (r_e + hm) * np.cos(mid), -np.diff(h)],
                    axis=1)
