"""Shared pieces of the IMU-free filters (KF, PF): measurement preparation, step times.

Their navigation frame is the origin's tangent plane (NED metres), where GPS position is
linear.  GPS velocity, which the receiver gives in the local-level NED frame at the
vehicle, is rotated into the tangent plane; the barometric altitude is corrected for the
Earth's curvature below the tangent plane, ``h = h0 - d + (n^2 + e^2) / (2 R)``.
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


def curvature_drop(pos):
    """Height of the ellipsoid above the tangent plane at horizontal offset (m), (n,)."""
    pos = np.atleast_2d(pos)
    return (pos[..., 0] ** 2 + pos[..., 1] ** 2) / (2.0 * E.A)


def events(streams, sensors):
    """Merged aiding events: sorted times and, for each, (sensor, index) pairs."""
    ev = []
    for name in ("gps", "baro"):
        s = getattr(streams, name)
        if s is not None and name in sensors:
            ev += [(float(t), 0 if name == "gps" else 1, i) for i, t in enumerate(s["t"])]
    ev.sort()
    return ev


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
