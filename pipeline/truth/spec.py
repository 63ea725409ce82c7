"""Trajectory specs: the TOML vocabulary of a flight, as frozen keyword-only dataclasses.

A spec file::

    name = "racetrack_landing"
    rate_hz = 200            # truth output rate (Hz)
    earth = "wgs84"          # "wgs84" (rotating ellipsoid, default) or "flat"
    [start]   lat_deg = 40.4  lon_deg = -3.6  alt_m = 600.0  speed_mps = 60.0  heading_deg = 90.0
    [vehicle] mass_kg = 25.0  inertia_kgm2 = [2.0, 3.0, 4.5]   # type = "multirotor"
    [wind]    speed_mps = 5  from_deg = 270  turbulence = "light"     # optional
    [[segment]] type = "straight"  duration_s = 30
    ...

``vehicle = "multirotor"`` is short for ``[vehicle] type = "multirotor"``.  Segment types
and their keys are the dataclasses below: ``SEGMENT_TYPES`` for fixed wings,
``MULTIROTOR_SEGMENT_TYPES`` for multirotors; ``waypoints`` belongs to both.
"""

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import ClassVar

from uavfusion.frames import UavfusionError
from uavfusion.frames.config import (
    build,
    check_keys,
    content_hash,
    dump_toml,
    load_toml,
    non_negative,
    positive,
    require,
    suggest,
    to_dict,
)


@dataclass(frozen=True, kw_only=True)
class Start:
    """Initial state: geodetic position, airspeed along the path and heading (a multirotor
    starts at rest: ``speed_mps = 0``; ``heading_deg`` is then its yaw)."""

    lat_deg: float
    lon_deg: float
    alt_m: float
    speed_mps: float
    heading_deg: float = 0.0

    def __post_init__(self):
        require(-90 <= self.lat_deg <= 90, "lat_deg", f"must be in [-90, 90], got {self.lat_deg}")
        require(-180 <= self.lon_deg <= 360, "lon_deg",
                f"must be in [-180, 360], got {self.lon_deg}")
        non_negative(self.speed_mps, "speed_mps")


VEHICLE_TYPES = ("fixed_wing", "multirotor")
_VEHICLE_DEFAULTS = {"fixed_wing": (25.0, (2.0, 3.0, 4.5)),
                     "multirotor": (1.5, (0.015, 0.015, 0.026))}


#: the JSBSim aircraft the truth's autopilot is tuned and tested on (JSBSim's own names)
AIRCRAFT = ("c172x", "c172p", "c172r")


@dataclass(frozen=True, kw_only=True)
class Vehicle:
    """Vehicle type and rigid-body properties: mass (kg) and principal inertia Ixx, Iyy, Izz
    (kg m^2), by default 25 kg for a fixed wing and 1.5 kg for a multirotor.
    ``dynamics = "jsbsim"`` flies a fixed-wing spec with the JSBSim model ``aircraft``
    instead (its own mass and inertia).  ``drag_coeff_per_s``: a multirotor's rotor drag
    (1/s, specific force per m/s of horizontal airspeed; about 0.2-0.5 for small quads)."""

    type: str = "fixed_wing"
    mass_kg: float | None = None
    inertia_kgm2: tuple | None = None
    dynamics: str = "kinematic"
    aircraft: str = "c172x"
    drag_coeff_per_s: float = 0.0

    def __post_init__(self):
        require(self.type in VEHICLE_TYPES, "type",
                f"must be one of {', '.join(VEHICLE_TYPES)}, got {self.type!r}")
        require(self.dynamics in ("kinematic", "jsbsim"), "dynamics",
                f"must be kinematic or jsbsim, got {self.dynamics!r}")
        require(self.dynamics == "kinematic" or self.type == "fixed_wing", "dynamics",
                "jsbsim flies fixed wings only")
        non_negative(self.drag_coeff_per_s, "drag_coeff_per_s")
        require(self.drag_coeff_per_s == 0 or self.type == "multirotor", "drag_coeff_per_s",
                "is a multirotor's rotor drag (a fixed wing's aerodynamics are JSBSim's)")
        require(self.aircraft in AIRCRAFT, "aircraft",
                f"must be one of {', '.join(AIRCRAFT)} (the JSBSim aircraft the autopilot is "
                f"tuned for), got {self.aircraft!r}")
        mass, inertia = _VEHICLE_DEFAULTS[self.type]
        if self.mass_kg is None:
            object.__setattr__(self, "mass_kg", mass)
        if self.inertia_kgm2 is None:
            object.__setattr__(self, "inertia_kgm2", inertia)
        elif isinstance(self.inertia_kgm2, list):
            object.__setattr__(self, "inertia_kgm2", tuple(self.inertia_kgm2))
        positive(self.mass_kg, "mass_kg")
        require(len(self.inertia_kgm2) == 3 and all(
            isinstance(v, int | float) and v > 0 for v in self.inertia_kgm2),
            "inertia_kgm2", f"must be three positive numbers [Ixx, Iyy, Izz], got "
            f"{list(self.inertia_kgm2)}")


