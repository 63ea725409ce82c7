"""Numba kernels that evaluate the compiled phases of a trajectory sample by sample.

:func:`uavfusion.pipeline.truth.trajectory.profile` calls them in order:

1. :func:`ramps` -- per sample, the phase's nonic ramps of airspeed ``V``, path angle
   ``gamma``, path bank ``phi`` and single-axis rotation ``alpha`` with their first two
   time derivatives, and the coordinated-turn heading rate ``psi_dot = g tan(phi) / V`` with
   its derivative;
2. :func:`cumulative_simpson` -- the heading (and later the position) integrals, the same
   rule as ``scipy.integrate.cumulative_simpson`` on a uniform grid;
3. :func:`path_kinematics` -- NED velocity and acceleration, ``q_nb``, the body rate
   relative to NED ``omega_nb_b`` and its derivative;
4. :func:`earth_terms` -- on the rotating Earth, the specific force, the inertial body rate
   ``omega_ib_b`` and its derivative; then :func:`inverse_dynamics` gives ``F_b`` and ``M_b``.

The equations are those written out in :mod:`uavfusion.pipeline.truth.trajectory`; one
loop per stage instead of tens of whole-array numpy expressions (no large temporaries).
All angles in rad, SI units.
"""

import numpy as np

from uavfusion.filters.ins import gravity_s2, radii_h
from uavfusion.frames import earth as E
from uavfusion.frames.jit import njit

_OM = E.OMEGA_IE
_A, _E2 = E.A, E.E2

#: columns of the :func:`ramps` output
RAMP_COLUMNS = ("V", "Vd", "gam", "gd", "gdd", "phi", "pd", "pdd", "alpha", "ad", "add",
                "psid", "psidd")


@njit(cache=True)
def _smoothstep(u):
    """Nonic smoothstep and its first two derivatives in u (see trajectory.smoothstep)."""
    u = min(max(u, 0.0), 1.0)
    v = 1.0 - u
    u2 = u * u
    s = u2 * u2 * u * (126.0 + u * (-420.0 + u * (540.0 + u * (-315.0 + 70.0 * u))))
    uv = u * v
    uv3 = uv * uv * uv
    return s, 630.0 * uv3 * uv, 2520.0 * uv3 * (1.0 - 2.0 * u)


@njit(cache=True)
def ramps(t, k, ph, g):
    """Per-sample ramps of the phase each sample falls in.

    Parameters
    ----------
    t : ndarray (n,)
        Times (s).
    k : ndarray (n,) int
        Phase index of each sample.
    ph : ndarray (m, 9)
        Phase table, columns ``t0, T, V0, V1, gam0, gam1, phi0, phi1, dalpha``.
    g : float
        Reference gravity of the coordinated-turn law (m/s^2).

    Returns
    -------
    ndarray (n, 13)
        The columns of :data:`RAMP_COLUMNS` (m/s, m/s^2, rad, rad/s, rad/s^2, ...).
    """
    n = t.shape[0]
    out = np.empty((n, 13))
    for i in range(n):
        p = ph[k[i]]
        T = p[1]
        s, s1, s2 = _smoothstep((t[i] - p[0]) / T)
        d1, d2 = s1 / T, s2 / (T * T)
        dV, dg, dp, da = p[3] - p[2], p[5] - p[4], p[7] - p[6], p[8]
        V, Vd = p[2] + dV * s, dV * d1
        phi, pd = p[6] + dp * s, dp * d1
        tp = np.tan(phi)
        cp = np.cos(phi)
        o = out[i]
        o[0], o[1] = V, Vd
        o[2], o[3], o[4] = p[4] + dg * s, dg * d1, dg * d2
        o[5], o[6], o[7] = phi, pd, dp * d2
        o[8], o[9], o[10] = da * s, da * d1, da * d2
        o[11] = g * tp / V
        o[12] = g * (pd / (cp * cp) * V - tp * Vd) / (V * V)
    return out


@njit(cache=True)
def cumulative_simpson(y, dx, y0):
    """``y0 + int_0^t y``, ``y`` (n,) on a uniform grid of step ``dx``.

    The rule of ``scipy.integrate.cumulative_simpson``: interval ``j`` takes the quadratic
    through samples ``j, j+1, j+2`` when ``j`` is even and through ``j-1, j, j+1`` when
    ``j`` is odd or the last one (trapezoid below three samples).
    """
    n = y.shape[0]
    out = np.empty(n)
    out[0] = y0
    if n < 3:
        for j in range(n - 1):
            out[j + 1] = out[j] + 0.5 * dx * (y[j] + y[j + 1])
        return out
    c = dx / 12.0
    for j in range(n - 1):
        if j % 2 == 0 and j < n - 2:
            step = c * (5.0 * y[j] + 8.0 * y[j + 1] - y[j + 2])
        else:
            step = c * (-y[j - 1] + 8.0 * y[j] + 5.0 * y[j + 1])
        out[j + 1] = out[j] + step
    return out


