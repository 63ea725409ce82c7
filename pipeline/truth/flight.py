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

JSBSim specs (``dynamics = "jsbsim"``) are flown by :mod:`~uavfusion.pipeline.truth.jsbsim`
instead.  Multirotor specs take their profile from
:mod:`~uavfusion.pipeline.truth.multirotor`, fixed wings from
:mod:`~uavfusion.pipeline.truth.trajectory`; both then run the same integration into the same
table.  The wind (:mod:`~uavfusion.pipeline.truth.wind`) and the air-relative
velocity ``v_n - wind_n`` are columns of it (zeros and ``v_n`` in still air).
"""

import numpy as np

from uavfusion.datasets.schema import FORCES, TRUTH, WIND
from uavfusion.filters.ins import gravity_s2
from uavfusion.frames import earth as E
from uavfusion.frames.attitude import quat_to_euler_fast
from uavfusion.frames.jit import njit
from uavfusion.pipeline.truth import multirotor
from uavfusion.pipeline.truth import trajectory as fixed_wing
from uavfusion.pipeline.truth.kinematics import geodetic_to_ned
from uavfusion.pipeline.truth.wind import wind_field

TRUTH_COLUMNS = [*TRUTH, *WIND]
FORCE_COLUMNS = FORCES

_A, _E2, _OM = E.A, E.E2, E.OMEGA_IE


@njit(cache=True)
def _rhs(x, Fx, Fy, Fz, Mx, My, Mz, im, inertia, flat, g_ref, dx):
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
    fx, fy, fz = Fx * im, Fy * im, Fz * im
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
        s2 = sl * sl
        iw = 1.0 / np.sqrt(1.0 - _E2 * s2)
        irn = 1.0 / (_A * (1.0 - _E2) * iw * iw * iw + h)
        ire = 1.0 / (_A * iw + h)
        ien, ied = _OM * cl, -_OM * sl
        enn, ene, ened = ve * ire, -vn * irn, -ve * sl / cl * ire
        # Coriolis + centripetal of the frame: (2 w_ie + w_en) x v
        an, ae, ad = 2 * ien + enn, ene, 2 * ied + ened
        g = gravity_s2(s2, iw, h)  # the sine and the root shared with the radii
        dx[0] = vn * irn
        dx[1] = ve * ire / cl
        dx[2] = -vd
        dx[3] = fn - (ae * vd - ad * ve)
        dx[4] = fe - (ad * vn - an * vd)
        dx[5] = fd - (an * ve - ae * vn) + g
        inn, ine, ind = ien + enn, ene, ied + ened
        ox = wx - (c00 * inn + c10 * ine + c20 * ind)
        oy = wy - (c01 * inn + c11 * ine + c21 * ind)
        oz = wz - (c02 * inn + c12 * ine + c22 * ind)
    dx[6] = 0.5 * (qw * ox + qy * oz - qz * oy)
    dx[7] = 0.5 * (qw * oy + qz * ox - qx * oz)
    dx[8] = 0.5 * (qw * oz + qx * oy - qy * ox)
    dx[9] = -0.5 * (qx * ox + qy * oy + qz * oz)
    ix, iy, iz = inertia[0], inertia[1], inertia[2]
    dx[10] = (Mx - (wy * iz * wz - wz * iy * wy)) / ix
    dx[11] = (My - (wz * ix * wx - wx * iz * wz)) / iy
    dx[12] = (Mz - (wx * iy * wy - wy * ix * wx)) / iz


@njit(cache=True)
def _midpoint(y, i, m):
    """``y[:, m]`` (n, 3) at ``t_i + dt/2`` by 4-point (cubic) interpolation of the samples:
    ``(-y[i-1] + 9 y[i] + 9 y[i+1] - y[i+2]) / 16`` inside, one-sided cubics at the ends."""
    n = y.shape[0]
    if 0 < i < n - 2:
        return (9.0 * (y[i, m] + y[i + 1, m]) - y[i - 1, m] - y[i + 2, m]) * 0.0625
    if n < 4:
        return 0.5 * (y[i, m] + y[i + 1, m])
    if i == 0:
        return (5.0 * y[0, m] + 15.0 * y[1, m] - 5.0 * y[2, m] + y[3, m]) * 0.0625
    return (5.0 * y[n - 1, m] + 15.0 * y[n - 2, m] - 5.0 * y[n - 3, m] + y[n - 4, m]) * 0.0625


@njit(cache=True)
def with_midpoints(y):
    """``y`` (n, 3) sampled every dt, with :func:`_midpoint` values inserted (2n-1, 3)."""
    n = y.shape[0]
    out = np.empty((2 * n - 1, y.shape[1]))
    for i in range(n):
        for m in range(y.shape[1]):
            out[2 * i, m] = y[i, m]
            if i < n - 1:
                out[2 * i + 1, m] = _midpoint(y, i, m)
    return out


@njit(cache=True)
def integrate_rk4(x0, F, M, dt, mass, inertia, flat, g_ref):
    """RK4 over ``len(F) - 1`` steps of ``dt``; ``F``, ``M`` (n, 3) at the step ends.

    The midpoint forces come from :func:`_midpoint`: 4th-order, like RK4 itself, for the
    smooth (C2) force and moment series, at a third of the cost of evaluating the profile
    on a grid twice as fine.  Returns the states ``(n, 13)``, the first row being ``x0``.
    """
    n = F.shape[0]
    out = np.empty((n, 13))
    x = x0.copy()
    out[0] = x
    xt = np.empty(13)
    k1, k2, k3, k4 = np.empty(13), np.empty(13), np.empty(13), np.empty(13)
    h2, h6, im = 0.5 * dt, dt / 6.0, 1.0 / mass
    for i in range(n - 1):
        Fx, Fy, Fz = _midpoint(F, i, 0), _midpoint(F, i, 1), _midpoint(F, i, 2)
        Mx, My, Mz = _midpoint(M, i, 0), _midpoint(M, i, 1), _midpoint(M, i, 2)
        _rhs(x, F[i, 0], F[i, 1], F[i, 2], M[i, 0], M[i, 1], M[i, 2], im, inertia, flat,
             g_ref, k1)
        for m in range(13):
            xt[m] = x[m] + h2 * k1[m]
        _rhs(xt, Fx, Fy, Fz, Mx, My, Mz, im, inertia, flat, g_ref, k2)
        for m in range(13):
            xt[m] = x[m] + h2 * k2[m]
        _rhs(xt, Fx, Fy, Fz, Mx, My, Mz, im, inertia, flat, g_ref, k3)
        for m in range(13):
            xt[m] = x[m] + dt * k3[m]
        j = i + 1
        _rhs(xt, F[j, 0], F[j, 1], F[j, 2], M[j, 0], M[j, 1], M[j, 2], im, inertia, flat,
             g_ref, k4)
        for m in range(13):
            x[m] += h6 * (k1[m] + 2.0 * k2[m] + 2.0 * k3[m] + k4[m])
        qn = 1.0 / np.sqrt(x[6] ** 2 + x[7] ** 2 + x[8] ** 2 + x[9] ** 2)
        for m in range(6, 10):
            x[m] *= qn
        for m in range(13):
            out[j, m] = x[m]
    return out


def compile_phases(spec):
    """The spec's phases and reference gravity, by vehicle type."""
    return (multirotor if spec.multirotor else fixed_wing).compile_phases(spec)


