"""ArduPilot DataFlash (``.bin``/``.log``) import through pymavlink, one reader, one type list.

IMU, GPS, BARO and MAG (first instance by default, ``instance`` chooses: the ``I`` column
from ArduPilot 4.1, the ``IMU2``/``GPS2``/``BAR2``/``MAG2`` message names before it).

The reference is one estimator's output, position, velocity and attitude from its own
messages (:func:`choose_estimator`): EKF3 (``XKF1``), EKF2 (``NKF1``) or the 3.2-3.3 EKF
(``EKF1``: "EKF1"), the one ``AHRS_EKF_TYPE`` names where it is logged; one core (the ``C``
column from 4.1, ``XKF6``/``NKF6`` for core 1 before it): the core that was primary longest
(``XKF4``/``NKF4`` ``PI``), else core 0, or ``core``.  Its ``PN``/``PE``/``PD`` are metres
from the EKF origin: the first ``ORGN`` of type 0 (the EKF origin), or where the log has none
(3.2-4.0 logs often do not) the origin that puts the EKF's positions onto the GPS fixes
(:func:`uavfusion.datasets.logs.derive_origin`), said in the problems; the rows where
that core's own status (``XKF4``/``NKF4``/``EKF4`` ``SS``, ``TS``) says it is not healthy
are left out (:func:`ekf_unhealthy`), counted in the problems.  Without EKF
messages: ``AHR2`` ("DCM (AHR2)"), else ``POS``/``ATT`` (the AHRS output; "simulator" when
``AHRS_EKF_TYPE`` is 10, SITL flying on the simulator's state); these carry no velocity
(NaN).  In SITL logs the simulator's true state from ``SIM`` (attitude, position) and
``SIM2`` (velocity; where it is missing, ``SIM``'s positions differenced), on ``SIM``'s times.

Units: ``TimeUS`` (or the 3.2-era ``TimeMS``) microseconds since boot, MAG milligauss,
GPS ``Alt`` AMSL, ``BARO.Alt`` metres above the ground calibration (stored relative to the
first fix's altitude, or ``AltAMSL`` where the log has it).  GPS velocity from ground speed,
course and ``VZ`` (down); GPS accuracy from HDOP (``eph = 2 m x HDOP``, ``epv = 1.5 eph``)
unless a ``GPA`` message gives it.  Latencies (``meta["latency_s"]``): the GPS lag ArduPilot
assumed (:func:`uavfusion.datasets.logs.ardupilot_gps_lag`: ``GPS_DELAY_MS = 0`` is the
driver's default lag, not none), the baro's ``EK3_HGT_DELAY``/``EK2_HGT_DELAY`` of the chosen
EKF.  pymavlink's own prints (bad bytes, unknown types) become problem lines.
"""

from collections import Counter

import numpy as np
from scipy.spatial.transform import Rotation

from uavfusion.datasets.logs import (
    LogData,
    ardupilot_gps_lag,
    ardupilot_local_to_geodetic,
    captured_output,
    clean_time,
    derive_origin,
    finish,
    gps_outliers,
    health_problem,
    nearest_within,
    never_healthy,
    reference_state,
    simulator_truth,
)
from uavfusion.frames import UavfusionError
from uavfusion.frames import earth as E

SENSOR_TYPES = {"imu": ("IMU", "IMU2", "IMU3"), "gps": ("GPS", "GPS2"),
                "baro": ("BARO", "BAR2", "BAR3"), "mag": ("MAG", "MAG2", "MAG3")}
#: estimator output messages -> (estimator family, core when the log has no ``C`` column)
EKF_TYPES = {"XKF1": ("EKF3", 0), "XKF6": ("EKF3", 1), "NKF1": ("EKF2", 0),
             "NKF6": ("EKF2", 1), "EKF1": ("EKF1", 0)}
#: status messages that carry the primary core index ``PI``
EKF_STATUS = {"XKF4": "EKF3", "XKF9": "EKF3", "NKF4": "EKF2", "NKF9": "EKF2"}
#: health messages (``SS`` nav filter status, ``TS`` timeouts) -> (family, core without ``C``)
EKF_HEALTH = {"XKF4": ("EKF3", 0), "XKF9": ("EKF3", 1), "NKF4": ("EKF2", 0),
              "NKF9": ("EKF2", 1), "EKF4": ("EKF1", 0)}
