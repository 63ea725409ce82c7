"""Seeded, composable sensor faults, applied to a dense generation after its error model.

A sensors file lists a sensor's faults as an array of tables, in the order they act::

    [[gps.fault]]
    kind = "ramp"          # the position drifts away at rate_mps (spoofing drags a receiver)
    start_s = [100, 200]   # a number, or [lo, hi]: drawn uniformly per seed
    duration_s = 60        # a number, [lo, hi], or absent: to the end of the flight
    rate_mps = 0.5         # a number (along azimuth_deg, horizontal) or [n, e, d]

    [[gps.fault]]
    kind = "step"
    start_s = 300
    offset_m = [20, 0, 0]

(``[[sensors.gps.fault]]`` in an experiment file.)  Kinds and their keys (SI inside, the
unit in the key's name; a fault is active on ``[start, start + duration)``):

========== ========= ==========================================================================
sensor     kind      keys
========== ========= ==========================================================================
gps        step      ``offset_m`` (number along ``azimuth_deg``, or [n, e, d])
gps        ramp      ``rate_mps`` (number along ``azimuth_deg``, or [n, e, d]): error
                     ``rate (t - start)`` in position only (the reported velocity stays
                     true: a receiver dragged by a spoofer that also reports the drag is
                     not modelled)
gps        freeze    the fix (position, velocity) holds its last value before the start
gps        degrade   extra white error ``sigma_h_m`` (N and E), ``sigma_v_m``; ``honest``:
                     ``eph``/``epv`` grow to match (jamming a receiver notices), else stay
gps        multipath bursts: exponential gaps of mean ``1 / burst_rate_hz`` between the end of
                     one burst and the start of the next (so fewer starts than a Poisson
                     process of that rate), each lasting an exponential time of
                     mean ``burst_s``; inside a burst each fix errs by ``scale_m`` times a
                     Student-t of ``dof`` per axis (heavy-tailed)
gps        outage    no fixes (the rows are dropped from the dense table)
baro       step      ``offset_m``
baro       drift     ``rate_mps``: error ``rate (t - start)``
mag        offset    ``offset_ut`` [x, y, z] (uT) added to the field, in ``frame`` "nav" (a
                     disturbance fixed in the world, as near a hangar) or "body"
imu        bias_step ``sensor`` ("gyro" or "accel"), ``offset`` [x, y, z] (rad/s or m/s^2)
imu        stuck     ``sensor``, ``axis`` ("x", "y", "z"): the axis holds its last value
imu        vibration band-limited Gaussian vibration of one-sided PSD ``accel_psd_g2hz``
                     (g^2/Hz, every axis) on ``band_hz`` [lo, hi] (and ``gyro_psd_dps2hz``),
                     then clipped at ``clip_g`` (0: the IMU's ``accel_range``); ``vehicle``
                     ("multirotor", "multirotor_loose", "piston") fills band and PSD
========== ========= ==========================================================================

Randomness: the faults draw from their own stream (``rng_for(traj, seed, sensor,
"faults")``, one spawned child per fault, in file order), never from the sensor's, so a
fault-free generation is bit-identical with or without this library, and adding a fault
leaves the draws of the faults before it unchanged.

The truth error of every fault is stored beside the measurement (final output less the
fault-free output): gps ``fault_n, fault_e, fault_d`` (m) and ``fault_vel_n..d`` (m/s; the
``err_n..d`` columns then hold the total position error), baro ``fault`` (m), mag
``fault_mag_x..z`` (T), imu ``fault_acc_x..z``, ``fault_gyr_x..z``.  What each fault did in a
seed (its drawn start and end, a multipath's bursts) is :func:`apply`'s second result,
stored as the measurement file's ``faults`` metadata.
"""

import math
from dataclasses import dataclass, fields

import numpy as np

from uavfusion.frames import UavfusionError
from uavfusion.frames.config import require

