"""Real flight logs in the store's units and frames: the common result of the importers.

Every importer returns a :class:`LogData`: the sensor tables (``imu``, ``gps``, ``baro``,
``mag``) with the store's column names, SI units, NED and body FRD axes, one clock ``t``
(seconds from the first sample kept), one onboard estimator's output as ``reference`` in
the truth table's columns (named in ``meta["estimator"]``: position, velocity and attitude
all from that estimator's own messages), the simulator's true state as ``truth`` where a
simulator (PX4 SITL, ArduPilot SITL) logged it, the log's metadata (with the latencies the
autopilot assumed, ``meta["latency_s"]``, and where they come from), and one line per problem
met (topic missing, corrupted data, time going backwards, gaps, outliers).
"""

import contextlib
import io
import re
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from uavfusion.frames import earth as E
from uavfusion.frames.attitude import wrap_pi


@dataclass
class LogData:
    source: str
    format: str
    tables: dict = field(default_factory=dict)  # sensor -> {column: array}
    reference: dict | None = None
    truth: dict | None = None  # a simulator's true state (SITL logs), truth columns
    meta: dict = field(default_factory=dict)
    problems: list = field(default_factory=list)
    origin: tuple | None = None  # lat_deg, lon_deg, alt_m


def clean_time(name, t_us, problems):
    """Indices of samples with strictly increasing time; reports what was dropped: stamps
    far from their neighbours' (bit-rot: more than 1 s and 50 sample intervals off the
    median of the 5 around them), then those going backwards or repeated."""
    t = np.asarray(t_us, dtype=np.int64)
    if len(t) == 0:
        return np.arange(0)
    keep = np.ones(len(t), bool)
    if len(t) >= 5:
        from numpy.lib.stride_tricks import sliding_window_view

        med = np.median(sliding_window_view(np.pad(t.astype(float), 2, mode="edge"), 5),
                        axis=1)
        step = max(float(np.median(np.abs(np.diff(t.astype(float))))), 1.0)
        wild = np.abs(t - med) > max(1e6, 50 * step)
        if wild.any():
            problems.append(f"{name}: {int(wild.sum())} samples with a stamp far from their "
                            "neighbours' were skipped")
            idx = np.flatnonzero(~wild)
            return idx[clean_time(name, t[idx], problems)]
    run_max = np.maximum.accumulate(t)
    keep[1:] = t[1:] > run_max[:-1]
    dropped = int((~keep).sum())
    if dropped:
        problems.append(f"{name}: {dropped} samples with time going backwards or repeated "
                        "were skipped")
    idx = np.flatnonzero(keep)
    if len(idx) > 10:
        dt = np.diff(t[idx])
        med = np.median(dt)
        gaps = np.flatnonzero(dt > 10 * med + 2e5)
        if len(gaps):
            worst = dt[gaps].max() / 1e6
            problems.append(f"{name}: {len(gaps)} gaps in the data (longest {worst:.1f} s)")
    return idx


