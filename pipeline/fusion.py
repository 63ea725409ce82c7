"""Fusion runs: feed a generation's selected measurements to a filter, store every step.

The pipeline owns the truth, never the filter: a filter sees only :class:`Streams`.  After
the run, the estimates are compared with the truth (or an imported log's reference) to add
the errors' NEES to the table.  Every filter step is one row of
``estimates/trajectory=<id>/seed=<n>/filter=<filter_id>/estimates.parquet``.
"""

import dataclasses
import functools
import hashlib
import re
import time
import tomllib
from dataclasses import dataclass, field

import numpy as np

from uavfusion.datasets.schema import MEASUREMENTS_FORMAT, to_fixed_point
from uavfusion.datasets.store import (
    is_remote,
    parquet_metadata,
    read_columns,
    read_metadata,
    table_from_columns,
    write_table,
)
from uavfusion.filters import base
from uavfusion.filters.aiding import REGISTRY as AIDS
from uavfusion.filters.ekf import INS_MIN_RATE_HZ
from uavfusion.filters.model import assumed_from_params, maneuver_psd
from uavfusion.frames import UavfusionError
from uavfusion.frames import earth as E
from uavfusion.frames.attitude import quat_to_euler_fast
from uavfusion.frames.config import build
from uavfusion.frames.jit import njit
from uavfusion.pipeline.estimation_errors import (
    ERROR_COLUMNS,
    EVALUATED_COLUMNS,
    REFERENCE_TOLERANCE_S,
    error_columns,
    errors_vs_truth,
    nees_blocks,
    truth_at,
)
from uavfusion.pipeline.seeds import rng_for
from uavfusion.sensors.config import MODELS, Selection
from uavfusion.sensors.gps import geodetic as gps_geodetic

#: what a filter sees by default: each sensor model's rate (IMU 100 Hz, GPS 5 Hz, baro and
#: magnetometer 10 Hz)
DEFAULT_SELECTION = {n: Selection(rate_hz=m.rate_hz) for n, m in MODELS.items()
                     if m.rate_hz is not None}
#: the sensors whose default selection every run id hashes (those of the first store
#: format: stored runs keep their ids); another sensor's enters the id of a run fusing it
ID_SELECTION_SENSORS = ("imu", "gps", "baro", "mag")


#: an imported log's IMU faster than 1.5 times this (Hz) is averaged down to it (the
#: samples' means over each 10 ms: EKF2 predicts at 100 Hz): a 200-300 Hz log fuses in
#: half the time to the same accuracy (PX4 SITL 0.10 m, ArduPlane 4.6 0.12 m)
LOG_IMU_RATE_HZ = 100.0



def default_filter(store, traj_id, seed=0):
    """``(type, reason)``: the filter ``uavfusion fuse`` runs when none is named: the EKF,
    unless the IMU is missing or slower than :data:`INS_MIN_RATE_HZ`, then the KF (GPS and
    baro only), with the reason in one line."""
    if "imu" not in store.sensors(traj_id, seed):
        return "kf", "no IMU: the kf (GPS and baro)"
    t = read_columns(store.measurement_path(traj_id, seed, "imu"), ["t"])["t"]
    rate = 1.0 / float(np.median(np.diff(t))) if len(t) > 2 else 0.0
    if rate < INS_MIN_RATE_HZ:
        return "kf", (f"the IMU is logged at {rate:.1f} Hz, below the {INS_MIN_RATE_HZ:g} Hz "
                      "an INS needs: the kf (GPS and baro) instead of the ekf")
    return "ekf", ""


def _import_filters():
    # importing registers them
    from uavfusion.filters import ekf, ekf_loop, kf, pf, ukf  # noqa: F401


def filter_registry():
    _import_filters()
    return base.REGISTRY


def make_filter(table, source="<filter>", where="[filter]", have=None):
    """Validate a ``[filter]`` table into ``(config, class)``.  ``have``: the sensors an
    imported log has; a table that names no ``sensors`` then fuses all of them the filter
    can (a log's magnetometer included).  The pipeline's own key ``output_rate_hz`` is
    validated (:func:`output_rate`) and left out of the filter's config."""
    _import_filters()
    if isinstance(table, dict) and OUTPUT_RATE_KEY in table:
        output_rate(table, source, where)
        table = {k: v for k, v in table.items() if k != OUTPUT_RATE_KEY}
    kind = table.get("type") if isinstance(table, dict) else None
    if have is not None and "sensors" not in table and kind in base.REGISTRY:
        fusable = base.REGISTRY[kind][0].fusable
        table = {**table, "sensors": [s for s in fusable if s in have]}
    return base.filter_from_table(table, source, where)


#: the ``[[filter]]`` key of the rate (Hz) at which its estimates are stored
OUTPUT_RATE_KEY = "output_rate_hz"


def output_rate(table, source="<filter>", where="[filter]"):
    """The ``output_rate_hz`` of a ``[[filter]]`` table (Hz), or None (every step stored).

    The filter runs at its own rate (every IMU sample for the EKF); the estimates table
    keeps the step nearest each time ``k / output_rate_hz``, every step with a measurement
    update, reset or rejection, and each segment's first and the last step
    (:func:`output_rows`).  At the evaluation's score rate (``score_rate_hz``, 10 Hz by
    default) or a multiple of it, the evaluation scores the same rows as with every step
    stored (docs/DESIGN.md, Throughput and store size)."""
    if not isinstance(table, dict) or table.get(OUTPUT_RATE_KEY) is None:
        return None
    v = table[OUTPUT_RATE_KEY]
    if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v) or v <= 0:
        raise UavfusionError(f"`{OUTPUT_RATE_KEY}` in {where} of {source} must be a positive "
                             f"number (Hz), got {v!r}")
    return float(v)


