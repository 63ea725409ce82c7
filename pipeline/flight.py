"""6DoF rigid-body flight: integrates the body forces and moments into the truth table.

States: position (geodetic lat, lon, h on ``earth = "wgs84"``; NED on ``"flat"``), NED
velocity ``v_n``, attitude ``q_nb`` ``[x, y, z, w]`` and the inertial body rate
``omega_ib_b``.  Equations:

* translation (local-level NED, rotating Earth):
  ``v_dot = C_nb F_b / m + g_n - (2 omega_ie_n + omega_en_n) x v_n``;
  on a flat Earth ``v_dot = C_nb F_b / m + g_ref`` and ``p_dot = v_n``;
* rotation (Euler's equations): ``I omega_dot = M_b - omega x (I omega)``;
* attitude: ``q_dot = 1/2 q (x) [omega_nb_b, 0]`` with
  ``omega_nb_b = omega_ib_b - C_bn (omega_ie_n + omega_en_n)``.

Classic RK4 with the forces at the step ends and the midpoint (the midpoint forces are
interpolated to 4th order from the output samples), compiled with numba because it is
inherently sequential.
"""

import numpy as np
from numba import njit

from uavfusion.filters.ins import gravity
from uavfusion.frames import earth as E
from uavfusion.frames.attitude import quat_to_euler
from uavfusion.pipeline.trajectory import compile_phases, profile

TRUTH_COLUMNS = ["t", "pos_n", "pos_e", "pos_d", "vel_n", "vel_e", "vel_d",
                 "q_x", "q_y", "q_z", "q_w", "roll", "pitch", "yaw",
                 "acc_x", "acc_y", "acc_z", "gyr_x", "gyr_y", "gyr_z", "lat", "lon", "alt"]
FORCE_COLUMNS = ["t", "F_x", "F_y", "F_z", "M_x", "M_y", "M_z"]

_A, _E2, _OM = E.A, E.E2, E.OMEGA_IE


@njit(cache=True)
def _rhs(x, F, M, mass, inertia, flat, g_ref, dx):
    qx, qy, qz, qw = x[6], x[7], x[8], x[9]
    # C_nb from the unit quaternion
    c00 = 1 - 2 * (qy * qy + qz * qz)
    c01 = 2 * (qx * qy - qz * qw)
    c02 = 2 * (qx * qz + qy * qw)
    c10 = 2 * (qx * qy + qz * qw)
    c11 = 1 - 2 * (qx * qx + qz * qz)
    c12 = 2 * (qy * qz - qx * qw)
    c20 = 2 * (qx * qz - qy * qw)
    c21 = 2 * (qy * qz + qx * qw)
    c22 = 1 - 2 * (qx * qx + qy * qy)
    fx, fy, fz = F[0] / mass, F[1] / mass, F[2] / mass
    fn = c00 * fx + c01 * fy + c02 * fz
    fe = c10 * fx + c11 * fy + c12 * fz
    fd = c20 * fx + c21 * fy + c22 * fz
    vn, ve, vd = x[3], x[4], x[5]
    wx, wy, wz = x[10], x[11], x[12]
    if flat:
        dx[0], dx[1], dx[2] = vn, ve, vd
        dx[3], dx[4], dx[5] = fn, fe, fd + g_ref
        ox, oy, oz = wx, wy, wz
    else:
        lat, h = x[0], x[2]
        sl, cl = np.sin(lat), np.cos(lat)
        w = np.sqrt(1.0 - _E2 * sl * sl)
        rn = _A * (1.0 - _E2) / w**3 + h
        re = _A / w + h
        ien, ied = _OM * cl, -_OM * sl
        enn, ene, ened = ve / re, -vn / rn, -ve * sl / cl / re
        # Coriolis + centripetal of the frame: (2 w_ie + w_en) x v
        an, ae, ad = 2 * ien + enn, ene, 2 * ied + ened
        dx[0] = vn / rn
        dx[1] = ve / (re * cl)
        dx[2] = -vd
        dx[3] = fn - (ae * vd - ad * ve)
        dx[4] = fe - (ad * vn - an * vd)
        dx[5] = fd - (an * ve - ae * vn) + gravity(lat, h)
        inn, ine, ind = ien + enn, ene, ied + ened
        ox = wx - (c00 * inn + c10 * ine + c20 * ind)
        oy = wy - (c01 * inn + c11 * ine + c21 * ind)
        oz = wz - (c02 * inn + c12 * ine + c22 * ind)
    dx[6] = 0.5 * (qw * ox + qy * oz - qz * oy)
    dx[7] = 0.5 * (qw * oy + qz * ox - qx * oz)
    dx[8] = 0.5 * (qw * oz + qx * oy - qy * ox)
    dx[9] = -0.5 * (qx * ox + qy * oy + qz * oz)
    ix, iy, iz = inertia[0], inertia[1], inertia[2]
    dx[10] = (M[0] - (wy * iz * wz - wz * iy * wy)) / ix
    dx[11] = (M[1] - (wz * ix * wx - wx * iz * wz)) / iy
    dx[12] = (M[2] - (wx * iy * wy - wy * ix * wx)) / iz


