"""The sensors file: which sensors, their true error parameters, and what a filter sees.

::

    [imu]  preset = "consumer"   gyro_bias_instability = 2.2e-5   rate_hz = 100
           gyro_bias_instability_tau_s = 500   noise_density_convention = "allan"
    [gps]  pos_sigma_h_m = 2.5   pos_tau_s = 60   rate_hz = 5   outages = [[300, 330]]
    [baro] quantization_m = 0.1   bias_m = 30
    [mag]  declination_deg = 1.2 inclination_deg = 55 intensity_ut = 45
    [[gps.fault]]  kind = "ramp"  start_s = 120  duration_s = 60  rate_mps = 0.5

Model keys are the fields of each sensor's params dataclass (a preset fills them first, the
user's values override it).  Selection keys (``rate_hz``, ``phase_s``, ``dropout``,
``outages``) do not change the dense generation; they say what a fusion run is fed (the
IMU's ``rate_hz`` decimates by integration, :func:`uavfusion.sensors.select.select_imu`).
``fault`` (an array of tables) lists the sensor's faults, :mod:`uavfusion.sensors.faults`;
they are part of the model (and of its hash only when there are any).
"""

import math
from dataclasses import dataclass, fields

from uavfusion.frames import UavfusionError
from uavfusion.frames.config import (
    build,
    content_hash,
    dump_toml,
    load_toml,
    require,
    suggest,
    to_dict,
)
from uavfusion.sensors import faults


def _discover():
    """Every sensor module's ``MODEL`` (:class:`uavfusion.sensors.SensorModel`), by name (the
    module's), in their ``order``."""
    import importlib
    import pkgutil

    import uavfusion.sensors as pkg

    found = {}
    for m in pkgutil.iter_modules(pkg.__path__):
        model = getattr(importlib.import_module(f"{pkg.__name__}.{m.name}"), "MODEL", None)
        if model is not None:
            found[m.name] = model
    return dict(sorted(found.items(), key=lambda kv: (kv[1].order, kv[0])))


#: name -> :class:`uavfusion.sensors.SensorModel` of every sensor module
MODELS = _discover()
#: sensors a generation has unless a sensors file says otherwise
DEFAULT_SENSORS = ("imu", "gps", "baro", "mag")
DEFAULT_PRESET = {"imu": "consumer"}


@dataclass(frozen=True, kw_only=True)
class Selection:
    """What a filter sees of a dense stream: update rate, phase, random loss, outages."""

    rate_hz: float | None = None  #: None: every dense sample
    phase_s: float = 0.0  #: time of the first selected sample
    dropout: float = 0.0  #: probability that a selected sample is lost
    outages: tuple = ()  #: ((t0, t1), ...) windows with no samples (s)

    def __post_init__(self):
        if self.rate_hz is not None:
            require(isinstance(self.rate_hz, int | float) and self.rate_hz > 0, "rate_hz",
                    f"must be a positive number, got {self.rate_hz!r}")
        require(isinstance(self.phase_s, int | float) and self.phase_s >= 0, "phase_s",
                "must be zero or positive")
        require(isinstance(self.dropout, int | float) and 0 <= self.dropout < 1, "dropout",
                f"must be a probability in [0, 1), got {self.dropout!r}")
        for w in self.outages:
            require(isinstance(w, list | tuple) and len(w) == 2 and all(
                isinstance(x, int | float) and math.isfinite(x) for x in w) and 0 <= w[0] < w[1],
                "outages", f"each outage is [t0, t1] with 0 <= t0 < t1, got {w!r}")


SELECT_KEYS = {f.name for f in fields(Selection)}
#: keys of older sensors files, renamed when the bias instability became the Allan floor
RENAMED = {f"{k}_bias_tau_s": f"{k}_bias_instability_tau_s" for k in ("gyro", "accel")}


