"""PX4 ULog import through pyulog (topics filtered at parse time: much faster).

IMU from ``sensor_combined``; GPS from ``vehicle_gps_position`` (or ``sensor_gps``) in both
field layouts (integer ``lat``/``lon`` 1e-7 deg and ``alt`` mm in PX4 <= 1.13, float
``latitude_deg``/``longitude_deg``/``altitude_*_m`` from 1.14); baro from ``vehicle_air_data``
(or the old ``sensor_combined`` baro fields); magnetometer from ``vehicle_magnetometer``
(gauss -> tesla); the onboard estimate (:func:`choose_instance`) from one EKF2 instance's
``estimator_attitude`` (q is [w, x, y, z]), ``estimator_local_position`` and
``estimator_global_position`` where the log has the multi-instance topics (PX4 1.12+: the
instance ``estimator_selector_status`` selected longest, or ``core``; "PX4 EKF2 instance
N"), else the selected output ``vehicle_attitude``, ``vehicle_local_position`` and
``vehicle_global_position`` (named by ``SYS_MC_EST_GROUP``: "PX4 EKF2", or LPE and the Q
attitude estimator in old logs), without the rows EKF2's own ``estimator_status`` (that
instance's) calls unhealthy (:func:`px4_unhealthy`); in SITL logs the simulator's
true state from ``vehicle_attitude_groundtruth`` (attitude, body rates) and
``vehicle_global_position_groundtruth`` (position, velocity, or the velocity of
``vehicle_local_position_groundtruth``), on the attitude's times.  ``timestamp_sample`` is
used where present.  Heights are ellipsoidal where the log has them (``alt_ellipsoid``); an
AMSL altitude (reference, truth) is shifted by the GPS's own ellipsoid - AMSL offset.
Latencies (``meta["latency_s"]``): ``EKF2_GPS_DELAY``, ``EKF2_BARO_DELAY``, ``EKF2_MAG_DELAY``
(ms, taken as they are: 0 means none in PX4; PX4's defaults 110, 0, 0 ms where not logged),
``LPE_GPS_DELAY`` (s) for a log flown on LPE.
"""

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from uavfusion.datasets.logs import (
    LogData,
    clean_time,
    finish,
    gps_outliers,
    health_problem,
    nearest_within,
    never_healthy,
    simulator_truth,
)
from uavfusion.frames import UavfusionError

TOPICS = ["sensor_combined", "vehicle_gps_position", "sensor_gps", "vehicle_air_data",
          "vehicle_magnetometer", "vehicle_attitude", "vehicle_local_position",
          "vehicle_global_position", "estimator_states", "estimator_status",
          "estimator_selector_status", "estimator_attitude", "estimator_local_position",
          "estimator_global_position",
          "vehicle_attitude_groundtruth", "vehicle_global_position_groundtruth",
          "vehicle_local_position_groundtruth"]


def _get(ulog, name, instance=0):
    for d in ulog.data_list:
        if d.name == name and d.multi_id == instance:
            return d.data
    return None


def _time(d):
    """``timestamp_sample`` where the log filled it in, else ``timestamp`` (us)."""
    if "timestamp_sample" in d:
        ts = d["timestamp_sample"]
        return np.where(ts > 0, ts, d["timestamp"])
    return d["timestamp"]


#: ``SYS_MC_EST_GROUP`` -> the estimator that made ``vehicle_attitude`` and the positions
#: ``estimator_status.solution_status_flags`` bits (MAVLink ``ESTIMATOR_STATUS_FLAGS``) a
#: usable reference row has set, and those it has clear
SOLUTION_REQUIRED = {0: "attitude", 1: "velocity_horiz", 2: "velocity_vert",
                     4: "pos_horiz_abs", 5: "pos_vert_abs"}
SOLUTION_FORBIDDEN = {7: "const_pos_mode"}
#: nearest status row farther than this (s) from a reference row says nothing about it
STATUS_MATCH_S = 0.25
EST_GROUP = {0: "PX4 INAV", 1: "PX4 LPE (attitude_estimator_q)", 2: "PX4 EKF2",
             3: "PX4 attitude_estimator_q"}


