"""``uavfusion import``: a real flight log into the store as a trajectory ``log-<name>-<hash>``.

Its measurements go under seed 0 (with the assumed sensor parameters a filter should start
from in their metadata: an IMU preset (:func:`imu_preset`), the receiver's median reported
accuracy for GPS, a loose baro bias, the latencies the autopilot assumed), and one onboard
estimator's output goes in ``reference/`` with the truth table's columns, marked ``kind =
"reference"``, its metadata naming the estimator (``estimator = "EKF3 core 0"``; the
readers choose it, ``core`` picks another core or instance).  A log with no estimator
messages imports without a reference.  Where the log has a truth, the GPS lag is also
estimated from the data (:func:`gps_latency_check`) and a disagreement with the assumed one
of more than 50 ms is reported.  A simulator's
log (PX4 or ArduPilot SITL) that holds the simulated vehicle's true state also gets a
``truth/`` table (``truth = "simulator"``): the filters are then scored against the truth,
and so is the onboard estimate (``pipeline.fusion.onboard_metrics``).  Nothing is written
unless the log has the minimum for fusion (an IMU, and GPS or baro), or ``--allow-partial``;
every table is built before the first is written, each file is written atomically, the
trajectory's TOML last, and a write that fails takes back the files already written, so a
failed import leaves nothing.
"""

import hashlib
from pathlib import Path

import numpy as np

from uavfusion.datasets.logs import estimate_gps_lag, gps_vs_state
from uavfusion.datasets.schema import TRUTH
from uavfusion.datasets.store import table_from_columns, write_table, write_text
from uavfusion.filters.base import AIDING
from uavfusion.frames import UavfusionError
from uavfusion.frames.config import dump_toml, to_dict
from uavfusion.pipeline.fusion import INS_MIN_RATE_HZ
from uavfusion.sensors import baro, gps, imu, mag

READERS = {".ulg": "ulog", ".bin": "dataflash", ".log": "dataflash", ".tlog": "tlog"}


def read_log(path, instance=0, core=None):
    """The :class:`~uavfusion.datasets.logs.LogData` of a log: sensor ``instance``, the
    reference from estimator core (or PX4 instance) ``core`` (default: the reader's choice,
    the primary)."""
    path = Path(path)
    if not path.is_file():
        raise UavfusionError(f"{path}: no such file")
    if path.stat().st_size == 0:
        raise UavfusionError(f"{path}: the file is empty")
    kind = READERS.get(path.suffix.lower())
    if kind is None:
        raise UavfusionError(f"{path}: unknown log type `{path.suffix}` (supported: "
                             f"{', '.join(READERS)})")
    if kind == "tlog":
        from uavfusion.datasets.tlog import read_tlog

        return read_tlog(path, instance, core)
    if kind == "dataflash":
        from uavfusion.datasets.dataflash import read_dataflash

        return read_dataflash(path, instance, core)
    from uavfusion.datasets.ulog import read_ulog

    return read_ulog(path, instance, core)


#: below this IMU rate (Hz) a strapdown INS cannot follow a multirotor's motion
MIN_INS_RATE_HZ = INS_MIN_RATE_HZ


def _check_imu_rate(log):
    """A problem line when the log's IMU is too slow for the INS filters: loggers often keep
    a sample of the sensor every few tens of ms (PX4's default profile, ArduPilot's IMU
    message at 25 Hz), not the integrated stream (on ``real_quad_mission_esc_status.ulg``,
    9.6 Hz: EKF 57 m against the KF's 0.19 m)."""
    imu_t = log.tables.get("imu", {}).get("t")
    if imu_t is None or len(imu_t) < 3:
        return
    rate = round(1.0 / float(np.median(np.diff(imu_t))), 1)  # as printed
    if rate < MIN_INS_RATE_HZ:
        log.problems.append(
            f"imu: logged at {rate:.1f} Hz, below the {MIN_INS_RATE_HZ:g} Hz an INS needs: the "
            "ekf and ukf drift on it, and `uavfusion fuse` without --filter uses the kf (no "
            "IMU) instead (log the IMU faster: PX4 SDLOG_PROFILE high rate, ArduPilot "
            "INS_LOG_BAT_MASK)")


#: above this difference (s) between the assumed GPS lag and the data's, the import warns
LAG_WARN_S = 0.05


def _latencies(log):
    """Latencies (s) the autopilot was configured with, from the stamp back to the time of
    validity, as the reader found them (``meta["latency_s"]``: each autopilot's meaning of
    its parameters); 0 for a sensor the reader says nothing of."""
    lat = log.meta.get("latency_s", {})
    return {k: max(float(lat.get(k, 0.0)), 0.0) for k in AIDING}