@njit(cache=True)
def path_kinematics(r, psi, k, axis, q_wb0):
    """Velocity, acceleration and attitude of the path, and the body rates.

    Parameters
    ----------
    r : ndarray (n, 13)
        :func:`ramps` output.
    psi : ndarray (n,)
        Path heading (rad).
    k : ndarray (n,) int
        Phase index of each sample.
    axis : ndarray (m,) int
        Body axis of each phase's rotation (-1: none).
    q_wb0 : ndarray (m, 4)
        Body offset ``[x, y, z, w]`` from the path frame at each phase's start.

    Returns
    -------
    v_n, a_n : ndarray (n, 3)
        NED velocity (m/s) and acceleration (m/s^2).
    q_nb : ndarray (n, 4)
    omega_nb_b, domega_nb_b : ndarray (n, 3)
        Body rate relative to NED (rad/s) and its time derivative (rad/s^2).
    """
    n = psi.shape[0]
    v_n, a_n = np.empty((n, 3)), np.empty((n, 3))
    q_nb = np.empty((n, 4))
    w_b, dw_b = np.empty((n, 3)), np.empty((n, 3))
    e = np.empty(3)
    w = np.empty(3)
    dw = np.empty(3)
    for i in range(n):
        V, Vd, gam, gd, gdd, phi, pd, pdd, alpha, ad, add, psid, psidd = r[i]
        # half-angle sines and cosines for q_nw, the full angles by the double-angle rules
        cr, sr = np.cos(0.5 * phi), np.sin(0.5 * phi)
        cy, sy = np.cos(0.5 * gam), np.sin(0.5 * gam)
        cz, sz = np.cos(0.5 * psi[i]), np.sin(0.5 * psi[i])
        cp, sp = 1.0 - 2.0 * sr * sr, 2.0 * sr * cr
        cg, sg = 1.0 - 2.0 * sy * sy, 2.0 * sy * cy
        cs, ss = 1.0 - 2.0 * sz * sz, 2.0 * sz * cz
        v_n[i, 0], v_n[i, 1], v_n[i, 2] = V * cg * cs, V * cg * ss, -V * sg
        a_n[i, 0] = Vd * cg * cs + V * (-sg * gd * cs - cg * ss * psid)
        a_n[i, 1] = Vd * cg * ss + V * (-sg * gd * ss + cg * cs * psid)
        a_n[i, 2] = -Vd * sg - V * cg * gd
        # path-frame rates from the ZYX Euler rates, and their derivatives
        w[0] = pd - psid * sg
        w[1] = gd * cp + psid * cg * sp
        w[2] = -gd * sp + psid * cg * cp
        dw[0] = pdd - psidd * sg - psid * cg * gd
        dw[1] = (gdd * cp - gd * sp * pd + psidd * cg * sp - psid * sg * gd * sp
                 + psid * cg * cp * pd)
        dw[2] = (-gdd * sp - gd * cp * pd + psidd * cg * cp - psid * sg * gd * cp
                 - psid * cg * sp * pd)
        # q_nw = Rz(psi) Ry(gam) Rx(phi)
        ax, ay, az = sr * cy * cz - cr * sy * sz, cr * sy * cz + sr * cy * sz, \
            cr * cy * sz - sr * sy * cz
        aw = cr * cy * cz + sr * sy * sz
        j = axis[k[i]]
        qb = q_wb0[k[i]]
        if j < 0 and qb[3] == 1.0:  # body = path frame
            q_nb[i, 0], q_nb[i, 1], q_nb[i, 2], q_nb[i, 3] = ax, ay, az, aw
            for m in range(3):
                w_b[i, m], dw_b[i, m] = w[m], dw[m]
            continue
        # q_wb = q_wb0 (x) exp(axis * alpha / 2)
        e[0] = e[1] = e[2] = 0.0
        if j >= 0:
            e[j] = np.sin(0.5 * alpha)
        c = np.cos(0.5 * alpha) if j >= 0 else 1.0
        bx = qb[3] * e[0] + qb[0] * c + qb[1] * e[2] - qb[2] * e[1]
        by = qb[3] * e[1] - qb[0] * e[2] + qb[1] * c + qb[2] * e[0]
        bz = qb[3] * e[2] + qb[0] * e[1] - qb[1] * e[0] + qb[2] * c
        bw = qb[3] * c - qb[0] * e[0] - qb[1] * e[1] - qb[2] * e[2]
        q_nb[i, 0] = aw * bx + ax * bw + ay * bz - az * by
        q_nb[i, 1] = aw * by - ax * bz + ay * bw + az * bx
        q_nb[i, 2] = aw * bz + ax * by - ay * bx + az * bw
        q_nb[i, 3] = aw * bw - ax * bx - ay * by - az * bz
        # w_b = C_wb^T w_nw + w_wb;  dw_b = C_wb^T dw_nw - w_wb x (C_wb^T w_nw) + axis * add
        wb = _rotate_T(bx, by, bz, bw, w[0], w[1], w[2])
        dwb = _rotate_T(bx, by, bz, bw, dw[0], dw[1], dw[2])
        e[0] = e[1] = e[2] = 0.0
        if j >= 0:
            e[j] = 1.0
        for m in range(3):
            w_b[i, m] = wb[m] + e[m] * ad
        cx = e[1] * wb[2] - e[2] * wb[1]
        cy_ = e[2] * wb[0] - e[0] * wb[2]
        cz_ = e[0] * wb[1] - e[1] * wb[0]
        dw_b[i, 0] = dwb[0] - ad * cx + e[0] * add
        dw_b[i, 1] = dwb[1] - ad * cy_ + e[1] * add
        dw_b[i, 2] = dwb[2] - ad * cz_ + e[2] * add
    return v_n, a_n, q_nb, w_b, dw_b


