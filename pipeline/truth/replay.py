"""A real flight as truth: an imported log's trajectory smoothed into a truth table.

``uavfusion simulate --from-log log-<id>`` takes the log's simulator truth where it has
one (a SITL log), else its onboard estimate (the reference), and turns it into a truth
table with the columns of a simulated one (:data:`uavfusion.datasets.schema.TRUTH`), on a
flat Earth at the log's origin, sampled at ``rate_hz`` from ``t = 0`` (the log's time less
``t0_log_s``, kept in the metadata):

- position: a quintic B-spline per NED axis, knots every ``knot_s``, fitted by weighted
  least squares to the log's positions *and* velocities (:func:`fit_position`): logs
  sample them sparsely (PX4 SITL's ground-truth position ~6 Hz, interpolated onto the
  attitude's times), and a spline of the positions alone made accelerations 1 m/s^2 off
  the ones the velocities show.  The velocity is its derivative and the acceleration its
  second, so ``dp/dt = v`` and ``dv/dt = C_nb f + g`` hold by construction, with the
  specific force ``f_b = C_bn (a_n - g_n)``, ``g_n = (0, 0, g)`` the normal gravity at the
  origin;
- attitude: a cubic rotation spline through the log's attitudes (``scipy``'s
  ``RotationSpline``, continuous angular rate), whose body rate is the gyro truth, so the
  integrated gyro is the attitude.

The trajectory (``replay-<log label>-<hash>``, spec ``kind = "replay"``) is not a log:
``uavfusion generate`` makes synthetic sensor seeds on it and an experiment runs on it like
on a simulated flight.  :func:`measured_sensors` writes a sensors file with the noise the
log's own sensors show, so a filter can be compared on the real and on synthetic sensors.
The truth's metadata holds the smoothing residual (spline position against the log's
samples) and the log's velocity against the spline's.
"""

import hashlib
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, RotationSpline

from uavfusion.datasets.schema import TRUTH
from uavfusion.datasets.store import (
    read_columns,
    read_metadata,
    table_from_columns,
    write_table,
    write_text,
)
from uavfusion.frames import UavfusionError
from uavfusion.frames import earth as E
from uavfusion.frames.attitude import quat_to_euler_fast
from uavfusion.frames.config import dump_toml, positive, require

SOURCES = ("auto", "truth", "reference")


@dataclass(frozen=True, kw_only=True)
class ReplayConfig:
    """How a log is replayed: the truth's rate and which of the log's tables to follow."""

    rate_hz: float = 200.0
    #: "truth" (a simulator's), "reference" (onboard), "auto" (truth first), or
    #: "estimates:<filter id>": a stored run on the log, e.g. an RTS-smoothed one
    #: (``uavfusion fuse LOG --smooth``: ``estimates:ekf-1a2b3c-rts``) as the pseudo-truth
    source: str = "auto"
    #: knot spacing of the position spline (s); 0: 0.1 s or twice the log's sample spacing,
    #: the larger (more coefficients than samples would fit the samples' noise)
    knot_s: float = 0.0
    pos_sigma_m: float = 0.05  #: weight of the log's positions in the fit (1 sigma, m)
    vel_sigma_mps: float = 0.05  #: weight of the log's velocities (1 sigma, m/s)
    #: the smoothness prior: the jerk as white noise of this PSD ((m/s^3)^2 s); it decides
    #: the spline only where the log has no samples (gaps of an onboard estimate)
    jerk_psd: float = 100.0

    def __post_init__(self):
        positive(self.rate_hz, "rate_hz")
        require(self.source in SOURCES or (self.source.startswith("estimates:") and len(
            self.source) > 10), "source", f"one of {', '.join(SOURCES)} or "
            "estimates:<filter id>")
        require(self.knot_s >= 0, "knot_s", "must be >= 0")
        positive(self.pos_sigma_m, "pos_sigma_m")
        positive(self.vel_sigma_mps, "vel_sigma_mps")
        positive(self.jerk_psd, "jerk_psd")


