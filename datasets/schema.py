"""Fixed column names of the store's tables (DESIGN.md), so any Parquet tool can read them, and
the fixed-point storage of the generations' noisy columns."""

import numpy as np

from uavfusion.frames.jit import njit
from uavfusion.sensors.config import MODELS

TRUTH = ["t", "pos_n", "pos_e", "pos_d", "vel_n", "vel_e", "vel_d", "q_x", "q_y", "q_z", "q_w",
         "roll", "pitch", "yaw", "acc_x", "acc_y", "acc_z", "gyr_x", "gyr_y", "gyr_z",
         "lat", "lon", "alt"]
#: the wind and the air-relative velocity (NED m/s), in every simulated truth written since
#: the wind model (older stores lack them: optional)
WIND = ["wind_n", "wind_e", "wind_d", "vel_air_n", "vel_air_e", "vel_air_d"]
FORCES = ["t", "F_x", "F_y", "F_z", "M_x", "M_y", "M_z"]
#: the columns every measurement table of a sensor has (its sensor module's ``MODEL``; the
#: true error terms, acc_bias_*, gyr_bias_*, err_*, bias, are there where the model has
#: them: simulated generations, not imported logs)
SENSORS = {n: list(m.columns) for n, m in MODELS.items()}


def expected_columns(kind, sensor=None, fmt=1):
    """The columns a table of ``kind`` (and ``sensor``) must have; a format-2 generation
    (``fmt``, its ``uavfusion.store_format``) has those of :data:`DERIVED` left out."""
    if kind in ("truth", "reference"):
        return ["t"] if kind == "reference" else TRUTH
    if kind == "forces":
        return FORCES
    if kind == "measurements":
        cols = SENSORS.get(sensor, ["t"])
        return cols if fmt < 2 else [c for c in cols if c not in DERIVED.get(sensor, ())]
    return ["t"]


#: the generations' storage format: 2 stores the noisy columns of a simulated generation as
#: integer multiples of a step (``uavfusion.fixed_point`` metadata: ``{column: step}``,
#: value = count x step, read back by ``datasets.store.read_columns``) and leaves out the
#: columns of :data:`DERIVED`
MEASUREMENTS_FORMAT = 2

#: the step of each fixed-point column (SI units): a number; ``("exact", param, fallback)``,
#: the sensor parameter whose quantization step the model's output is an exact multiple of
#: (lossless), or where it is 0 (no quantization) the ``fallback`` step (None: the column
#: stays float); ``("of", param, factor, fallback)``, ``factor`` times a parameter (the
#: fallback where it is 0).  GPS and baro steps are 1e-4 of the default models' noise or
#: finer (2.5 m and 0.1 m/s, 0.2 m, 0.3 uT); the true biases' a hundredth of the IMU's
#: bias stability (DESIGN.md, Throughput and store size).  Each sensor module declares its
#: rules (``MODEL.fixed_point``).
FIXED_POINT = {n: m.fixed_point for n, m in MODELS.items() if m.fixed_point}
#: columns a format-2 generation leaves out (derivable from the others and the truth: the
#: GPS's ``lat, lon, alt`` by ``sensors.gps.geodetic``, ``err_*`` as ``pos_*`` less the
#: truth ``latency_s`` earlier)
DERIVED = {"gps": ("err_n", "err_e", "err_d", "lat", "lon", "alt")}


def _step(rule, params):
    """``(step or None, exact)`` of a :data:`FIXED_POINT` rule for the sensor's params."""
    if rule is None or isinstance(rule, float):
        return rule, False
    value = float(getattr(params, rule[1], 0.0) or 0.0)
    if rule[0] == "exact":
        return (value, True) if value else (rule[2], False)
    return (rule[2] * value if value else rule[3]), False


def fixed_point(sensor, cols, params):
    """``(columns, steps)``: ``cols`` with the :data:`FIXED_POINT` columns of ``sensor`` as
    int32 / int64 counts and the step of each, and without its :data:`DERIVED` columns.

    An exact rule's column is encoded only where every value is a multiple of the step
    (saturated samples need not be: the column then stays float); ``round(x / step) *
    step`` of the others differs from ``x`` by at most half a step.
    """
    spec = FIXED_POINT.get(sensor, {})
    rules = {name: _step(spec.get(name), params) for name in cols}
    return to_fixed_point({k: v for k, v in cols.items() if k not in DERIVED.get(sensor, ())},
                          {k: s for k, (s, _) in rules.items() if s},
                          exact={k for k, (s, e) in rules.items() if e})


def to_fixed_point(cols, steps, *, exact=(), nulls=False):
    """``(columns, steps)``: ``cols`` with those named in ``steps`` (``{column: step}``) as
    int32 / int64 counts of their step (where the values are not too large for an int64),
    and the steps of those encoded.  ``exact``: columns encoded only where every value is
    a multiple of the step (else left float).  ``nulls``: NaN is stored as a null (a
    ``numpy.ma`` array; read back as NaN by ``datasets.store.read_columns``), where
    without it a column with a non-finite value stays float; a column with an infinity
    always does."""
    out, used = {}, {}
    for name, x in cols.items():
        step = steps.get(name)
        x = np.asarray(x)
        if not step or x.dtype.kind != "f":
            out[name] = x
            continue
        xf = x.astype(np.float64, copy=False)
        k = np.empty(len(xf))
        _rint_div(xf, float(step), k)
        nan = np.isnan(k)
        n_nan = int(np.count_nonzero(nan))
        if n_nan and not nulls:
            out[name] = x
            continue
        if n_nan:
            k[nan] = 0.0
        top = float(np.abs(k).max(initial=0.0))  # inf for an infinity
        if not top < 2.0**62 or (name in exact and not _multiples(k, xf, float(step))):
            out[name] = x
            continue
        k = k.astype(np.int64 if top >= 2**31 - 1 else np.int32)
        out[name] = np.ma.masked_array(k, nan) if n_nan else k
        used[name] = step
    return out, used


@njit(cache=True)
def _rint_div(x, step, out):
    """``out = rint(x / step)`` (a loop the compiler vectorizes)."""
    for i in range(x.shape[0]):
        out[i] = np.rint(x[i] / step)


@njit(cache=True)
def _multiples(k, x, step):
    """Whether every ``x`` is ``k`` steps exactly."""
    for i in range(k.shape[0]):
        if k[i] * step != x[i]:
            return False
    return True


def from_fixed_point(name, values, steps):
    """The float64 values of a column read back (count x step), or ``values`` itself."""
    step = steps.get(name)
    return values if step is None else values.astype(np.float64) * step
