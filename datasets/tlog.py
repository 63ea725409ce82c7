"""MAVLink telemetry (``.tlog``) import through pymavlink, one reader, one type list.

Times come from the payload (``time_boot_ms`` / ``time_usec``), never from the receive
time; a ``time_usec`` that is Unix time (GPS_RAW_INT on some autopilots) is mapped onto the
boot clock with SYSTEM_TIME's (unix, boot) pairs.  Units on the link: RAW_IMU and SCALED_IMU
in mG, mrad/s, mgauss; HIGHRES_IMU in m/s^2, rad/s, gauss; GPS_RAW_INT in 1e-7 deg, mm,
cm/s, centidegrees, ``eph``/``epv`` as HDOP/VDOP x 100 (``h_acc``/``v_acc`` in mm where
set), no vertical speed (derived from the fixes' altitude); SCALED_PRESSURE in hPa
(turned into an ISA altitude); ATTITUDE in rad, ATTITUDE_QUATERNION [w, x, y, z];
GLOBAL_POSITION_INT in 1e-7 deg, mm, cm/s.  Only the first system id seen (the vehicle)
is read.

The reference is the autopilot's output on the link, GLOBAL_POSITION_INT and ATTITUDE (one
estimator: the AHRS's), named from ``AHRS_EKF_TYPE`` where PARAM_VALUE carries it ("AHRS
output (EKF3)"; "simulator" for 10, SITL flying on the simulator's state); a telemetry log
has no per-core estimator messages, so ``core`` is refused.  Latencies as the DataFlash
reader takes them (``GPS_DELAY_MS = 0``: the driver's default lag; ``EKx_HGT_DELAY``), or
PX4's ``EKF2_*_DELAY``.
"""

import numpy as np
from scipy.spatial.transform import Rotation

from uavfusion.datasets.logs import (
    LogData,
    ardupilot_gps_lag,
    captured_output,
    clean_time,
    finish,
    gps_outliers,
    reference_state,
)
from uavfusion.frames import UavfusionError
from uavfusion.sensors.baro import isa_altitude

TYPES = ["RAW_IMU", "SCALED_IMU", "HIGHRES_IMU", "GPS_RAW_INT", "SCALED_PRESSURE",
         "ATTITUDE", "ATTITUDE_QUATERNION", "GLOBAL_POSITION_INT", "SYSTEM_TIME", "HEARTBEAT",
         "STATUSTEXT", "PARAM_VALUE"]
G0 = 9.80665