def finish(log, t0_us=None):
    """Rebase every table on one clock (s from the first kept sample), set the origin (the
    first GPS fix) and the NED positions of GPS, reference and truth, and drop their
    isolated position spikes (:func:`state_spikes`)."""
    firsts = [c["t_us"][0] for c in log.tables.values() if len(c["t_us"])]
    states = [c for c in (log.reference, log.truth) if c is not None]
    firsts += [c["t_us"][0] for c in states if len(c["t_us"])]
    t0 = min(firsts) if t0_us is None else t0_us
    for c in [*log.tables.values(), *states]:
        c["t"] = (np.asarray(c.pop("t_us"), np.int64) - t0) / 1e6
    gps = log.tables.get("gps")
    if gps is not None and len(gps["t"]):
        lat0, lon0, h0 = gps["lat"][0], gps["lon"][0], gps["alt"][0]
    elif log.reference is not None and len(log.reference["t"]):
        lat0, lon0, h0 = (log.reference[k][0] for k in ("lat", "lon", "alt"))
    else:
        lat0, lon0, h0 = 0.0, 0.0, 0.0
    log.origin = (float(lat0), float(lon0), float(h0))
    o = np.radians(lat0), np.radians(lon0), h0
    for c in ([gps] if gps is not None else []) + [c for c in states if len(c["t"])]:
        p = E.geodetic_to_ned(np.radians(c["lat"]), np.radians(c["lon"]), c["alt"], *o)
        c["pos_n"], c["pos_e"], c["pos_d"] = p[:, 0], p[:, 1], p[:, 2]
    for tag, c in (("gps", gps), ("reference", log.reference), ("truth", log.truth)):
        if c is not None and len(c["t"]) >= 3:
            keep = state_spikes(c, log.problems, tag)
            if len(keep) < len(c["t"]):
                for k in list(c):
                    c[k] = np.asarray(c[k])[keep]
    log.meta["origin"] = list(log.origin)
    log.meta["t0_boot_s"] = t0 / 1e6  # the log's boot clock at t = 0
    return log


def state_spikes(c, problems, tag, limit_m=50.0, v_max_mps=100.0):
    """Indices of a table's rows (``t`` s, ``pos_*`` m: GPS, reference, truth) without
    isolated position spikes (bit-rot: a 460 m fix between two 0.2 s apart): a row more than
    ``limit_m`` + ``v_max_mps`` x the time around it from both neighbours while they agree
    with each other.  A step (an EKF reset, a GPS jump that stays) is kept."""
    p = np.column_stack([c["pos_n"], c["pos_e"], c["pos_d"]])
    t = np.asarray(c["t"], float)
    lim = limit_m + v_max_mps * (t[2:] - t[:-2])
    d_prev = np.linalg.norm(p[1:-1] - p[:-2], axis=1)
    d_next = np.linalg.norm(p[2:] - p[1:-1], axis=1)
    d_skip = np.linalg.norm(p[2:] - p[:-2], axis=1)
    spike = np.zeros(len(t), bool)
    spike[1:-1] = (d_prev > lim) & (d_next > lim) & (d_skip < lim)
    if spike.any():
        problems.append(f"{tag}: {int(spike.sum())} isolated position spikes were skipped")
    return np.flatnonzero(~spike)


def simulator_truth(t_us, lat_deg, lon_deg, alt, v_n, q_xyzw, w_b=None):
    """A simulator's true state in the truth table's columns (``t_us`` (n,) us, positions
    geodetic, ``v_n`` (n, 3) m/s NED, ``q_xyzw`` (n, 4) body FRD to NED, ``w_b`` (n, 3) rad/s
    or None).  The true specific force is not logged by the simulators: ``acc_*`` are NaN."""
    from scipy.spatial.transform import Rotation

    q = np.asarray(q_xyzw, float)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.where(q[:, 3:4] < 0, -1.0, 1.0)
    ypr = Rotation.from_quat(q).as_euler("ZYX")
    n = len(t_us)
    w = np.full((n, 3), np.nan) if w_b is None else np.asarray(w_b, float)
    out = {"t_us": np.asarray(t_us, np.int64), "vel_n": v_n[:, 0], "vel_e": v_n[:, 1],
           "vel_d": v_n[:, 2], "q_x": q[:, 0], "q_y": q[:, 1], "q_z": q[:, 2], "q_w": q[:, 3],
           "roll": ypr[:, 2], "pitch": ypr[:, 1], "yaw": ypr[:, 0],
           "lat": np.asarray(lat_deg, float), "lon": np.asarray(lon_deg, float),
           "alt": np.asarray(alt, float)}
    for k, a in enumerate("xyz"):
        out[f"acc_{a}"] = np.full(n, np.nan)
        out[f"gyr_{a}"] = w[:, k]
    return out