@njit(cache=True)
def integrate_rk4(x0, F2, M2, dt, mass, inertia, flat, g_ref):
    """RK4 over ``(len(F2) - 1) // 2`` steps; F2/M2 hold forces at every half step.

    Returns the states ``(n, 13)`` at the full steps, the first row being ``x0``.
    """
    n = (F2.shape[0] - 1) // 2 + 1
    out = np.empty((n, 13))
    out[0] = x0
    x = x0.copy()
    xt = np.empty(13)
    k1, k2, k3, k4 = np.empty(13), np.empty(13), np.empty(13), np.empty(13)
    h2, h6 = 0.5 * dt, dt / 6.0
    for i in range(n - 1):
        j = 2 * i
        _rhs(x, F2[j], M2[j], mass, inertia, flat, g_ref, k1)
        for m in range(13):
            xt[m] = x[m] + h2 * k1[m]
        _rhs(xt, F2[j + 1], M2[j + 1], mass, inertia, flat, g_ref, k2)
        for m in range(13):
            xt[m] = x[m] + h2 * k2[m]
        _rhs(xt, F2[j + 1], M2[j + 1], mass, inertia, flat, g_ref, k3)
        for m in range(13):
            xt[m] = x[m] + dt * k3[m]
        _rhs(xt, F2[j + 2], M2[j + 2], mass, inertia, flat, g_ref, k4)
        for m in range(13):
            x[m] += h6 * (k1[m] + 2.0 * k2[m] + 2.0 * k3[m] + k4[m])
        qn = np.sqrt(x[6] ** 2 + x[7] ** 2 + x[8] ** 2 + x[9] ** 2)
        for m in range(6, 10):
            x[m] /= qn
        out[i + 1] = x
    return out


def output_times(spec):
    """The truth sample times (s): every ``1/rate_hz`` from 0 to the end of the flight."""
    phases, _ = compile_phases(spec)
    end = phases[-1].t0 + phases[-1].T
    n = int(np.floor(end * spec.rate_hz + 1e-9)) + 1
    return np.arange(n) / spec.rate_hz


def simulate(spec):
    """Run the spec: inverse dynamics on a half-step grid, then forward 6DoF integration.

    Returns
    -------
    truth : dict of ndarray (n,)
        The columns of :data:`TRUTH_COLUMNS` (``lat, lon`` in degrees).
    forces : dict of ndarray (n,)
        :data:`FORCE_COLUMNS`, the body forces (N) and moments (N m) at the output times.
    prof : dict
        The kinematic profile at the output times (:func:`trajectory.profile`).
    """
    phases, g_ref = compile_phases(spec)
    t_out = output_times(spec)
    dt = 1.0 / spec.rate_hz
    prof = profile(spec, t_out, phases, g_ref)
    # RK4 needs the forces at the half steps too: 4-point (4th-order) interpolation of the
    # smooth (C2) force and moment series, a third of the cost of evaluating the profile
    # on a grid twice as fine, at the same accuracy
    F2 = _with_midpoints(prof["F_b"])
    M2 = _with_midpoints(prof["M_b"])
    prof2 = {"lat": prof["lat"], "lon": prof["lon"], "h": prof["h"], "v_n": prof["v_n"],
             "q_nb": prof["q_nb"], "omega_ib_b": prof["omega_ib_b"], "F_b": F2, "M_b": M2}
    flat = spec.earth == "flat"
    x0 = np.empty(13)
    if flat:
        x0[0:3] = 0.0
    else:
        x0[0:3] = prof2["lat"][0], prof2["lon"][0], prof2["h"][0]
    x0[3:6] = prof2["v_n"][0]
    x0[6:10] = prof2["q_nb"][0]
    x0[10:13] = prof2["omega_ib_b"][0]
    inertia = np.asarray(spec.vehicle.inertia_kgm2, float)
    X = integrate_rk4(x0, F2, M2, dt, float(spec.vehicle.mass_kg), inertia, flat,
                      float(g_ref))
    st = spec.start
    lat0, lon0, h0 = np.radians(st.lat_deg), np.radians(st.lon_deg), st.alt_m
    if flat:
        pos_n = X[:, 0:3]
        lat, lon, h = E.ned_to_geodetic(pos_n, lat0, lon0, h0)
    else:
        lat, lon, h = X[:, 0], X[:, 1], X[:, 2]
        pos_n = E.geodetic_to_ned(lat, lon, h, lat0, lon0, h0)
    q = X[:, 6:10]
    q = q * np.where(q[:, 3:4] < 0, -1.0, 1.0)  # one hemisphere, w >= 0
    rpy = quat_to_euler(q)
    F_b, M_b = prof["F_b"], prof["M_b"]
    f_b = F_b / spec.vehicle.mass_kg
    cols = [t_out, *pos_n.T, *X[:, 3:6].T, *q.T, *rpy.T, *f_b.T, *X[:, 10:13].T,
            np.degrees(lat), np.degrees(lon), h]
    truth = dict(zip(TRUTH_COLUMNS, cols, strict=True))
    forces = dict(zip(FORCE_COLUMNS, [t_out, *F_b.T, *M_b.T], strict=True))
    return truth, forces, prof


def _with_midpoints(y):
    """``y`` (n, 3) sampled every dt, with its values at the half steps inserted (2n-1, 3):
    ``(-y[k-1] + 9 y[k] + 9 y[k+1] - y[k+2]) / 16`` inside, one-sided cubic at the ends."""
    n = len(y)
    out = np.empty((2 * n - 1, y.shape[1]))
    out[0::2] = y
    if n < 4:
        out[1::2] = 0.5 * (y[:-1] + y[1:])
        return out
    mid = np.empty((n - 1, y.shape[1]))
    mid[1:-1] = (-y[:-3] + 9.0 * y[1:-2] + 9.0 * y[2:-1] - y[3:]) / 16.0
    mid[0] = (5.0 * y[0] + 15.0 * y[1] - 5.0 * y[2] + y[3]) / 16.0
    mid[-1] = (5.0 * y[-1] + 15.0 * y[-2] - 5.0 * y[-3] + y[-4]) / 16.0
    out[1::2] = mid
    return out