def output_rows(out, rate_hz):
    """Indices of the steps of ``out`` (an :class:`~uavfusion.filters.base.Output`) stored at
    ``rate_hz`` (:func:`output_rate`): the nearest step to each time ``k / rate_hz`` (ties
    kept), every step with an update, rejection or reset, each segment's first step and the
    first and last steps."""
    t = np.asarray(out.t, float)
    n = len(t)
    if n == 0:
        return np.arange(0)
    keep = base.nearest_grid_steps(t, rate_hz)
    keep[0] = keep[-1] = True
    for v in out.nis.values():
        keep |= np.isfinite(v)
    for v in out.rejected.values():
        keep |= np.asarray(v, bool)
    for name in ("gps_reset",):
        if name in out.extras:
            keep |= np.asarray(out.extras[name], bool)
    if "segment" in out.extras and n:
        seg = np.asarray(out.extras["segment"])
        keep[1:] |= seg[1:] != seg[:-1]
    return np.flatnonzero(keep)


def take_rows(out, idx):
    """``out`` with only the steps ``idx`` (every per-step array and list sliced)."""
    n = len(out.t)

    def cut(v):
        if isinstance(v, np.ndarray) and v.ndim and v.shape[0] == n:
            return v[idx]
        if isinstance(v, list) and len(v) == n:
            return [v[i] for i in idx]
        return v

    return dataclasses.replace(
        out, t=out.t[idx], pos_n=out.pos_n[idx], vel_n=out.vel_n[idx], q_nb=out.q_nb[idx],
        P=out.P[idx], biases={k: (cut(v), cut(s)) for k, (v, s) in out.biases.items()},
        nis={k: cut(v) for k, v in out.nis.items()},
        rejected={k: cut(v) for k, v in out.rejected.items()},
        innovations={k: cut(v) for k, v in out.innovations.items()},
        extras={k: cut(v) for k, v in out.extras.items()})


def log_sensors(store, traj_id):
    """The sensors of an imported log (what its filters fuse by default), or None for a
    simulated trajectory (its filters fuse their configs' default sensors)."""
    return store.sensors(traj_id, 0) if store.is_log(traj_id) else None


@dataclass
class Trajectory:
    """What the pipeline knows of a stored trajectory."""

    traj_id: str
    truth: dict
    origin: tuple  # lat, lon (rad), h (m)
    flat: bool
    is_reference: bool = False  # the truth is the log's onboard estimate
    meta: dict = field(default_factory=dict)
    is_log: bool = False  # an imported log (its truth, if any, a simulator's, sampled sparsely)


#: the truth columns a fusion run reads (its errors, metrics and recording)
FUSION_TRUTH = ("t", "pos_n", "pos_e", "pos_d", "vel_n", "vel_e", "vel_d", "q_x", "q_y", "q_z",
                "q_w", "roll", "pitch", "yaw", "lat", "lon", "alt")

#: the estimates table's format: 2 adds ``output_rate_hz`` (rows at a stored rate) and
#: leaves out ``lat, lon, alt``; 3 stores the columns of :data:`ESTIMATES_STEPS` as
#: fixed-point counts (``uavfusion.fixed_point`` metadata, as the generations' format 2)
#: and leaves out the Euler angles (:data:`NOT_STORED`)
ESTIMATES_FORMAT = 3
#: columns of :func:`estimates_table` a stored table leaves out: ``frames.earth.
#: ned_to_geodetic`` of ``pos_*`` about the metadata's ``origin`` (:func:`geodetic_of`),
#: and ``frames.attitude.quat_to_euler_fast`` of ``q_*`` (:func:`read_estimates` gives both)
NOT_STORED = ("lat", "lon", "alt", "roll", "pitch", "yaw")

#: the resolution each stored estimates column keeps (SI units: s, m, m/s, rad, m/s^2,
#: rad/s; scale factors, NIS and NEES dimensionless), by full-match name pattern, first
#: match; a column matching none stays float32.  On the racetrack EKF (position sigma
#: 0.8 m, velocity 0.01 m/s, attitude 3e-3 rad, gyro bias 2e-5 rad/s, ...) the columns the
#: evaluation scores (errors, NEES, NIS, the protection levels' sigmas) keep 1e-5 of their
#: sigma or finer, so a metric moves less than 1e-6 relative; the rest 1e-3 of it or finer
#: (docs/DESIGN.md, Estimates in fixed point).  ``true_*`` biases take the generation's
#: own step where it has one (lossless: :func:`_estimates_steps`).
ESTIMATES_STEPS = (
    ("t", 1e-9),
    (r"pos_[ned]", 1e-4), (r"vel_[ned]", 1e-5), (r"q_[xyzw]", 1e-7),  # 2e-7 rad
    (r"err_pos_[ned]", 1e-5), (r"err_vel_[ned]", 1e-6), (r"err_(roll|pitch|yaw)", 1e-7),
    (r"pos_[ned]_std", 1e-5), (r"pos_ne_cov", 1e-7), (r"vel_[ned]_std", 2e-6),
    (r"(roll|pitch|yaw)_std", 2e-7),
    (r"(true_)?acc_bias_[xyz](_std)?", 1e-6), (r"(true_)?gyr_bias_[xyz]", 1e-9),
    (r"gyr_bias_[xyz]_std", 2e-9),
    (r"(acc|gyr)_scale_[xyz](_std)?", 1e-7), (r"gps_err_[ned](_std)?", 1e-3),
    (r"baro_bias(_std)?", 1e-3), (r"mag_heading_bias(_std)?", 1e-7),
    (r"gps_innov_pos_[ned]|baro_innov", 1e-4), (r"gps_innov_vel_[ned]", 1e-5),
    (r"mag_innov", 1e-7), (r"[a-z]+_nis", 1e-5), ("nees", 1e-4),
    (r"nees_(pos|vel|att)", 1e-2),
)