def gps_outliers(gps, problems, limit_m=5000.0, tag="gps"):
    """Fixes farther than ``limit_m`` from the median position (bit-rot, scrubbed logs)."""
    lat, lon = np.radians(gps["lat"]), np.radians(gps["lon"])
    d = np.hypot((lat - np.median(lat)) * E.A, (lon - np.median(lon)) * E.A * np.cos(lat))
    bad = d > limit_m
    if bad.any():
        problems.append(f"{tag}: {int(bad.sum())} positions more than {limit_m / 1000:g} km "
                        "from the others were skipped")
    return np.flatnonzero(~bad)


def reference_state(t_us, lat, lon, alt, v_n, rpy, problems):
    """An onboard estimate in the truth table's columns: ``t_us`` (n,), geodetic ``lat``,
    ``lon`` (deg) and ``alt`` (m) (n,), NED velocity ``v_n`` (n, 3) (m/s, NaN where the
    estimator gives none) and ``rpy`` roll, pitch, yaw (n, 3) (rad; the yaw wrapped into
    [-pi, pi), the quaternion ``w >= 0``), no IMU columns; the positions
    :func:`gps_outliers` finds are left out."""
    q = Rotation.from_euler("ZYX", rpy[:, ::-1]).as_quat()
    q *= np.where(q[:, 3:4] < 0, -1.0, 1.0)
    ref = {"t_us": t_us, "lat": lat, "lon": lon, "alt": alt, "vel_n": v_n[:, 0],
           "vel_e": v_n[:, 1], "vel_d": v_n[:, 2], "q_x": q[:, 0], "q_y": q[:, 1],
           "q_z": q[:, 2], "q_w": q[:, 3], "roll": rpy[:, 0], "pitch": rpy[:, 1],
           "yaw": wrap_pi(rpy[:, 2])}
    for a in "xyz":
        ref[f"acc_{a}"] = np.full(len(t_us), np.nan)
        ref[f"gyr_{a}"] = np.full(len(t_us), np.nan)
    keep = gps_outliers(ref, problems, tag="reference")
    return {k: v[keep] for k, v in ref.items()}


def nearest_within(t, ts, max_s):
    """Index into the sorted times ``ts`` nearest to each of ``t`` (same unit, us), and
    whether it is within ``max_s`` seconds."""
    t, ts = np.asarray(t, float), np.asarray(ts, float)
    if len(ts) < 2:
        j = np.zeros(len(t), int)
    else:
        j = np.clip(np.searchsorted(ts, t), 1, len(ts) - 1)
        j = np.where(np.abs(ts[j - 1] - t) <= np.abs(ts[j] - t), j - 1, j)
    return j, np.abs(ts[j] - t) <= max_s * 1e6


def health_problem(t_us, why, name):
    """The problem line for the reference rows an estimator's own status marks unusable:
    ``why`` (n,) the reasons (``", "``-joined, ``""`` where usable) at ``t_us`` (n,) us
    since boot; counts each reason and gives the spans in boot seconds."""
    bad = why != ""
    t = np.asarray(t_us, float) / 1e6
    step = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    edges = np.flatnonzero(np.diff(np.r_[0, bad.astype(int), 0]))
    spans = [(t[a], t[b - 1]) for a, b in zip(edges[::2], edges[1::2], strict=True)]
    flags = {}
    for w in why[bad]:
        for f in w.split(", "):
            flags[f] = flags.get(f, 0) + 1
    at = ", ".join(f"{a:.1f}-{b:.1f}" for a, b in spans[:4]) + (
        f" and {len(spans) - 4} more" if len(spans) > 4 else "")
    return (f"reference: {int(bad.sum())} rows ({int(bad.sum()) * step:.1f} s) dropped where "
            f"{name} reported itself unhealthy: "
            + ", ".join(f"{f} ({n})" for f, n in sorted(flags.items(), key=lambda x: -x[1]))
            + f" (at {at} s boot)")