def read_tlog(path, instance=0, core=None):
    from pymavlink import mavutil

    if core is not None:
        raise UavfusionError(f"{path}: --core {core}: a telemetry log carries only the "
                             "autopilot's output, no estimator cores")
    rows = {t: [] for t in TYPES}
    log = LogData(str(path), "tlog")
    sysid, n = None, 0
    with captured_output(log.problems, "pymavlink"):
        try:
            conn = mavutil.mavlink_connection(str(path))
        except Exception as exc:
            raise UavfusionError(f"{path}: not a readable MAVLink telemetry log "
                                 f"({exc})") from None
        try:
            while True:
                m = conn.recv_match(type=TYPES)
                if m is None:
                    break
                if m.get_type() == "BAD_DATA":
                    continue
                if sysid is None and m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                    sysid = m.get_srcSystem()
                if sysid is not None and m.get_srcSystem() != sysid:
                    continue
                n += 1
                rows[m.get_type()].append(m.to_dict())
        except Exception as exc:
            log.problems.append(f"reading stopped after {n} messages ({type(exc).__name__}: "
                                f"{exc})")
    if n == 0:
        raise UavfusionError(f"{path}: no MAVLink messages could be read")
    P = log.problems
    texts = [r.get("text", "") for r in rows["STATUSTEXT"]]
    fw = [s for s in texts if s.startswith(("ArduCopter", "ArduPlane", "ArduRover", "PX4"))]
    if fw:
        log.meta["firmware"] = fw[0]
        log.meta["vehicle"] = fw[0].split()[0]
    params = {r["param_id"]: float(r["param_value"]) for r in rows["PARAM_VALUE"]}
    _latencies(log, params, texts, instance)
    st = rows["SYSTEM_TIME"]
    unix_to_boot = None
    if st:
        off = np.median([r["time_unix_usec"] - r["time_boot_ms"] * 1000 for r in st
                         if r["time_unix_usec"] > 0])
        unix_to_boot = float(off) if np.isfinite(off) else None

    def boot_us(r):
        if "time_boot_ms" in r:
            return int(r["time_boot_ms"]) * 1000
        t = int(r["time_usec"])
        if t > 10**15 and unix_to_boot is not None:  # Unix time
            return int(t - unix_to_boot)
        return t

    def col(rs, k, s=1.0):
        return np.array([r[k] for r in rs], float) * s

    imu_rows = rows["HIGHRES_IMU"] or rows["RAW_IMU"] or rows["SCALED_IMU"]
    if imu_rows:
        t = np.array([boot_us(r) for r in imu_rows], np.int64)
        i = clean_time("imu", t, P)
        hi = imu_rows is rows["HIGHRES_IMU"]
        sa, sg = (1.0, 1.0) if hi else (G0 * 1e-3, 1e-3)
        log.tables["imu"] = {"t_us": t[i], **{f"acc_{a}": col(imu_rows, f"{a}acc", sa)[i]
                                              for a in "xyz"},
                             **{f"gyr_{a}": col(imu_rows, f"{a}gyro", sg)[i] for a in "xyz"}}
        sm = 1e-4 if hi else 1e-7
        log.tables["mag"] = {"t_us": t[i], **{f"mag_{a}": col(imu_rows, f"{a}mag", sm)[i]
                                              for a in "xyz"}}
    else:
        P.append("no RAW_IMU, SCALED_IMU or HIGHRES_IMU: no IMU")
    g = [r for r in rows["GPS_RAW_INT"] if r["fix_type"] >= 3]
    if len(g) < len(rows["GPS_RAW_INT"]):
        P.append(f"gps: {len(rows['GPS_RAW_INT']) - len(g)} samples without a 3D fix skipped")
    if g:
        t = np.array([boot_us(r) for r in g], np.int64)
        i = clean_time("gps", t, P)
        vel, cog = col(g, "vel", 0.01)[i], np.radians(col(g, "cog", 0.01)[i])
        hacc = col(g, "h_acc", 1e-3)[i] if "h_acc" in g[0] else np.zeros(len(i))
        vacc = col(g, "v_acc", 1e-3)[i] if "v_acc" in g[0] else np.zeros(len(i))
        eph = np.where(hacc > 0, hacc, 2.0 * col(g, "eph", 0.01)[i])
        epv = np.where(vacc > 0, vacc, 2.0 * col(g, "epv", 0.01)[i])
        alt = col(g, "alt", 1e-3)[i]
        # GPS_RAW_INT has no vertical speed: difference the fixes' own altitude
        vd = -np.gradient(alt, t[i] / 1e6) if len(i) > 2 else np.zeros(len(i))
        gg = {"t_us": t[i], "lat": col(g, "lat", 1e-7)[i], "lon": col(g, "lon", 1e-7)[i],
              "alt": alt, "vel_n": vel * np.cos(cog), "vel_e": vel * np.sin(cog), "vel_d": vd,
              "eph": eph, "epv": epv, "speed_sigma": np.full(len(i), 0.5)}
        keep = gps_outliers(gg, P)
        log.tables["gps"] = {k: v[keep] for k, v in gg.items()}
    else:
        P.append("no GPS_RAW_INT with a 3D fix: no GPS")
    if rows["SCALED_PRESSURE"]:
        r = rows["SCALED_PRESSURE"]
        t = np.array([boot_us(x) for x in r], np.int64)
        i = clean_time("baro", t, P)
        p = col(r, "press_abs", 100.0)[i]
        log.tables["baro"] = {"t_us": t[i], "alt": isa_altitude(p), "pressure": p}
    else:
        P.append("no SCALED_PRESSURE: no baro")
    log.reference = _reference(rows, P, boot_us, col)
    if log.reference is not None:
        ahrs = params.get("AHRS_EKF_TYPE")
        px4 = "EKF2_GPS_DELAY" in params or log.meta.get("vehicle") == "PX4"
        log.meta["estimator"] = ("simulator" if ahrs == 10 else "PX4 (selected estimator "
                                 "output)" if px4 else "AHRS output" + (
                                     f" (EKF{ahrs:g})" if ahrs in (2, 3) else ""))
    return finish(log)