#: ``nav_filter_status`` bits (ArduPilot ``AP_Nav_Common.h``) a usable reference row has set
SS_REQUIRED = {0: "attitude", 1: "horiz_vel", 2: "vert_vel", 4: "horiz_pos_abs",
               5: "vert_pos"}
#: ``nav_filter_status`` bits it has clear
SS_FORBIDDEN = {7: "const_pos_mode", 18: "dead_reckoning"}
#: ``nav_filter_status.using_gps``: set while the last GPS position the EKF accepted is less
#: than :data:`USING_GPS_HOLD_S` old (EKF2, EKF3: ``imuSampleTime_ms - lastPosPassTime_ms <
#: 4000``)
SS_USING_GPS = 13
USING_GPS_HOLD_S = 4.0
#: ``TS`` timeout bits that make a row unusable (the others: 3 magnetometer, 4 airspeed,
#: 5 drag, are set for the whole flight on vehicles without those sensors' fusion)
TS_TIMEOUTS = {0: "position timeout", 1: "velocity timeout", 2: "height timeout"}
#: nearest status row farther than this (s) from a reference row says nothing about it
STATUS_MATCH_S = 0.25
AHRS_EKF_TYPE = {2: "EKF2", 3: "EKF3"}
PARAM_PREFIXES = ("EK3_SRC", "AHRS_EKF_TYPE", "INS_", "GPS_TYPE", "GPS_DELAY", "GPS1_",
                  "GPS2_", "FRAME_CLASS", "COMPASS_DEC", "EK2_HGT_DELAY", "EK3_HGT_DELAY",
                  "EK2_ENABLE", "EK3_ENABLE", "EK2_IMU_MASK", "EK3_IMU_MASK", "EK2_PRIMARY",
                  "EK3_PRIMARY", "EKF_POS_DELAY", "EKF_VEL_DELAY", "EK2_GPS_DELAY",
                  "EK3_GPS_DELAY")


#: a stamp beyond this (us since boot, about 3 years) is damage, not time
MAX_T_US = 10**14
#: struct codes of pymavlink's DataFlash format characters -> numpy
NP_CODES = {"b": "i1", "B": "u1", "h": "<i2", "H": "<u2", "i": "<i4", "I": "<u4",
            "f": "<f4", "d": "<f8", "q": "<i8", "Q": "<u8", "e": "<f2", "4s": "S4",
            "16s": "S16", "64s": "S64"}


def _times(c):
    """Boot time (us, int64) of each row of a message's columns; -1 where the stamp is
    damaged (dropped later as going backwards)."""
    if "TimeUS" in c:
        t = np.asarray(c["TimeUS"], float)
    else:
        t = np.asarray(c.get("TimeMS", np.zeros(_n(c))), float) * 1000.0
    ok = (t >= 0) & (t < MAX_T_US)
    return np.where(ok, t, -1).astype(np.int64)


def _n(c):
    return len(next(iter(c.values()))) if c else 0


def _sub(c, k):
    """Rows ``k`` (mask or indices) of a message's columns."""
    return {f: v[k] for f, v in c.items()}


