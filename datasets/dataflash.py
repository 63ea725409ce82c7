"""ArduPilot DataFlash (``.bin``/``.log``) import through pymavlink, one reader, one type list.

IMU, GPS, BARO and MAG (first instance by default, ``instance`` chooses: the ``I`` column
from ArduPilot 4.1, the ``IMU2``/``GPS2``/``BAR2``/``MAG2`` message names before it); the
onboard estimate from ``POS`` (position) and ``ATT`` (attitude, degrees), with the
velocity of ``XKF1``/``NKF1``/``EKF1`` (core ``C`` 0); in SITL logs the simulator's true
state from ``SIM`` (attitude, position) and ``SIM2`` (velocity), on ``SIM``'s times.
Units: ``TimeUS`` (or the 3.2-era ``TimeMS``) microseconds since boot, MAG milligauss,
GPS ``Alt`` AMSL, ``BARO.Alt`` metres above the ground calibration (stored relative to the
first fix's altitude, or ``AltAMSL`` where the log has it).  GPS velocity from ground speed,
course and ``VZ`` (down); GPS accuracy from HDOP (``eph = 2 m x HDOP``, ``epv = 1.5 eph``)
unless a ``GPA`` message gives it.
"""

import numpy as np
from scipy.spatial.transform import Rotation

from uavfusion.datasets.logs import LogData, clean_time, finish, gps_outliers, simulator_truth
from uavfusion.frames import UavfusionError

SENSOR_TYPES = {"imu": ("IMU", "IMU2", "IMU3"), "gps": ("GPS", "GPS2"),
                "baro": ("BARO", "BAR2", "BAR3"), "mag": ("MAG", "MAG2", "MAG3")}
EKF_TYPES = ("XKF1", "NKF1", "EKF1")


def _t(m):
    if "TimeUS" in m:
        return int(m["TimeUS"])
    return int(m.get("TimeMS", 0)) * 1000


def read_dataflash(path, instance=0):
    from pymavlink import mavutil

    try:
        conn = mavutil.mavlink_connection(str(path))
    except Exception as exc:
        raise UavfusionError(f"{path}: not a readable DataFlash log ({exc})") from None
    types = [t for ts in SENSOR_TYPES.values() for t in ts] + list(EKF_TYPES) + [
        "ATT", "POS", "GPA", "VER", "MSG", "PARM", "SIM", "SIM2"]
    rows = {k: [] for k in ("imu", "gps", "baro", "mag", "att", "pos", "ekf", "gpa", "sim",
                            "sim2")}
    log = LogData(str(path), "dataflash")
    msgs, params = [], {}
    n = 0
    try:
        while True:
            m = conn.recv_match(type=types)
            if m is None:
                break
            n += 1
            t = m.get_type()
            d = m.to_dict()
            if t == "PARM":
                params[d["Name"]] = d["Value"]
                continue
            if t == "MSG":
                msgs.append(d.get("Message", ""))
                continue
            if t == "VER":
                log.meta.update({k: str(v) for k, v in d.items() if k in ("FWS", "GH", "APJ",
                                                                           "BU", "FV")})
                continue
            for sensor, names in SENSOR_TYPES.items():
                if t in names:
                    inst = d.get("I", names.index(t))
                    if inst == instance:
                        rows[sensor].append(d)
                    break
            else:
                if t in EKF_TYPES and d.get("C", 0) == 0:
                    rows["ekf"].append(d)
                elif t == "ATT":
                    rows["att"].append(d)
                elif t == "POS":
                    rows["pos"].append(d)
                elif t == "GPA" and d.get("I", 0) == instance:
                    rows["gpa"].append(d)
                elif t in ("SIM", "SIM2"):
                    rows[t.lower()].append(d)
    except Exception as exc:  # a truncated or damaged tail: keep what was read
        log.problems.append(f"reading stopped after {n} messages ({type(exc).__name__}: {exc})")
    if n == 0:
        raise UavfusionError(f"{path}: no DataFlash messages could be read")
    fw = [s for s in msgs if s.startswith(("ArduCopter", "ArduPlane", "ArduRover", "ArduSub",
                                           "Rover", "Blimp"))]
    if fw:
        log.meta["firmware"] = fw[0]
        log.meta["vehicle"] = fw[0].split()[0]
    log.meta["parameters"] = {k: float(v) for k, v in params.items()
                              if k.startswith(("EK3_SRC", "AHRS_EKF_TYPE", "INS_", "GPS_TYPE",
                                               "GPS_DELAY", "GPS1_DELAY", "FRAME_CLASS",
                                               "COMPASS_DEC"))}
    if "COMPASS_DEC" in params:  # radians, set by the autopilot from its field tables
        log.meta["declination_deg"] = float(np.degrees(params["COMPASS_DEC"]))
    P = log.problems
    for sensor in SENSOR_TYPES:
        if not rows[sensor]:
            P.append(f"no {sensor.upper()} messages (instance {instance})")
    log.tables.update(_sensors(rows, P, instance))
    log.reference = _reference(rows, P)
    log.truth = _truth(rows, P)
    return finish(log)