@dataclass(frozen=True, kw_only=True)
class Straight:
    """Straight flight at constant speed and flight-path angle."""

    type: ClassVar[str] = "straight"
    duration_s: float

    def __post_init__(self):
        positive(self.duration_s, "duration_s")


@dataclass(frozen=True, kw_only=True)
class Accelerate:
    """Longitudinal acceleration to a new speed, over ``duration_s`` or at mean ``accel_mps2``."""

    type: ClassVar[str] = "accelerate"
    to_speed_mps: float
    duration_s: float | None = None
    accel_mps2: float | None = None

    def __post_init__(self):
        positive(self.to_speed_mps, "to_speed_mps")
        require((self.duration_s is None) != (self.accel_mps2 is None), "duration_s",
                "give exactly one of `duration_s` and `accel_mps2`")
        if self.duration_s is not None:
            positive(self.duration_s, "duration_s")
        else:
            positive(self.accel_mps2, "accel_mps2")


@dataclass(frozen=True, kw_only=True)
class Turn:
    """Coordinated level turn; a negative heading change turns left."""

    type: ClassVar[str] = "turn"
    heading_change_deg: float
    bank_deg: float = 25.0
    roll_rate_dps: float = 15.0

    def __post_init__(self):
        require(self.heading_change_deg != 0, "heading_change_deg", "must not be zero")
        require(0 < self.bank_deg < 80, "bank_deg", f"must be in (0, 80), got {self.bank_deg}")
        positive(self.roll_rate_dps, "roll_rate_dps")


@dataclass(frozen=True, kw_only=True)
class Climb:
    """Climb (``rate_mps`` > 0) or descend (< 0) at constant speed to ``to_alt_m``."""

    type: ClassVar[str] = "climb"
    to_alt_m: float
    rate_mps: float
    pitch_rate_dps: float = 2.0

    def __post_init__(self):
        require(self.rate_mps != 0 and math.isfinite(self.rate_mps), "rate_mps",
                "must be non-zero (negative descends)")
        positive(self.pitch_rate_dps, "pitch_rate_dps")


@dataclass(frozen=True, kw_only=True)
class Rotate:
    """Rotation about one body axis (the flight path is unchanged): a test maneuver."""

    type: ClassVar[str] = "rotate"
    axis: str
    angle_deg: float
    duration_s: float

    def __post_init__(self):
        require(self.axis in ("roll", "pitch", "yaw"), "axis",
                f"must be one of roll, pitch, yaw, got {self.axis!r}")
        require(abs(self.angle_deg) < 90, "angle_deg", "must be within (-90, 90)")
        positive(self.duration_s, "duration_s")


@dataclass(frozen=True, kw_only=True)
class Racetrack:
    """Holding pattern: ``laps`` x (leg, 180 deg turn, leg, 180 deg turn)."""

    type: ClassVar[str] = "racetrack"
    leg_s: float
    bank_deg: float = 25.0
    laps: int = 1
    direction: str = "right"
    roll_rate_dps: float = 15.0

    def __post_init__(self):
        positive(self.leg_s, "leg_s")
        require(0 < self.bank_deg < 80, "bank_deg", f"must be in (0, 80), got {self.bank_deg}")
        require(isinstance(self.laps, int) and self.laps >= 1, "laps",
                f"must be a whole number >= 1, got {self.laps!r}")
        require(self.direction in ("left", "right"), "direction",
                f"must be left or right, got {self.direction!r}")
        positive(self.roll_rate_dps, "roll_rate_dps")