def _decode_binary(conn, names):
    """``{name: {field: array}}`` for the numeric fields of the messages ``names``, decoded
    with numpy at the offsets pymavlink's indexer found (its per-message decoding cost
    ~50 us a message), scaled as pymavlink scales them (the format character's multiplier:
    centi-units, 1e-7 degrees).  Messages cut by the end of the file are left out."""
    from pymavlink.DFReader import FORMAT_TO_STRUCT

    data = np.frombuffer(conn.data_map, np.uint8)
    out = {}
    for name in names:
        tid = conn.name_to_id.get(name)
        if tid is None or not conn.offsets[tid]:
            continue
        fmt = conn.formats[tid]
        codes = [FORMAT_TO_STRUCT[ch][0] for ch in fmt.format]
        if any(cd not in NP_CODES for cd in codes) or len(codes) != len(fmt.columns):
            continue
        dtype = np.dtype([(col, NP_CODES[cd]) for col, cd in zip(fmt.columns, codes, strict=True)])
        if dtype.itemsize != fmt.len - 3:
            continue
        offs = np.asarray(conn.offsets[tid], np.int64)
        offs = offs[offs + fmt.len <= len(data)]
        raw = data[offs[:, None] + 3 + np.arange(dtype.itemsize)]
        rec = np.ascontiguousarray(raw).view(dtype).ravel()
        cols = {}
        for col, ch, cd in zip(fmt.columns, fmt.format, codes, strict=True):
            if cd.endswith("s"):
                continue
            mul = FORMAT_TO_STRUCT[ch][1]
            v = rec[col]
            cols[col] = v.astype(float) * mul if mul is not None else (
                v.astype(np.int64) if v.dtype.kind in "iu" and v.dtype.itemsize == 8 else v)
        out[name] = cols
    return out


def _decode_rows(conn, names, P):
    """The same from pymavlink's messages one by one (text logs): numeric fields only."""
    rows, n = {}, 0
    try:
        while True:
            m = conn.recv_match(type=list(names))
            if m is None:
                break
            n += 1
            rows.setdefault(m.get_type(), []).append(m.to_dict())
    except Exception as exc:  # a truncated or damaged tail: keep what was read
        P.append(f"reading stopped after {n} messages ({type(exc).__name__}: {exc})")
    out = {}
    for name, rs in rows.items():
        keys = [k for k, v in rs[0].items() if isinstance(v, (int, float)) and k != "mavpackettype"]
        out[name] = {k: np.array([r.get(k, np.nan) for r in rs], float) for k in keys}
        for k in ("TimeUS", "TimeMS"):
            if k in out[name]:
                out[name][k] = out[name][k].astype(np.int64)
    return out


def _instance(cols, names, instance):
    """The columns of sensor ``instance``: the ``I`` column from 4.1, else the message
    named for it (IMU, IMU2, IMU3)."""
    c = cols.get(names[0])
    if c is not None and "I" in c:
        return _sub(c, np.asarray(c["I"]) == instance)
    if instance < len(names) and names[instance] in cols:
        return cols[names[instance]]
    return {}