def _col(rows, key, scale=1.0):
    return np.array([r[key] for r in rows], float) * scale


def _sensors(rows, P, instance):
    out = {}
    if rows["imu"]:
        r = rows["imu"]
        t = np.array([_t(x) for x in r], np.int64)
        i = clean_time("imu", t, P)
        out["imu"] = {"t_us": t[i], **{f"gyr_{a}": _col(r, f"Gyr{a.upper()}")[i] for a in "xyz"},
                      **{f"acc_{a}": _col(r, f"Acc{a.upper()}")[i] for a in "xyz"}}
    if rows["gps"]:
        r = [x for x in rows["gps"] if x.get("Status", 0) >= 3]
        if len(r) < len(rows["gps"]):
            P.append(f"gps: {len(rows['gps']) - len(r)} samples without a 3D fix were skipped")
        if r:
            t = np.array([_t(x) for x in r], np.int64)
            i = clean_time("gps", t, P)
            spd, crs = _col(r, "Spd")[i], np.radians(_col(r, "GCrs")[i])
            hdop = _col(r, "HDop")[i]
            g = {"t_us": t[i], "lat": _col(r, "Lat")[i], "lon": _col(r, "Lng")[i],
                 "alt": _col(r, "Alt")[i], "vel_n": spd * np.cos(crs),
                 "vel_e": spd * np.sin(crs), "vel_d": _col(r, "VZ")[i],
                 "eph": 2.0 * hdop, "epv": 3.0 * hdop, "speed_sigma": np.full(len(i), 0.3)}
            if rows["gpa"]:
                ga = rows["gpa"]
                tg = np.array([_t(x) for x in ga], float)
                g["eph"] = np.interp(g["t_us"].astype(float), tg, _col(ga, "HAcc"))
                g["epv"] = np.interp(g["t_us"].astype(float), tg, _col(ga, "VAcc"))
                g["speed_sigma"] = np.interp(g["t_us"].astype(float), tg, _col(ga, "SAcc"))
            keep = gps_outliers(g, P)
            out["gps"] = {k: v[keep] for k, v in g.items()}
    if rows["baro"]:
        r = rows["baro"]
        t = np.array([_t(x) for x in r], np.int64)
        i = clean_time("baro", t, P)
        if "AltAMSL" in r[0]:
            alt = _col(r, "AltAMSL")[i]
        else:
            g0 = out["gps"]["alt"][0] if "gps" in out and len(out["gps"]["alt"]) else 0.0
            alt = _col(r, "Alt")[i] + g0  # above the ground calibration -> AMSL-ish
        out["baro"] = {"t_us": t[i], "alt": alt, "pressure": _col(r, "Press")[i]}
    if rows["mag"]:
        r = rows["mag"]
        t = np.array([_t(x) for x in r], np.int64)
        i = clean_time("mag", t, P)
        out["mag"] = {"t_us": t[i], **{f"mag_{a}": _col(r, f"Mag{a.upper()}", 1e-7)[i]
                                       for a in "xyz"}}
    return out