@dataclass(frozen=True, kw_only=True)
class Landing:
    """Approach on a glide slope, flare and touchdown on a runway at ``runway_alt_m``.

    ``runway_alt_m`` defaults to the start altitude; ``approach_speed_mps`` to the current
    speed.  The flight ends at touchdown.
    """

    type: ClassVar[str] = "landing"
    glide_slope_deg: float = 3.0
    flare_alt_m: float = 15.0
    touchdown_speed_mps: float
    touchdown_sink_mps: float = 0.3
    runway_alt_m: float | None = None
    approach_speed_mps: float | None = None
    pitch_rate_dps: float = 1.0

    def __post_init__(self):
        require(0 < self.glide_slope_deg < 20, "glide_slope_deg", "must be in (0, 20)")
        positive(self.flare_alt_m, "flare_alt_m")
        positive(self.touchdown_speed_mps, "touchdown_speed_mps")
        positive(self.touchdown_sink_mps, "touchdown_sink_mps")
        if self.approach_speed_mps is not None:
            positive(self.approach_speed_mps, "approach_speed_mps")
        positive(self.pitch_rate_dps, "pitch_rate_dps")


@dataclass(frozen=True, kw_only=True)
class Waypoints:
    """A route of ``points`` ``[lat_deg, lon_deg, alt_m, speed_mps]`` (speed 0: the
    segment's ``speed_mps``), from the spec or read from a QGroundControl ``.plan`` or an
    ArduPilot ``.waypoints`` ``file`` (relative to the spec) when the spec is loaded.

    A multirotor flies each leg in a straight line from rest to rest within ``accel_mps2``,
    turning in place to face the leg first (``yaw = "course"``) or keeping its yaw
    (``"hold"``).  A fixed wing flies over each waypoint, then turns (at most ``bank_deg``)
    straight at the next one, climbing at ``climb_rate_mps`` on the way.  The planner checks
    that the route passes each waypoint within ``acceptance_m``.
    """

    type: ClassVar[str] = "waypoints"
    points: tuple
    speed_mps: float = 5.0
    accel_mps2: float = 2.0
    yaw: str = "course"
    yaw_rate_dps: float = 45.0
    bank_deg: float = 30.0
    roll_rate_dps: float = 15.0
    climb_rate_mps: float = 3.0
    acceptance_m: float = 2.0

    def __post_init__(self):
        pts = tuple(tuple(float(v) for v in p) if isinstance(p, list | tuple) and all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in p) else None
            for p in self.points)
        require(len(pts) > 0, "points", "a route needs at least one waypoint")
        for j, p in enumerate(pts):
            require(p is not None and len(p) in (3, 4), "points",
                    f"waypoint {j} must be [lat_deg, lon_deg, alt_m] or [lat_deg, lon_deg, "
                    f"alt_m, speed_mps], got {self.points[j]!r}")
            require(-90 <= p[0] <= 90 and -180 <= p[1] <= 360, "points",
                    f"waypoint {j}: latitude or longitude out of range: {list(p)}")
            require(len(p) == 3 or p[3] >= 0, "points",
                    f"waypoint {j}: speed must be >= 0, got {p[3] if len(p) == 4 else ''}")
        object.__setattr__(self, "points", tuple(p if len(p) == 4 else (*p, 0.0)
                                                 for p in pts))
        positive(self.speed_mps, "speed_mps")
        positive(self.accel_mps2, "accel_mps2")
        require(self.yaw in ("course", "hold"), "yaw",
                f"must be course or hold, got {self.yaw!r}")
        positive(self.yaw_rate_dps, "yaw_rate_dps")
        require(0 < self.bank_deg < 80, "bank_deg", f"must be in (0, 80), got {self.bank_deg}")
        positive(self.roll_rate_dps, "roll_rate_dps")
        positive(self.climb_rate_mps, "climb_rate_mps")
        positive(self.acceptance_m, "acceptance_m")