def _latencies(log, params, texts, instance):
    """``meta["latency_s"]`` / ``["latency_source"]`` (and the delay parameters) of the
    autopilot on the link: PX4's ``EKF2_*_DELAY`` as they are, else ArduPilot's meaning."""
    keep = ("AHRS_EKF_TYPE", "GPS_TYPE", "GPS_DELAY", "GPS1_", "GPS2_", "EK2_HGT_DELAY",
            "EK3_HGT_DELAY", "EKF2_GPS_DELAY", "EKF2_BARO_DELAY", "EKF2_MAG_DELAY")
    log.meta["parameters"] = {k: v for k, v in params.items() if k.startswith(keep)}
    if "EKF2_GPS_DELAY" in params:
        lat = {s: params.get(f"EKF2_{k}_DELAY", 0.0) / 1000.0
               for s, k in (("gps", "GPS"), ("baro", "BARO"), ("mag", "MAG"))}
        src = {s: f"EKF2_{k}_DELAY = {params.get(f'EKF2_{k}_DELAY', 0.0):g} ms"
               for s, k in (("gps", "GPS"), ("baro", "BARO"), ("mag", "MAG"))}
    else:
        lag, how = ardupilot_gps_lag(params, texts, instance)
        lat, src = {"gps": lag, "baro": 0.0, "mag": 0.0}, {"gps": how}
        ekf = {2: "EK2_HGT_DELAY", 3: "EK3_HGT_DELAY"}.get(params.get("AHRS_EKF_TYPE"))
        if ekf and params.get(ekf, 0) > 0:
            lat["baro"], src["baro"] = params[ekf] / 1000.0, f"{ekf} = {params[ekf]:g} ms"
    log.meta["latency_s"], log.meta["latency_source"] = lat, src


def _reference(rows, P, boot_us, col):
    gp, att, attq = rows["GLOBAL_POSITION_INT"], rows["ATTITUDE"], rows["ATTITUDE_QUATERNION"]
    if not gp or not (att or attq):
        P.append("no onboard estimate (GLOBAL_POSITION_INT and ATTITUDE)")
        return None
    t = np.array([boot_us(r) for r in gp], np.int64)
    i = clean_time("reference", t, P)
    t = t[i]
    tf = t.astype(float)
    if attq:
        ta = np.array([boot_us(r) for r in attq], float)
        q = np.column_stack([col(attq, k) for k in ("q2", "q3", "q4", "q1")])
        ypr = Rotation.from_quat(q).as_euler("ZYX")
        ang = np.column_stack([ypr[:, 2], ypr[:, 1], ypr[:, 0]])
    else:
        ta = np.array([boot_us(r) for r in att], float)
        ang = np.column_stack([col(att, k) for k in ("roll", "pitch", "yaw")])
    ang = np.column_stack([np.interp(tf, ta, np.unwrap(ang[:, j])) for j in range(3)])
    v_n = np.column_stack([col(gp, k, 0.01)[i] for k in ("vx", "vy", "vz")])
    return reference_state(t, col(gp, "lat", 1e-7)[i], col(gp, "lon", 1e-7)[i],
                           col(gp, "alt", 1e-3)[i], v_n, ang, P)