def never_healthy(name):
    """The problem line for an estimator whose status never calls it healthy."""
    return (f"reference: {name} never reported itself healthy (no horizontal position: a "
            "bench or ground log); its rows are kept as they are")


#: ArduPilot's ``LOCATION_SCALING_FACTOR``: metres per 1e-7 degree of latitude
AP_M_PER_1E7_DEG = 0.011131884502145034


def ardupilot_local_to_geodetic(pos_n, pos_e, pos_d, lat0_deg, lon0_deg, alt0_m):
    """An ArduPilot EKF's NED position (m, relative to its origin) to latitude, longitude
    (deg) and altitude (m), the way ``Location::offset`` does it (flat: metres per degree
    fixed, longitude scaled by the cosine of the mid latitude, altitude = origin - down)."""
    m_per_deg = AP_M_PER_1E7_DEG * 1e7
    lat = lat0_deg + np.asarray(pos_n, float) / m_per_deg
    scale = np.clip(np.cos(np.radians(0.5 * (lat + lat0_deg))), 0.01, 1.0)
    lon = lon0_deg + np.asarray(pos_e, float) / (m_per_deg * scale)
    return lat, lon, alt0_m - np.asarray(pos_d, float)


def derive_origin(t_us, pos_ned, gps, lag_s):
    """The origin (lat, lon, alt) that puts an EKF's local NED positions ``pos_ned`` (n, 3) m
    at ``t_us`` (n,) onto the GPS fixes (``t_us``, ``lat``, ``lon``, ``alt``): the median over
    the fixes of GPS minus EKF, the EKF taken at each fix's stamp minus ``lag_s``; None with
    fewer than 5 fixes inside the EKF's time span.  For logs that do not record the origin."""
    tg = np.asarray(gps["t_us"], float) - lag_s * 1e6
    te = np.asarray(t_us, float)
    k = (tg >= te[0]) & (tg <= te[-1])
    if k.sum() < 5:
        return None
    e = np.column_stack([np.interp(tg[k], te, pos_ned[:, j]) for j in range(3)])
    lat, lon, alt = (np.asarray(gps[c], float)[k] for c in ("lat", "lon", "alt"))
    m_per_deg = AP_M_PER_1E7_DEG * 1e7
    lat0 = float(np.median(lat - e[:, 0] / m_per_deg))
    scale = np.cos(np.radians(lat0))
    lon0 = float(np.median(lon - e[:, 1] / (m_per_deg * scale)))
    return lat0, lon0, float(np.median(alt + e[:, 2]))


#: ArduPilot's u-blox lag by hardware generation (``AP_GPS_UBLOX::get_lag``), keyed by the
#: MON-VER hardware string the driver logs ("u-blox 1 HW: 00080000 SW: ...")
UBLOX_HW_LAG_S = {"00040005": 0.22, "00040007": 0.22, "00070000": 0.12, "00080000": 0.12,
                  "00190000": 0.12, "000A0000": 0.12}
#: the lag ArduPilot's drivers report when GPS_DELAY_MS is 0 (``get_lag`` of each backend;
#: ``AP_GPS_Backend::get_lag`` 0.2 s where a driver does not override it), by GPS_TYPE
AP_GPS_TYPE_LAG_S = {5: ("NMEA", 0.2), 9: ("DroneCAN", 0.2), 10: ("SBF", 0.08),
                     19: ("MSP", 0.11), 21: ("ExternalAHRS", 0.11), 22: ("DroneCAN", 0.2),
                     23: ("DroneCAN", 0.2), 24: ("Unicore NMEA", 0.14),
                     25: ("Unicore NMEA", 0.14), 26: ("SBF", 0.08)}
AP_UBLOX_TYPES = (2, 17, 18)


