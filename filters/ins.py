"""Strapdown INS mechanization in local-level NED (compiled with numba).

One step from IMU samples ``k`` to ``k+1`` (sampled rates, not increments):

* attitude: ``q <- exp(-omega_in_n dt) (x) q (x) exp(omega_ib_b dt)`` with the mean body
  rate of the two samples and the navigation-frame rate ``omega_ie_n + omega_en_n``;
* velocity: ``v <- v + (C_nb_mid f_mid + g_n - (2 omega_ie + omega_en) x v) dt`` with the
  mean specific force rotated by the mid-interval attitude;
* position: trapezoidal in lat/lon/h (or NED on a flat Earth).

The state vector is ``[p0, p1, p2, v_n, v_e, v_d, q_x, q_y, q_z, q_w]`` with ``p`` =
``(lat, lon, h)`` on ``wgs84`` or NED metres on ``flat``.

Also the compiled quaternion pieces every INS filter and the evaluation share (exp, log,
Hamilton product) and a Cholesky factorization.
"""

import numpy as np

from uavfusion.frames import earth as E
from uavfusion.frames.jit import njit

_A, _E2, _OM = E.A, E.E2, E.OMEGA_IE
_GEQ, _K, _F, _M = E.G_EQ, E._K, E.F, E._M


@njit(cache=True)
def gravity(lat, h):
    """Normal gravity (m/s^2), as :func:`uavfusion.frames.earth.gravity`."""
    s2 = np.sin(lat) ** 2
    return gravity_s2(s2, 1.0 / np.sqrt(1.0 - _E2 * s2), h)


@njit(cache=True)
def gravity_s2(s2, iw, h):
    """:func:`gravity` from ``sin(lat)^2`` and ``1 / sqrt(1 - e^2 sin(lat)^2)``, for callers
    that already have both (the radii need them too)."""
    g0 = _GEQ * (1.0 + _K * s2) * iw
    return g0 * (1.0 - 2.0 / _A * (1.0 + _F + _M - 2.0 * _F * s2) * h + 3.0 / _A**2 * h * h)


@njit(cache=True)
def radii_h(lat, h):
    """``(R_N + h, R_E + h)``: meridian and transverse radii plus height (m)."""
    sl = np.sin(lat)
    w = np.sqrt(1.0 - _E2 * sl * sl)
    return _A * (1.0 - _E2) / w**3 + h, _A / w + h


@njit(cache=True)
def quat_to_dcm(q, C):
    x, y, z, w = q[0], q[1], q[2], q[3]
    C[0, 0] = 1 - 2 * (y * y + z * z)
    C[0, 1] = 2 * (x * y - z * w)
    C[0, 2] = 2 * (x * z + y * w)
    C[1, 0] = 2 * (x * y + z * w)
    C[1, 1] = 1 - 2 * (x * x + z * z)
    C[1, 2] = 2 * (y * z - x * w)
    C[2, 0] = 2 * (x * z - y * w)
    C[2, 1] = 2 * (y * z + x * w)
    C[2, 2] = 1 - 2 * (x * x + y * y)


@njit(cache=True)
def rotate(q, fx, fy, fz):
    """``C(q) f`` for a unit quaternion q (scalar-last), as three scalars."""
    x, y, z, w = q[0], q[1], q[2], q[3]
    return ((1 - 2 * (y * y + z * z)) * fx + 2 * (x * y - z * w) * fy + 2 * (x * z + y * w) * fz,
            2 * (x * y + z * w) * fx + (1 - 2 * (x * x + z * z)) * fy + 2 * (y * z - x * w) * fz,
            2 * (x * z - y * w) * fx + 2 * (y * z + x * w) * fy + (1 - 2 * (x * x + y * y)) * fz)


@njit(cache=True)
def rotvec_quat(rx, ry, rz):
    """``exp(r)`` of a rotation vector r (rad) as a scalar-last quaternion (four scalars)."""
    a = np.sqrt(rx * rx + ry * ry + rz * rz)
    if a < 1e-12:
        s, c = 0.5, 1.0
    else:
        s, c = np.sin(0.5 * a) / a, np.cos(0.5 * a)
    return s * rx, s * ry, s * rz, c


@njit(cache=True)
def quat_rotvec(qx, qy, qz, qw):
    """``log(q)``: the rotation vector (rad, three scalars) of a unit scalar-last quaternion,
    the shorter way round (``q`` and ``-q`` give the same)."""
    if qw < 0:
        qx, qy, qz, qw = -qx, -qy, -qz, -qw
    s = np.sqrt(qx * qx + qy * qy + qz * qz)
    f = 2.0 * np.arctan2(s, qw) / s if s > 1e-12 else 2.0
    return qx * f, qy * f, qz * f


@njit(cache=True)
def hamilton(ax, ay, az, aw, bx, by, bz, bw):
    """The Hamilton product ``a (x) b`` of scalar-last quaternions (four scalars each)."""
    return (aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz)


@njit(cache=True)
def quat_mul_rotvec(q, rx, ry, rz, out):
    """out = q (x) exp(r) for a rotation vector r (rad), scalar-last, normalized."""
    px, py, pz, pw = rotvec_quat(rx, ry, rz)
    out[0], out[1], out[2], out[3] = hamilton(q[0], q[1], q[2], q[3], px, py, pz, pw)
    n = np.sqrt(out[0] ** 2 + out[1] ** 2 + out[2] ** 2 + out[3] ** 2)
    for i in range(4):
        out[i] /= n