SEGMENT_TYPES = {c.type: c for c in (Straight, Accelerate, Turn, Climb, Rotate, Racetrack, Landing,
                                      Waypoints)}


# -- multirotor segments ------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class Hover:
    """Hold position (the vehicle must be at rest)."""

    type: ClassVar[str] = "hover"
    duration_s: float

    def __post_init__(self):
        positive(self.duration_s, "duration_s")


@dataclass(frozen=True, kw_only=True)
class Vertical:
    """Vertical climb or descent from rest to rest at up to ``speed_mps`` and
    ``accel_mps2``."""

    type: ClassVar[str] = "vertical"
    to_alt_m: float
    speed_mps: float = 2.0
    accel_mps2: float = 1.0

    def __post_init__(self):
        positive(self.speed_mps, "speed_mps")
        positive(self.accel_mps2, "accel_mps2")


@dataclass(frozen=True, kw_only=True)
class CopterAccelerate:
    """Horizontal acceleration to ``to_speed_mps`` (0 stops) along the current velocity, or
    ``course_deg`` from rest (default: the yaw), at a steady ``accel_mps2`` reached and
    left over ``ramp_s``."""

    type: ClassVar[str] = "accelerate"
    to_speed_mps: float
    accel_mps2: float = 2.0
    ramp_s: float = 1.0
    course_deg: float | None = None

    def __post_init__(self):
        non_negative(self.to_speed_mps, "to_speed_mps")
        positive(self.accel_mps2, "accel_mps2")
        positive(self.ramp_s, "ramp_s")


@dataclass(frozen=True, kw_only=True)
class CopterStraight:
    """Constant velocity (hover when at rest)."""

    type: ClassVar[str] = "straight"
    duration_s: float

    def __post_init__(self):
        positive(self.duration_s, "duration_s")


@dataclass(frozen=True, kw_only=True)
class Goto:
    """Fly from rest to a point ``north_m, east_m, up_m`` from here, in a straight line at up
    to ``speed_mps`` and ``accel_mps2``, and stop there."""

    type: ClassVar[str] = "goto"
    north_m: float = 0.0
    east_m: float = 0.0
    up_m: float = 0.0
    speed_mps: float = 5.0
    accel_mps2: float = 2.0

    def __post_init__(self):
        require(math.hypot(self.north_m, self.east_m, self.up_m) > 0, "north_m",
                "the point must differ from here (north_m, east_m, up_m)")
        positive(self.speed_mps, "speed_mps")
        positive(self.accel_mps2, "accel_mps2")


@dataclass(frozen=True, kw_only=True)
class Yaw:
    """Yaw by ``heading_change_deg`` (< 0 left) at up to ``rate_dps`` (peak)."""

    type: ClassVar[str] = "yaw"
    heading_change_deg: float
    rate_dps: float = 30.0

    def __post_init__(self):
        require(self.heading_change_deg != 0, "heading_change_deg", "must not be zero")
        positive(self.rate_dps, "rate_dps")


@dataclass(frozen=True, kw_only=True)
class Orbit:
    """From rest, ``angle_deg`` around a circle of ``radius_m`` at ``speed_mps`` and back to
    rest.  ``yaw = "center"``: the centre lies ahead and the vehicle faces it; ``"hold"``:
    the centre lies to the ``direction`` side and the yaw is kept."""

    type: ClassVar[str] = "orbit"
    radius_m: float
    speed_mps: float = 5.0
    angle_deg: float = 360.0
    direction: str = "right"
    yaw: str = "center"
    accel_mps2: float = 1.0

    def __post_init__(self):
        positive(self.radius_m, "radius_m")
        positive(self.speed_mps, "speed_mps")
        positive(self.angle_deg, "angle_deg")
        require(self.direction in ("left", "right"), "direction",
                f"must be left or right, got {self.direction!r}")
        require(self.yaw in ("center", "hold"), "yaw",
                f"must be center or hold, got {self.yaw!r}")
        positive(self.accel_mps2, "accel_mps2")


MULTIROTOR_SEGMENT_TYPES = {c.type: c for c in (Hover, Vertical, CopterAccelerate,
                                                 CopterStraight, Goto, Yaw, Orbit, Waypoints)}