@dataclass(frozen=True)
class SensorSpec:
    """One sensor: its model parameters (true errors) and the selection a filter sees."""

    name: str
    params: object
    preset: str | None
    selection: Selection
    faults: tuple = ()  #: of sensors.faults.Fault, in the order they act

    def model_toml(self):
        d = {"sensor": self.name, "preset": self.preset or "", "params": to_dict(self.params)}
        if self.faults:  # absent when fault-free: the hashes of existing generations hold
            d["fault"] = [faults.fault_dict(f) for f in self.faults]
        return dump_toml(d)

    @property
    def config_hash(self):
        """Hash of the model only: changing the rate or the outages keeps the generation."""
        return content_hash(self.model_toml(), 12)

    def simulate(self, truth, rng):
        return MODELS[self.name].simulate(truth, self.params, rng)


@dataclass(frozen=True)
class SensorsConfig:
    sensors: tuple  # of SensorSpec, in file order

    def __getitem__(self, name):
        for s in self.sensors:
            if s.name == name:
                return s
        raise KeyError(name)

    def names(self):
        return [s.name for s in self.sensors]

    def to_toml(self):
        d = {}
        for s in self.sensors:
            sel = {k: v for k, v in to_dict(s.selection).items() if v not in (None, [], ())}
            d[s.name] = {**({"preset": s.preset} if s.preset else {}), **to_dict(s.params),
                         **sel}
            if s.faults:
                d[s.name]["fault"] = [faults.fault_dict(f) for f in s.faults]
        return dump_toml(d)


def sensor_from_table(name, table, source, where=None):
    """Validate one sensor table (preset, model keys, selection keys) into a SensorSpec."""
    where = where or f"[{name}]"
    if name not in MODELS:
        raise UavfusionError(f"unknown sensor `{name}` in {source}{suggest(name, MODELS)} "
                             f"(one of {', '.join(MODELS)})")
    if not isinstance(table, dict):
        raise UavfusionError(f"{where} of {source} must be a table")
    cls, presets = MODELS[name].params, MODELS[name].presets
    model_keys = {f.name for f in fields(cls)}
    allowed = model_keys | SELECT_KEYS | {"preset", "fault"}
    for key in table:
        if key in RENAMED:
            raise UavfusionError(f"`{key}` in {where} of {source} was the Gauss-Markov "
                                 f"correlation time; give `{RENAMED[key]}`, the averaging "
                                 f"time of the Allan floor (1.89 x the correlation time)")
        if key not in allowed:
            raise UavfusionError(f"unknown key `{key}` in {where} of {source}"
                                 f"{suggest(key, allowed)}")
    preset = table.get("preset", DEFAULT_PRESET.get(name))
    if preset is not None and preset not in presets:
        raise UavfusionError(f"unknown preset `{preset}` in {where} of {source}"
                             f"{suggest(str(preset), presets)} (one of "
                             f"{', '.join(presets) or 'none for this sensor'})")
    values = dict(presets.get(preset, {})) if preset else {}
    values.update({k: v for k, v in table.items() if k in model_keys})
    params = build(cls, values, where=where, source=source)
    sel = build(Selection, {k: v for k, v in table.items() if k in SELECT_KEYS}, where=where,
                source=source)
    raw = table.get("fault", [])
    if isinstance(raw, dict):
        raw = [raw]
    if not isinstance(raw, list):
        raise UavfusionError(f"`fault` in {where} of {source} must be an array of tables "
                             f"[[{where.strip('[]')}.fault]]")
    flts = tuple(faults.fault_from_table(name, f, where=f"[[{where.strip('[]')}.fault]] {i}",
                                         source=source) for i, f in enumerate(raw))
    return SensorSpec(name, params, preset, sel, flts)


def sensors_from_dict(data, source):
    return SensorsConfig(tuple(sensor_from_table(n, t, source) for n, t in data.items()))


def default_config():
    """The four default sensors with their defaults (the consumer IMU)."""
    return sensors_from_dict({n: {} for n in DEFAULT_SENSORS}, "<defaults>")


def load_sensor_file(path):
    """Read a sensors TOML file (or the defaults for ``None``)."""
    if path is None:
        return default_config()
    data = load_toml(path)
    if not data:
        raise UavfusionError(f"{path}: no sensor tables (expected [imu], [gps], [baro], [mag])")
    return sensors_from_dict(data, str(path))