def profile(spec, t, phases=None, g_ref=None):
    """The kinematic profile and inverse dynamics on ``t``, by vehicle type."""
    return (multirotor if spec.multirotor else fixed_wing).profile(spec, t, phases, g_ref)


def output_times(spec, phases=None):
    """The truth sample times (s): every ``1/rate_hz`` from 0 to the end of the flight."""
    if phases is None:
        phases, _ = compile_phases(spec)
    end = phases[-1].t0 + phases[-1].T
    n = int(np.floor(end * spec.rate_hz + 1e-9)) + 1
    return np.arange(n) / spec.rate_hz


def simulate(spec):
    """Run the spec: the profile and inverse dynamics at the output times, then the forward
    6DoF integration of the forces and moments.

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
    t_out = output_times(spec, phases)
    if spec.vehicle.dynamics == "jsbsim":
        from uavfusion.pipeline.truth import jsbsim

        return jsbsim.simulate(spec, t_out, TRUTH_COLUMNS)
    dt = 1.0 / spec.rate_hz
    prof = profile(spec, t_out, phases, g_ref)
    flat = spec.earth == "flat"
    x0 = np.empty(13)
    x0[0:3] = 0.0 if flat else (prof["lat"][0], prof["lon"][0], prof["h"][0])
    x0[3:6] = prof["v_n"][0]
    x0[6:10] = prof["q_nb"][0]
    x0[10:13] = prof["omega_ib_b"][0]
    inertia = np.asarray(spec.vehicle.inertia_kgm2, float)
    X = integrate_rk4(x0, prof["F_b"], prof["M_b"], dt, float(spec.vehicle.mass_kg),
                      inertia, flat, float(g_ref))
    st = spec.start
    lat0, lon0, h0 = np.radians(st.lat_deg), np.radians(st.lon_deg), st.alt_m
    if flat:
        pos_n = X[:, 0:3]
        lat, lon, h = E.ned_to_geodetic(pos_n, lat0, lon0, h0)
    else:
        lat, lon, h = X[:, 0], X[:, 1], X[:, 2]
        pos_n = geodetic_to_ned(lat, lon, h, lat0, lon0, h0)
    q = X[:, 6:10]
    q = q * np.where(q[:, 3:4] < 0, -1.0, 1.0)  # one hemisphere, w >= 0
    rpy = quat_to_euler_fast(q)
    F_b, M_b = prof["F_b"], prof["M_b"]
    f_b = F_b / spec.vehicle.mass_kg
    h_wind = spec.start.alt_m - pos_n[:, 2] if flat else h  # flat: the tangent plane's
    wind_n = wind_field(spec, t_out, h_wind, rpy[:, 2], X[:, 3:6])
    cols = [t_out, *pos_n.T, *X[:, 3:6].T, *q.T, *rpy.T, *f_b.T, *X[:, 10:13].T,
            np.degrees(lat), np.degrees(lon), h, *wind_n.T, *(X[:, 3:6] - wind_n).T]
    truth = dict(zip(TRUTH_COLUMNS, cols, strict=True))
    forces = dict(zip(FORCE_COLUMNS, [t_out, *F_b.T, *M_b.T], strict=True))
    return truth, forces, prof