G0 = 9.80665
DEG = math.pi / 180.0

#: kinds per sensor and the keys each kind takes (beyond kind, start_s, duration_s)
KINDS = {
    "gps": {"step": {"offset_m", "azimuth_deg"}, "ramp": {"rate_mps", "azimuth_deg"},
            "freeze": set(), "degrade": {"sigma_h_m", "sigma_v_m", "honest"},
            "multipath": {"burst_rate_hz", "burst_s", "scale_m", "dof"}, "outage": set()},
    "baro": {"step": {"offset_m"}, "drift": {"rate_mps"}},
    "mag": {"offset": {"offset_ut", "frame"}},
    "imu": {"bias_step": {"sensor", "offset"}, "stuck": {"sensor", "axis"},
            "vibration": {"accel_psd_g2hz", "gyro_psd_dps2hz", "band_hz", "clip_g",
                          "vehicle"}},
}
#: keys a kind must have
REQUIRED = {("gps", "step"): {"offset_m"}, ("gps", "ramp"): {"rate_mps"},
            ("gps", "multipath"): {"burst_rate_hz", "burst_s", "scale_m"},
            ("baro", "step"): {"offset_m"}, ("baro", "drift"): {"rate_mps"},
            ("mag", "offset"): {"offset_ut"}, ("imu", "bias_step"): {"sensor", "offset"},
            ("imu", "stuck"): {"sensor", "axis"}}
#: vibration levels by vehicle (one-sided accelerometer PSD g^2/Hz over a band, Hz): a
#: soft-mounted multirotor (~1.3 g rms), the same loose on its mount (~7 g rms: a 16 g
#: consumer accelerometer clips), a piston engine airframe (~2.2 g rms).  Illustrative
#: levels for studies, below 100 Hz so a 200 Hz truth resolves them.
VEHICLES = {"multirotor": (0.03, (40.0, 95.0)), "multirotor_loose": (0.9, (40.0, 95.0)),
            "piston": (0.08, (30.0, 90.0))}


def _num(v):
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _time(v, key, allow_inf=False):
    ok = (_num(v) and v >= 0) or (allow_inf and v == math.inf) or (
        isinstance(v, list | tuple) and len(v) == 2 and all(_num(x) and x >= 0 for x in v)
        and v[0] <= v[1])
    require(ok, key, f"must be a number >= 0 or a range [lo, hi] to draw from, got {v!r}")


def _vec(v, key, n=3):
    require(_num(v) or (isinstance(v, list | tuple) and len(v) == n and all(
        _num(x) for x in v)), key, f"must be a number or [{', '.join('xyz' if n == 3 else '')}]"
            f" ({n} numbers), got {v!r}")