def ardupilot_gps_lag(params, texts, instance=0):
    """The GPS lag (s) an ArduPilot EKF assumed, and where it comes from (``AP_GPS::get_lag``).

    ``GPS_DELAY_MS`` (``GPS1_DELAY_MS`` from 4.5; ``GPS_DELAY_MS2`` / ``GPS2_DELAY_MS`` for
    the second receiver) when above 0; before those existed (3.2-3.5) the EKF's own
    ``EKF_POS_DELAY``, ``EK2_GPS_DELAY`` or ``EK3_GPS_DELAY`` (plain ms).  At 0, the
    default, the driver's own lag for the receiver: u-blox 0.12 s for the 7, M8, M9, M10 and
    F9 generations, 0.22 s for the 5 and 6 or a generation not known; SBF 0.08 s, Unicore
    0.14 s, MSP and ExternalAHRS 0.11 s, NMEA, DroneCAN and the others 0.2 s (the backend
    default).  The receiver is the one ``GPS_TYPE`` names, or for auto (1) the driver the
    autopilot says it detected in its messages.  With no GPS parameters at all, 0.2 s.
    """
    n = instance + 1
    names = ((f"GPS{n}_DELAY_MS", "GPS_DELAY_MS") if n == 1 else
             (f"GPS{n}_DELAY_MS", "GPS_DELAY_MS2"))
    for k in names:
        if params.get(k, 0) > 0:
            return params[k] / 1000.0, f"{k} = {params[k]:g} ms"
    delay_name = next((k for k in names if k in params), None)
    if delay_name is None:  # 3.2-3.5, before GPS_DELAY_MS: the EKF's own delay parameter
        for k in ("EK3_GPS_DELAY", "EK2_GPS_DELAY", "EKF_POS_DELAY"):
            if k in params:
                return params[k] / 1000.0, f"{k} = {params[k]:g} ms"
    tk = next((k for k in ((f"GPS{n}_TYPE", "GPS_TYPE") if n == 1 else
                           (f"GPS{n}_TYPE", "GPS_TYPE2")) if k in params), None)
    if tk is None and delay_name is None:
        return 0.2, "no GPS parameters in the log: ArduPilot's backend default 0.2 s assumed"
    gtype = int(params.get(tk, 1)) if tk else 1
    zero = f"{delay_name} = 0 (the driver's default)" if delay_name else "no GPS_DELAY_MS"
    hw = [m.group(1).upper() for s in texts
          if (m := re.match(rf"u-blox {n} HW: ([0-9A-Fa-f]{{8}})", s))]
    detected = " ".join(s for s in texts if s.startswith(f"GPS {n}: "))
    if gtype in AP_UBLOX_TYPES or (gtype == 1 and ("u-blox" in detected or hw)):
        if hw and hw[0] in UBLOX_HW_LAG_S:
            return UBLOX_HW_LAG_S[hw[0]], f"{zero}: u-blox HW {hw[0]}, {UBLOX_HW_LAG_S[hw[0]]:g} s"
        return 0.22, f"{zero}: u-blox of unknown generation, 0.22 s"
    if gtype == 1:
        for name, lag in AP_GPS_TYPE_LAG_S.values():
            if name.split()[0] in detected:
                return lag, f"{zero}: {tk} = 1, detected {name}, {lag:g} s"
        return 0.2, f"{zero}: {tk} = 1, receiver not identified, 0.2 s"
    name, lag = AP_GPS_TYPE_LAG_S.get(gtype, (f"type {gtype}", 0.2))
    return lag, f"{zero}: {tk} = {gtype} ({name}), {lag:g} s"


def _flush_c_stdio():
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # no C library to reach: nothing buffered there
        pass


