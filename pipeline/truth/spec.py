"""Trajectory specs: the TOML vocabulary of a flight, as frozen keyword-only dataclasses.

A spec file::

    name = "racetrack_landing"
    rate_hz = 200            # truth output rate (Hz)
    earth = "wgs84"          # "wgs84" (rotating ellipsoid, default) or "flat"
    [start]   lat_deg = 40.4  lon_deg = -3.6  alt_m = 600.0  speed_mps = 60.0  heading_deg = 90.0
    [vehicle] mass_kg = 25.0  inertia_kgm2 = [2.0, 3.0, 4.5]
    [[segment]] type = "straight"  duration_s = 30
    ...

Segment types and their keys are the dataclasses below (``SEGMENT_TYPES``).
"""

import math
from dataclasses import dataclass, field
from typing import ClassVar

from uavfusion.frames import UavfusionError
from uavfusion.frames.config import (
    build,
    check_keys,
    content_hash,
    dump_toml,
    load_toml,
    positive,
    require,
    suggest,
    to_dict,
)


@dataclass(frozen=True, kw_only=True)
class Start:
    """Initial state: geodetic position, airspeed along the path and heading."""

    lat_deg: float
    lon_deg: float
    alt_m: float
    speed_mps: float
    heading_deg: float = 0.0

    def __post_init__(self):
        require(-90 <= self.lat_deg <= 90, "lat_deg", f"must be in [-90, 90], got {self.lat_deg}")
        require(-180 <= self.lon_deg <= 360, "lon_deg",
                f"must be in [-180, 360], got {self.lon_deg}")
        positive(self.speed_mps, "speed_mps")


@dataclass(frozen=True, kw_only=True)
class Vehicle:
    """Rigid-body properties: mass (kg) and principal inertia Ixx, Iyy, Izz (kg m^2)."""

    mass_kg: float = 25.0
    inertia_kgm2: tuple = (2.0, 3.0, 4.5)

    def __post_init__(self):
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


SEGMENT_TYPES = {c.type: c for c in (Straight, Accelerate, Turn, Climb, Rotate, Racetrack, Landing)}


@dataclass(frozen=True, kw_only=True)
class TrajectorySpec:
    """A whole flight: start state, vehicle, output rate, Earth model and segments."""

    name: str
    rate_hz: float = 200.0
    earth: str = "wgs84"
    start: Start
    vehicle: Vehicle = field(default_factory=Vehicle)
    segments: tuple

    def __post_init__(self):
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
        d["segment"] = [{"type": s.type, **to_dict(s)} for s in self.segments]
        del d["segments"]
        return dump_toml(d)

    @property
    def traj_id(self):
        """``<name>-<6 hex of the canonical TOML's sha256>``."""
        return f"{self.name}-{content_hash(self.to_toml())}"


_TOP_KEYS = {"name", "rate_hz", "earth", "start", "vehicle", "segment"}


def spec_from_dict(data, source):
    """Validate a parsed TOML dict into a :class:`TrajectorySpec` (errors name file and key)."""
    check_keys(data, _TOP_KEYS, "the top level", source)
    for key in ("name", "start", "segment"):
        if key not in data:
            raise UavfusionError(f"missing required key `{key}` at the top level of {source}")
    start = build(Start, data["start"], where="[start]", source=source)
    vehicle = build(Vehicle, data.get("vehicle", {}), where="[vehicle]", source=source)
    raw = data["segment"]
    if not isinstance(raw, list):
        raise UavfusionError(f"`segment` in {source} must be an array of tables [[segment]]")
    segments = []
    for i, seg in enumerate(raw):
        if not isinstance(seg, dict) or "type" not in seg:
            raise UavfusionError(f"missing required key `type` in segment {i} of {source}")
        kind = seg["type"]
        if kind not in SEGMENT_TYPES:
            raise UavfusionError(f"unknown segment type `{kind}` in segment {i} of {source}"
                                 f"{suggest(str(kind), SEGMENT_TYPES)} (one of "
                                 f"{', '.join(SEGMENT_TYPES)})")
        segments.append(build(SEGMENT_TYPES[kind], seg, where=f"segment {i} ({kind})",
                              source=source, extra=("type",)))
    top = {k: data[k] for k in ("name", "rate_hz", "earth") if k in data}
    return build(TrajectorySpec, {**top, "start": start, "vehicle": vehicle,
                                  "segments": tuple(segments)}, where="the top level",
                 source=source)


def load_spec(path):
    """Read and validate a trajectory spec TOML file."""
    return spec_from_dict(load_toml(path), str(path))


def spec_from_toml(text, source="<spec>"):
    import tomllib

    return spec_from_dict(tomllib.loads(text), source)