def read_ulog(path, instance=0, core=None):
    import contextlib
    import io

    out = io.StringIO()
    try:
        from pyulog import ULog

        with contextlib.redirect_stdout(out):  # pyulog prints its warnings
            ulog = ULog(str(path), message_name_filter_list=TOPICS,
                        disable_str_exceptions=True)
    except Exception as exc:  # pyulog raises many kinds on non-ULog input
        raise UavfusionError(f"{path}: not a readable ULog file ({type(exc).__name__}: "
                             f"{exc})") from None
    log = LogData(str(path), "ulog")
    P = log.problems
    seen = {}
    for line in out.getvalue().splitlines():
        key = line.split(" for message id")[0].strip() if line.strip() else ""
        if key:
            seen[key] = seen.get(key, 0) + 1
    for key, n in seen.items():
        P.append(f"pyulog: {key}" + (f" ({n} times)" if n > 1 else ""))
    if ulog.file_corruption:
        P.append("the file is corrupted (pyulog skipped unreadable messages)")
    info = ulog.msg_info_dict
    log.meta.update({k: str(info[k]) for k in ("sys_name", "ver_hw", "ver_sw",
                                                "ver_sw_release", "sys_uuid") if k in info})
    params = ulog.initial_parameters
    log.meta["parameters"] = {k: float(v) for k, v in params.items()
                              if k.startswith(("EKF2_GPS", "EKF2_BARO", "EKF2_MAG", "IMU_",
                                               "SENS_BOARD", "MAV_TYPE", "SYS_AUTOSTART",
                                               "SYS_MC_EST_GROUP", "EKF2_MULTI",
                                               "LPE_GPS_DELAY"))}
    _latencies(log.meta)

    sc = _get(ulog, "sensor_combined", instance)
    if sc is None:
        P.append("topic sensor_combined missing: no IMU")
    else:
        i = clean_time("imu", sc["timestamp"], P)
        t = sc["timestamp"][i]
        log.tables["imu"] = {"t_us": t, **{f"gyr_{a}": sc[f"gyro_rad[{k}]"][i].astype(float)
                                           for k, a in enumerate("xyz")},
                             **{f"acc_{a}": sc[f"accelerometer_m_s2[{k}]"][i].astype(float)
                                for k, a in enumerate("xyz")}}
        if "baro_alt_meter" in sc:  # PX4 <= 1.8 kept the baro here
            log.tables["baro"] = {"t_us": t, "alt": sc["baro_alt_meter"][i].astype(float)}

    gps = None
    for name in ("vehicle_gps_position", "sensor_gps"):
        gps = _get(ulog, name, instance)
        if gps is not None:
            break
    if gps is None:
        P.append("topics vehicle_gps_position and sensor_gps missing: no GPS")
    else:
        t = _time(gps)
        if "latitude_deg" in gps:
            lat, lon = gps["latitude_deg"].astype(float), gps["longitude_deg"].astype(float)
            msl = gps["altitude_msl_m"].astype(float)
            alt = gps["altitude_ellipsoid_m"].astype(float) if "altitude_ellipsoid_m" in gps \
                else msl
        else:
            lat, lon = gps["lat"] * 1e-7, gps["lon"] * 1e-7
            msl = gps["alt"] * 1e-3
            alt = gps["alt_ellipsoid"] * 1e-3 if "alt_ellipsoid" in gps and np.any(
                gps["alt_ellipsoid"]) else msl
        fix = gps["fix_type"] >= 3 if "fix_type" in gps else np.ones(len(t), bool)
        if (~fix).any():
            P.append(f"gps: {int((~fix).sum())} samples without a 3D fix were skipped")
        i = np.flatnonzero(fix)
        i = i[clean_time("gps", t[i], P)]
        g = {"t_us": t[i], "lat": lat[i], "lon": lon[i], "alt": alt[i],
             "vel_n": gps["vel_n_m_s"][i].astype(float), "vel_e": gps["vel_e_m_s"][i].astype(
                 float), "vel_d": gps["vel_d_m_s"][i].astype(float),
             "eph": gps["eph"][i].astype(float), "epv": gps["epv"][i].astype(float),
             "speed_sigma": gps["s_variance_m_s"][i].astype(float)}
        if len(i):
            keep = gps_outliers(g, P)
            g = {k: v[keep] for k, v in g.items()}
            log.meta["geoid_offset_m"] = float(np.median(alt[i] - msl[i]))
        log.tables["gps"] = g

    ad = _get(ulog, "vehicle_air_data", instance)
    if ad is not None:
        t = _time(ad)
        i = clean_time("baro", t, P)
        log.tables["baro"] = {"t_us": t[i], "alt": ad["baro_alt_meter"][i].astype(float),
                              "pressure": ad["baro_pressure_pa"][i].astype(float)}
    elif "baro" not in log.tables:
        P.append("topic vehicle_air_data missing: no baro")

    vm = _get(ulog, "vehicle_magnetometer", instance)
    if vm is not None:
        t = _time(vm)
        i = clean_time("mag", t, P)
        log.tables["mag"] = {"t_us": t[i], **{f"mag_{a}": vm[f"magnetometer_ga[{k}]"][i] * 1e-4
                                              for k, a in enumerate("xyz")}}
    else:
        P.append("topic vehicle_magnetometer missing: no magnetometer")

    k = choose_instance(ulog, core, P, path)
    if k is None:
        topics = ("vehicle_attitude", "vehicle_local_position", "vehicle_global_position")
        group = log.meta["parameters"].get("SYS_MC_EST_GROUP", 2)
        name = EST_GROUP.get(int(group), f"PX4 (SYS_MC_EST_GROUP {group:g})")
        sel = _get(ulog, "estimator_selector_status")
        if sel is not None and len(sel["primary_instance"]):
            ids = sorted({int(x) for x in sel["primary_instance"]})
            name += (f" instance {ids[0]}" if len(ids) == 1 else
                     f" (the selected instance: {', '.join(map(str, ids))})")
        att, lp, gp = (_get(ulog, n) for n in topics)
    else:
        name = f"PX4 EKF2 instance {k}"
        att, lp, gp = (_get(ulog, n, k) for n in ("estimator_attitude",
                                                   "estimator_local_position",
                                                   "estimator_global_position"))
    log.reference = _reference(att, lp, gp, log, P)
    if log.reference is not None:
        log.meta["estimator"] = name
        n_status = len({d.multi_id for d in ulog.data_list if d.name == "estimator_status"})
        j = k if k is not None else (0 if n_status == 1 else None)
        status = _get(ulog, "estimator_status", j) if "EKF2" in name and j is not None \
            else None
        if status is not None and "solution_status_flags" in status:
            log.reference = _healthy_rows(log.reference, status, name, P)
    log.truth = _truth(ulog, log, P)
    return finish(log)