def load_trajectory(store, traj_id, columns=None):
    """The trajectory's truth (or an imported log's reference; None for a log with
    neither), origin and Earth model; ``columns``: only those of the truth (the ones it
    has)."""
    path = store.scoring_path(traj_id)
    is_log = store.is_log(traj_id)
    if path is None:
        if not is_log:
            raise UavfusionError(f"no truth for {traj_id} in {store.root}")
        spec = tomllib.loads(store.spec_path(traj_id).read_text())
        lat, lon, h = spec["origin"]
        return Trajectory(traj_id, None, (np.radians(lat), np.radians(lon), float(h)), False,
                          False, {}, True)
    truth = read_columns(path) if columns is None else _truth_columns(path, tuple(columns))
    is_ref = path == store.reference_path(traj_id)
    meta = read_metadata(path)
    if "origin" in meta:
        lat, lon, h = meta["origin"]
    else:
        spec = tomllib.loads(meta["spec"])
        lat, lon, h = (spec["start"][k] for k in ("lat_deg", "lon_deg", "alt_m"))
    flat = meta.get("earth", "wgs84") == "flat"
    return Trajectory(traj_id, truth, (np.radians(lat), np.radians(lon), float(h)), flat,
                      is_ref, meta, is_log)


_TRUTH_CACHE = {}


def _truth_columns(path, columns):
    """The ``columns`` (those the file has) of a truth table, read-only, kept for the next
    job of the same worker while the file is unchanged (the truth of a 10-minute flight is
    a sixth of a job's reading)."""
    if is_remote(path):  # an object's listing has no cheap change stamp: read it
        have = parquet_metadata(path).schema.names
        return read_columns(path, [c for c in columns if c in have])
    st = path.stat()
    key = (str(path), st.st_mtime_ns, st.st_size, columns)
    if key not in _TRUTH_CACHE:
        have = parquet_metadata(path).schema.names
        truth = read_columns(path, [c for c in columns if c in have])
        for v in truth.values():
            v.setflags(write=False)
        _TRUTH_CACHE.clear()
        _TRUTH_CACHE[key] = truth
    return dict(_TRUTH_CACHE[key])


def _sensor_params(meta, name):
    """The true params dataclass a generation was made with (from its metadata)."""
    cfg = tomllib.loads(meta["config"])
    return build(MODELS[name].params, cfg["params"], where=f"[{name}]", source="metadata")


#: the columns of each generation a fusion run reads (None: all; the IMU's true biases go
#: to the estimates table's ``true_*`` columns)
STREAM_COLUMNS = {"imu": None, **{s: ["t", *a.columns] for s, a in AIDS.items()}}


def load_streams(store, traj, seed, sensors, selection=None):
    """Selected measurement streams of one seed and the generation's true params.  An
    imported log's streams are taken whole unless a selection asks otherwise."""
    default = {k: Selection() for k in MODELS} if traj.is_log else DEFAULT_SELECTION
    selection = {**default, **(selection or {})}
    have = store.sensors(traj.traj_id, seed)
    if not have:
        raise UavfusionError(f"no measurements for seed {seed} of {traj.traj_id}; run "
                             f"`uavfusion generate {traj.traj_id} --seeds {seed}`")
    tables, params, dense_dt = {}, {}, None
    integrated = not traj.is_log  # a generation's IMU is decimated by integration
    for name in base.FUSABLE:
        # the magnetometer is read even when not fused: it can initialize the heading
        if name not in have or (name not in sensors and name != "mag"):
            tables[name], params[name] = None, None
            continue
        path = store.measurement_path(traj.traj_id, seed, name)
        want = STREAM_COLUMNS.get(name)
        if want is not None:
            stored = set(parquet_metadata(path).schema.names)
            want = [c for c in want if c in stored]
        cols = read_columns(path, want)
        meta = read_metadata(path)
        if int(meta.get("store_format", 1)) > MEASUREMENTS_FORMAT:
            raise UavfusionError(f"{path}: generation format {meta['store_format']} is newer than "
                                 f"this uavfusion reads ({MEASUREMENTS_FORMAT}): upgrade it")
        params[name] = _sensor_params(meta, name) if "config" in meta else None
        if len(cols["t"]) > 1 and name == "imu":
            dense_dt = float(np.median(np.diff(cols["t"])))
        from uavfusion.sensors.select import select

        sel = selection.get(name, Selection())
        if name == "imu" and traj.is_log and sel.rate_hz is None and len(cols["t"]) > 2 and \
                np.median(np.diff(cols["t"])) < 1.0 / (1.5 * LOG_IMU_RATE_HZ):
            # a fast logged IMU is integrated down to the rate EKF2 predicts at
            sel = dataclasses.replace(sel, rate_hz=LOG_IMU_RATE_HZ)
        tables[name] = select(cols, sel, rng_for(traj.traj_id, seed, name, "loss"), name=name)
        if name == "gps" and "lat" not in tables[name]:  # derivable (schema.DERIVED)
            g = tables[name]
            g.update(gps_geodetic(g["t"], traj.truth, params[name].latency_s,
                                  np.column_stack([g["pos_n"], g["pos_e"], g["pos_d"]])))
    missing = [s for s in sensors if s not in have]
    if missing:
        raise UavfusionError(f"seed {seed} of {traj.traj_id} has no {', '.join(missing)} "
                             f"measurements (has {', '.join(have)})")
    dense_dt = dense_dt or (float(np.median(np.diff(traj.truth["t"]))))
    # the IMU stream holds means over its intervals (sensors.select.select_imu): the noise
    # the filter sees is that of the interval, not of one dense sample
    imu_dt = (float(np.median(tables["imu"]["interval_s"])) if tables["imu"] is not None
              and len(tables["imu"]["t"]) else dense_dt)
    assumed = assumed_from_params(params["imu"], params["gps"], params["baro"], params["mag"],
                                  dense_dt, imu_dt, others={s: params[s] for s in base.AIDING
                                                            if tables[s] is not None})
    if traj.is_log and tables["gps"] is not None:  # the log's own maneuvers, for the KF / PF
        g = tables["gps"]
        assumed = dataclasses.replace(assumed, maneuver_psd=maneuver_psd(
            g["t"], np.column_stack([g["vel_n"], g["vel_e"], g["vel_d"]])))
    for name in base.FUSABLE:
        # every measurement is fused at its time of validity, the stamp less the sensor's
        # latency: offline, what a delayed-horizon filter (PX4's EKF2) fuses at its horizon
        lag = assumed.latency(name)
        if tables[name] is not None and lag:
            tables[name] = {**tables[name], "t": np.asarray(tables[name]["t"]) - lag}
    imu = tables["imu"]
    gps = tables["gps"]
    streams = base.Streams(
        # a generation's IMU is decimated by integration (interval means); a log's samples
        # are instantaneous (ArduPilot's IMU message, PX4's logged sub-sample), and stay so
        # when a few are averaged (above 1.5 x LOG_IMU_RATE_HZ): their means are no exact
        # interval means (taken as such, without the sampling noise, the PX4 log of 200 Hz
        # read GPS NIS 23 and reset 6 times)
        imu=None if imu is None else dict(
            t=imu["t"], acc=np.column_stack([imu[f"acc_{a}"] for a in "xyz"]),
            gyr=np.column_stack([imu[f"gyr_{a}"] for a in "xyz"]),
            interval_mean=integrated),
        aiding={s: None if tables[s] is None else AIDS[s].stream(tables[s])
                for s in base.AIDING},
        origin=traj.origin, flat=traj.flat,
        g_flat=float(E.gravity(traj.origin[0], traj.origin[2])),
        mag_field_n=None if params["mag"] is None else params["mag"].field_n())
    if imu is None and gps is not None:
        streams.step_times = gps["t"]
    return streams, assumed, tables


