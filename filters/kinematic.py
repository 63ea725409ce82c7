"""Shared pieces of the IMU-free filters (KF, PF): measurement preparation, step times,
the output frame and the GPS lock-out reset.

Their navigation frame is the origin's tangent plane (NED metres), where GPS position is
linear.  GPS velocity, which the receiver gives in the local-level NED frame at the
vehicle, is rotated into the tangent plane; the barometric altitude is corrected for the
Earth's curvature below the tangent plane, ``h = h0 - d + (n^2 + e^2) / (2 R)``.  The
output keeps the position in the tangent plane (as the truth's ``pos_n``) and rotates the
velocity, with its covariance, back into the local-level NED frame at the estimated
position (:func:`local_level_output`), the frame of the truth's ``vel_n``.

State order (10), shared by both filters: position (3), velocity (3), GPS Gauss-Markov
position error (3), baro bias (1).
"""

import numpy as np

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


class GpsReset:
    """When a filter locked out by its own gate resets to a GPS fix.

    A reset fires on a rejected fix once fixes have been received and rejected without an
    accepted one in between for more than ``reset_s`` (s): from the first rejected fix
    after the last accepted one.  So the first fix after an outage, however long, is only
    gated; a reset needs ``reset_s`` of fixes that all disagree with the filter.  0: never.
    """

    def __init__(self, reset_s):
        self.reset_s = float(reset_s)
        self.t_first = None  #: time of the first rejection since the last accepted fix
        self.count = 0

    def accepted(self):
        self.t_first = None

    def rejected(self, t):
        """Note a rejected fix at ``t`` (s); True when it resets the filter."""
        if self.t_first is None:
            self.t_first = t
            return False
        if self.reset_s > 0.0 and t - self.t_first > self.reset_s:
            self.t_first = None
            self.count += 1
            return True
        return False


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


def curvature_drop(pos):
    """Height of the ellipsoid above the tangent plane at horizontal offset (m), (n,)."""
    pos = np.atleast_2d(pos)
    return (pos[..., 0] ** 2 + pos[..., 1] ** 2) / (2.0 * E.A)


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
    ``models`` the ``((Hg, Rg), (Hb, Rb))`` of :func:`kf.measurement_models`."""
    (Hg, Rg), (Hb, Rb) = models
    if which == 0:
        return np.concatenate([streams.gps["pos"][i], vel_t[i]]), Hg, Rg
    z = streams.baro["alt"][i] - streams.origin[2] - curvature_drop(pos)[0]
    return np.array([z]), Hb, Rb