def _reference(rows, P):
    pos, att = rows["pos"], rows["att"]
    if not pos or not att:
        P.append("no onboard estimate (POS and ATT messages)")
        return None
    t = np.array([_t(x) for x in pos], np.int64)
    i = clean_time("reference", t, P)
    t = t[i]
    ta = np.array([_t(x) for x in att], np.int64)
    ia = clean_time("attitude", ta, P)
    ta = ta[ia].astype(float)
    rpy = np.radians(np.column_stack([_col(att, k)[ia] for k in ("Roll", "Pitch", "Yaw")]))
    tf = t.astype(float)
    # interpolate the Euler angles (yaw unwrapped) onto the position times
    ang = np.column_stack([np.interp(tf, ta, np.unwrap(rpy[:, j])) for j in range(3)])
    q = Rotation.from_euler("ZYX", ang[:, ::-1]).as_quat()
    q *= np.where(q[:, 3:4] < 0, -1.0, 1.0)
    ref = {"t_us": t, "lat": _col(pos, "Lat")[i], "lon": _col(pos, "Lng")[i],
           "alt": _col(pos, "Alt")[i], "q_x": q[:, 0], "q_y": q[:, 1], "q_z": q[:, 2],
           "q_w": q[:, 3], "roll": ang[:, 0], "pitch": ang[:, 1],
           "yaw": (ang[:, 2] + np.pi) % (2 * np.pi) - np.pi}
    if rows["ekf"]:
        e = rows["ekf"]
        te = np.array([_t(x) for x in e], float)
        for k, c in (("VN", "vel_n"), ("VE", "vel_e"), ("VD", "vel_d")):
            ref[c] = np.interp(tf, te, _col(e, k))
    else:
        for c in ("vel_n", "vel_e", "vel_d"):
            ref[c] = np.full(len(t), np.nan)
    for a in "xyz":
        ref[f"acc_{a}"] = np.full(len(t), np.nan)
        ref[f"gyr_{a}"] = np.full(len(t), np.nan)
    keep = gps_outliers(ref, P, tag="reference")
    return {k: v[keep] for k, v in ref.items()}


def _truth(rows, P):
    """The simulator's true state (SITL logs only), or None."""
    sim, sim2 = rows["sim"], rows["sim2"]
    if not sim or not sim2:
        return None
    t = np.array([_t(x) for x in sim], np.int64)
    i = clean_time("truth", t, P)
    t2 = np.array([_t(x) for x in sim2], np.int64)
    i2 = clean_time("truth velocity", t2, P)
    i = i[(t[i] >= t2[i2][0]) & (t[i] <= t2[i2][-1])]
    if len(i) < 2:
        P.append("truth: the simulator's SIM and SIM2 do not overlap in time")
        return None
    if "Q1" in sim[0]:  # [w, x, y, z]
        q = np.column_stack([_col(sim, f"Q{k}")[i] for k in (2, 3, 4, 1)])
    else:
        rpy = np.radians(np.column_stack([_col(sim, k)[i] for k in ("Roll", "Pitch", "Yaw")]))
        q = Rotation.from_euler("ZYX", rpy[:, ::-1]).as_quat()
    tf = t[i].astype(float)
    v = np.column_stack([np.interp(tf, t2[i2].astype(float), _col(sim2, k)[i2])
                         for k in ("VN", "VE", "VD")])
    return simulator_truth(t[i], _col(sim, "Lat")[i], _col(sim, "Lng")[i], _col(sim, "Alt")[i],
                           v, q)