@dataclass(frozen=True, kw_only=True)
class Fault:
    """One fault of one sensor (see the module for the kinds and keys)."""

    kind: str
    start_s: float | tuple = 0.0  #: s, or (lo, hi) drawn uniformly per seed
    duration_s: float | tuple = math.inf  #: s, or (lo, hi); inf: to the end
    offset_m: float | tuple = 0.0  #: m (gps: number along azimuth_deg or (n, e, d))
    rate_mps: float | tuple = 0.0  #: m/s (gps: number along azimuth_deg or (n, e, d))
    azimuth_deg: float = 0.0  #: deg from north, for a scalar gps offset or rate
    sigma_h_m: float = 0.0  #: m, extra white error north and east (degrade)
    sigma_v_m: float = 0.0  #: m, down (degrade)
    honest: bool = True  #: degrade: eph/epv say so
    burst_rate_hz: float = 0.0  #: multipath bursts per second
    burst_s: float = 1.0  #: s, mean burst length
    scale_m: float = 0.0  #: m, scale of the Student-t error inside a burst
    dof: float = 3.0  #: degrees of freedom of that Student-t
    offset_ut: tuple = (0.0, 0.0, 0.0)  #: uT (mag)
    frame: str = "nav"  #: "nav" or "body" (mag)
    sensor: str = ""  #: "gyro" or "accel" (imu)
    offset: tuple = (0.0, 0.0, 0.0)  #: rad/s or m/s^2 (imu bias_step)
    axis: str = ""  #: "x", "y" or "z" (imu stuck)
    accel_psd_g2hz: float = 0.0  #: g^2/Hz, one-sided, every axis (vibration)
    gyro_psd_dps2hz: float = 0.0  #: (deg/s)^2/Hz, one-sided (vibration)
    band_hz: tuple = ()  #: (lo, hi) Hz (vibration)
    clip_g: float = 0.0  #: g; 0: the IMU's accel_range
    vehicle: str = ""  #: a VEHICLES preset for band_hz and accel_psd_g2hz

    def __post_init__(self):
        _time(self.start_s, "start_s")
        _time(self.duration_s, "duration_s", allow_inf=True)
        _vec(self.offset_m, "offset_m")
        _vec(self.rate_mps, "rate_mps")
        for k in ("azimuth_deg", "sigma_h_m", "sigma_v_m", "burst_rate_hz", "burst_s",
                  "scale_m", "dof", "accel_psd_g2hz", "gyro_psd_dps2hz", "clip_g"):
            v = getattr(self, k)
            require(_num(v) and (k == "azimuth_deg" or v >= 0), k,
                    f"must be a number{'' if k == 'azimuth_deg' else ' >= 0'}, got {v!r}")
        require(self.burst_s > 0, "burst_s", "must be positive")
        require(self.dof > 0, "dof", "must be positive")
        require(isinstance(self.honest, bool), "honest", "must be true or false")
        for k in ("offset_ut", "offset"):
            v = getattr(self, k)
            require(isinstance(v, list | tuple) and len(v) == 3 and all(_num(x) for x in v),
                    k, f"must be [x, y, z], got {v!r}")
        require(self.frame in ("nav", "body"), "frame", f"must be nav or body, got "
                f"{self.frame!r}")
        require(self.sensor in ("", "gyro", "accel"), "sensor",
                f"must be gyro or accel, got {self.sensor!r}")
        require(self.axis in ("", "x", "y", "z"), "axis", f"must be x, y or z, got "
                f"{self.axis!r}")
        require(self.vehicle in ("", *VEHICLES), "vehicle",
                f"must be one of {', '.join(VEHICLES)}, got {self.vehicle!r}")
        if self.band_hz != ():
            b = self.band_hz
            require(isinstance(b, list | tuple) and len(b) == 2 and all(_num(x) for x in b)
                    and 0 <= b[0] < b[1], "band_hz", f"must be [lo, hi] Hz with 0 <= lo < hi,"
                    f" got {b!r}")

    def vibration(self):
        """``(accel PSD g^2/Hz, gyro PSD (deg/s)^2/Hz, (lo, hi) Hz)`` of a vibration fault."""
        psd, band = VEHICLES.get(self.vehicle, (0.0, ()))
        return (self.accel_psd_g2hz or psd, self.gyro_psd_dps2hz,
                tuple(self.band_hz) or band)