def source_table(store, log_id, source="auto"):
    """``(columns, kind)`` of what a replay of ``log_id`` follows: its simulator truth
    (``kind = "truth"``) or its onboard estimate (``"reference"``)."""
    if not store.has_trajectory(log_id) or not store.is_log(log_id):
        raise UavfusionError(f"--from-log: {log_id} is not an imported log in {store.root} "
                             "(`uavfusion import LOG` first; `uavfusion datasets list`)")
    if source.startswith("estimates:"):
        fid = source.split(":", 1)[1]
        path = store.estimates_path(log_id, 0, fid)
        if not path.is_file():
            raise UavfusionError(f"--source {source}: no estimates {fid} on {log_id} (run "
                                 f"`uavfusion fuse {log_id} --smooth` first; its id ends "
                                 "in -rts)")
        cols = read_columns(path)
        if not np.any(np.isfinite(cols["q_w"])):
            raise UavfusionError(f"--source {source}: {fid} has no attitude (a kf or pf "
                                 "run): replay needs an INS filter's estimates")
        return cols, source
    paths = {"truth": store.truth_path(log_id), "reference": store.reference_path(log_id)}
    p = store.scoring_path(log_id) if source == "auto" else paths[source]
    if p is not None and p.is_file():
        return read_columns(p), "truth" if p == paths["truth"] else "reference"
    what = "truth and no reference" if source == "auto" else source
    raise UavfusionError(f"--from-log: {log_id} has no {what} table to replay")


def _clean(src):
    """Rows with a finite position and attitude, in strictly increasing time."""
    t = np.asarray(src["t"], float)
    pos = np.column_stack([src[c] for c in ("pos_n", "pos_e", "pos_d")])
    q = np.column_stack([src[c] for c in ("q_x", "q_y", "q_z", "q_w")])
    ok = np.all(np.isfinite(pos), axis=1) & np.all(np.isfinite(q), axis=1) & np.isfinite(t)
    t, pos, q = t[ok], pos[ok], q[ok]
    vel = np.column_stack([np.asarray(src[c], float)[ok] for c in ("vel_n", "vel_e", "vel_d")])
    keep = np.concatenate([[True], np.diff(t) > 1e-6])
    return t[keep], pos[keep], vel[keep], q[keep]


def replay_truth(src, origin, cfg):
    """The truth columns (``TRUTH``) of a log's table ``src`` and the fit's statistics.

    Parameters
    ----------
    src : dict of arrays with the truth's columns (``t`` s, ``pos_*`` m NED of the origin's
        tangent plane, ``vel_*`` m/s, ``q_*`` q_nb scalar-last).
    origin : (lat_deg, lon_deg, h_m) of the NED origin.
    cfg : :class:`ReplayConfig`.

    Returns
    -------
    truth : dict of (n,) arrays, ``t`` from 0 at ``cfg.rate_hz``.
    info : dict: ``t0_log_s`` (the log time of ``t = 0``), ``residual_rms_m`` (3,) and
        ``residual_max_m`` of the spline against the log's positions, ``vel_rms_mps`` (3,)
        of the spline's velocity against the log's, the GCV penalties, ``samples``.
    """
    t, pos, vel, q = _clean(src)
    if len(t) < 10:
        raise UavfusionError(f"--from-log: only {len(t)} usable samples to replay")
    t_lo, t_hi = t[0], t[-1]
    t_rel = np.arange(int(np.floor((t_hi - t_lo) * cfg.rate_hz + 1e-9)) + 1) / cfg.rate_hz
    grid = t_lo + t_rel
    lat0, lon0, h0 = origin
    g0 = float(E.gravity(np.radians(lat0), h0))
    p_s, v_s, a_s, resid, v_at = [], [], [], [], []
    for i in range(3):
        spl = fit_position(t, pos[:, i], vel[:, i], cfg)
        d1, d2 = spl.derivative(1), spl.derivative(2)
        p_s.append(spl(grid))
        v_s.append(d1(grid))
        a_s.append(d2(grid))
        resid.append(spl(t) - pos[:, i])
        v_at.append(d1(t))
    p_s, v_s, a_s = (np.column_stack(x) for x in (p_s, v_s, a_s))
    resid = np.column_stack(resid)
    v_at = np.column_stack(v_at)
    rot = Rotation.from_quat(q)
    spline = RotationSpline(t, rot)
    R = spline(grid)
    w_b = spline(grid, 1)  # the rotation spline's angular rate, in the body frame
    C_bn = R.inv()
    g_n = np.array([0.0, 0.0, g0])
    f_b = C_bn.apply(a_s - g_n)
    qq = R.as_quat()
    qq[qq[:, 3] < 0] *= -1.0
    rpy = quat_to_euler_fast(np.ascontiguousarray(qq))
    lat, lon, h = E.ned_to_geodetic(p_s, np.radians(lat0), np.radians(lon0), h0)
    cols = [t_rel, *p_s.T, *v_s.T, *qq.T, *rpy.T, *f_b.T, *w_b.T, np.degrees(lat),
            np.degrees(lon), h]
    truth = dict(zip(TRUTH, (np.ascontiguousarray(c, dtype=float) for c in cols), strict=True))
    fin = np.all(np.isfinite(vel), axis=1)
    info = {"t0_log_s": float(t_lo), "samples": int(len(t)),
            "knot_s": cfg.knot_s or max(0.1, 2.0 * float(np.median(np.diff(t)))),
            "residual_rms_m": np.sqrt(np.mean(resid**2, axis=0)).tolist(),
            "residual_max_m": float(np.abs(resid).max()),
            "vel_rms_mps": (np.sqrt(np.mean((v_at[fin] - vel[fin]) ** 2, axis=0)).tolist()
                            if fin.any() else [float("nan")] * 3),
            "g_mps2": g0}
    return truth, info