def _latencies(meta):
    """``meta["latency_s"]`` and ``meta["latency_source"]`` from the EKF2 (or LPE) delays."""
    p = meta["parameters"]
    lat, src = {}, {}
    for s, k, default in (("gps", "EKF2_GPS_DELAY", 110.0), ("baro", "EKF2_BARO_DELAY", 0.0),
                          ("mag", "EKF2_MAG_DELAY", 0.0)):
        v = p.get(k)
        lat[s] = (default if v is None else max(float(v), 0.0)) / 1000.0
        src[s] = f"{k} = {v:g} ms" if v is not None else f"{k} not logged: PX4's default " \
            f"{default:g} ms"
    if p.get("SYS_MC_EST_GROUP") == 1 and "LPE_GPS_DELAY" in p:
        lat["gps"] = float(p["LPE_GPS_DELAY"])
        src["gps"] = f"LPE_GPS_DELAY = {p['LPE_GPS_DELAY']:g} s"
    meta["latency_s"], meta["latency_source"] = lat, src


def choose_instance(ulog, core, P, path):
    """The EKF2 instance whose ``estimator_attitude`` and ``estimator_local_position`` give
    the reference: ``core``, else the one ``estimator_selector_status`` had as primary the
    longest; None where the log has no such per-instance topics (or no selector, unless
    ``core`` asks), meaning the selected output ``vehicle_*``."""
    have = sorted({d.multi_id for d in ulog.data_list if d.name == "estimator_attitude"}
                  & {d.multi_id for d in ulog.data_list
                     if d.name == "estimator_local_position"})
    if core is not None:
        if core not in have:
            has = f"instances {', '.join(map(str, have))}" if have else "none"
            raise UavfusionError(f"{path}: --core {core}: no estimator_attitude and "
                                 f"estimator_local_position for that EKF2 instance (the log "
                                 f"has {has})")
        return core
    sel = _get(ulog, "estimator_selector_status")
    if sel is None or not have or not len(sel["primary_instance"]):
        return None
    t = sel["timestamp"].astype(float)
    pi = sel["primary_instance"].astype(int)
    dt = np.diff(np.append(t, t[-1] + (np.median(np.diff(t)) if len(t) > 1 else 1.0)))
    share = {k: float(dt[pi == k].sum()) for k in have}
    best = max(have, key=lambda k: share[k])
    if len(set(pi)) > 1:
        P.append(f"reference: the estimator selector switched between EKF2 instances "
                 f"{', '.join(map(str, sorted(set(pi))))}; the reference is instance {best} "
                 f"throughout (primary {share[best] / dt.sum():.0%} of the time)")
    return best