# -- wind -------------------------------------------------------------------------------
TURBULENCE = ("none", "light", "moderate", "severe")


@dataclass(frozen=True, kw_only=True)
class Gust:
    """A discrete (1 - cos) gust starting at ``t_s``, lasting ``duration_s``, peaking at
    the NED vector ``north_mps, east_mps, down_mps`` halfway."""

    t_s: float
    duration_s: float
    north_mps: float = 0.0
    east_mps: float = 0.0
    down_mps: float = 0.0

    def __post_init__(self):
        non_negative(self.t_s, "t_s")
        positive(self.duration_s, "duration_s")


@dataclass(frozen=True, kw_only=True)
class Wind:
    """Steady wind ``speed_mps`` blowing from ``from_deg`` (meteorological, 0 = from north)
    at ``ref_height_m`` above ground, scaled by ``(h_agl / ref_height_m) ** shear_exponent``
    (0: no shear; 1/7: open terrain); Dryden ``turbulence`` (MIL-F-8785C low altitude,
    realization ``seed``) and discrete gusts (``[[wind.gust]]``).  ``ground_alt_m`` defaults
    to the start altitude."""

    speed_mps: float = 0.0
    from_deg: float = 0.0
    shear_exponent: float = 0.0
    ref_height_m: float = 10.0
    ground_alt_m: float | None = None
    turbulence: str = "none"
    seed: int = 0
    gust: tuple = ()

    def __post_init__(self):
        non_negative(self.speed_mps, "speed_mps")
        require(0 <= self.shear_exponent <= 1, "shear_exponent",
                f"must be in [0, 1], got {self.shear_exponent}")
        positive(self.ref_height_m, "ref_height_m")
        require(self.turbulence in TURBULENCE, "turbulence",
                f"must be one of {', '.join(TURBULENCE)}, got {self.turbulence!r}")
        require(isinstance(self.seed, int) and not isinstance(self.seed, bool)
                and 0 <= self.seed < 2**32, "seed", f"must be a whole number >= 0, got "
                f"{self.seed!r}")


@dataclass(frozen=True, kw_only=True)
class TrajectorySpec:
    """A whole flight: start state, vehicle, output rate, Earth model and segments."""

    name: str
    rate_hz: float = 200.0
    earth: str = "wgs84"
    start: Start
    vehicle: Vehicle = field(default_factory=Vehicle)
    wind: Wind | None = None
    segments: tuple

    def __post_init__(self):
        if self.vehicle.type == "fixed_wing":
            require(self.start.speed_mps > 0, "start", "a fixed wing needs `speed_mps` > 0 "
                    "in [start]")
        else:
            require(self.start.speed_mps == 0, "start", "a multirotor starts at rest: "
                    "`speed_mps` = 0 in [start]")
        require(isinstance(self.name, str) and self.name.replace("_", "").replace("-", "")
                .isalnum(), "name", "must be letters, digits, - and _")
        positive(self.rate_hz, "rate_hz")
        require(self.rate_hz <= 10000, "rate_hz", "must be at most 10000 Hz")
        require(self.earth in ("wgs84", "flat"), "earth", f"must be wgs84 or flat, got "
                f"{self.earth!r}")
        require(len(self.segments) > 0, "segment", "a trajectory needs at least one segment")

    def to_toml(self):
        """Canonical TOML text (all defaults written), the source of the content hash."""
        d = to_dict(self)
        if d["vehicle"]["type"] == "fixed_wing":  # the ids of specs older than the key
            del d["vehicle"]["type"]
        if d["vehicle"]["dynamics"] == "kinematic":
            del d["vehicle"]["dynamics"], d["vehicle"]["aircraft"]
        if d["vehicle"]["drag_coeff_per_s"] == 0:
            del d["vehicle"]["drag_coeff_per_s"]
        if d["wind"] is not None and not d["wind"]["gust"]:
            del d["wind"]["gust"]
        d["segment"] = [{"type": s.type, **to_dict(s)} for s in self.segments]
        del d["segments"]
        return dump_toml(d)

    @property
    def multirotor(self):
        return self.vehicle.type == "multirotor"

    @property
    def traj_id(self):
        """``<name>-<6 hex of the canonical TOML's sha256>``."""
        return f"{self.name}-{content_hash(self.to_toml())}"