@contextlib.contextmanager
def captured_output(problems, tag, max_lines=5):
    """Run a block with its output captured, Python's and the C extensions' (pymavlink's
    indexer writes "bad header" lines to file descriptor 2): each kind of line (numbers
    masked) goes to ``problems`` once, prefixed by ``tag``, with a count; past ``max_lines``
    kinds, one line says how many more."""
    import os
    import sys
    import tempfile

    out = io.StringIO()
    saved = []
    with tempfile.TemporaryFile() as f:
        for stream in (sys.stdout, sys.stderr):
            stream.flush()
        _flush_c_stdio()
        try:
            for fd in (1, 2):
                saved.append((fd, os.dup(fd)))
                os.dup2(f.fileno(), fd)
        except OSError:  # no such descriptors (embedded interpreters): Python's output only
            pass
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
                yield
        finally:
            _flush_c_stdio()
            for fd, dup in saved:
                os.dup2(dup, fd)
                os.close(dup)
            f.seek(0)
            text = out.getvalue() + "\n" + f.read().decode("utf-8", "replace")
    seen = {}
    for line in text.splitlines():
        key = re.sub(r"0x[0-9a-fA-F]+|\d+", "N", line.strip())
        if key:
            seen.setdefault(key, [line.strip(), 0])[1] += 1
    kinds = list(seen.values())
    for first, n in kinds[:max_lines]:
        problems.append(f"{tag}: {first}" + (f" ({n} times)" if n > 1 else ""))
    if len(kinds) > max_lines:
        rest = sum(n for _, n in kinds[max_lines:])
        problems.append(f"{tag}: {rest} more lines of {len(kinds) - max_lines} other kinds")


def gps_vs_state(gps, state, lag_s=0.0):
    """Horizontal RMS (m) between the GPS fixes and a state table (``t`` s, ``pos_n``,
    ``pos_e``) interpolated at each fix's stamp minus ``lag_s``; NaN with no overlap."""
    tg = np.asarray(gps["t"], float) - lag_s
    ts = np.asarray(state["t"], float)
    k = (tg >= ts[0]) & (tg <= ts[-1])
    if not k.any():
        return float("nan")
    dn = np.interp(tg[k], ts, state["pos_n"]) - np.asarray(gps["pos_n"])[k]
    de = np.interp(tg[k], ts, state["pos_e"]) - np.asarray(gps["pos_e"])[k]
    return float(np.sqrt(np.mean(dn ** 2 + de ** 2)))


#: above this horizontal RMS (m) at the best shift the GPS and the state are not one track
MAX_LAG_FIT_M = 50.0


def estimate_gps_lag(gps, state, max_lag_s=0.5, step_s=0.005, min_speed_mps=1.0):
    """The GPS lag the data show: the shift in [0, ``max_lag_s``] that minimises the
    horizontal RMS between the fixes and ``state`` (a truth) interpolated at stamp - lag.
    Only fixes whose lagged time lies in the state's span for every shift count.  Returns
    ``{"lag_s", "rmse_at_stamp_m", "rmse_at_lag_m", "fixes"}``, or None where it is not
    observable: fewer than 20 fixes, a state moving at under ``min_speed_mps`` RMS (a
    hover: every shift fits as well), or fixes more than ``MAX_LAG_FIT_M`` from the state at
    the best shift (not the same track: a scrubbed or damaged log)."""
    tg = np.asarray(gps["t"], float)
    ts = np.asarray(state["t"], float)
    k = (tg - max_lag_s >= ts[0]) & (tg <= ts[-1])
    if k.sum() < 20:
        return None
    v = np.hypot(np.interp(tg[k], ts, state["vel_n"]), np.interp(tg[k], ts, state["vel_e"]))
    if not np.isfinite(v).all() or np.sqrt(np.mean(v ** 2)) < min_speed_mps:
        return None
    sub = {c: np.asarray(gps[c])[k] for c in ("t", "pos_n", "pos_e")}
    lags = np.arange(0.0, max_lag_s + step_s / 2, step_s)
    rms = np.array([gps_vs_state(sub, state, lag) for lag in lags])
    j = int(np.argmin(rms))
    if not rms[j] < MAX_LAG_FIT_M:
        return None
    return {"lag_s": float(lags[j]), "rmse_at_stamp_m": float(rms[0]),
            "rmse_at_lag_m": float(rms[j]), "fixes": int(k.sum())}
