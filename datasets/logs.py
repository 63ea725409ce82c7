"""Real flight logs in the store's units and frames: the common result of the importers.

Every importer returns a :class:`LogData`: the sensor tables (``imu``, ``gps``, ``baro``,
``mag``) with the store's column names, SI units, NED and body FRD axes, one clock ``t``
(seconds from the first sample kept), the autopilot's own estimate as ``reference`` in the
truth table's columns, the simulator's true state as ``truth`` where a simulator (PX4 SITL,
ArduPilot SITL) logged it, the log's metadata, and one line per problem met (topic missing,
corrupted data, time going backwards, gaps, outliers).
"""

from dataclasses import dataclass, field

import numpy as np

from uavfusion.frames import earth as E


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
    """Indices of samples with strictly increasing time; reports what was dropped."""
    t = np.asarray(t_us, dtype=np.int64)
    if len(t) == 0:
        return np.arange(0)
    keep = np.ones(len(t), bool)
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
    """Rebase every table on one clock (s from the first kept sample) and set the origin
    (the first GPS fix) and the NED positions of GPS and reference."""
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
    log.meta["origin"] = list(log.origin)
    log.meta["t0_boot_s"] = t0 / 1e6  # the log's boot clock at t = 0
    return log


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
