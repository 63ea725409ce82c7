"""The filter registry, the common filter config and the output every filter returns.

A filter type registers itself with :func:`register`; it is then built from a ``[filter]``
TOML table by :func:`filter_from_table` and checked by the shared contract battery in
``tests/filters/test_contract.py`` (add a filter, it gets tested).  The contract:
``cls(config, assumed, rng)`` then ``run(streams) -> Output``, with every random draw from
``rng`` (a Generator the pipeline derives from trajectory, seed and filter id).

Every filter consumes the same :class:`Streams` (IMU and aiding measurements, in the time
order the fusion pipeline gives them) and fills the same :class:`Output`: one row per filter
step, with the navigation state, the covariance of its position / velocity / attitude
errors, bias estimates with their sigmas, and per update the innovation and NIS.
"""

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from uavfusion.filters import gpsins  # noqa: F401  (registers the aiding sensors)
from uavfusion.filters.aiding import REGISTRY as AIDS
from uavfusion.frames import UavfusionError
from uavfusion.frames.config import (
    build,
    content_hash,
    dump_toml,
    positive,
    require,
    suggest,
    to_dict,
)

REGISTRY = {}
#: the aiding sensors the filters fuse (:mod:`uavfusion.filters.aiding`), in the order every
#: table, recording and report lists them; with the IMU, what a filter may take
#: (``FUSABLE``)
AIDING = tuple(AIDS)
#: each aiding measurement's dimension: the degrees of freedom of its NIS
AIDING_DOF = {s: a.dim for s, a in AIDS.items()}
FUSABLE = ("imu", *AIDING)


def register(type_name, config_cls):
    """Class decorator: register a filter class under ``type_name`` with its config class."""
    def deco(cls):
        REGISTRY[type_name] = (config_cls, cls)
        cls.type_name = type_name
        return cls
    return deco


@dataclass(frozen=True, kw_only=True)
class FilterConfig:
    """Keys every filter has.  Scales multiply the assumed model (1 = the generation's)."""

    type: str
    name: str = ""
    sensors: tuple = ("imu", "gps", "baro")
    gate_prob: float = 0.9999  #: chi-square gate: reject an update whose NIS is beyond it
    process_noise_scale: float = 1.0
    measurement_noise_scale: float = 1.0
    init_pos_sigma_m: float = 0.0  #: 0: from the GPS model
    init_vel_sigma_mps: float = 0.0  #: 0: from the GPS model
    #: the sensors the filter can fuse (on an imported log it fuses all of these it has)
    fusable: ClassVar[tuple] = FUSABLE

    def __post_init__(self):
        for s in self.sensors:
            require(s in FUSABLE, "sensors", f"unknown sensor `{s}`"
                    f"{suggest(str(s), FUSABLE)} (filters fuse {', '.join(FUSABLE)})")
            require(s in self.fusable, "sensors", f"a `{self.type}` filter does not fuse `{s}` "
                    f"(it fuses {', '.join(self.fusable)})")
        require(0.5 < self.gate_prob <= 1.0, "gate_prob", "must be in (0.5, 1]")
        positive(self.process_noise_scale, "process_noise_scale")
        positive(self.measurement_noise_scale, "measurement_noise_scale")

    def to_toml(self):
        return dump_toml(to_dict(self))

    @property
    def filter_id(self):
        return f"{self.name or self.type}-{content_hash(self.to_toml())}"


def filter_from_table(table, source="<filter>", where="[filter]"):
    """Validate a ``[filter]`` table into ``(config, filter class)``."""
    if not isinstance(table, dict) or "type" not in table:
        raise UavfusionError(f"missing required key `type` in {where} of {source} (one of "
                             f"{', '.join(sorted(REGISTRY))})")
    kind = table["type"]
    if kind not in REGISTRY:
        raise UavfusionError(f"unknown filter type `{kind}` in {where} of {source}"
                             f"{suggest(str(kind), REGISTRY)} "
                             f"(one of {', '.join(sorted(REGISTRY))})")
    cfg_cls, cls = REGISTRY[kind]
    table = {**table}
    if "sensors" in table and isinstance(table["sensors"], list):
        table["sensors"] = tuple(table["sensors"])
    cfg = build(cfg_cls, table, where=where, source=source)
    return cfg, cls