def gps_latency_check(log):
    """The GPS latency used and, against each state the log has (``reference``, ``truth``),
    the raw GPS's horizontal RMS (m) at its stamps and at stamp - latency, and the lag the
    data show (:func:`uavfusion.datasets.logs.estimate_gps_lag`, None where the vehicle
    hardly moved).  A problem line when the truth's lag is more than ``LAG_WARN_S`` from the
    one used."""
    g = log.tables.get("gps")
    lag = _latencies(log)["gps"]
    out = {"latency_s": lag, "source": log.meta.get("latency_source", {}).get("gps", "")}
    if g is None or len(g["t"]) < 2:
        return out
    for name, state in (("reference", log.reference), ("truth", log.truth)):
        if state is None or len(state["t"]) < 2:
            continue
        est = estimate_gps_lag(g, state)
        r0, r1 = gps_vs_state(g, state, 0.0), gps_vs_state(g, state, lag)
        out[name] = {"rmse_at_stamp_m": r0 if np.isfinite(r0) else None,
                     "rmse_at_latency_m": r1 if np.isfinite(r1) else None,
                     "lag_estimate_s": None if est is None else est["lag_s"]}
    est = out.get("truth", {}).get("lag_estimate_s")
    if est is not None and abs(est - lag) > LAG_WARN_S:
        log.problems.append(
            f"gps: the data show a lag of {est:.3f} s against the simulator's truth, the "
            f"autopilot assumed {lag:.3f} s ({out['source']})")
    return out


def imu_preset(log):
    """The IMU preset a filter should assume for the log: PX4's SITL (``ver_hw =
    PX4_SITL``) simulates the Gazebo IMU plugin's defaults, the ``industrial`` preset
    (measured on ``sitl_quad_position.ulg``: noise 3.0e-3 m/s^2/sqrt(Hz) and 2.4e-4
    rad/s/sqrt(Hz), turn-on biases 0.13-0.21 m/s^2 and 6e-3 rad/s; a jMAVSim log, which
    reports the same ``ver_hw``, is assumed alike, unmeasured); real hardware gets
    ``consumer`` (MPU-6000 class)."""
    return "industrial" if log.meta.get("ver_hw") == "PX4_SITL" else "consumer"


#: the World Magnetic Model epoch the field of a log is taken at (logs carry no date here;
#: the field moves ~0.1 deg a year)
WMM_EPOCH = 2020.5


def world_field(lat_deg, lon_deg, alt_m):
    """``(declination, inclination (deg), intensity (uT))`` of the World Magnetic Model (WMM
    2020, through pygeomag) at a place."""
    from pygeomag import GeoMag

    r = GeoMag(coefficients_file="wmm/WMM_2020.COF").calculate(
        glat=float(lat_deg), glon=float(lon_deg), alt=float(alt_m) / 1000.0, time=WMM_EPOCH,
        allow_date_outside_lifespan=True)
    return float(r.d), float(r.i), float(r.f) / 1000.0


def _declination_deg(log):
    """The declination the autopilot used: ArduPilot's ``COMPASS_DEC`` (read as
    ``declination_deg``) when set; else the World Magnetic Model's at the log's origin
    (:func:`world_field`); PX4's ``EKF2_MAG_DECL`` where not zero (EKF2 saves its own WMM
    lookup there, ``EKF2_DECL_TYPE``).  A real ArduCopter 3.3 log with no declination
    read 10.8 deg off its EKF's yaw; the WMM gives 12.5 deg there."""
    dec = log.meta.get("declination_deg") or log.meta.get("parameters", {}).get(
        "EKF2_MAG_DECL")
    if dec:  # what the autopilot used (PX4 saves its WMM lookup there, EKF2_DECL_TYPE)
        return float(dec)
    return world_field(*log.origin)[0]


def _mag_noise_ut(m, default=0.3):
    """White noise of a logged magnetometer (uT a sample): the robust spread of successive
    differences over sqrt 2, the median over the axes; an upper bound where the vehicle
    turns between samples (a slow log), ``default`` where there is no magnetometer.  On
    ``sitl_quad_position.ulg``: 1.0 uT, as the simulator's truth attitude shows."""
    if m is None or len(m["t"]) < 20:
        return default
    d = np.diff(np.column_stack([m[f"mag_{a}"] for a in "xyz"]), axis=0) * 1e6
    mad = np.median(np.abs(d - np.median(d, axis=0)), axis=0)
    return float(max(np.median(1.4826 * mad) / np.sqrt(2.0), 0.05))


#: the residual iron assumed for a logged magnetometer: ArduPilot's MAG message and PX4's
#: vehicle_magnetometer hold the field after the autopilot's calibration (offsets, scale,
#: motor compensation), so what is left is a calibration's residual, not a raw sensor's iron
LOG_HARD_IRON_UT = 1.0
LOG_SOFT_IRON = 0.02