def read_dataflash(path, instance=0, core=None):
    from pymavlink import DFReader, mavutil

    log = LogData(str(path), "dataflash")
    P = log.problems
    bulk = [t for ts in SENSOR_TYPES.values() for t in ts] + list(EKF_TYPES) + list(
        EKF_STATUS) + list(EKF_HEALTH) + ["ATT", "POS", "AHR2", "ORGN", "GPA", "SIM", "SIM2"]
    msgs, params = [], {}
    n = 0
    with captured_output(P, "pymavlink"):
        try:
            conn = mavutil.mavlink_connection(str(path))
        except Exception as exc:
            raise UavfusionError(f"{path}: not a readable DataFlash log ({exc})") from None
        if isinstance(conn, DFReader.DFReader_binary):
            cols = _decode_binary(conn, bulk)
        else:
            cols = _decode_rows(conn, bulk, P)
            conn.rewind()
        n = sum(_n(c) for c in cols.values())
        try:  # the few text messages, through pymavlink
            while True:
                m = conn.recv_match(type=["PARM", "MSG", "VER"])
                if m is None:
                    break
                n += 1
                d = m.to_dict()
                t = m.get_type()
                if t == "PARM":
                    params[d["Name"]] = d["Value"]
                elif t == "MSG":
                    msgs.append(d.get("Message", ""))
                else:
                    log.meta.update({k: str(v) for k, v in d.items()
                                     if k in ("FWS", "GH", "APJ", "BU", "FV")})
        except Exception as exc:
            P.append(f"reading stopped after {n} messages ({type(exc).__name__}: {exc})")
    if n == 0:
        raise UavfusionError(f"{path}: no DataFlash messages could be read")
    rows = {s: _instance(cols, names, instance) for s, names in SENSOR_TYPES.items()}
    gpa = cols.get("GPA", {})
    rows["gpa"] = _sub(gpa, np.asarray(gpa["I"]) == instance) if "I" in gpa else gpa
    for k in ("ATT", "POS", "AHR2", "ORGN", "SIM", "SIM2"):
        rows[k.lower()] = cols.get(k, {})
    ekf, primary = {}, {}
    for t, (fam, c0) in EKF_TYPES.items():
        c = cols.get(t)
        if not c:
            continue
        core_of = np.asarray(c["C"], int) if "C" in c else np.full(_n(c), c0)
        for k in np.unique(core_of):
            ekf[(fam, int(k))] = _sub(c, core_of == k)
    health = {}
    for t, (fam, c0) in EKF_HEALTH.items():
        c = cols.get(t)
        if not c or "SS" not in c:
            continue
        core_of = np.asarray(c["C"], int) if "C" in c else np.full(_n(c), c0)
        for k in np.unique(core_of):
            health[(fam, int(k))] = _sub(c, core_of == k)
    for t, fam in EKF_STATUS.items():
        if "PI" in cols.get(t, {}):
            primary.setdefault(fam, Counter()).update(int(x) for x in cols[t]["PI"])
    fw = [s for s in msgs if s.startswith(("ArduCopter", "ArduPlane", "ArduRover", "ArduSub",
                                           "Rover", "Blimp", "APM:"))]
    if fw:
        log.meta["firmware"] = fw[0]
        log.meta["vehicle"] = fw[0].split()[0].removeprefix("APM:")
    log.meta["parameters"] = {k: float(v) for k, v in params.items()
                              if k.startswith(PARAM_PREFIXES)}
    if "COMPASS_DEC" in params:  # radians, set by the autopilot from its field tables
        log.meta["declination_deg"] = float(np.degrees(params["COMPASS_DEC"]))
    for sensor in SENSOR_TYPES:
        if not _n(rows[sensor]):
            P.append(f"no {sensor.upper()} messages (instance {instance})")
    log.tables.update(_sensors(rows, P, instance))
    to_vehicle_frame(log.tables, params, P)
    lag, how = ardupilot_gps_lag(params, msgs, instance)
    family, c = choose_estimator(ekf, primary, params, core, path)
    log.meta["latency_s"] = {"gps": lag, "baro": 0.0, "mag": 0.0}
    log.meta["latency_source"] = {"gps": how}
    if family is not None:
        k = f"EK{family[-1]}_HGT_DELAY"
        if params.get(k, 0) > 0:
            log.meta["latency_s"]["baro"] = params[k] / 1000.0
            log.meta["latency_source"]["baro"] = f"{k} = {params[k]:g} ms"
    ahrs = params.get("AHRS_EKF_TYPE")
    ahr2 = rows["ahr2"]
    if family is not None:
        name = "EKF1" if family == "EKF1" else f"{family} core {c}"
        log.reference = _ekf_reference(ekf[(family, c)], rows["orgn"], log.tables.get("gps"),
                                       lag, P, health.get((family, c)), name,
                                       trim=(float(params.get("AHRS_TRIM_X", 0.0)),
                                             float(params.get("AHRS_TRIM_Y", 0.0))))
        if ahrs == 10:
            P.append(f"AHRS_EKF_TYPE = 10: the autopilot flew on the simulator's state (POS and "
                     f"ATT are the simulator's); the reference is {name}")
    elif _n(ahr2) and np.any((ahr2.get("Lat", 0) != 0) | (ahr2.get("Lng", 0) != 0)):
        name = "DCM (AHR2)"
        log.reference = _ahr2_reference(ahr2, P)
    else:
        name = "simulator" if ahrs == 10 else "AHRS (POS/ATT)"
        log.reference = _pos_att_reference(rows["pos"], rows["att"], P)
    if log.reference is None:
        P.append("no onboard estimate (no XKF1, NKF1, EKF1, AHR2, or POS and ATT messages)")
    else:
        log.meta["estimator"] = name
    log.truth = _truth(rows, P)
    return finish(log)