@dataclass
class Streams:
    """What a filter sees, each stream sorted by time.

    ``imu``: ``t`` (n,), ``acc`` (n, 3), ``gyr`` (n, 3).  ``aiding``: sensor name -> its
    stream (:attr:`uavfusion.filters.aiding.Aiding.stream`; None when absent): ``gps``:
    ``t``, ``pos`` (m, 3) NED of the origin tangent plane, ``llh`` (m, 3) lat/lon (rad) and
    height, ``vel`` (m, 3); ``baro``: ``t``, ``alt`` (m,); ``mag``: ``t``, ``mag`` (m, 3)
    tesla.  ``origin``: (lat, lon, h) of the NED origin; ``flat``: flat-Earth navigation.
    """

    imu: dict | None
    aiding: dict
    origin: tuple
    flat: bool
    g_flat: float = 9.80665
    mag_field_n: np.ndarray | None = None
    step_times: np.ndarray | None = None  #: filter step times when there is no IMU

    def of(self, name):
        """The stream of sensor ``name`` with at least one sample, else None."""
        s = self.aiding.get(name)
        return s if s is not None and len(s["t"]) else None

    @property
    def gps(self):
        return self.aiding.get("gps")

    @property
    def baro(self):
        return self.aiding.get("baro")

    @property
    def mag(self):
        return self.aiding.get("mag")


@dataclass
class Output:
    """One row per filter step.  Missing quantities are NaN."""

    t: np.ndarray
    pos_n: np.ndarray  #: (n, 3) NED in the origin tangent plane
    vel_n: np.ndarray  #: (n, 3)
    q_nb: np.ndarray  #: (n, 4) [x, y, z, w]; NaN for filters without attitude
    P: np.ndarray  #: (n, 9, 9) covariance of [dp, dv, dtheta_n]; NaN blocks where absent
    biases: dict = field(default_factory=dict)  #: name -> (values (n,), sigmas (n,))
    nis: dict = field(default_factory=dict)  #: sensor -> (n,) NaN where no update
    rejected: dict = field(default_factory=dict)  #: sensor -> (n,) bool
    innovations: dict = field(default_factory=dict)  #: column name -> (n,)
    extras: dict = field(default_factory=dict)  #: e.g. PF particles for recordings
    diverged: str = ""  #: one line naming time and cause, or ""
    notes: list = field(default_factory=list)  #: lines for the summary (what was not observable)


def nearest_grid_steps(t, rate_hz):
    """Mask (n,) of the steps at times ``t`` (n,), sorted, nearest each time
    ``k / rate_hz`` (ties kept): the steps an output rate keeps besides its updates."""
    t = np.asarray(t, float)
    n = len(t)
    if n == 0:
        return np.zeros(0, bool)
    k = np.round(t * rate_hz)
    dist = np.abs(t - k / rate_hz)
    # the nearest step to each grid time: a run of equal k is contiguous in a sorted t
    start = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    best = np.minimum.reduceat(dist, start)
    return dist == np.repeat(best, np.diff(np.r_[start, n]))


def chi2_gate(gate_prob, dof):
    """The chi-square quantile ``gate_prob`` of ``dof`` degrees of freedom (inf at 1):
    ``2 P^-1(dof / 2, gate_prob)``, scipy.stats' ``chi2.ppf`` formula, without importing
    scipy.stats (a fusion worker does not)."""
    from scipy.special import gammaincinv

    return float("inf") if gate_prob >= 1.0 else float(2.0 * gammaincinv(dof / 2.0, gate_prob))


def aiding_gates(gate_prob, sensors=AIDING):
    """The chi-square gate thresholds (len(sensors),) of ``sensors`` at ``gate_prob``."""
    return np.array([chi2_gate(gate_prob, AIDING_DOF[s]) for s in sensors])