@njit(cache=True)
def _rotate_T(x, y, z, w, v0, v1, v2):
    """``C^T v`` for the rotation matrix ``C`` of the unit quaternion ``[x, y, z, w]``."""
    c00, c01, c02 = 1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)
    c10, c11, c12 = 2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)
    c20, c21, c22 = 2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)
    return (c00 * v0 + c10 * v1 + c20 * v2, c01 * v0 + c11 * v1 + c21 * v2,
            c02 * v0 + c12 * v1 + c22 * v2)


@njit(cache=True)
def geodetic_position(v_n, dx, lat0, lon0, h0):
    """Latitude, longitude (rad) and height (m) by integrating ``v_n`` (n, 3) on WGS84.

    ``lat`` enters its own rate only through the meridian radius, so three fixed-point
    passes converge to rounding.
    """
    n = v_n.shape[0]
    h = cumulative_simpson(-v_n[:, 2].copy(), dx, h0)
    lat = np.full(n, lat0)
    y = np.empty(n)
    for _ in range(3):
        for i in range(n):
            r_n, _r_e = radii_h(lat[i], h[i])
            y[i] = v_n[i, 0] / r_n
        lat = cumulative_simpson(y, dx, lat0)
    for i in range(n):
        _r_n, r_e = radii_h(lat[i], h[i])
        y[i] = v_n[i, 1] / (r_e * np.cos(lat[i]))
    lon = cumulative_simpson(y, dx, lon0)
    return lat, lon, h


@njit(cache=True)
def geodetic_to_ned(lat, lon, h, lat0, lon0, h0):
    """NED ``(n, 3)`` (m) in the tangent plane at ``(lat0, lon0, h0)`` of geodetic points."""
    n = lat.shape[0]
    out = np.empty((n, 3))
    s0, c0 = np.sin(lat0), np.cos(lat0)
    so, co = np.sin(lon0), np.cos(lon0)
    r0 = _A / np.sqrt(1.0 - _E2 * s0 * s0)
    x0, y0, z0 = (r0 + h0) * c0 * co, (r0 + h0) * c0 * so, (r0 * (1.0 - _E2) + h0) * s0
    for i in range(n):
        sl, cl = np.sin(lat[i]), np.cos(lat[i])
        r = _A / np.sqrt(1.0 - _E2 * sl * sl)
        dx = (r + h[i]) * cl * np.cos(lon[i]) - x0
        dy = (r + h[i]) * cl * np.sin(lon[i]) - y0
        dz = (r * (1.0 - _E2) + h[i]) * sl - z0
        out[i, 0] = -s0 * co * dx - s0 * so * dy + c0 * dz
        out[i, 1] = -so * dx + co * dy
        out[i, 2] = -c0 * co * dx - c0 * so * dy - s0 * dz
    return out