def estimates_table(out, traj, imu_table=None):
    """Columns of the estimates table for an :class:`Output` (with the errors against the
    truth and their NEES) and the NEES's degrees of freedom.

    Row by row: the table of some steps is those rows of the table of every step.  The
    geodetic position ``lat, lon, alt`` is not stored (:data:`NOT_STORED`)."""
    cols = {"t": out.t}
    for i, a in enumerate(("pos_n", "pos_e", "pos_d")):
        cols[a] = out.pos_n[:, i]
    for i, a in enumerate(("vel_n", "vel_e", "vel_d")):
        cols[a] = out.vel_n[:, i]
    for i, a in enumerate(("q_x", "q_y", "q_z", "q_w")):
        cols[a] = out.q_nb[:, i]
    has_att = bool(np.any(np.isfinite(out.q_nb)))  # the filter estimates an attitude
    rpy = quat_to_euler_fast(np.ascontiguousarray(out.q_nb))  # NaN rows stay NaN
    for i, a in enumerate(("roll", "pitch", "yaw")):
        cols[a] = rpy[:, i]
    lat, lon, h = E.ned_to_geodetic(out.pos_n, *traj.origin)
    cols["lat"], cols["lon"], cols["alt"] = np.degrees(lat), np.degrees(lon), h
    sd = np.sqrt(np.abs(np.diagonal(out.P, axis1=1, axis2=2)))
    cols["pos_ne_cov"] = out.P[:, 0, 1]  # for horizontal protection levels
    for i, a in enumerate(("pos_n", "pos_e", "pos_d", "vel_n", "vel_e", "vel_d")):
        cols[f"{a}_std"] = sd[:, i]
    # Euler sigmas through the Jacobian d(roll, pitch, yaw) / d(theta_n)
    if has_att:
        y, p = rpy[:, 2], rpy[:, 1]
        cy, sy, cp, tp = np.cos(y), np.sin(y), np.cos(p), np.tan(p)
        J = np.zeros((len(y), 3, 3))
        J[:, 0, 0], J[:, 0, 1] = cy / cp, sy / cp
        J[:, 1, 0], J[:, 1, 1] = -sy, cy
        J[:, 2, 0], J[:, 2, 1], J[:, 2, 2] = cy * tp, sy * tp, 1.0
        esd = np.sqrt(np.abs(_jpjt_diagonal(J, out.P)))
    else:
        esd = np.full((len(out.t), 3), np.nan)
    for i, a in enumerate(("roll", "pitch", "yaw")):
        cols[f"{a}_std"] = esd[:, i]
    for name, (v, s) in out.biases.items():
        cols[name] = v
        cols[f"{name}_std"] = s
    for s, v in out.nis.items():
        cols[f"{s}_nis"] = v
        cols[f"{s}_rejected"] = out.rejected[s]
    cols.update(out.innovations)
    for name in ("gps_reset", "segment"):  # the INS filters' lock-out resets and segments
        if name in out.extras:
            cols[name] = np.asarray(out.extras[name])
    if traj.truth is None:  # nothing to score against
        err = np.full((len(out.t), 9), np.nan)
        cols.update({c: np.full(len(out.t), np.nan) for c in ERROR_COLUMNS})
    else:
        err, tr = errors_vs_truth(out, traj.truth)
        cols.update(error_columns(out.t, err, rpy, tr,
                                  traj.truth["t"] if traj.is_log else None))
    dof = 9 if has_att else 6
    blocks = {"nees": range(dof), "nees_pos": [0, 1, 2], "nees_vel": [3, 4, 5]}
    if has_att:
        blocks["nees_att"] = [6, 7, 8]
    cols.update(zip(blocks, nees_blocks(err, out.P, list(blocks.values())), strict=True))
    if not has_att:
        cols["nees_att"] = np.full(len(out.t), np.nan)
    if imu_table is not None and "gyr_bias_x" in imu_table and "gyr_bias_x" in out.biases:
        it = imu_table["t"]
        j = np.clip(np.searchsorted(it, out.t), 0, len(it) - 1)
        for q in ("gyr_bias", "acc_bias"):
            for a in "xyz":
                cols[f"true_{q}_{a}"] = np.asarray(imu_table[f"{q}_{a}"])[j]
    return cols, dof


