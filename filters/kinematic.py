"""Shared pieces of the IMU-free filters (KF, PF): measurement preparation, step times,
the output frame and the GPS lock-out reset.

Their navigation frame is the origin's tangent plane (NED metres), where GPS position is
linear.  GPS velocity, which the receiver gives in the local-level NED frame at the
vehicle, is rotated into the tangent plane; the barometric altitude is corrected for the
Earth's curvature below the tangent plane, ``h = h0 - d + (n^2 + e^2) / (2 R)``
(:func:`~uavfusion.filters.gpsins.curvature_drop`, at the current estimate; the baro's H is
the linear model's, without the curvature's slope, below 1e-3 within 6 km).  The
output keeps the position in the tangent plane (as the truth's ``pos_n``) and rotates the
velocity, with its covariance, back into the local-level NED frame at the estimated
position (:func:`local_level_output`), the frame of the truth's ``vel_n``.

State order (10), shared by both filters: position (3), velocity (3), GPS Gauss-Markov
position error (3), baro bias (1).
"""

import numpy as np

from uavfusion.filters.base import Output, chi2_gate
from uavfusion.filters.gpsins import curvature_drop
from uavfusion.filters.model import noise_sigmas
from uavfusion.frames import earth as E


def tangent_velocity(streams):
    """GPS velocity ``(m, 3)`` rotated from local-level NED into the origin tangent plane."""
    gps = streams.gps
    if streams.flat:
        return gps["vel"]
    lat0, lon0, _ = streams.origin
    C_n0e = E.C_en(lat0, lon0).T
    C_en = E.C_en(gps["llh"][:, 0], gps["llh"][:, 1])
    return np.einsum("ij,njk,nk->ni", C_n0e, C_en, gps["vel"])


def C_n_t(streams, pos_t):
    """Rotations ``(n, 3, 3)`` from the origin's tangent-plane axes to the local-level NED
    axes at the tangent-plane positions ``pos_t`` (n, 3) (m); the identity on a flat Earth."""
    pos_t = np.atleast_2d(pos_t)
    if streams.flat:
        return np.broadcast_to(np.eye(3), (len(pos_t), 3, 3))
    lat0, lon0, h0 = streams.origin
    lat, lon, _ = E.ned_to_geodetic(pos_t, lat0, lon0, h0)
    return np.einsum("nji,jk->nik", E.C_en(lat, lon), E.C_en(lat0, lon0))


def local_level_output(streams, X, P):
    """Velocity in the local-level NED frame at the estimated position, and the covariance.

    Parameters
    ----------
    X : (n, 10) states, velocity (columns 3-5, m/s) in the tangent-plane axes.
    P : (n, 10, 10) their covariances.

    Returns
    -------
    vel_n : (n, 3) m/s, ``C_nt v_t``.
    P6 : (n, 6, 6) covariance of ``[dp_t, dv_n]``: the velocity block and its
        cross-covariance with the position rotated by ``C_nt`` (the rotation's dependence
        on the position, ``|v| / R`` ~ 1e-5 per metre, is left out).
    """
    if streams.flat:
        return X[:, 3:6], P[:, :6, :6]
    C = C_n_t(streams, X[:, 0:3])
    T = np.zeros((len(X), 6, 6))
    T[:, 0, 0] = T[:, 1, 1] = T[:, 2, 2] = 1.0
    T[:, 3:, 3:] = C
    P6 = T @ P[:, :6, :6] @ np.transpose(T, (0, 2, 1))
    return np.einsum("nij,nj->ni", C, X[:, 3:6]), 0.5 * (P6 + np.transpose(P6, (0, 2, 1)))