def fault_from_table(sensor, table, *, where, source):
    """Validate one ``[[<sensor>.fault]]`` table into a :class:`Fault`."""
    from uavfusion.frames.config import build, suggest

    if not isinstance(table, dict):
        raise UavfusionError(f"{where} of {source} must be a table")
    kinds = KINDS.get(sensor, {})
    kind = table.get("kind")
    if kind is None:
        raise UavfusionError(f"missing required key `kind` in {where} of {source} (one of "
                             f"{', '.join(kinds) or 'none for this sensor'})")
    if kind not in kinds:
        raise UavfusionError(f"unknown fault kind `{kind}` in {where} of {source}"
                             f"{suggest(str(kind), kinds)} (a {sensor} fault is one of "
                             f"{', '.join(kinds) or 'none'})")
    allowed = {"kind", "start_s", "duration_s"} | kinds[kind]
    known = {f.name for f in fields(Fault)}
    for key in table:
        if key in known and key not in allowed:
            raise UavfusionError(f"`{key}` in {where} of {source} does not apply to a {sensor}"
                                 f" {kind} fault (it takes {', '.join(sorted(allowed))})")
    for key in sorted(REQUIRED.get((sensor, kind), set()) - set(table)):
        raise UavfusionError(f"missing required key `{key}` in {where} of {source} (a "
                             f"{sensor} {kind} fault)")
    table = {k: tuple(v) if isinstance(v, list) else v for k, v in table.items()}
    f = build(Fault, table, where=where, source=source)
    if kind == "vibration":
        a, g, band = f.vibration()
        if not (a or g) or not band:
            raise UavfusionError(f"{where} of {source}: a vibration needs `vehicle` or "
                                 "`accel_psd_g2hz` / `gyro_psd_dps2hz` with `band_hz`")
    return f


def fault_dict(f):
    """The keys of a fault that differ from the defaults (its TOML table)."""
    out = {"kind": f.kind}
    for fl in fields(Fault):
        v = getattr(f, fl.name)
        if fl.name != "kind" and v != fl.default:
            out[fl.name] = list(v) if isinstance(v, tuple) else v
    return out


def _draw(rng, v):
    if isinstance(v, tuple | list):
        return float(v[0] + (v[1] - v[0]) * rng.random())
    return float(v)


def _window(t, f, rng):
    """The fault's drawn ``(start, end)`` (s, from the flight's start ``t[0]``) and the
    mask of the samples inside it."""
    start = t[0] + _draw(rng, f.start_s)
    end = start + _draw(rng, f.duration_s)
    return start, end, (t >= start) & (t < end)


def _ned(v, azimuth_deg):
    if isinstance(v, tuple | list):
        return np.asarray(v, float)
    a = azimuth_deg * DEG
    return float(v) * np.array([math.cos(a), math.sin(a), 0.0])


def _hold(x, w):
    """``x`` (n, ...) with the samples of mask ``w`` replaced by the last one before the
    first of them (or the first inside, when the fault starts with the data)."""
    x = np.array(x, copy=True)
    idx = np.flatnonzero(w)
    if len(idx):
        x[idx] = x[max(idx[0] - 1, 0)]
    return x


def apply(sensor, table, truth, faults, params, rng):
    """Apply ``faults`` (tuple of :class:`Fault`, in order) to a dense sensor table.

    Parameters
    ----------
    sensor : str
        "gps", "baro", "mag" or "imu".
    table : dict of ndarray (n,)
        The fault-free dense table of the sensor model (not modified).
    truth : dict of ndarray
        The truth table (``q_*`` for a magnetometer offset in the nav frame).
    faults : tuple of Fault
    params : the sensor's params dataclass (the IMU's range for clipping)
    rng : numpy.random.Generator
        The faults' own stream; fault ``i`` draws from its ``i``-th spawned child.

    Returns
    -------
    table : dict of ndarray
        The faulty table with the faults' truth error columns (module doc); an outage
        drops rows.
    realized : list of dict
        Per fault its ``kind``, drawn ``start_s`` and ``end_s`` (s), ``samples`` inside,
        and for multipath its ``bursts`` ([[t0, t1], ...]).
    """
    if not faults:
        return table, []
    out = {k: np.array(v, copy=True) for k, v in table.items()}
    t = np.asarray(out["t"], float)
    keep = np.ones(len(t), bool)
    realized = []
    for f, r in zip(faults, rng.spawn(len(faults)), strict=True):
        start, end, w = _window(t, f, r)
        info = {"kind": f.kind, "start_s": float(start), "end_s": float(min(end, t[-1])),
                "samples": int(w.sum())}
        if sensor == "gps":
            _gps(out, t, f, w, start, r, info, keep)
        elif sensor == "baro":
            _baro(out, t, f, w, start)
        elif sensor == "mag":
            _mag(out, truth, f, w)
        else:
            _imu(out, t, f, w, r, params)
        realized.append(info)
    _fault_columns(sensor, out, table)
    if not keep.all():
        out = {k: v[keep] for k, v in out.items()}
    return out, realized