@dataclass
class FusionResult:
    traj_id: str
    seed: int
    filter_id: str
    columns: dict
    nees_dof: int
    seconds: float
    steps: int
    diverged: str
    gps: dict | None
    path: object = None
    output: object = None
    metrics: dict = field(default_factory=dict)
    #: the autopilot's estimate against a simulator log's truth (set by ``uavfusion fuse``)
    onboard: dict | None = None
    notes: list = field(default_factory=list)  #: what the run could not observe
    smoothed: object = None  #: the RTS-smoothed run's FusionResult (``smooth=True``)


#: the modules whose code makes a run's numbers: the filters, what they are fed, the errors
CODE_MODULES = ("filters", "pipeline/fusion.py", "pipeline/estimation_errors.py",
                "sensors/select.py", "sensors/config.py", "frames")


@functools.cache
def code_key():
    """A hash of the source of :data:`CODE_MODULES`: stored runs made by other code are
    stale (a resumed experiment re-runs them rather than mixing two versions' numbers)."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for name in CODE_MODULES:
        p = root / name
        for f in sorted(p.rglob("*.py")) if p.is_dir() else [p]:
            h.update(f.relative_to(root).as_posix().encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:12]


def generation_key(store, traj_id, seed, metas=None):
    """The sensor-config hashes of a seed's generation (a job's estimates are stale once
    the measurements are regenerated from another config); ``metas``: its files' metadata
    (:func:`generation_metadata`) when already read."""
    metas = generation_metadata(store, traj_id, seed) if metas is None else metas
    return {s: m.get("config_hash") for s, m in metas.items()}


def generation_metadata(store, traj_id, seed):
    """``{sensor: metadata}`` of a seed's generation files."""
    return {s: read_metadata(store.measurement_path(traj_id, seed, s))
            for s in store.sensors(traj_id, seed)}


def run_selection(selection, sensors):
    """What a run fusing ``sensors`` is fed: ``selection`` over the default selection of
    :data:`ID_SELECTION_SENSORS` and of ``sensors``."""
    return {**{k: v for k, v in DEFAULT_SELECTION.items()
               if k in ID_SELECTION_SENSORS or k in sensors}, **(selection or {})}


def selection_toml(selection, sensors=()):
    """Canonical TOML of what the filter sees (:func:`run_selection`)."""
    from uavfusion.frames.config import dump_toml, to_dict

    sel = run_selection(selection, sensors)
    return dump_toml({k: to_dict(v) for k, v in sorted(sel.items())})


def run_id(cfg, selection, output_rate_hz=None):
    """The filter id of a run: the filter's name and a hash of its config, of what it sees
    and of its ``output_rate_hz`` (when set), so the same filter fed other rates or
    outages, or stored at another rate, is stored apart."""
    from uavfusion.frames.config import content_hash

    text = cfg.to_toml() + selection_toml(selection, cfg.sensors)
    if output_rate_hz is not None:
        text += f"{OUTPUT_RATE_KEY} = {float(output_rate_hz)!r}\n"
    return f"{cfg.name or cfg.type}-{content_hash(text)}"


def table_run_id(table, source, selection, have=None):
    """``(name, filter id)`` of a ``[[filter]]`` table (what an experiment's jobs and its
    evaluation look the run up by)."""
    cfg, _ = make_filter(table, source, have=have)
    return cfg.name or cfg.type, run_id(cfg, selection, output_rate(table, source))


def run_fusion(store, traj_id, seed, table, *, source="<filter>", selection=None, write=True,
               recorder=None, smooth=False):
    """Run one filter on one seed and (by default) store its estimates table; with
    ``smooth``, also its RTS-smoothed run (:mod:`uavfusion.filters.smoother`) as the filter
    ``<filter id>-rts``, returned as the result's ``smoothed``."""
    traj = load_trajectory(store, traj_id, columns=FUSION_TRUTH)
    cfg, cls = make_filter(table, source, have=log_sensors(store, traj_id))
    rate = output_rate(table, source)
    filter_id = run_id(cfg, selection, rate)
    streams, assumed, tables = load_streams(store, traj, seed, cfg.sensors, selection)
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):  # small matrices: more BLAS threads only cost time
        flt = cls(cfg, assumed, rng_for(traj_id, seed, "filter", filter_id))
        kwargs = {}
        if recorder is not None:
            recorder.start(traj_id, seed, filter_id, traj, streams)
            if hasattr(flt, "keep_particles"):
                flt.keep_particles = True
            if recorder.live and "on_chunk" in flt.run.__code__.co_varnames:
                # a live viewer follows the run chunk by chunk
                def on_chunk(part):
                    cols, _ = estimates_table(part, traj, tables["imu"])
                    recorder.chunk(cols, part)
                kwargs["on_chunk"] = on_chunk
        if smooth:
            _smoothable(cfg, flt)
            flt.record_smoother = True
        elif rate is not None and recorder is None and hasattr(flt, "output_rate_hz"):
            flt.output_rate_hz = rate  # the filter outputs only the steps stored
        t0 = time.perf_counter()
        out = flt.run(streams, **kwargs)
        seconds = time.perf_counter() - t0
        if smooth:
            from uavfusion.filters.smoother import smooth as rts_smooth

            t1 = time.perf_counter()
            s_out = rts_smooth(out)
            s_seconds = time.perf_counter() - t1
            out.extras.pop("smoother")
    cols, stored, dof = _tables(out, traj, tables, rate, every_step=recorder is not None)
    res = FusionResult(traj_id, seed, filter_id, cols, dof, seconds, len(out.t),
                       out.diverged, tables["gps"], output=out, notes=out.notes)
    res.metrics = run_metrics(stored, tables["gps"], traj.truth, dof, sparse_truth=traj.is_log)
    if write:
        res.path = _write_estimates(store, traj, seed, cfg, filter_id, selection, rate, out,
                                    stored, dof, {})
    if smooth:
        res.smoothed = _smoothed_result(store, traj, seed, cfg, filter_id, selection, rate,
                                        s_out, s_seconds, tables, write)
    if recorder is not None:
        recorder.finish(res)
    return res