def choose_estimator(ekf, primary, params, core, path):
    """``(family, core)`` of the reference, or ``(None, None)`` without EKF messages.  The
    family ``AHRS_EKF_TYPE`` names (2: EKF2, 3: EKF3) where it was logged, else EKF3, EKF2,
    EKF1 in that order; the core ``core``, else the one most often primary (``PI``), else the
    lowest.  A ``core`` the log does not have raises, naming those it has."""
    families = {f for f, c in ekf if _n(ekf[(f, c)]) >= 2}
    if not families:
        if core is not None:
            raise UavfusionError(f"{path}: --core {core}: the log has no EKF messages (XKF1, "
                                 "NKF1, EKF1)")
        return None, None
    want = AHRS_EKF_TYPE.get(int(params.get("AHRS_EKF_TYPE", -1)))
    family = want if want in families else next(f for f in ("EKF3", "EKF2", "EKF1")
                                                 if f in families)
    cores = sorted(c for f, c in ekf if f == family and _n(ekf[(f, c)]) >= 2)
    if core is not None:
        if core not in cores:
            raise UavfusionError(f"{path}: --core {core}: the log has {family} core"
                                 f"{'s' if len(cores) > 1 else ''} "
                                 f"{', '.join(map(str, cores))}")
        return family, core
    votes = primary.get(family, Counter())
    best = [c for c, _ in votes.most_common() if c in cores]
    return family, (best[0] if best else cores[0])


def to_vehicle_frame(tables, params, P):
    """Rotate the IMU and magnetometer samples in place from the autopilot's body frame into
    the vehicle's, in which ArduPilot reports its estimate: ``AHRS_TRIM_X/Y`` (rad) rotate one
    into the other (``AP_AHRS``: ``accel_ef = C_nb_vehicle R_a2v accel``, ``R_a2v =
    from_euler(trim_x, trim_y, 0)``).  Without it a plane trimmed 7 deg nose-up (a real
    ArduPlane 4.6 log) is scored 7 deg off in pitch for the whole flight."""
    tx, ty = float(params.get("AHRS_TRIM_X", 0.0)), float(params.get("AHRS_TRIM_Y", 0.0))
    if tx == 0.0 and ty == 0.0:
        return
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("ZYX", [0.0, ty, tx]).as_matrix()  # Rz Ry Rx, as from_euler
    for name, quantities in (("imu", ("acc", "gyr")), ("mag", ("mag",))):
        cols = tables.get(name)
        if cols is None:
            continue
        for q in quantities:
            v = np.column_stack([cols[f"{q}_{a}"] for a in "xyz"]) @ R.T
            for i, a in enumerate("xyz"):
                cols[f"{q}_{a}"] = v[:, i]
    P.append(f"IMU and magnetometer rotated into the vehicle frame by AHRS_TRIM_X/Y = "
             f"{np.degrees(tx):.2f} / {np.degrees(ty):.2f} deg")


def _col(c, key, scale=1.0):
    return np.asarray(c[key], float) * scale