@njit(cache=True)
def rotvec_mul_quat(rx, ry, rz, q, out):
    """out = exp(r) (x) q for a rotation vector r (rad), scalar-last."""
    px, py, pz, pw = rotvec_quat(rx, ry, rz)
    out[0], out[1], out[2], out[3] = hamilton(px, py, pz, pw, q[0], q[1], q[2], q[3])


@njit(cache=True)
def nav_rates(lat, h, vn, ve, flat, w_ie, w_en):
    """Earth rate and transport rate in NED (zero on a flat Earth); returns (R_N+h, R_E+h)."""
    if flat:
        for i in range(3):
            w_ie[i] = 0.0
            w_en[i] = 0.0
        return 1.0, 1.0
    sl, cl = np.sin(lat), np.cos(lat)
    rn, re = radii_h(lat, h)
    w_ie[0], w_ie[1], w_ie[2] = _OM * cl, 0.0, -_OM * sl
    w_en[0], w_en[1], w_en[2] = ve / re, -vn / rn, -ve * sl / cl / re
    return rn, re


WS = 32  #: size of the scratch workspace of :func:`ins_step`


@njit(cache=True)
def ins_step(x, f0, f1, w0, w1, dt, flat, g_flat, out, ws=None):
    """Advance the INS state ``x`` (10,) over ``dt`` from IMU samples 0 -> 1 into ``out``.

    ``ws`` is an optional scratch array of :data:`WS` floats (saves the allocations in tight
    loops such as the UKF's sigma points)."""
    if ws is None:
        ws = np.empty(WS)
    w_ie, w_en = ws[0:3], ws[3:6]
    lat, h = x[0], x[2]
    vn, ve, vd = x[3], x[4], x[5]
    rn, re = nav_rates(lat, h, vn, ve, flat, w_ie, w_en)
    # q' = exp(-w_in_n dt) (x) q (x) exp(w_ib_b dt): the left (navigation frame) and right
    # (body) rotations commute, so the split is exact for constant rates
    ax, ay, az = -(w_ie[0] + w_en[0]) * dt, -(w_ie[1] + w_en[1]) * dt, -(w_ie[2] + w_en[2]) * dt
    rx = 0.5 * (w0[0] + w1[0]) * dt
    ry = 0.5 * (w0[1] + w1[1]) * dt
    rz = 0.5 * (w0[2] + w1[2]) * dt
    qt, qm = ws[15:19], ws[19:23]
    quat_mul_rotvec(x[6:10], 0.5 * rx, 0.5 * ry, 0.5 * rz, qt)
    rotvec_mul_quat(0.5 * ax, 0.5 * ay, 0.5 * az, qt, qm)
    quat_mul_rotvec(x[6:10], rx, ry, rz, qt)
    rotvec_mul_quat(ax, ay, az, qt, out[6:10])
    fn, fe, fd = rotate(qm, 0.5 * (f0[0] + f1[0]), 0.5 * (f0[1] + f1[1]),
                        0.5 * (f0[2] + f1[2]))
    g = g_flat if flat else gravity(lat, h)
    an, ae, ad = 2 * w_ie[0] + w_en[0], 2 * w_ie[1] + w_en[1], 2 * w_ie[2] + w_en[2]
    # velocity at the mid interval for the Coriolis term (one predictor step)
    dvn = fn - (ae * vd - ad * ve)
    dve = fe - (ad * vn - an * vd)
    dvd = fd - (an * ve - ae * vn) + g
    mn, me, md = vn + 0.5 * dt * dvn, ve + 0.5 * dt * dve, vd + 0.5 * dt * dvd
    out[3] = vn + dt * (fn - (ae * md - ad * me))
    out[4] = ve + dt * (fe - (ad * mn - an * md))
    out[5] = vd + dt * (fd - (an * me - ae * mn) + g)
    if flat:
        out[0] = x[0] + 0.5 * dt * (vn + out[3])
        out[1] = x[1] + 0.5 * dt * (ve + out[4])
        out[2] = x[2] + 0.5 * dt * (vd + out[5])
    else:
        out[2] = h - 0.5 * dt * (vd + out[5])
        hm = 0.5 * (h + out[2])
        out[0] = lat + 0.5 * dt * (vn + out[3]) / (rn - h + hm)
        latm = 0.5 * (lat + out[0])
        out[1] = x[1] + 0.5 * dt * (ve + out[4]) / ((re - h + hm) * np.cos(latm))


@njit(cache=True)
def strapdown(x0, t, f_b, w_b, flat, g_flat):
    """Free-inertial integration of IMU samples ``f_b, w_b`` (n, 3) at times ``t`` (n,).

    Returns the INS states ``(n, 10)`` (see module docstring), the first row ``x0``.
    """
    n = t.shape[0]
    out = np.empty((n, 10))
    out[0] = x0
    for k in range(n - 1):
        ins_step(out[k], f_b[k], f_b[k + 1], w_b[k], w_b[k + 1], t[k + 1] - t[k], flat,
                 g_flat, out[k + 1])
    return out


@njit(cache=True)
def cholesky(A, L):
    """The lower Cholesky factor of a symmetric A (n, n) into L (zeros above the diagonal
    on entry); returns False, L unfinished, when A is not positive definite."""
    n = A.shape[0]
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return False
        L[j, j] = np.sqrt(s)
        for i in range(j + 1, n):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / L[j, j]
    return True