def _derivative_design(x, knots, k, nu):
    """The sparse matrix (len(x), n basis) of the ``nu``-th derivative of the degree-``k``
    B-spline basis on ``knots`` at ``x``: ``s' = sum_i k (c_i - c_{i-1}) / (t_{i+k} - t_i)
    N_{i,k-1}`` on the knots less one at each end, applied ``nu`` times."""
    import scipy.sparse as sp
    from scipy.interpolate import BSpline

    nb = len(knots) - k - 1
    D = sp.identity(nb, format="csr")
    kk, kn = k, knots
    for _ in range(nu):
        m = len(kn) - kk - 1
        w = kk / (kn[kk + 1:kk + m] - kn[1:m])
        D = sp.diags([-w, w], [0, 1], shape=(m - 1, m)) @ D
        kn, kk = kn[1:-1], kk - 1
    return (BSpline.design_matrix(x, kn, kk).tocsr() @ D).tocsr()


def fit_position(t, p, v, cfg, k=5):
    """A degree-``k`` B-spline of one position axis, knots every ``cfg.knot_s`` (0: see
    :class:`ReplayConfig`), fitting the
    samples ``p`` (m) and ``v`` (m/s; NaN: none) at ``t`` by weighted least squares
    (``cfg.pos_sigma_m``, ``cfg.vel_sigma_mps``) with the jerk prior ``cfg.jerk_psd`` (so
    that a knot interval without data stays determined, and smooth).  Sparse
    normal equations: linear in the number of samples."""
    import scipy.sparse as sp
    from scipy.interpolate import BSpline
    from scipy.sparse.linalg import spsolve

    t0, t1 = float(t[0]), float(t[-1])
    knot_s = cfg.knot_s or max(0.1, 2.0 * float(np.median(np.diff(t))))
    n_int = max(1, int(np.ceil((t1 - t0) / knot_s)))
    inner = np.linspace(t0, t1, n_int + 1)
    knots = np.r_[[t0] * k, inner, [t1] * k]
    A0 = BSpline.design_matrix(t, knots, k).tocsr()
    A1 = _derivative_design(t, knots, k, 1)
    fin = np.isfinite(v)
    # the jerk prior: sum over a grid of 4 points a knot interval of j^2 dt / psd
    tg = np.linspace(t0, t1, 4 * n_int + 1)
    A3 = _derivative_design(tg, knots, k, 3) * np.sqrt((tg[1] - tg[0]) / cfg.jerk_psd)
    A = sp.vstack([A0 / cfg.pos_sigma_m, A1[fin] / cfg.vel_sigma_mps]).tocsr()
    b = np.r_[p / cfg.pos_sigma_m, v[fin] / cfg.vel_sigma_mps]
    N = (A.T @ A + A3.T @ A3).tocsc()
    c = spsolve(N, A.T @ b)
    return BSpline(knots, c, k)


def replay_id(log_id, cfg, kind):
    """``replay-<log label>-<hash>`` of the log id and the replay settings."""
    label = log_id[4:] if log_id.startswith("log-") else log_id
    label = label.rsplit("-", 1)[0]
    from uavfusion.frames.config import to_dict

    h = hashlib.sha256(f"{log_id}|{kind}|{dump_toml(to_dict(cfg))}".encode())
    return f"replay-{label}-{h.hexdigest()[:6]}"