def _sensors(rows, P, instance):
    out = {}
    if _n(rows["imu"]):
        r = rows["imu"]
        t = _times(r)
        i = clean_time("imu", t, P)
        out["imu"] = {"t_us": t[i], **{f"gyr_{a}": _col(r, f"Gyr{a.upper()}")[i] for a in "xyz"},
                      **{f"acc_{a}": _col(r, f"Acc{a.upper()}")[i] for a in "xyz"}}
    if _n(rows["gps"]):
        r0 = rows["gps"]
        fix = np.asarray(r0.get("Status", np.zeros(_n(r0))), float) >= 3
        if not fix.all():
            P.append(f"gps: {int((~fix).sum())} samples without a 3D fix were skipped")
        r = _sub(r0, fix)
        if fix.any():
            # 3.2-3.3: TimeMS is the GPS time of week there, T the boot time in ms
            t = (_times({"TimeMS": r["T"]}) if "T" in r and "TimeUS" not in r else _times(r))
            i = clean_time("gps", t, P)
            spd, crs = _col(r, "Spd")[i], np.radians(_col(r, "GCrs")[i])
            hdop = _col(r, "HDop")[i]
            g = {"t_us": t[i], "lat": _col(r, "Lat")[i], "lon": _col(r, "Lng")[i],
                 "alt": _col(r, "Alt")[i], "vel_n": spd * np.cos(crs),
                 "vel_e": spd * np.sin(crs), "vel_d": _col(r, "VZ")[i],
                 "eph": 2.0 * hdop, "epv": 3.0 * hdop, "speed_sigma": np.full(len(i), 0.3)}
            if _n(rows["gpa"]):
                ga = rows["gpa"]
                tg = _times(ga).astype(float)
                g["eph"] = np.interp(g["t_us"].astype(float), tg, _col(ga, "HAcc"))
                g["epv"] = np.interp(g["t_us"].astype(float), tg, _col(ga, "VAcc"))
                g["speed_sigma"] = np.interp(g["t_us"].astype(float), tg, _col(ga, "SAcc"))
            keep = gps_outliers(g, P)
            out["gps"] = {k: v[keep] for k, v in g.items()}
    if _n(rows["baro"]):
        r = rows["baro"]
        t = _times(r)
        i = clean_time("baro", t, P)
        if "AltAMSL" in r:
            alt = _col(r, "AltAMSL")[i]
        else:
            g0 = out["gps"]["alt"][0] if "gps" in out and len(out["gps"]["alt"]) else 0.0
            alt = _col(r, "Alt")[i] + g0  # above the ground calibration -> AMSL-ish
        out["baro"] = {"t_us": t[i], "alt": alt, "pressure": _col(r, "Press")[i]}
    if _n(rows["mag"]):
        r = rows["mag"]
        t = _times(r)
        i = clean_time("mag", t, P)
        out["mag"] = {"t_us": t[i], **{f"mag_{a}": _col(r, f"Mag{a.upper()}", 1e-7)[i]
                                       for a in "xyz"}}
    return out


def ekf_unhealthy(t_us, status):
    """Why each reference row is unusable by its EKF core's own status, ``""`` where usable.

    Parameters
    ----------
    t_us : (n,) int array
        Reference row times, us since boot.
    status : dict
        That core's ``XKF4``/``NKF4``/``EKF4`` columns: ``TimeUS`` (or ``TimeMS``), ``SS``
        (``nav_filter_status`` bits), optionally ``TS`` (timeout bits).

    Returns
    -------
    (n,) object array of str
        The reasons, ``", "``-joined: a :data:`SS_REQUIRED` flag clear (``"no
        horiz_pos_abs"``), a :data:`SS_FORBIDDEN` flag set, a :data:`TS_TIMEOUTS` bit set,
        ``"not using GPS"`` where a core that reports ``using_gps`` somewhere has it clear,
        and ``"no GPS fused"`` in the :data:`USING_GPS_HOLD_S` before each time it clears
        (the flag holds that long after the last GPS position the EKF accepted).  Each row
        takes the status row nearest in time; none within :data:`STATUS_MATCH_S`: usable.
        The innovation test ratios (``SV``, ``SP``, ``SH`` > 1: one measurement rejected)
        are not used: rejection that lasts is what the timeout bits report.
    """
    t = np.asarray(t_us, float)
    out = np.full(len(t), "", dtype=object)
    ts = _times(status).astype(float)
    ok = ts >= 0
    ts = ts[ok]
    if not len(ts) or not len(t):
        return out
    order = np.argsort(ts, kind="stable")
    ts = ts[order]
    ss = np.asarray(status["SS"], float)[ok][order].astype(np.int64)
    to = (np.asarray(status["TS"], float)[ok][order].astype(np.int64) if "TS" in status
          else np.zeros(len(ts), np.int64))
    j, near = nearest_within(t, ts, STATUS_MATCH_S)
    s_row, t_row = ss[j], to[j]
    reasons = [(s_row >> b & 1 == 0, f"no {f}") for b, f in SS_REQUIRED.items()]
    reasons += [(s_row >> b & 1 == 1, f) for b, f in SS_FORBIDDEN.items()]
    reasons += [(t_row >> b & 1 == 1, f) for b, f in TS_TIMEOUTS.items()]
    gps_on = ss >> SS_USING_GPS & 1 == 1
    if gps_on.any():
        reasons.append((~gps_on[j], "not using GPS"))
        cleared = ts[1:][gps_on[:-1] & ~gps_on[1:]]
        held = np.zeros(len(t), bool)
        for tc in cleared:
            held |= (t >= tc - USING_GPS_HOLD_S * 1e6) & (t < tc)
        reasons.append((held, "no GPS fused"))
    for bad, why in reasons:
        for k in np.flatnonzero(bad & near):
            out[k] = f"{out[k]}, {why}" if out[k] else why
    return out