def reset_to_fix(x, P, z, Rg, assumed):
    """State (10,) and covariance (10, 10) re-initialized from a GPS fix.

    Position and velocity are taken from the fix ``z`` (6,) (tangent-plane position and
    velocity) and the GPS-error state restarts from its prior (zero, ``sigma_gm^2``), as
    at the filter's start.  The position then carries the fix's errors,
    ``dp = w - de`` (w the white noise of ``Rg`` (6, 6), de the GPS-error state's error), so
    its covariance is ``R_p + P_ee`` with ``P_pe = -P_ee``; the velocity's is ``R_v``; both
    are uncorrelated with the baro bias, which keeps its estimate and variance (the
    covariance :func:`uavfusion.filters.ekf.reset_to_gps` gives with a fresh GPS-error
    state).
    """
    gm = np.array([assumed.gps_gm_h, assumed.gps_gm_h, assumed.gps_gm_v])
    x = x.copy()
    x[0:6] = z
    x[6:9] = 0.0
    Pn = np.zeros_like(P)
    Pn[9, 9] = P[9, 9]
    Pn[0:3, 0:3] = Rg[0:3, 0:3]
    Pn[3:6, 3:6] = Rg[3:6, 3:6]
    for i in range(3):
        Pn[6 + i, 6 + i] = max(gm[i] ** 2, 1e-12)
        Pn[i, i] += gm[i] ** 2
        Pn[i, 6 + i] = Pn[6 + i, i] = -min(gm[i] ** 2, 0.999 * Pn[i, i])
    return x, Pn


def events(streams, sensors, t0, baro0=None):
    """Merged aiding events from ``t0`` (s) on, ``(t, which, index)`` sorted (``which`` 0:
    GPS fix, 1: baro sample), without the first GPS fix and the baro sample ``baro0`` (the
    ones that initialize the state: fusing them again would count their information
    twice), and the step times: ``t0`` and every event time."""
    ev = []
    for name in ("gps", "baro"):
        s = getattr(streams, name)
        if s is not None and name in sensors:
            skip = 0 if name == "gps" else baro0
            ev += [(float(t), 0 if name == "gps" else 1, i)
                   for i, t in enumerate(s["t"]) if i != skip and t >= t0]
    ev.sort()
    return ev, sorted({t0, *(e[0] for e in ev)})


def cv_matrices(dt, q_acc):
    """Constant-velocity transition and white-acceleration process noise for one axis."""
    F = np.array([[1.0, dt], [0.0, 1.0]])
    Q = q_acc * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    return F, Q


def measurement(streams, which, i, vel_t, pos, models):
    """``(z, H, R)`` of aiding event ``i`` (``which`` 0: GPS fix, 1: baro sample); ``pos``
    (3,) is the current position estimate, for the baro's curvature correction, and
    ``models`` the ``((Hg, Rg), (Hb, Rb))`` of :func:`measurement_models`."""
    (Hg, Rg), (Hb, Rb) = models
    if which == 0:
        return np.concatenate([streams.gps["pos"][i], vel_t[i]]), Hg, Rg
    z = streams.baro["alt"][i] - streams.origin[2] - curvature_drop(pos[0], pos[1])
    return np.array([z]), Hb, Rb


def transition(dt, cfg, assumed):
    """F and Q of the 10-state model over dt.  The white acceleration's PSD is the config's
    ``accel_psd``, or the maneuvers the assumed model measured in a log's GPS velocity
    (``AssumedModel.maneuver_psd``) where those are harder."""
    psd = max(cfg.accel_psd, assumed.maneuver_psd)
    F1, Q1 = cv_matrices(dt, psd * cfg.process_noise_scale)
    F, Q = np.eye(10), np.zeros((10, 10))
    for i in range(3):
        ix = [i, 3 + i]
        F[np.ix_(ix, ix)] = F1
        Q[np.ix_(ix, ix)] = Q1
    a = np.exp(-dt / assumed.gps_tau)
    gm = np.array([assumed.gps_gm_h, assumed.gps_gm_h, assumed.gps_gm_v])
    for i in range(3):
        F[6 + i, 6 + i] = a
        Q[6 + i, 6 + i] = gm[i] ** 2 * (1 - a * a)
    Q[9, 9] = assumed.baro_bias_psd * dt * cfg.process_noise_scale
    return F, Q