def replay_to_store(store, log_id, cfg=None, *, force=False):
    """Write the replayed truth of ``log_id`` and its spec to ``store``; returns
    ``(traj_id, written, info)``."""
    cfg = cfg or ReplayConfig()
    src, kind = source_table(store, log_id, cfg.source)
    import tomllib

    origin = tomllib.loads(store.spec_path(log_id).read_text())["origin"]
    traj_id = replay_id(log_id, cfg, kind)
    if store.has_trajectory(traj_id) and not force:
        meta = read_metadata(store.truth_path(traj_id))
        return traj_id, False, meta.get("replay", {})
    truth, info = replay_truth(src, origin, cfg)
    info = {**info, "log": log_id, "followed": kind}
    spec = dump_toml({"name": traj_id.rsplit("-", 1)[0], "kind": "replay", "log": log_id,
                      "followed": kind, "rate_hz": cfg.rate_hz, "knot_s": cfg.knot_s,
                      "pos_sigma_m": cfg.pos_sigma_m, "vel_sigma_mps": cfg.vel_sigma_mps,
                      "jerk_psd": cfg.jerk_psd,
                      "origin": list(origin),
                      "earth": "flat"})
    meta = {"kind": "truth", "trajectory": traj_id, "origin": list(origin), "earth": "flat",
            "rate_hz": cfg.rate_hz, "replay": info, "spec": spec}
    write_table(store.truth_path(traj_id), table_from_columns(truth, meta))
    write_text(store.spec_path(traj_id), spec)
    return traj_id, True, info


def _std_diff(x):
    """The white-noise sigma of samples ``x`` from their successive differences (robust:
    the median absolute difference), with the slow signal differenced away."""
    d = np.diff(np.asarray(x, float))
    d = d[np.isfinite(d)]
    return float(1.4826 * np.median(np.abs(d - np.median(d))) / np.sqrt(2.0)) if len(d) else 0.0