def _ekf_reference(e, orgn, gps, lag_s, P, status=None, name="the EKF", trim=(0.0, 0.0)):
    """One EKF core's ``XKF1``/``NKF1``/``EKF1`` rows on the EKF origin, without the rows
    where that core's ``status`` (its ``XKF4``/``NKF4``/``EKF4`` columns) says it is not
    healthy (:func:`ekf_unhealthy`), unless it never says it is (a bench or ground log:
    then all are kept, said in the problems)."""
    t = _times(e)
    i = clean_time("reference", t, P)
    e = _sub(e, i)
    t = t[i]
    ned = np.column_stack([_col(e, k) for k in ("PN", "PE", "PD")])
    moving = np.flatnonzero((ned[:, 0] != 0) | (ned[:, 1] != 0))
    if not len(moving):
        P.append("reference: the EKF never left its origin (PN = PE = 0): no reference")
        return None
    if moving[0] > 0:  # no horizontal position yet (no origin, no GPS): not an estimate
        P.append(f"reference: the EKF had no horizontal position for its first "
                 f"{(t[moving[0]] - t[0]) / 1e6:.1f} s (PN = PE = 0): those rows are left out")
        e, t, ned = _sub(e, slice(moving[0], None)), t[moving[0]:], ned[moving[0]:]
    if status is not None and _n(status):
        why = ekf_unhealthy(t, status)
        if (why != "").all():
            P.append(never_healthy(name))
        elif (why != "").any():
            P.append(health_problem(t, why, name))
            e, t, ned = _sub(e, why == ""), t[why == ""], ned[why == ""]
    org = np.flatnonzero((np.asarray(orgn.get("Type", np.zeros(_n(orgn)))) == 0)
                         & ((orgn.get("Lat", 0) != 0) | (orgn.get("Lng", 0) != 0))) \
        if _n(orgn) else []
    if len(org):
        j = org[np.argmin(_times(orgn)[org])]
        origin = tuple(float(orgn[k][j]) for k in ("Lat", "Lng", "Alt"))
    else:
        origin = None if gps is None or not len(gps["t_us"]) else derive_origin(
            t, ned, gps, lag_s)
        if origin is None:
            P.append("reference: the log has no EKF origin (ORGN) and too few GPS fixes to "
                     "derive it: no reference")
            return None
        P.append("reference: the log has no EKF origin (ORGN); derived from the GPS fixes "
                 f"(the median of GPS minus EKF position, EKF at stamp - {lag_s:g} s)")
    lat, lon, alt = ardupilot_local_to_geodetic(ned[:, 0], ned[:, 1], ned[:, 2], *origin)
    v = np.column_stack([_col(e, k) for k in ("VN", "VE", "VD")])
    rpy = np.radians(np.column_stack([_col(e, k) for k in ("Roll", "Pitch", "Yaw")]))
    return reference_state(t, lat, lon, alt, v, untrimmed_attitude(rpy, *trim), P)