def _tables(out, traj, tables, rate, every_step=False):
    """The estimates table of every step (``cols``) and of the stored steps (``stored``: at
    the output rate, :func:`output_rows`), and the NEES dof."""
    rows = None if rate is None else output_rows(out, rate)
    if rows is None or every_step:  # a recording holds every step
        cols, dof = estimates_table(out, traj, tables["imu"])
        stored = cols if rows is None else {k: v[rows] for k, v in cols.items()}
    else:  # the table is made of the stored steps only (it is row by row)
        stored, dof = estimates_table(take_rows(out, rows), traj, tables["imu"])
        cols = stored
    return cols, stored, dof


def _write_estimates(store, traj, seed, cfg, filter_id, selection, rate, out, stored, dof,
                     extra):
    """Store a run's estimates (``stored`` columns, metadata ``extra`` added); its path."""
    gens = generation_metadata(store, traj.traj_id, seed)
    gen_steps = gens.get("imu", {}).get("fixed_point")
    meta = {"kind": "estimates", "trajectory": traj.traj_id, "seed": seed,
            "filter": filter_id, "filter_type": cfg.type, "filter_name": cfg.name or cfg.type,
            "config": cfg.to_toml(), "selection_toml": selection_toml(selection, cfg.sensors),
            "diverged": out.diverged or "", "nees_dof": dof, "notes": out.notes,
            "scored": traj.truth is not None,
            "reference": traj.is_reference,
            "generation": generation_key(store, traj.traj_id, seed, gens), "code": code_key(),
            "store_format": ESTIMATES_FORMAT, "output_rate_hz": rate,
            "origin": [float(np.degrees(traj.origin[0])), float(np.degrees(traj.origin[1])),
                       float(traj.origin[2])],
            "selection": {k: v.rate_hz for k, v in run_selection(selection,
                                                                 cfg.sensors).items()},
            **extra}
    path = store.estimates_path(traj.traj_id, seed, filter_id)
    stored = {k: v for k, v in stored.items() if k not in NOT_STORED}
    cols, steps = to_fixed_point(stored, _estimates_steps(tuple(stored), gen_steps),
                                 nulls=True)
    meta["fixed_point"] = steps
    write_table(path, table_from_columns(cols, meta, float32=_float32(cols)),
                plain=_piecewise_constant(cols) + [c for c in EVALUATED_COLUMNS
                                                   if c in cols and c not in steps], level=3,
                statistics=["t"])
    return path


@functools.cache
def _step_of(name):
    return next((s for pat, s in ESTIMATES_STEPS if re.fullmatch(pat, name)), None)


def _estimates_steps(names, gen_steps=None):
    """``{column: step}`` of :data:`ESTIMATES_STEPS` for the columns ``names``; a ``true_*``
    bias at the generation's step of its column (``gen_steps``, the IMU file's
    ``fixed_point`` metadata) where it has one."""
    gen_steps = gen_steps or {}
    out = {}
    for n in names:
        step = gen_steps.get(n[5:]) if n.startswith("true_") else None
        step = step or _step_of(n)
        if step:
            out[n] = step
    return out


def _piecewise_constant(cols):
    """The integer columns most of whose steps repeat the last value (a filter's bias
    estimates between updates): plain-encoded, zstd takes the repeats, where delta
    encoding packs each miniblock at the width of its update's jump (3x larger)."""
    out = []
    for name, v in cols.items():
        v = np.ma.getdata(v)
        if v.dtype.kind == "i" and len(v) > 1 and 2 * _changes(v) < len(v):
            out.append(name)
    return out


@njit(cache=True)
def _jpjt_diagonal(J, P):
    """The diagonal of ``J_r P_r J_r^T`` (n, 3) for each row's (3, 3) ``J`` and the attitude
    block ``P[r, 6:9, 6:9]``, summed in the order of numpy's ``J @ B @ J^T``."""
    n = J.shape[0]
    out = np.empty((n, 3))
    A = np.empty((3, 3))
    for r in range(n):
        for i in range(3):
            for k in range(3):
                s = 0.0
                for j in range(3):
                    s += J[r, i, j] * P[r, 6 + j, 6 + k]
                A[i, k] = s
        for i in range(3):
            s = 0.0
            for k in range(3):
                s += A[i, k] * J[r, i, k]
            out[r, i] = s
    return out


@njit(cache=True)
def _changes(v):
    """How many of ``v[1:]`` differ from the value before."""
    n = 0
    for i in range(1, v.shape[0]):
        n += v[i] != v[i - 1]
    return n


def _smoothable(cfg, flt):
    if not getattr(flt, "smoothable", False):
        from uavfusion.filters.smoother import SMOOTHABLE

        raise UavfusionError(f"filter {cfg.name or cfg.type} ({cfg.type}) has no smoother "
                             f"(smoothing: {', '.join(SMOOTHABLE)})")