def _reference(att, lp, gp, log, P):
    if att is None or (lp is None and gp is None):
        P.append("no onboard estimate (vehicle_attitude and vehicle_local/global_position)")
        return None
    base = gp if gp is not None else lp
    t = _time(base)
    i = clean_time("reference", t, P)
    t = t[i]
    ta = _time(att)
    ia = clean_time("attitude", ta, P)
    ta = ta[ia]
    q = np.column_stack([att[f"q[{k}]"][ia] for k in (1, 2, 3, 0)]).astype(float)  # xyzw
    ok = np.linalg.norm(q, axis=1) > 0.5
    rot = Slerp(ta[ok].astype(float), Rotation.from_quat(q[ok]))
    inside = (t >= ta[ok][0]) & (t <= ta[ok][-1])
    t, i = t[inside], i[inside]
    qi = rot(t.astype(float)).as_quat()
    qi *= np.where(qi[:, 3:4] < 0, -1.0, 1.0)
    ref = {"t_us": t, "q_x": qi[:, 0], "q_y": qi[:, 1], "q_z": qi[:, 2], "q_w": qi[:, 3]}
    ypr = Rotation.from_quat(qi).as_euler("ZYX")
    ref["roll"], ref["pitch"], ref["yaw"] = ypr[:, 2], ypr[:, 1], ypr[:, 0]
    off = log.meta.get("geoid_offset_m", 0.0)
    if gp is not None:
        ref["lat"], ref["lon"] = gp["lat"][i].astype(float), gp["lon"][i].astype(float)
        ref["alt"] = gp["alt"][i].astype(float) + off
        if "vel_n" in gp:
            ref["vel_n"], ref["vel_e"], ref["vel_d"] = (gp[k][i].astype(float) for k in (
                "vel_n", "vel_e", "vel_d"))
        elif lp is not None:  # newer PX4: velocity only in the local position
            tl = _time(lp).astype(float)
            for k, c in (("vx", "vel_n"), ("vy", "vel_e"), ("vz", "vel_d")):
                ref[c] = np.interp(t.astype(float), tl, lp[k].astype(float))
    else:
        from uavfusion.frames import earth as E

        lat0, lon0 = np.radians(lp["ref_lat"][i]), np.radians(lp["ref_lon"][i])
        h0 = lp["ref_alt"][i].astype(float) + off if "ref_alt" in lp else np.zeros(len(i))
        g = log.tables.get("gps")
        if (lat0[0] == 0 and lon0[0] == 0) and g is not None and len(g["lat"]):
            # EKF2 had no geodetic reference: anchor its local frame at the first fix
            P.append("reference: the onboard local frame has no geodetic origin; anchored "
                     "at the first GPS fix")
            lat0 = np.full(len(i), np.radians(g["lat"][0]))
            lon0 = np.full(len(i), np.radians(g["lon"][0]))
            h0 = np.full(len(i), g["alt"][0] + lp["z"][i][0])
        lat, lon, h = E.ned_to_geodetic(np.column_stack([lp["x"][i], lp["y"][i], lp["z"][i]]),
                                        lat0[0], lon0[0], np.atleast_1d(h0)[0])
        ref["lat"], ref["lon"], ref["alt"] = np.degrees(lat), np.degrees(lon), h
        ref["vel_n"], ref["vel_e"], ref["vel_d"] = (lp[k][i].astype(float) for k in (
            "vx", "vy", "vz"))
    for a in "xyz":
        ref[f"acc_{a}"] = np.full(len(t), np.nan)
        ref[f"gyr_{a}"] = np.full(len(t), np.nan)
    if len(t):
        keep = gps_outliers(ref, P, tag="reference")  # scrubbed or bit-rotten positions
        ref = {k: v[keep] for k, v in ref.items()}
    return ref