def untrimmed_attitude(rpy, trim_x, trim_y):
    """The vehicle-frame attitude (roll, pitch, yaw (n, 3), rad) of an ArduPilot EKF's
    logged Euler angles: its cores log ``quat.to_euler() - trim`` (``getEulerAngles``), Euler
    angles less the trim rather than a rotation, so the autopilot body's attitude is
    rebuilt, ``C_na = C(roll + tx, pitch + ty, yaw)``, and turned into the vehicle frame the
    IMU is rotated to (:func:`to_vehicle_frame`): ``C_nv = C_na R_a2v^T``.  At 30 deg of bank
    with a 7 deg pitch trim the two readings differ by 3.5 deg of yaw."""
    if trim_x == 0.0 and trim_y == 0.0:
        return rpy
    from scipy.spatial.transform import Rotation

    C_na = Rotation.from_euler("ZYX", np.column_stack([rpy[:, 2], rpy[:, 1] + trim_y,
                                                       rpy[:, 0] + trim_x]))
    R_a2v = Rotation.from_euler("ZYX", [0.0, trim_y, trim_x])
    ypr = (C_na * R_a2v.inv()).as_euler("ZYX")
    return ypr[:, ::-1]


def _ahr2_reference(a, P):
    """ArduPilot's DCM (``AHR2``): position and attitude, no velocity."""
    a = _sub(a, (a["Lat"] != 0) | (a["Lng"] != 0))
    t = _times(a)
    i = clean_time("reference", t, P)
    a = _sub(a, i)
    rpy = np.radians(np.column_stack([_col(a, k) for k in ("Roll", "Pitch", "Yaw")]))
    return reference_state(t[i], _col(a, "Lat"), _col(a, "Lng"), _col(a, "Alt"),
                           np.full((len(i), 3), np.nan), rpy, P)


def _pos_att_reference(pos, att, P):
    """The AHRS output: ``POS`` position with ``ATT`` attitude (degrees) interpolated onto
    its times; no velocity."""
    if not _n(pos) or not _n(att):
        return None
    t = _times(pos)
    i = clean_time("reference", t, P)
    t = t[i]
    ta = _times(att)
    ia = clean_time("attitude", ta, P)
    ta = ta[ia].astype(float)
    rpy = np.radians(np.column_stack([_col(att, k)[ia] for k in ("Roll", "Pitch", "Yaw")]))
    tf = t.astype(float)
    ang = np.column_stack([np.interp(tf, ta, np.unwrap(rpy[:, j])) for j in range(3)])
    return reference_state(t, _col(pos, "Lat")[i], _col(pos, "Lng")[i], _col(pos, "Alt")[i],
                           np.full((len(t), 3), np.nan), ang, P)


def _truth(rows, P):
    """The simulator's true state (SITL logs only), or None."""
    sim, sim2 = rows["sim"], rows["sim2"]
    if _n(sim) < 3:
        return None
    t = _times(sim)
    i = clean_time("truth", t, P)
    if _n(sim2):
        t2 = _times(sim2)
        i2 = clean_time("truth velocity", t2, P)
        i = i[(t[i] >= t2[i2][0]) & (t[i] <= t2[i2][-1])]
    if len(i) < 3:
        P.append("truth: the simulator's SIM and SIM2 do not overlap in time")
        return None
    i = i[gps_outliers({"lat": _col(sim, "Lat")[i], "lon": _col(sim, "Lng")[i]}, P, tag="truth")]
    if "Q1" in sim:  # [w, x, y, z]
        q = np.column_stack([_col(sim, f"Q{k}")[i] for k in (2, 3, 4, 1)])
    else:
        rpy = np.radians(np.column_stack([_col(sim, k)[i] for k in ("Roll", "Pitch", "Yaw")]))
        q = Rotation.from_euler("ZYX", rpy[:, ::-1]).as_quat()
    tf = t[i].astype(float)
    lat, lon, alt = _col(sim, "Lat")[i], _col(sim, "Lng")[i], _col(sim, "Alt")[i]
    if _n(sim2):
        v = np.column_stack([np.interp(tf, t2[i2].astype(float), _col(sim2, k)[i2])
                             for k in ("VN", "VE", "VD")])
    else:  # no SIM2 (ArduPilot <= 4.1): the velocity of SIM's own positions
        p = E.geodetic_to_ned(np.radians(lat), np.radians(lon), alt, np.radians(lat[0]),
                              np.radians(lon[0]), alt[0])
        v = np.gradient(p, tf / 1e6, axis=0)
        P.append("truth: no SIM2 in the log; the simulator's velocity is its SIM positions "
                 "differenced")
    return simulator_truth(t[i], lat, lon, alt, v, q)