_TOP_KEYS = {"name", "rate_hz", "earth", "start", "vehicle", "wind", "segment"}


def _wind(table, source):
    if not isinstance(table, dict):
        raise UavfusionError(f"[wind] of {source} must be a table, got {table!r}")
    gusts = table.get("gust", [])
    if not isinstance(gusts, list):
        raise UavfusionError(f"`gust` in [wind] of {source} must be an array of tables "
                             "[[wind.gust]]")
    built = tuple(build(Gust, g, where=f"[[wind.gust]] {j}", source=source)
                  for j, g in enumerate(gusts))
    return build(Wind, {**table, "gust": built}, where="[wind]", source=source)


def spec_from_dict(data, source):
    """Validate a parsed TOML dict into a :class:`TrajectorySpec` (errors name file and key).

    A waypoints segment's ``file`` is read here (relative to ``source``'s folder) into its
    ``points``, so the canonical spec, and its id, hold the route itself.
    """
    check_keys(data, _TOP_KEYS, "the top level", source)
    for key in ("name", "start", "segment"):
        if key not in data:
            raise UavfusionError(f"missing required key `{key}` at the top level of {source}")
    start = build(Start, data["start"], where="[start]", source=source)
    vtable = data.get("vehicle", {})
    if isinstance(vtable, str):
        vtable = {"type": vtable}
    vehicle = build(Vehicle, vtable, where="[vehicle]", source=source)
    if vehicle.type == "fixed_wing" and not start.speed_mps > 0:
        raise UavfusionError(f"`speed_mps` in [start] of {source}: must be a positive number "
                             f"for a fixed wing (0 starts a multirotor at rest), got "
                             f"{start.speed_mps}")
    if vehicle.type == "multirotor" and start.speed_mps != 0:
        raise UavfusionError(f"`speed_mps` in [start] of {source}: a multirotor starts at "
                             f"rest, must be 0, got {start.speed_mps}")
    wind = _wind(data["wind"], source) if "wind" in data else None
    types = MULTIROTOR_SEGMENT_TYPES if vehicle.type == "multirotor" else SEGMENT_TYPES
    raw = data["segment"]
    if not isinstance(raw, list):
        raise UavfusionError(f"`segment` in {source} must be an array of tables [[segment]]")
    segments = []
    for i, seg in enumerate(raw):
        if not isinstance(seg, dict) or "type" not in seg:
            raise UavfusionError(f"missing required key `type` in segment {i} of {source}")
        kind = seg["type"]
        if kind not in types:
            raise UavfusionError(f"unknown segment type `{kind}` for a {vehicle.type} in "
                                 f"segment {i} of {source}{suggest(str(kind), types)} (one "
                                 f"of {', '.join(types)})")
        where = f"segment {i} ({kind})"
        if kind == "waypoints" and "file" in seg:
            from uavfusion.pipeline.truth.waypoints import read_mission

            if "points" in seg:
                raise UavfusionError(f"{where} of {source}: give `points` or `file`, not both")
            path = Path(str(seg["file"]))
            if not path.is_absolute():
                path = Path(source).parent / path
            seg = {k: v for k, v in seg.items() if k != "file"}
            seg["points"], acceptance = read_mission(path, start.alt_m)
            if acceptance and "acceptance_m" not in seg:
                seg["acceptance_m"] = acceptance
        segments.append(build(types[kind], seg, where=where, source=source, extra=("type",)))
    top = {k: data[k] for k in ("name", "rate_hz", "earth") if k in data}
    return build(TrajectorySpec, {**top, "start": start, "vehicle": vehicle, "wind": wind,
                                  "segments": tuple(segments)}, where="the top level",
                 source=source)


def with_wind(spec, wind):
    """``spec`` with ``wind`` (a :class:`Wind` or None) in place of its own."""
    return replace(spec, wind=wind)


def load_spec(path):
    """Read and validate a trajectory spec TOML file."""
    return spec_from_dict(load_toml(path), str(path))


def spec_from_toml(text, source="<spec>"):
    import tomllib

    return spec_from_dict(tomllib.loads(text), source)