def initial(streams, assumed, cfg):
    """x0, P0 from the first GPS fix (errors correlated with the GM state as for the EKF)."""
    gps = streams.gps
    x = np.zeros(10)
    x[0:3], x[3:6] = gps["pos"][0], tangent_velocity(streams)[0]
    gm = np.array([assumed.gps_gm_h, assumed.gps_gm_h, assumed.gps_gm_v])
    wh = np.array([assumed.gps_pos_white_h, assumed.gps_pos_white_h, assumed.gps_pos_white_v])
    sp = np.sqrt(gm**2 + wh**2)
    if cfg.init_pos_sigma_m:
        sp = np.full(3, cfg.init_pos_sigma_m)
    sv = cfg.init_vel_sigma_mps or max(assumed.gps_vel_sigma, 0.05)
    P = np.zeros((10, 10))
    for i in range(3):
        P[i, i] = sp[i] ** 2
        P[3 + i, 3 + i] = sv**2
        P[6 + i, 6 + i] = max(gm[i] ** 2, 1e-12)
        P[i, 6 + i] = P[6 + i, i] = -min(gm[i] ** 2, 0.999 * sp[i] ** 2)
    P[9, 9] = max(assumed.baro_bias_init, 1e-3) ** 2
    t0 = float(gps["t"][0])
    j = first_baro(streams, cfg, t0)
    r_b = noise_sigmas(assumed)["baro"] ** 2 * cfg.measurement_noise_scale
    z = None if j is None else (
        streams.baro["alt"][j] - streams.origin[2] - curvature_drop(x[0], x[1]))
    if z is not None and (z + x[2]) ** 2 / (P[9, 9] + P[2, 2] + r_b) > chi2_gate(
            cfg.gate_prob, 1):
        # the first sample contradicts the bias prior, as in the EKF
        # (:func:`uavfusion.filters.ekf.initial_filter_state`): the bias from that sample
        # against the fix's height; its error is the sample's noise plus the height's
        x[9] = z + x[2]
        P[9, :] = P[2, :]
        P[:, 9] = P[:, 2]
        P[9, 9] = P[2, 2] + r_b
        return x, P, t0, j
    return x, P, t0, None


def first_baro(streams, cfg, t0, within_s=1.0):
    """Index of the baro sample that may set the initial baro bias: the first at or after
    ``t0`` (s), within ``within_s``, when the filter fuses the baro; else None."""
    b = streams.baro
    if b is None or "baro" not in cfg.sensors or not len(b["t"]):
        return None
    j = int(np.searchsorted(b["t"], t0 - 1e-9))
    return j if j < len(b["t"]) and b["t"][j] <= t0 + within_s else None


def measurement_models(assumed, cfg):
    """H and R of a GPS fix (6) and a baro sample (1)."""
    Hg = np.zeros((6, 10))
    for i in range(3):
        Hg[i, i] = Hg[i, 6 + i] = 1.0
        Hg[3 + i, 3 + i] = 1.0
    s = cfg.measurement_noise_scale
    sig = noise_sigmas(assumed)
    Rg = np.diag([sig["gps_h"] ** 2] * 2 + [sig["gps_v"] ** 2] + [sig["gps_vel"] ** 2] * 3) * s \
        + np.eye(6) * 1e-9
    Hb = np.zeros((1, 10))
    Hb[0, 2], Hb[0, 9] = -1.0, 1.0
    Rb = np.array([[sig["baro"] ** 2 * s]])
    return (Hg, Rg), (Hb, Rb)


def kinematic_output(cfg, streams, t, X, P, nis, rej, resets):
    """An :class:`Output` of the 10-state kinematic filters (no attitude): the tangent-plane
    states ``X`` (n, 10) and covariances ``P`` (n, 10, 10) at the step times ``t`` (n,),
    with the velocity in local-level NED; ``resets`` (n,) bool: the steps that reset to a
    GPS fix (``extras["gps_reset"]``)."""
    n = len(t)
    vel_n, P6 = local_level_output(streams, X, P)
    P9 = np.full((n, 9, 9), np.nan)
    P9[:, :6, :6] = P6
    sd = np.sqrt(np.abs(np.diagonal(P, axis1=1, axis2=2)))
    biases = {f"gps_err_{a}": (X[:, 6 + i], sd[:, 6 + i]) for i, a in enumerate("ned")}
    biases["baro_bias"] = (X[:, 9], sd[:, 9])
    out = Output(t=t, pos_n=X[:, 0:3], vel_n=vel_n, q_nb=np.full((n, 4), np.nan), P=P9,
                 biases=biases)
    for j, s in enumerate(("gps", "baro")):
        if s in cfg.sensors and getattr(streams, s) is not None:
            out.nis[s], out.rejected[s] = nis[:, j], rej[:, j]
    out.extras["gps_reset"] = np.asarray(resets, bool)
    return out