POS = ("pos_n", "pos_e", "pos_d")
VEL = ("vel_n", "vel_e", "vel_d")


def _gps(out, t, f, w, start, r, info, keep):
    from uavfusion.frames import earth as E

    d = np.zeros((len(t), 3))
    if f.kind == "step":
        d[w] = _ned(f.offset_m, f.azimuth_deg)
    elif f.kind == "ramp":
        d[w] = (t[w] - start)[:, None] * _ned(f.rate_mps, f.azimuth_deg)
    elif f.kind == "degrade":
        n = int(w.sum())
        d[w] = r.standard_normal((n, 3)) * np.array([f.sigma_h_m] * 2 + [f.sigma_v_m])
        if f.honest:
            out["eph"][w] = np.hypot(out["eph"][w], f.sigma_h_m)
            out["epv"][w] = np.hypot(out["epv"][w], f.sigma_v_m)
    elif f.kind == "multipath":
        idx = np.flatnonzero(w)
        bursts, inside = [], np.zeros(len(t), bool)
        if len(idx):
            t0, t1 = t[idx[0]], t[idx[-1]] + 1e-9
            b = t0 + r.exponential(1.0 / f.burst_rate_hz) if f.burst_rate_hz else np.inf
            while b < t1:
                e = b + r.exponential(f.burst_s)
                bursts.append([float(b), float(min(e, t1))])
                inside |= w & (t >= b) & (t < e)
                b = e + r.exponential(1.0 / f.burst_rate_hz)
        n = int(inside.sum())
        d[inside] = r.standard_t(f.dof, (n, 3)) * f.scale_m
        info["bursts"] = bursts
    elif f.kind == "freeze":
        for c in (*POS, *VEL, "lat", "lon", "alt", "eph", "epv"):
            out[c] = _hold(out[c], w)
        return  # the true error of a held fix (err_*) grows as the truth moves on
    elif f.kind == "outage":
        keep &= ~w
        return
    for i, c in enumerate(POS):
        out[c] = out[c] + d[:, i]
    lat = np.radians(out["lat"])
    r_n, r_e = E.radii(lat)
    h = out["alt"]
    out["lat"] = out["lat"] + np.degrees(d[:, 0] / (r_n + h))
    out["lon"] = out["lon"] + np.degrees(d[:, 1] / ((r_e + h) * np.cos(lat)))
    out["alt"] = h - d[:, 2]


def _baro(out, t, f, w, start):
    from uavfusion.sensors.baro import isa_altitude, isa_pressure

    d = np.zeros(len(t))
    d[w] = f.offset_m if f.kind == "step" else (t[w] - start) * f.rate_mps
    out["alt"] = out["alt"] + d
    out["pressure"] = isa_pressure(isa_altitude(out["pressure"]) + d)


def _mag(out, truth, f, w):
    from scipy.spatial.transform import Rotation

    off = np.asarray(f.offset_ut, float) * 1e-6
    n = int(w.sum())
    if f.frame == "nav":
        tt = np.asarray(truth["t"], float)
        j = np.clip(np.searchsorted(tt, out["t"][w]), 0, len(tt) - 1)
        q = np.column_stack([np.asarray(truth[c])[j] for c in ("q_x", "q_y", "q_z", "q_w")])
        d = Rotation.from_quat(q).inv().apply(off) if n else np.zeros((0, 3))
    else:
        d = np.tile(off, (n, 1))
    for i, a in enumerate("xyz"):
        out[f"mag_{a}"][w] += d[:, i]