def px4_unhealthy(t_us, status):
    """Why each reference row is unusable by EKF2's own ``estimator_status``, ``""`` where
    usable: a :data:`SOLUTION_REQUIRED` bit of ``solution_status_flags`` clear (``"no
    pos_horiz_abs"``), a :data:`SOLUTION_FORBIDDEN` one set, ``filter_fault_flags`` not 0
    (``"filter fault"``); from the status row nearest in time, none within
    :data:`STATUS_MATCH_S`: usable.  ``t_us`` (n,) us since boot; returns (n,) str."""
    t = np.asarray(t_us, float)
    out = np.full(len(t), "", dtype=object)
    ts = np.asarray(_time(status), float)
    order = np.argsort(ts, kind="stable")
    ts = ts[order]
    if not len(ts) or not len(t):
        return out
    j, near = nearest_within(t, ts, STATUS_MATCH_S)
    sol = np.asarray(status["solution_status_flags"], np.int64)[order][j]
    fault = (np.asarray(status["filter_fault_flags"], np.int64)[order][j]
             if "filter_fault_flags" in status else np.zeros(len(t), np.int64))
    reasons = [(sol >> b & 1 == 0, f"no {f}") for b, f in SOLUTION_REQUIRED.items()]
    reasons += [(sol >> b & 1 == 1, f) for b, f in SOLUTION_FORBIDDEN.items()]
    reasons.append((fault != 0, "filter fault"))
    for bad, why in reasons:
        for i in np.flatnonzero(bad & near):
            out[i] = f"{out[i]}, {why}" if out[i] else why
    return out


def _healthy_rows(ref, status, name, P):
    """The reference rows :func:`px4_unhealthy` leaves usable, all of them (said in the
    problems) where EKF2 never reports itself healthy (a bench or ground log)."""
    why = px4_unhealthy(ref["t_us"], status)
    if (why != "").all():
        P.append(never_healthy(name))
        return ref
    if (why != "").any():
        P.append(health_problem(ref["t_us"], why, name))
        ref = {c: v[why == ""] for c, v in ref.items()}
    return ref


def _truth(ulog, log, P):
    """The simulator's true state (SITL logs only), or None."""
    att = _get(ulog, "vehicle_attitude_groundtruth")
    gp = _get(ulog, "vehicle_global_position_groundtruth")
    if att is None or gp is None:
        return None
    ia = clean_time("truth attitude", att["timestamp"], P)
    ig = clean_time("truth position", gp["timestamp"], P)
    tg = gp["timestamp"][ig].astype(float)
    ia = ia[(att["timestamp"][ia] >= tg[0]) & (att["timestamp"][ia] <= tg[-1])]
    if len(ia) < 2:
        P.append("truth: the simulator's attitude and position do not overlap in time")
        return None
    t = att["timestamp"][ia]

    def at(d, k, td=tg, i=ig):  # a position-rate column on the attitude's times
        return np.interp(t.astype(float), td, d[k][i].astype(float))

    if "alt_ellipsoid" in gp and np.any(gp["alt_ellipsoid"]):
        alt = at(gp, "alt_ellipsoid")
    else:  # AMSL, moved onto the GPS's ellipsoidal heights as the reference is
        alt = at(gp, "alt") + log.meta.get("geoid_offset_m", 0.0)
    if "vel_n" in gp:
        v = np.column_stack([at(gp, k) for k in ("vel_n", "vel_e", "vel_d")])
    else:
        lp = _get(ulog, "vehicle_local_position_groundtruth")
        if lp is None:
            P.append("truth: the simulator logged no velocity")
            return None
        tl, il = lp["timestamp"].astype(float), slice(None)
        v = np.column_stack([at(lp, k, tl, il) for k in ("vx", "vy", "vz")])
    q = np.column_stack([att[f"q[{k}]"][ia] for k in (1, 2, 3, 0)]).astype(float)  # xyzw
    w = np.column_stack([att[k][ia] for k in ("rollspeed", "pitchspeed", "yawspeed")]) \
        if "rollspeed" in att else None
    return simulator_truth(t, at(gp, "lat"), at(gp, "lon"), alt, v, q, w)