def _smoothed_result(store, traj, seed, cfg, filter_id, selection, rate, out, seconds, tables,
                     write):
    """The :class:`FusionResult` of a smoothed run, stored as ``<filter_id>-rts`` (at the
    filter's output rate)."""
    from uavfusion.filters.smoother import SUFFIX

    fid = filter_id + SUFFIX
    cols, stored, dof = _tables(out, traj, tables, rate)
    res = FusionResult(traj.traj_id, seed, fid, cols, dof, seconds, len(out.t), out.diverged,
                       tables["gps"], output=out, notes=out.notes)
    res.metrics = run_metrics(stored, tables["gps"], traj.truth, dof, sparse_truth=traj.is_log)
    if write:
        res.path = _write_estimates(
            store, traj, seed, cfg, fid, selection, rate, out, stored, dof,
            {"filter_name": (cfg.name or cfg.type) + SUFFIX, "smoothed": filter_id,
             "smoothing_s": seconds})
    return res


def read_estimates(path, columns=None):
    """A stored estimates table as ``{column: float64 array}`` (``datasets.store.
    read_columns``: fixed-point counts as count x step, nulls as NaN) with the columns a
    stored table leaves out (:data:`NOT_STORED`) derived: ``roll, pitch, yaw`` (rad) from the
    quaternion, ``lat, lon`` (deg) and ``alt`` (m) from ``pos_*`` about the metadata's
    origin.  ``columns``: only those (None: all)."""
    want = None if columns is None else list(columns)
    derive = set(NOT_STORED) if want is None else set(want) & set(NOT_STORED)
    have = set(parquet_metadata(path).schema.names)
    derive -= have
    read = None if want is None else [c for c in dict.fromkeys(want + [
        *(("q_x", "q_y", "q_z", "q_w") if derive & {"roll", "pitch", "yaw"} else ()),
        *(("pos_n", "pos_e", "pos_d") if derive & {"lat", "lon", "alt"} else ())]) if c in have]
    cols = read_columns(path, read)
    if derive & {"roll", "pitch", "yaw"} and "q_w" in cols:
        q = np.column_stack([cols[c] for c in ("q_x", "q_y", "q_z", "q_w")])
        rpy = quat_to_euler_fast(np.ascontiguousarray(q))  # NaN rows stay NaN
        cols.update(zip(("roll", "pitch", "yaw"), rpy.T, strict=True))
    meta = read_metadata(path) if derive & {"lat", "lon", "alt"} else {}
    if "origin" in meta and "pos_n" in cols:
        cols["lat"], cols["lon"], cols["alt"] = geodetic_of(cols, meta)
    return cols if want is None else {c: cols[c] for c in want if c in cols}


def geodetic_of(cols, meta):
    """``(lat, lon)`` (deg) and height (m) of an estimates table's ``pos_*`` columns, from
    the ``origin`` (lat, lon deg, h m) of its metadata (format 2 on)."""
    lat0, lon0, h0 = meta["origin"]
    lat, lon, h = E.ned_to_geodetic(np.column_stack([cols["pos_n"], cols["pos_e"],
                                                     cols["pos_d"]]),
                                    np.radians(lat0), np.radians(lon0), float(h0))
    return np.degrees(lat), np.degrees(lon), h


def _float32(cols):
    """The columns stored as float32: all floats not in fixed point (:data:`ESTIMATES_STEPS`)
    but the time and the position (float64: metres on a tangent plane kilometres wide)."""
    keep64 = {"t", "pos_n", "pos_e", "pos_d"}
    return {c for c, v in cols.items() if c not in keep64 and np.asarray(v).dtype == np.float64}


def _rms(x):
    x = np.asarray(x, float)
    x = x[np.all(np.isfinite(x), axis=-1)] if x.ndim > 1 else x[np.isfinite(x)]
    return float(np.sqrt(np.mean(np.sum(x**2, axis=-1) if x.ndim > 1 else x**2))) if len(
        x) else float("nan")


def _nanmean(x):
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.mean(x)) if len(x) else float("nan")


def error_metrics(cols):
    """The RMSE metrics of one run (:func:`~uavfusion.pipeline.scoring.rmse_metrics`, the
    evaluation's) over its ``err_*`` columns, every step with a position error (an imported
    log's steps far from its reference have none); the attitude's where it was estimated."""
    import polars as pl

    from uavfusion.pipeline.scoring import rmse_metrics

    short = {"e_n": "err_pos_n", "e_e": "err_pos_e", "e_d": "err_pos_d", "ev_n": "err_vel_n",
             "ev_e": "err_vel_e", "ev_d": "err_vel_d", "e_roll": "err_roll",
             "e_pitch": "err_pitch", "e_yaw": "err_yaw"}
    df = pl.DataFrame({k: np.asarray(cols[v], float) for k, v in short.items()})
    df = df.filter(pl.col("e_n").is_not_nan())
    if not df.height:
        return {m: float("nan") for m in ("rmse_pos_n", "rmse_pos_e", "rmse_pos_d",
                                          "rmse_pos_h", "rmse_pos_v", "rmse_pos_3d",
                                          "rmse_vel_3d")}
    e_h = (pl.col("e_n") ** 2 + pl.col("e_e") ** 2).sqrt()
    m = {k: float(v) for k, v in df.select(rmse_metrics(pl.col, e_h)).row(0,
                                                                          named=True).items()}
    if not np.any(np.isfinite(cols["err_roll"])):  # no attitude estimated
        for a in ("roll", "pitch", "yaw"):
            del m[f"rmse_{a}_deg"]
    return m