def band_noise(rng, n, m, dt, psd, band):
    """Gaussian noise (n, m) of one-sided PSD ``psd`` (unit^2/Hz) flat on ``band`` (Hz) and
    zero elsewhere, sampled at ``dt`` (s): its variance is ``psd (hi - lo)``.  Shaped in
    the frequency domain (exact band edges): a unit white sequence spread over the rfft
    bins, the in-band bins kept and scaled to that variance."""
    if psd == 0 or n == 0:
        return np.zeros((n, m))
    f = np.fft.rfftfreq(n, dt)
    inband = (f >= band[0]) & (f <= band[1])
    weight = np.full(len(f), 2.0)  # each bin's share of the variance (Parseval), times n
    weight[0] = 1.0
    if n % 2 == 0:
        weight[-1] = 1.0
    kept = float(weight[inband].sum()) / n
    if kept == 0:
        return np.zeros((n, m))
    spec = np.fft.rfft(rng.standard_normal((n, m)), axis=0)
    spec[~inband] = 0.0
    return np.fft.irfft(spec, n, axis=0) * math.sqrt(psd * (band[1] - band[0]) / kept)


def _imu(out, t, f, w, r, params):
    if f.kind == "bias_step":
        q = "gyr" if f.sensor == "gyro" else "acc"
        for i, a in enumerate("xyz"):
            out[f"{q}_{a}"][w] += f.offset[i]
    elif f.kind == "stuck":
        c = f"{'gyr' if f.sensor == 'gyro' else 'acc'}_{f.axis}"
        out[c] = _hold(out[c], w)
    else:
        a_psd, g_psd, band = f.vibration()
        dt = float(np.median(np.diff(t)))
        nyq = 0.5 / dt
        if band[1] > nyq * (1 + 1e-9):
            raise UavfusionError(f"`band_hz` {list(band)} of an imu vibration fault is above "
                                 f"the Nyquist frequency {nyq:g} Hz of the truth's rate: "
                                 f"simulate the trajectory at >= {2 * band[1]:g} Hz or lower "
                                 "the band")
        idx = np.flatnonzero(w)
        n = len(idx)
        va = band_noise(r, n, 3, dt, a_psd * G0**2, band)
        vg = band_noise(r, n, 3, dt, g_psd * DEG**2, band)
        clip = f.clip_g * G0 if f.clip_g else getattr(params, "accel_range", 0.0)
        for i, a in enumerate("xyz"):
            x = out[f"acc_{a}"][idx] + va[:, i]
            out[f"acc_{a}"][idx] = np.clip(x, -clip, clip) if clip else x
            g = out[f"gyr_{a}"][idx] + vg[:, i]
            grange = getattr(params, "gyro_range", 0.0)
            out[f"gyr_{a}"][idx] = np.clip(g, -grange, grange) if grange else g


#: the faults' truth-error columns of each sensor, and the output columns they difference
FAULT_COLUMNS = {
    "gps": {"fault_n": "pos_n", "fault_e": "pos_e", "fault_d": "pos_d",
            "fault_vel_n": "vel_n", "fault_vel_e": "vel_e", "fault_vel_d": "vel_d"},
    "baro": {"fault": "alt"},
    "mag": {f"fault_mag_{a}": f"mag_{a}" for a in "xyz"},
    "imu": {**{f"fault_acc_{a}": f"acc_{a}" for a in "xyz"},
            **{f"fault_gyr_{a}": f"gyr_{a}" for a in "xyz"}},
}


def _fault_columns(sensor, out, clean):
    for col, src in FAULT_COLUMNS[sensor].items():
        out[col] = np.asarray(out[src], float) - np.asarray(clean[src], float)
    if sensor == "gps":
        # the stored true error is the total one: the model's plus the faults'
        for a in "ned":
            out[f"err_{a}"] = np.asarray(clean[f"err_{a}"], float) + out[f"fault_{a}"]