def _assumed_params(log):
    """Sensor params for the filters' default assumed model of a real log."""
    lag = _latencies(log)
    g = log.tables.get("gps")
    eph = float(np.median(g["eph"])) if g is not None and len(g["t"]) else 2.5
    epv = float(np.median(g["epv"])) if g is not None and len(g["t"]) else 4.0
    sv = float(np.median(g["speed_sigma"])) if g is not None and len(g["t"]) else 0.3
    return {
        "imu": imu.ImuParams(**imu.PRESETS[imu_preset(log)]),
        "gps": gps.GpsParams(pos_sigma_h_m=0.0, pos_sigma_v_m=0.0, pos_white_h_m=max(eph, 0.5),
                             pos_white_v_m=max(epv, 0.8), vel_sigma_mps=max(sv, 0.1),
                             latency_s=lag["gps"]),
        "baro": baro.BaroParams(noise_sigma_m=0.5, bias_m=0.0, bias_sigma_m=30.0,
                                drift_sigma_m=2.0, drift_tau_s=300.0, latency_s=lag["baro"]),
        "mag": mag.MagParams(hard_iron_sigma_ut=LOG_HARD_IRON_UT, soft_iron_sigma=LOG_SOFT_IRON,
                             declination_deg=_declination_deg(log),
                             inclination_deg=world_field(*log.origin)[1],
                             intensity_ut=world_field(*log.origin)[2],
                             noise_sigma_ut=_mag_noise_ut(log.tables.get("mag")),
                             latency_s=lag["mag"]),
    }


def _plain(d):
    """A params dict with numpy scalars as Python numbers (TOML has no numpy: a preset
    holding ``np.float64`` values dumped as ``np.float64(...)``, an unreadable config)."""
    return {k: (v.item() if isinstance(v, np.generic) else v) for k, v in d.items()}


def import_log(path, store, *, name=None, allow_partial=False, instance=0, core=None):
    """Import ``path``; returns ``(traj_id, log)``; ``log.meta["gps_latency"]`` holds
    :func:`gps_latency_check`'s result."""
    log = read_log(path, instance, core)
    path = Path(path)
    have = {k for k, v in log.tables.items() if len(v["t"])}
    _check_imu_rate(log)
    log.meta["gps_latency"] = gps_latency_check(log)
    if not allow_partial and ("imu" not in have or not ({"gps", "baro"} & have)):
        has = ", ".join(sorted(have)) or "nothing"
        raise UavfusionError(f"{path}: not enough for fusion (has {has}; needs an IMU and GPS "
                             "or baro); --allow-partial stores it anyway")
    if not allow_partial and "gps" in have and len(log.tables["gps"]["t"]) < 2:
        raise UavfusionError(f"{path}: only {len(log.tables['gps']['t'])} GPS fix survived "
                             "the checks; --allow-partial stores it anyway")
    digest = hashlib.sha256(path.read_bytes()).hexdigest()[:6]
    label = "".join(c if c.isalnum() or c in "-_" else "_" for c in (name or path.stem))
    traj_id = f"log-{label}-{digest}"
    params = _assumed_params(log)
    base = {"trajectory": traj_id, "source": str(path.name), "format": log.format,
            "origin": list(log.origin), **{k: v for k, v in log.meta.items()
                                           if k not in ("origin",)}}
    tables = []  # (path, table): all built before anything is written
    for sensor, cols in log.tables.items():
        if not len(cols["t"]):
            continue
        spec = params[sensor]
        preset = imu_preset(log) if sensor == "imu" else ""
        toml = dump_toml({"sensor": sensor, "preset": preset, "params": _plain(to_dict(spec))})
        meta = {**base, "kind": "measurements", "seed": 0, "sensor": sensor,
                "config": toml, "config_hash": hashlib.sha256(toml.encode()).hexdigest()[:12],
                "preset": preset}
        if sensor == "gps":
            cols = {k: v for k, v in cols.items() if k != "speed_sigma"}
        tables.append((store.measurement_path(traj_id, 0, sensor),
                       table_from_columns(cols, meta)))
    if log.reference is not None:
        tables.append((store.reference_path(traj_id), table_from_columns(
            {k: log.reference[k] for k in TRUTH}, {**base, "kind": "reference",
                                                   "earth": "wgs84"})))
    if log.truth is not None and len(log.truth["t"]) >= 2:
        tables.append((store.truth_path(traj_id), table_from_columns(
            {k: log.truth[k] for k in TRUTH}, {**base, "kind": "truth", "truth": "simulator",
                                               "earth": "wgs84"})))
    spec = dump_toml({
        "name": label, "kind": "log", "source": str(path.name), "format": log.format,
        "sha256": hashlib.sha256(path.read_bytes()).hexdigest(), "origin": list(log.origin),
        "problems": log.problems})
    written = []
    try:
        for p, table in tables:
            write_table(p, table)
            written.append(p)
        store.publish_seed(traj_id, 0)  # an object store lists a published seed only
        write_text(store.spec_path(traj_id), spec)
    except BaseException:  # nothing half-written: take back what this import wrote
        for p in written:
            p.unlink(missing_ok=True)
        raise
    return traj_id, log