def measured_sensors(store, log_id, replay_truth_cols=None, t0_log_s=0.0):
    """A sensors file (TOML text) with the noise measured in the log's own sensors, for
    generating synthetic seeds on the log's replay, and the numbers it came from.

    IMU: white noise from successive differences of the raw samples (their vehicle
    vibration included), as Allan densities ``sigma sqrt(dt)``, and with a replay's truth
    the accelerometer and gyro mean offsets against it as turn-on bias sigmas; the rest of
    the IMU model is the log's assumed preset.  GPS: the fixes' error against the replay's
    truth (at the log's GPS latency): its white part from successive differences, the rest
    as the Gauss-Markov sigma.  Baro: noise from differences, bias against the truth's
    height.  Magnetometer: the log's assumed model."""
    import tomllib

    from uavfusion.pipeline.fusion import LOG_IMU_RATE_HZ

    rows = {}
    have = store.sensors(log_id, 0)
    info = {}
    for s in have:
        meta = read_metadata(store.measurement_path(log_id, 0, s))
        rows[s] = dict(tomllib.loads(meta["config"])["params"])
        rows[s].pop("latency_s", None)
        # what the filters see: the log's rate (its IMU averaged to what a fusion of the
        # log averages it to, pipeline.fusion.LOG_IMU_RATE_HZ)
        t = read_columns(store.measurement_path(log_id, 0, s), ["t"])["t"]
        rate = round(1.0 / float(np.median(np.diff(t))), 3) if len(t) > 2 else None
        if s == "imu" and rate and rate > 1.5 * LOG_IMU_RATE_HZ:
            rate = LOG_IMU_RATE_HZ
        if rate:
            rows[s]["rate_hz"] = rate
    if "imu" in have:
        imu = read_columns(store.measurement_path(log_id, 0, "imu"))
        dt = float(np.median(np.diff(imu["t"])))
        sa = np.array([_std_diff(imu[f"acc_{a}"]) for a in "xyz"])
        sg = np.array([_std_diff(imu[f"gyr_{a}"]) for a in "xyz"])
        rows["imu"]["accel_noise_density"] = float(np.mean(sa) * np.sqrt(dt))
        rows["imu"]["gyro_noise_density"] = float(np.mean(sg) * np.sqrt(dt))
        rows["imu"]["noise_density_convention"] = "allan"
        info["imu"] = {"accel_sigma_mps2": sa.tolist(), "gyro_sigma_rps": sg.tolist(),
                       "dt_s": dt}
        if replay_truth_cols is not None:
            tr = replay_truth_cols
            ti = imu["t"] - t0_log_s
            m = (ti >= tr["t"][0]) & (ti <= tr["t"][-1])
            da = np.column_stack([imu[f"acc_{a}"][m] - np.interp(ti[m], tr["t"], tr[f"acc_{a}"])
                                  for a in "xyz"])
            dg = np.column_stack([imu[f"gyr_{a}"][m] - np.interp(ti[m], tr["t"], tr[f"gyr_{a}"])
                                  for a in "xyz"])
            info["imu"]["acc_offset_mps2"] = np.mean(da, axis=0).tolist()
            info["imu"]["gyr_offset_rps"] = np.mean(dg, axis=0).tolist()
            rows["imu"]["accel_bias_sigma"] = float(np.sqrt(np.mean(np.mean(da, axis=0) ** 2)))
            rows["imu"]["gyro_bias_sigma"] = float(np.sqrt(np.mean(np.mean(dg, axis=0) ** 2)))
    if "gps" in have:
        g = read_columns(store.measurement_path(log_id, 0, "gps"))
        lag = read_metadata(store.measurement_path(log_id, 0, "gps")).get(
            "latency_s", {}).get("gps", 0.0)
        gp = {"pos_sigma_h_m": 0.0, "pos_sigma_v_m": 0.0, "pos_tau_s": 60.0,
              "pos_white_h_m": float(np.median(g["eph"])) / np.sqrt(2),
              "pos_white_v_m": float(np.median(g["epv"])),
              "vel_sigma_mps": max(_std_diff(g["vel_n"]), _std_diff(g["vel_e"]), 0.02)}
        if replay_truth_cols is not None:
            tr = replay_truth_cols
            tg = g["t"] - lag - t0_log_s
            m = (tg >= tr["t"][0]) & (tg <= tr["t"][-1])
            e = np.column_stack([g[c][m] - np.interp(tg[m], tr["t"], tr[c])
                                 for c in ("pos_n", "pos_e", "pos_d")])
            ev = np.column_stack([g[c][m] - np.interp(tg[m], tr["t"], tr[c])
                                  for c in ("vel_n", "vel_e", "vel_d")])
            white = np.array([_std_diff(e[:, i]) for i in range(3)])
            tot = np.sqrt(np.mean((e - np.mean(e, axis=0)) ** 2, axis=0))
            gm = np.sqrt(np.maximum(tot**2 - white**2, 0.0))
            gp.update(pos_white_h_m=float(np.hypot(*white[:2]) / np.sqrt(2)),
                      pos_white_v_m=float(white[2]),
                      pos_sigma_h_m=float(np.hypot(*gm[:2]) / np.sqrt(2)),
                      pos_sigma_v_m=float(gm[2]),
                      vel_sigma_mps=float(np.sqrt(np.mean(ev[:, :2] ** 2))))
            info["gps"] = {"err_mean_m": np.mean(e, axis=0).tolist(), "err_rms_m": tot.tolist(),
                           "white_m": white.tolist(), "vel_rms_mps": np.sqrt(
                               np.mean(ev**2, axis=0)).tolist(), "latency_s": lag}
        rows["gps"] = {**rows["gps"], **gp}
    if "baro" in have:
        b = read_columns(store.measurement_path(log_id, 0, "baro"))
        rows["baro"]["noise_sigma_m"] = _std_diff(b["alt"])
        info["baro"] = {"noise_sigma_m": rows["baro"]["noise_sigma_m"]}
        if replay_truth_cols is not None:
            tr = replay_truth_cols
            tb = b["t"] - t0_log_s
            m = (tb >= tr["t"][0]) & (tb <= tr["t"][-1])
            off = b["alt"][m] - np.interp(tb[m], tr["t"], tr["alt"])
            rows["baro"]["bias_m"] = float(np.mean(off))
            rows["baro"]["bias_sigma_m"] = 0.0
            rows["baro"]["drift_sigma_m"] = float(np.std(off))
            info["baro"].update(bias_m=float(np.mean(off)), offset_std_m=float(np.std(off)))
    return dump_toml({s: _plain(v) for s, v in rows.items()}), info


def _plain(d):
    return {k: (v.item() if isinstance(v, np.generic) else v) for k, v in d.items()}