@njit(cache=True)
def earth_terms(t, lat, h, v_n, a_n, q_nb, w_nb, dw_nb, flat, g_ref):
    """Specific force ``f_b`` and the inertial body rate ``omega_ib_b`` and derivative.

    On WGS84: ``f_n = a_n + (2 w_ie + w_en) x v_n - g_n``,
    ``omega_ib_b = omega_nb_b + C_bn w_in`` and
    ``domega_ib_b = domega_nb_b - omega_nb_b x C_bn w_in + C_bn dw_in/dt``, the last
    derivative by central differences (``numpy.gradient``'s rule).  Flat:
    ``f_n = a_n - (0, 0, g_ref)``.
    """
    n = t.shape[0]
    f_b, w_ib, dw_ib = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    w_in = np.zeros((n, 3))
    f_n = np.empty(3)
    for i in range(n):
        if flat:
            f_n[0], f_n[1], f_n[2] = a_n[i, 0], a_n[i, 1], a_n[i, 2] - g_ref
        else:
            sl, cl = np.sin(lat[i]), np.cos(lat[i])
            s2 = sl * sl
            iw = 1.0 / np.sqrt(1.0 - _E2 * s2)
            r_n, r_e = _A * (1.0 - _E2) * iw * iw * iw + h[i], _A * iw + h[i]
            vn, ve, vd = v_n[i, 0], v_n[i, 1], v_n[i, 2]
            ien, ied = _OM * cl, -_OM * sl
            enn, ene, ened = ve / r_e, -vn / r_n, -ve * sl / cl / r_e
            w_in[i, 0], w_in[i, 1], w_in[i, 2] = ien + enn, ene, ied + ened
            an, ae, ad = 2 * ien + enn, ene, 2 * ied + ened
            f_n[0] = a_n[i, 0] + (ae * vd - ad * ve)
            f_n[1] = a_n[i, 1] + (ad * vn - an * vd)
            f_n[2] = a_n[i, 2] + (an * ve - ae * vn) - gravity_s2(s2, iw, h[i])
        q = q_nb[i]
        f_b[i, 0], f_b[i, 1], f_b[i, 2] = _rotate_T(q[0], q[1], q[2], q[3],
                                                    f_n[0], f_n[1], f_n[2])
    for i in range(n):
        q = q_nb[i]
        if flat:
            for m in range(3):
                w_ib[i, m], dw_ib[i, m] = w_nb[i, m], dw_nb[i, m]
            continue
        lo, hi = max(i - 1, 0), min(i + 1, n - 1)
        dt = t[hi] - t[lo]
        wi = _rotate_T(q[0], q[1], q[2], q[3], w_in[i, 0], w_in[i, 1], w_in[i, 2])
        dwi = _rotate_T(q[0], q[1], q[2], q[3], (w_in[hi, 0] - w_in[lo, 0]) / dt,
                        (w_in[hi, 1] - w_in[lo, 1]) / dt, (w_in[hi, 2] - w_in[lo, 2]) / dt)
        wx, wy, wz = w_nb[i, 0], w_nb[i, 1], w_nb[i, 2]
        w_ib[i, 0], w_ib[i, 1], w_ib[i, 2] = wx + wi[0], wy + wi[1], wz + wi[2]
        dw_ib[i, 0] = dw_nb[i, 0] - (wy * wi[2] - wz * wi[1]) + dwi[0]
        dw_ib[i, 1] = dw_nb[i, 1] - (wz * wi[0] - wx * wi[2]) + dwi[1]
        dw_ib[i, 2] = dw_nb[i, 2] - (wx * wi[1] - wy * wi[0]) + dwi[2]
    return f_b, w_ib, dw_ib


@njit(cache=True)
def inverse_dynamics(f_b, w, dw, mass, inertia):
    """Body force ``F_b = m f_b`` (N) and moment ``M_b = I dw + w x (I w)`` (N m)."""
    n = f_b.shape[0]
    F, M = np.empty((n, 3)), np.empty((n, 3))
    ix, iy, iz = inertia[0], inertia[1], inertia[2]
    for i in range(n):
        wx, wy, wz = w[i, 0], w[i, 1], w[i, 2]
        for m in range(3):
            F[i, m] = mass * f_b[i, m]
        M[i, 0] = ix * dw[i, 0] + (wy * iz * wz - wz * iy * wy)
        M[i, 1] = iy * dw[i, 1] + (wz * ix * wx - wx * iz * wz)
        M[i, 2] = iz * dw[i, 2] + (wx * iy * wy - wy * ix * wx)
    return F, M