def run_metrics(cols, gps, truth, dof, sparse_truth=False):
    """Headline numbers of one run: RMSE against the truth, raw GPS, mean NIS and NEES.

    The errors are the table's own ``err_*`` columns, the ones the evaluation reads (an
    imported log's steps far from its reference have none).  The raw GPS is scored over the
    run's span, and, against an imported log's ``sparse_truth``, only where a reference
    sample is within :data:`REFERENCE_TOLERANCE_S`, as the filter's steps are."""
    m = error_metrics(cols)
    m["scored"] = truth is not None
    if "gps_reset" in cols:
        m["gps_resets"] = int(np.sum(cols["gps_reset"]))
    if "segment" in cols and len(cols["segment"]):
        m["segments"] = int(len(np.unique(cols["segment"])))
    if gps is not None and len(gps["t"]) and truth is not None and len(cols["t"]):
        t = np.asarray(gps["t"])
        k = (t >= cols["t"][0]) & (t <= cols["t"][-1])
        if sparse_truth:
            tt = truth["t"]
            j = np.clip(np.searchsorted(tt, t), 1, len(tt) - 1)
            k &= np.minimum(np.abs(tt[j] - t), np.abs(t - tt[j - 1])) <= REFERENCE_TOLERANCE_S
        g, _ = truth_at(truth, t[k])
        e = np.column_stack([gps["pos_n"][k] - g["pos_n"], gps["pos_e"][k] - g["pos_e"]])
        m["rmse_gps_h"] = _rms(e)
        m["rmse_gps_d"] = _rms(gps["pos_d"][k] - g["pos_d"])
    for s in base.AIDING:
        if f"{s}_nis" in cols:
            m[f"mean_nis_{s}"] = _nanmean(cols[f"{s}_nis"])
            m[f"rejected_{s}"] = int(np.sum(cols[f"{s}_rejected"]))
    m["mean_nees"] = _nanmean(cols["nees"])
    m["nees_dof"] = dof
    return m


def onboard_metrics(store, traj, skip_s=0.0):
    """:func:`error_metrics` of an imported simulator log's onboard estimate against the
    simulator's truth (the autopilot's filter scored as ours are), over ``t >= skip_s``, or
    None unless the log has both."""
    path = store.reference_path(traj.traj_id)
    if not traj.is_log or traj.is_reference or not path.is_file():
        return None
    from types import SimpleNamespace

    ref = read_columns(path)
    keep = ref["t"] >= skip_s
    ref = {k: v[keep] for k, v in ref.items()}

    def cols(*names):
        return np.column_stack([ref[c] for c in names])

    est = SimpleNamespace(t=ref["t"], pos_n=cols("pos_n", "pos_e", "pos_d"),
                          vel_n=cols("vel_n", "vel_e", "vel_d"),
                          q_nb=cols("q_x", "q_y", "q_z", "q_w"))
    err, tr = errors_vs_truth(est, traj.truth)
    return error_metrics(error_columns(ref["t"], err, cols("roll", "pitch", "yaw"), tr,
                                       traj.truth["t"]))


def format_summary(res):
    """The one-screen summary ``uavfusion fuse`` prints."""
    m = res.metrics
    lines = [f"{res.filter_id} on {res.traj_id} seed {res.seed}: {res.steps} steps in "
             f"{res.seconds:.2f} s ({1e6 * res.seconds / max(res.steps, 1):.1f} us/step)"]
    if res.diverged:
        lines.append(f"DIVERGED: {res.diverged}")
    lines += [f"  note: {n}" for n in res.notes]
    if m.get("segments", 1) > 1:
        lines.append(f"  segments       {m['segments']} (the IMU stream has gaps; the filter "
                     "restarted after each)")
    if m.get("gps_resets"):
        lines.append(f"  GPS resets     {m['gps_resets']} (locked out by the gate, reset to "
                     "a fix)")
    if not m["scored"]:
        lines.append("  no truth and no onboard estimate: nothing to score against")
        if res.path is not None:
            lines.append(f"  estimates      {res.path}")
        return "\n".join(lines)
    lines.append(f"  position RMSE  N {m['rmse_pos_n']:.2f}  E {m['rmse_pos_e']:.2f}  "
                 f"D {m['rmse_pos_d']:.2f}  horizontal {m['rmse_pos_h']:.2f}  "
                 f"3D {m['rmse_pos_3d']:.2f} m")
    if "rmse_gps_h" in m:
        lines.append(f"  raw GPS RMSE   horizontal {m['rmse_gps_h']:.2f}  "
                     f"down {m['rmse_gps_d']:.2f} m")
    lines.append(f"  velocity RMSE  {m['rmse_vel_3d']:.3f} m/s (3D)")
    if "rmse_roll_deg" in m:
        lines.append(f"  attitude RMSE  roll {m['rmse_roll_deg']:.3f}  pitch "
                     f"{m['rmse_pitch_deg']:.3f}  yaw {m['rmse_yaw_deg']:.3f} deg")
    nis = "  ".join(f"{s} {m[f'mean_nis_{s}']:.2f} (dof {d}, {m[f'rejected_{s}']} rejected)"
                    for s, d in base.AIDING_DOF.items() if f"mean_nis_{s}" in m)
    if nis:
        lines.append(f"  mean NIS       {nis}")
    lines.append(f"  mean NEES      {m['mean_nees']:.2f} (dof {m['nees_dof']})")
    if res.onboard:
        o = res.onboard
        att = (f", roll {o['rmse_roll_deg']:.3f}  pitch {o['rmse_pitch_deg']:.3f}  yaw "
               f"{o['rmse_yaw_deg']:.3f} deg") if "rmse_roll_deg" in o else ""
        lines.append(f"  onboard RMSE   horizontal {o['rmse_pos_h']:.2f}  D "
                     f"{o['rmse_pos_d']:.2f} m, velocity {o['rmse_vel_3d']:.3f} m/s{att} "
                     "(the autopilot's estimate, against the same simulator truth)")
    if res.path is not None:
        lines.append(f"  estimates      {res.path}")
    return "\n".join(lines)
