"""Error-state EKF for loosely coupled GPS/INS in local-level NED.

Plain numpy compiled with numba rather than filterpy's ``ExtendedKalmanFilter``: the INS
nominal state (quaternion, lat/lon/h) is not a vector filterpy can add a correction to, the
error state has to be reset after every update, and the structured kernels below use the
sparsity of F and H (a step costs a third of a bare filterpy EKF loop of 38 states with
its dense products; ``bench/fusion.py`` measures both).  The equations follow filterpy's
names (x, P, F, Q, H, R, K, y, S).

Error state (38), every entry "estimate minus truth":

====  ===========  =================================================
idx   name         model
====  ===========  =================================================
0-2   dp           NED position error (m); dp' = dv
3-5   dv           velocity error;
                   dv' = -f_n x dtheta - C_nb (dba + dMa f) - (2w_ie + w_en) x dv
6-8   dtheta       attitude error in n (C_est = (I + [dtheta x]) C_true);
                   dtheta' = -w_in x dtheta - C_nb (dbg + dM w)
9-11  ba           accelerometer bias, random walk
12-14 bg           gyro bias, random walk
15-23 M            gyro scale factors (diagonal) and misalignment (off-diagonal), row
                   major: w_meas = (I + M) w + bg; random constants
24-32 Ma           accelerometer scale factors and misalignment, as M for the gyro
33    bb           baro bias, random walk
34-36 ge           GPS position error, first-order Gauss-Markov
37    mb           magnetometer heading bias, a random walk in the heading: it gains
                   ``mag_heading_bias_per_rad`` of variance per radian turned (the
                   iron's heading error follows the heading)
====  ===========  =================================================

Updates: GPS position + velocity (6), baro altitude (1), magnetometer heading (1), each at
its time of validity, from the shared models of :mod:`uavfusion.filters.gpsins`; without
GPS, the accelerometer as gravity (2).  Joseph form, chi-square gate on the NIS, error
reset into the nominal after each update.  A run is cut into segments at IMU gaps and
clipped samples (:func:`run_segments`); a filter locked out by its gate resets to GPS.
The step loop :func:`ekf_run` is the shared fusion loop (:mod:`uavfusion.filters.loop`)
with these steps inlined and compiled; :mod:`uavfusion.filters.ekf_loop` runs the same
steps on the Python loop (tested equal).
"""

from dataclasses import dataclass

import numpy as np

from uavfusion.filters import lockout
from uavfusion.filters.aiding import REGISTRY as AIDS
from uavfusion.filters.aiding import innovation_columns
from uavfusion.filters.alignment import initial_state, leveling_jacobian
from uavfusion.filters.base import (
    AIDING,
    FilterConfig,
    Output,
    aiding_gates,
    chi2_gate,
    nearest_grid_steps,
    register,
)
from uavfusion.filters.gpsins import (  # noqa: F401  (the index space, re-exported)
    IA,
    IBA,
    IBB,
    IBG,
    IGE,
    IMB,
    IP,
    ISA,
    ISG,
    IV,
    NIMU,
    NS,
    NX,
    XBA,
    XBB,
    XBG,
    XGE,
    XM,
    XMA,
    XMB,
    baro_height,
    ellipsoid_height,
    field_angles,
    gps_fix,
    level_from_gravity,
    level_variance,
    mag_heading,
)
from uavfusion.filters.ins import (  # noqa: F401  (cholesky re-exported)
    WS,
    cholesky,
    gravity,
    ins_step,
    nav_rates,
    quat_to_dcm,
    radii_h,
    rotvec_mul_quat,
)
from uavfusion.filters.model import noise_sigmas, sampling_variance
from uavfusion.filters.segments import imu_segments, window
from uavfusion.frames import UavfusionError
from uavfusion.frames import earth as E
from uavfusion.frames.config import non_negative, positive, require
from uavfusion.frames.jit import njit

# the error-state (NS) and nominal (NX) index space is the GPS/INS model's (one place):
# nominal pos 0-2, vel 3-5, q 6-9, ba 10-12, bg 13-15, M 16-24, Ma 25-33, bb 34, ge 35-37,
# mb 38
# parameter vector layout
(Q_G, Q_A, Q_BG, Q_BA, R_GWH, R_GWV, GM_H, GM_V, TAU_G, R_GV, R_B, Q_BB, R_M, Q_MB,
 N_PAR) = range(15)



@njit(cache=True)
def correct_nominal(x, dx, flat):
    """Fold the estimated error dx into the nominal x (estimate minus truth: subtract)."""
    if flat:
        x[0] -= dx[0]
        x[1] -= dx[1]
        x[2] -= dx[2]
    else:
        lat = x[0]
        rn, re = radii_h(lat, x[2])
        x[0] -= dx[0] / rn
        x[1] -= dx[1] / (re * np.cos(lat))
        x[2] += dx[2]
    for i in range(3):
        x[3 + i] -= dx[3 + i]
    q = np.empty(4)
    rotvec_mul_quat(-dx[6], -dx[7], -dx[8], x[6:10], q)
    n = np.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
    for i in range(4):
        x[6 + i] = q[i] / n
    for i in range(NIMU):
        x[XBA + i] -= dx[IBA + i]
    x[XBB] -= dx[IBB]
    for i in range(3):
        x[XGE + i] -= dx[IGE + i]
    x[XMB] -= dx[IMB]


@njit(cache=True)
def correction_rotation(dth):
    """``exp(-[dth x])`` (3, 3): the rotation :func:`correct_nominal` turns the nominal attitude by
    for the attitude error ``dth`` (3,) (Rodrigues)."""
    a = np.sqrt(dth[0] ** 2 + dth[1] ** 2 + dth[2] ** 2)
    if a == 0.0:
        return np.eye(3)
    kx, ky, kz = -dth[0] / a, -dth[1] / a, -dth[2] / a
    c, s = np.cos(a), np.sin(a)
    v = 1.0 - c
    return np.array([[c + kx * kx * v, kx * ky * v - kz * s, kx * kz * v + ky * s],
                     [ky * kx * v + kz * s, c + ky * ky * v, ky * kz * v - kx * s],
                     [kz * kx * v - ky * s, kz * ky * v + kx * s, c + kz * kz * v]])

@njit(cache=True)
def attitude_turn(dth):
    """``T`` (3, 3): the turn :func:`rotate_attitude_cov` gives P's attitude rows for the
    attitude correction ``dth`` (3,), the nominal's own, ``exp(-[dth x])``; the one place
    it is defined (the RTS smoother undoes it with ``T^T``)."""
    return correction_rotation(dth)


@njit(cache=True)
def turn_attitude_rows(P, T):
    """``P <- G P G^T`` in place, G the identity but ``T`` (3, 3) on the attitude block."""
    r = np.empty(3)
    for j in range(P.shape[0]):
        if IA <= j < IA + 3:
            continue
        for i in range(3):
            r[i] = T[i, 0] * P[IA, j] + T[i, 1] * P[IA + 1, j] + T[i, 2] * P[IA + 2, j]
        for i in range(3):
            P[IA + i, j] = P[j, IA + i] = r[i]
    # the block T P_aa T^T (written out: a 3 x 3 product through BLAS costs more than it)
    TP = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            TP[i, j] = T[i, 0] * P[IA, IA + j] + T[i, 1] * P[IA + 1, IA + j] \
                + T[i, 2] * P[IA + 2, IA + j]
    B = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            B[i, j] = TP[i, 0] * T[j, 0] + TP[i, 1] * T[j, 1] + TP[i, 2] * T[j, 2]
    for i in range(3):
        for j in range(3):
            P[IA + i, IA + j] = 0.5 * (B[i, j] + B[j, i])


@njit(cache=True)
def rotate_attitude_cov(P, dth):
    """Carry P's attitude rows and columns through the nominal's correction by ``dth`` (3,),
    ``C_new = exp(-[dth x]) C_old``: ``P <- G P G^T``, G the identity but
    ``T = exp(-[dth x])`` (:func:`attitude_turn`) on the attitude block.

    This is more than the reset Jacobian of the error state (``I - [dth x] / 2`` to first
    order, Sola 2017, sec. 7.2; exact: the right Jacobian of SO(3) at ``dth``): it is the
    reset plus a re-linearization of the attitude error the body-frame states explain.
    The navigation-frame attitude error of a body-frame error source is
    ``theta_n = C theta_b``: a rotation of the whole IMU (antisymmetric gyro and
    accelerometer misalignment with the attitude) and, in unaccelerated flight, the tilt
    against the accelerometer bias are directions no GPS fix sees, written in P through the
    estimated ``C``.  A correction that turns the nominal leaves them at the old ``C``
    (turned by half with the reset alone), where F and H see them: each correction (the
    heading's, by degrees in the first turn) gains information on a direction that has
    none.  The full turn writes them at the new ``C`` exactly; it equals the split
    congruence that turns only the body-explained part fully and the rest by the reset
    (``[[J, (T - J) A], [0, I]]``, ``A = P_ab P_bb^-1``) to within 0.1 of the attitude
    NEES on the flights measured, where the attitude covariance is almost all
    body-explained; attitude error the body states do not explain is over-turned by
    ``dth / 2``, a second-order amount.  A congruence keeps P symmetric positive
    definite, and the Joseph update before it stays exact for the gain applied.

    The filters do not turn P after the magnetometer's heading update (fused with the
    tilt considered): on the PX4 SITL log any turn after it, full, half or split, made
    the filter overconfident (NEES 6.4 without, 10.7 full, 21 half, 11.3 split; dof 9)
    and it did nothing measurable on the synthetic copter mission; why is open."""
    if dth[0] == 0.0 and dth[1] == 0.0 and dth[2] == 0.0:
        return
    turn_attitude_rows(P, attitude_turn(dth))


@njit(cache=True)
def fill_qd_diag(dt, par, scale_q, qd):
    """Discrete process noise over dt, a diagonal (NS,): white IMU noise per sample, bias
    random walks, and the exact Gauss-Markov GPS error."""
    ea = np.exp(-dt / par[TAU_G])
    qd[:] = 0.0
    for i in range(3):
        qd[IV + i] = (par[Q_A] * dt) ** 2 * scale_q
        qd[IA + i] = (par[Q_G] * dt) ** 2 * scale_q
        qd[IBA + i] = par[Q_BA] * dt * scale_q
        qd[IBG + i] = par[Q_BG] * dt * scale_q
        g = par[GM_H] if i < 2 else par[GM_V]
        qd[IGE + i] = g * g * (1.0 - ea * ea)
    qd[IBB] = par[Q_BB] * dt * scale_q


@njit(cache=True)
def heading_rate(C, w_b):
    """The rate (rad/s) of the heading: the body rate ``w_b`` (3,) about the local
    vertical, through the attitude ``C`` (C_nb)."""
    return C[2, 0] * w_b[0] + C[2, 1] * w_b[1] + C[2, 2] * w_b[2]


@njit(cache=True)
def fill_qd(dt, par, scale_q, Qd):
    """:func:`fill_qd_diag` as a matrix Qd (NS, NS)."""
    qd = np.empty(NS)
    fill_qd_diag(dt, par, scale_q, qd)
    Qd[:, :] = 0.0
    for i in range(NS):
        Qd[i, i] = qd[i]


PWS = 34 + WS  #: workspace size of :func:`propagate`


@njit(cache=True)
def _correct_pair(x, at, bias_at, m0, m1, o0, o1):
    """``o = (I + M)^-1 (m - b)`` for two raw samples ``m0``, ``m1`` (3,) into ``o0``,
    ``o1``: M the 3x3 error matrix stored row major at ``x[at:at + 9]``, b the bias at
    ``x[bias_at:bias_at + 3]``; the inverse by the adjugate, formed once for both."""
    a, b, c = 1.0 + x[at], x[at + 1], x[at + 2]
    d, e, f = x[at + 3], 1.0 + x[at + 4], x[at + 5]
    g, h, k = x[at + 6], x[at + 7], 1.0 + x[at + 8]
    i0, i1, i2 = e * k - f * h, c * h - b * k, b * f - c * e
    i3, i4, i5 = f * g - d * k, a * k - c * g, c * d - a * f
    i6, i7, i8 = d * h - e * g, b * g - a * h, a * e - b * d
    r = 1.0 / (a * i0 + b * i3 + c * i6)
    u0, u1, u2 = m0[0] - x[bias_at], m0[1] - x[bias_at + 1], m0[2] - x[bias_at + 2]
    o0[0] = (i0 * u0 + i1 * u1 + i2 * u2) * r
    o0[1] = (i3 * u0 + i4 * u1 + i5 * u2) * r
    o0[2] = (i6 * u0 + i7 * u1 + i8 * u2) * r
    u0, u1, u2 = m1[0] - x[bias_at], m1[1] - x[bias_at + 1], m1[2] - x[bias_at + 2]
    o1[0] = (i0 * u0 + i1 * u1 + i2 * u2) * r
    o1[1] = (i3 * u0 + i4 * u1 + i5 * u2) * r
    o1[2] = (i6 * u0 + i7 * u1 + i8 * u2) * r


@njit(cache=True)
def imu_correct(x, fm, wm, f, w):
    """The specific force ``f`` and body rate ``w`` (3,) of the raw samples ``fm``, ``wm``
    (3,) under the nominal ``x``'s IMU errors: the exact inverse of the sensor model
    ``w_m = (I + M) w + b_g`` (and ``f_m`` alike), ``w = (I + M)^-1 (w_m - b_g)``.  The
    first-order ``(I - M)(f_m - b_a)`` would leave ``M^2 f``, which no state carries
    (docs/DESIGN.md, GPS outages and the IMU correction)."""
    _correct_pair(x, XM, XBG, wm, wm, w, w)
    _correct_pair(x, XMA, XBA, fm, fm, f, f)


@njit(cache=True)
def propagate(x, fm0, fm1, wm0, wm1, dt, flat, g_flat, par, ws=None):
    """Propagate the nominal x (39,) in place with raw IMU samples, correcting them with
    x's own biases and error matrices (:func:`imu_correct`); returns the corrected (f1, w1)
    for F.  ``ws``: an optional scratch array of :data:`PWS` floats."""
    if ws is None:
        ws = np.empty(PWS)
    f0, f1, w0, w1 = ws[12:15], ws[15:18], ws[18:21], ws[21:24]
    _correct_pair(x, XM, XBG, wm0, wm1, w0, w1)
    _correct_pair(x, XMA, XBA, fm0, fm1, f0, f1)
    xt = ws[24:34]
    ins_step(x[0:10], f0, f1, w0, w1, dt, flat, g_flat, xt, ws[34:])
    for i in range(10):  # loops, not slice assignments: numba's shape-error code
        x[i] = xt[i]  # for those costs seconds of compilation
    ea = np.exp(-dt / par[TAU_G])
    for i in range(3):
        x[XGE + i] *= ea  # the estimate of a Gauss-Markov error decays too
    return f1, w1


@njit(cache=True)
def _is_pd(P):
    return cholesky(P, np.zeros(P.shape))


ND = 9  #: error dynamics: only the rows of dp, dv and dtheta of F are not zero


@njit(cache=True)
def cov_workspace():
    """Scratch of :func:`propagate_cov`: each row's terms ``F[r, k] dt`` (ND, NS), their
    columns k (ND, NS) and counts (ND,)."""
    return np.empty((ND, NS)), np.empty((ND, NS), np.int64), np.empty(ND, np.int64)


@njit(cache=True)
def propagate_cov(P, F, dt, ea, qd, A, ws=None):
    """``P <- Phi P Phi^T + diag(qd)`` in place, ``Phi = I + F dt`` except for the
    GPS-error diagonal ``ea``, for this filter's F: zero outside its first :data:`ND` rows.

    The dense product costs 2 NS^3 = 110k multiply-adds a step; this one about 4k: below
    ND, the rows of Phi are the identity or (ge) a scale, and F's rows are sparse: only
    the entries :data:`F_NZ` lists are visited.

    Parameters
    ----------
    P : (NS, NS) symmetric covariance, updated in place.
    F : (ND, NS) the first rows of the continuous error dynamics.
    dt : step (s).  ea : exp(-dt / tau) of the GPS error.  qd : (NS,) process noise.
    A : (ND, NS) scratch.  ws : None, or the scratch :func:`cov_workspace` (saves its
    allocation).
    """
    n = P.shape[0]  # a run-time trip count: LLVM vectorizes it (a constant one it unrolls)
    # each row's nonzero ``F[r, k] dt`` (of the entries F_NZ lists, in its order) and k
    fs, ks, nq = cov_workspace() if ws is None else ws
    for r in range(ND):
        c = 0
        for q in range(F_NNZ[r]):
            k = F_NZ[r, q]
            f = F[r, k] * dt
            if f != 0.0:
                fs[r, c] = f
                ks[r, c] = k
                c += 1
        nq[r] = c
    # A = Phi[:ND] P: row r is P[r] plus f P[k] over the row's terms in order, four terms
    # a pass over the row (the same sums in the same order as one a pass)
    for r in range(ND):
        for j in range(n):
            A[r, j] = P[r, j]
        q = 0
        while q + 4 <= nq[r]:
            f0, f1, f2, f3 = fs[r, q], fs[r, q + 1], fs[r, q + 2], fs[r, q + 3]
            k0, k1, k2, k3 = ks[r, q], ks[r, q + 1], ks[r, q + 2], ks[r, q + 3]
            for j in range(n):
                A[r, j] = (((A[r, j] + f0 * P[k0, j]) + f1 * P[k1, j]) + f2 * P[k2, j]) \
                    + f3 * P[k3, j]
            q += 4
        while q < nq[r]:
            f0, k0 = fs[r, q], ks[r, q]
            for j in range(n):
                A[r, j] += f0 * P[k0, j]
            q += 1
    # the top-left block A Phi[:ND]^T, symmetric
    for i in range(ND):
        for c in range(i + 1):
            s = A[i, c]
            for q in range(nq[c]):
                s += fs[c, q] * A[i, ks[c, q]]
            P[i, c] = s
            P[c, i] = s
    # the blocks beside it: A Phi[ND:]^T = A (the ge columns scaled below)
    for i in range(ND):
        for c in range(ND, n):
            P[i, c] = A[i, c]
            P[c, i] = A[i, c]
    # the rest is P, but for the ge rows and columns
    for g in range(IGE, IGE + 3):
        for j in range(n):
            P[g, j] *= ea
        for j in range(n):
            P[j, g] *= ea
    for i in range(n):
        P[i, i] += qd[i]


@njit(cache=True, inline="always")
def fill_F(F, C, fn, f1, w1, w_ie, w_en):
    """The first :data:`ND` rows F (ND, NS) of the continuous error dynamics at the attitude
    C (C_nb), the corrected specific force ``f1`` (``fn = C f1``) and body rate ``w1``, and
    the Earth and transport rates ``w_ie``, ``w_en`` (3,) each; every entry that is not zero
    is set (the rest must be zero on entry)."""
    for i in range(3):
        F[IP + i, IV + i] = 1.0
    # dv' = -[f_n x] dtheta - C dba - [(2 w_ie + w_en) x] dv
    F[IV + 0, IA + 1] = fn[2]
    F[IV + 0, IA + 2] = -fn[1]
    F[IV + 1, IA + 0] = -fn[2]
    F[IV + 1, IA + 2] = fn[0]
    F[IV + 2, IA + 0] = fn[1]
    F[IV + 2, IA + 1] = -fn[0]
    cx = 2 * w_ie[0] + w_en[0]
    cy = 2 * w_ie[1] + w_en[1]
    cz = 2 * w_ie[2] + w_en[2]
    F[IV + 0, IV + 1] = cz
    F[IV + 0, IV + 2] = -cy
    F[IV + 1, IV + 0] = -cz
    F[IV + 1, IV + 2] = cx
    F[IV + 2, IV + 0] = cy
    F[IV + 2, IV + 1] = -cx
    ix = w_ie[0] + w_en[0]
    iy = w_ie[1] + w_en[1]
    iz = w_ie[2] + w_en[2]
    F[IA + 0, IA + 1] = iz
    F[IA + 0, IA + 2] = -iy
    F[IA + 1, IA + 0] = -iz
    F[IA + 1, IA + 2] = ix
    F[IA + 2, IA + 0] = iy
    F[IA + 2, IA + 1] = -ix
    for i in range(3):
        for j in range(3):
            F[IV + i, IBA + j] = -C[i, j]
            F[IA + i, IBG + j] = -C[i, j]
            # d(M w)_j / d M_jl = w_l
            for m in range(3):
                F[IA + i, ISG + 3 * j + m] = -C[i, j] * w1[m]
                F[IV + i, ISA + 3 * j + m] = -C[i, j] * f1[m]


def _f_pattern():
    """The columns (ND, NS) and count (ND,) of the entries of each row of F that
    :func:`fill_F` can set to anything but zero (every input one)."""
    F, ones = np.zeros((ND, NS)), np.ones(3)
    fill_F(F, np.ones((3, 3)), ones, ones, ones, ones, ones)
    nz, count = np.zeros((ND, NS), np.int64), np.zeros(ND, np.int64)
    for r in range(ND):
        cols = np.flatnonzero(F[r])
        nz[r, :len(cols)], count[r] = cols, len(cols)
    return nz, count


#: F's structure, for :func:`propagate_cov` (numba takes the arrays as constants)
F_NZ, F_NNZ = _f_pattern()


@njit(cache=True)
def _spd_inv(S, Si):
    """Inverse of a small symmetric positive definite S (m, m) into Si by Cholesky;
    returns False when S is not positive definite."""
    m = S.shape[0]
    L = np.zeros((m, m))
    if not cholesky(S, L):
        return False
    # Li = L^-1 (lower), then Si = Li^T Li
    Li = np.zeros((m, m))
    for j in range(m):
        Li[j, j] = 1.0 / L[j, j]
        for i in range(j + 1, m):
            s = 0.0
            for k in range(j, i):
                s -= L[i, k] * Li[k, j]
            Li[i, j] = s / L[i, i]
    for i in range(m):
        for j in range(i + 1):
            s = 0.0
            for k in range(i, m):
                s += Li[k, i] * Li[k, j]
            Si[i, j] = Si[j, i] = s
    return True


@njit(cache=True)
def _h_times(H, M, out):
    """``out <- H M^T`` (m, n) for a sparse H (m, NS) and M (n, NS), over H's entries that
    are not zero only, in column order."""
    m, n = H.shape[0], M.shape[0]
    for r in range(m):
        for i in range(n):
            out[r, i] = 0.0
        for k in range(NS):
            h = H[r, k]
            if h != 0.0:
                for i in range(n):
                    out[r, i] += M[i, k] * h


@njit(cache=True)
def update_workspace():
    """Scratch of :func:`_update` for up to 6 measurement rows: ``H P``, ``K^T``, ``D^T``
    (6, NS) each, ``B`` (NS, NS) and the state correction (NS,)."""
    return (np.empty((6, NS)), np.empty((6, NS)), np.empty((6, NS)), np.empty((NS, NS)),
            np.empty(NS))


@njit(cache=True)
def _update(x, P, y, H, R, gate, flat, consider_lo=0, consider_hi=0, srec=None, ws=None):
    """Kalman update with NIS gate, Joseph form; returns (nis, accepted).

    ``(I - K H) P (I - K H)^T + K R K^T`` is evaluated as ``B - D K^T`` with
    ``B = P - K (H P)`` and ``D = B H^T - K R``: the same products grouped for a sparse H
    (m, NS), about 1.5 m NS^2 multiply-adds instead of 4 NS^3, the last product over the
    lower triangle only (mirrored).  ``D`` is formed from the rounded ``B``, so that
    ``B``'s rounding along H is taken out again (the form multiplied out loses accuracy
    for a measurement far more precise than the prior: docs/DESIGN.md).  The gain and the
    m-row products are held transposed (``K^T``, ``H P``,
    ``(B H^T - K R)^T``: (m, NS) each), so the long loops run along rows.  The Joseph form
    holds for any gain, so the states ``consider_lo:consider_hi`` can be *considered*
    (Schmidt): their rows of K are zeroed, they are not corrected, and their covariance
    with the rest is still updated.  ``srec``: the smoother's records
    (:func:`smoother_records`), or None; ``ws``: None, or the scratch
    :func:`update_workspace` (saves its allocations)."""
    m, n = y.shape[0], P.shape[0]  # n: a run-time trip count, vectorized
    if ws is None:
        ws = update_workspace()
    HP, Kt, Dt, B, dx = ws[0][:m], ws[1][:m], ws[2][:m], ws[3], ws[4]
    _h_times(H, P, HP)  # H P^T = (P H^T)^T
    S = np.empty((m, m))
    for r in range(m):
        for c in range(m):
            s = R[r, c]
            for k in range(NS):
                h = H[r, k]
                if h != 0.0:
                    s += h * HP[c, k]
            S[r, c] = s
    Si = np.empty((m, m))
    if not _spd_inv(S, Si):
        return np.inf, False
    nis = 0.0
    for r in range(m):
        for c in range(m):
            nis += y[r] * Si[r, c] * y[c]
    if nis > gate:
        return nis, False
    Kt[:, :] = 0.0  # K^T
    for i in range(NS):
        if consider_lo <= i < consider_hi:
            continue
        for c in range(m):
            s = 0.0
            for r in range(m):
                s += HP[r, i] * Si[r, c]
            Kt[c, i] = s
    dx[:] = 0.0
    for i in range(NS):
        for r in range(m):
            dx[i] += Kt[r, i] * y[r]
    # B = P - K (H P)
    for i in range(NS):
        for j in range(n):
            B[i, j] = P[i, j]
        for r in range(m):
            kr = Kt[r, i]
            for j in range(n):
                B[i, j] -= kr * HP[r, j]
    # D^T = (B H^T - K R)^T
    _h_times(H, B, Dt)
    for i in range(NS):
        for r in range(m):
            s = 0.0
            for c in range(m):
                s += Kt[c, i] * R[c, r]
            Dt[r, i] -= s
    # P = B - D K^T, row i's lower triangle at a time, then mirrored
    for i in range(n):
        for j in range(i + 1):
            P[i, j] = B[i, j]
        for r in range(m):
            d_ir = Dt[r, i]
            for j in range(i + 1):
                P[i, j] -= d_ir * Kt[r, j]
    for i in range(n):
        for j in range(i):
            P[j, i] = P[i, j]
    turn = dx[IA:IA + 3] if consider_hi == 0 else np.zeros(3)
    rotate_attitude_cov(P, turn)  # not after the heading update (rotate_attitude_cov)
    correct_nominal(x, dx, flat)
    if srec is not None:
        _record_update(srec, y, H, np.ascontiguousarray(Kt.T), Si, turn)
    return nis, True


@njit(cache=True)
def reset_to_gps(x, P, y, R, flat):
    """Reset position and velocity to a GPS fix whose innovation ``y`` (6,) against ``x``
    (position less the GPS-error estimate, velocity) the gate rejected, after too long
    without an accepted one (``gps_reset_s``), as PX4's EKF2 does after a GPS fusion
    timeout: a filter locked out by its own gate never recovers otherwise.

    The position then carries the fix's errors, ``dp = w - de`` (w the white noise of R,
    de the GPS-error estimate's error), so its covariance is ``R_p + P_ee`` and its
    correlation with every other state that of ``-de``; the velocity's is R_v, correlated
    with nothing."""
    dx = np.zeros(NS)
    for i in range(3):
        dx[IP + i] = -y[i]
        dx[IV + i] = -y[3 + i]
    correct_nominal(x, dx, flat)
    for i in range(3):
        for j in range(NS):
            P[IV + i, j] = P[j, IV + i] = 0.0
    for i in range(3):
        for j in range(NS):
            if j < IP + 3 or j >= IV + 3:  # not position or velocity
                P[IP + i, j] = P[j, IP + i] = -P[IGE + i, j]
        for k in range(3):
            P[IP + i, IP + k] = P[IGE + i, IGE + k] + R[i, k]
        P[IV + i, IV + i] = R[3 + i, 3 + i]


#: the error states an RTS smoother of the INS filters estimates (and so the rows of P it
#: records): position, velocity, attitude, the IMU biases, the scale-factor diagonals, baro
#: bias, GPS error and heading bias; the off-diagonal IMU error matrices are not smoothed
SROWS = np.array([*range(15), ISG, ISG + 4, ISG + 8, ISA, ISA + 4, ISA + 8, IBB, IGE,
                  IGE + 1, IGE + 2, IMB], np.int64)
NLIN = 23  #: a step's linearization: C_nb (9), f1 (3), w1 (3), w_ie (3), w_en (3), dt, ea


def smoother_records(n_steps, n_updates):
    """Empty records for an RTS smoother over ``n_steps`` IMU steps with at most
    ``n_updates`` updates: ``(lin (n, NLIN), Prows (n, len(SROWS), NS) float32, u_step
    (u,), u_m (u,), u_H (u, 6, NS), u_K (u, NS, 6), counters [updates, step], u_Si (u, 6,
    6), u_y (u, 6), u_turn (u, 3))``, ``u_turn`` the attitude correction P's attitude rows
    were turned by after the update (:func:`rotate_attitude_cov`).  float32 rows of P:
    237 MB for 10 minutes at 100 Hz in float64 would be twice that, and the smoother's
    products lose nothing that matters (relative precision 6e-8)."""
    nu = n_updates + 1  # one spare: a full pool means updates were lost
    return (np.full((n_steps, NLIN), np.nan), np.zeros((n_steps, len(SROWS), NS), np.float32),
            np.full(nu, -1, np.int64), np.zeros(nu, np.int64), np.zeros((nu, 6, NS)),
            np.zeros((nu, NS, 6)), np.zeros(2, np.int64), np.zeros((nu, 6, 6)),
            np.zeros((nu, 6)), np.zeros((nu, 3)))


@njit(cache=True)
def _record_lin(srec, k, C, f1, w1, w_ie, w_en, dt, par):
    lin = srec[0]
    for i in range(3):
        for j in range(3):
            lin[k, 3 * i + j] = C[i, j]
        lin[k, 9 + i] = f1[i]
        lin[k, 12 + i] = w1[i]
        lin[k, 15 + i] = w_ie[i]
        lin[k, 18 + i] = w_en[i]
    lin[k, 21] = dt
    lin[k, 22] = np.exp(-dt / par[TAU_G])


@njit(cache=True)
def record_linearization(srec, k, x, fm, wm, dt, flat, par):
    """Record step k's linearization (:func:`fill_F`'s inputs) at the nominal ``x`` and
    the raw IMU sample ``fm``, ``wm`` (3,), corrected by x's biases and error matrices as
    :func:`propagate` corrects it (for the UKF, whose prediction builds no F)."""
    f1, w1 = np.empty(3), np.empty(3)
    imu_correct(x, fm, wm, f1, w1)
    C = np.empty((3, 3))
    quat_to_dcm(x[6:10], C)
    w_ie, w_en = np.empty(3), np.empty(3)
    nav_rates(x[0], x[2], x[3], x[4], flat, w_ie, w_en)
    _record_lin(srec, k, C, f1, w1, w_ie, w_en, dt, par)


@njit(cache=True)
def _record_rows(srec, k, P):
    Pr = srec[1]
    for r in range(SROWS.shape[0]):
        for j in range(NS):
            Pr[k, r, j] = P[SROWS[r], j]


@njit(cache=True)
def _record_update(srec, y, H, K, Si, turn):
    cnt = srec[6]
    u = cnt[0]
    if u >= srec[2].shape[0]:
        return
    m = y.shape[0]
    srec[2][u] = cnt[1]
    srec[3][u] = m
    for i in range(3):
        srec[9][u, i] = turn[i]
    for r in range(m):
        srec[8][u, r] = y[r]
        for c in range(m):
            srec[7][u, r, c] = Si[r, c]
        for j in range(NS):
            srec[4][u, r, j] = H[r, j]
            srec[5][u, j, r] = K[j, r]
    cnt[0] = u + 1


@njit(cache=True)
def aiding_noise(par, scale_r):
    """The aiding measurements' noise covariances ``(R_gps (6, 6), R_baro (1, 1), R_mag
    (1, 1))`` of the parameters ``par``, scaled by ``scale_r``."""
    Rg = np.zeros((6, 6))
    Rg[0, 0] = Rg[1, 1] = par[R_GWH] ** 2 * scale_r
    Rg[2, 2] = par[R_GWV] ** 2 * scale_r
    for i in range(3, 6):
        Rg[i, i] = par[R_GV] ** 2 * scale_r
    return Rg, np.array([[par[R_B] ** 2 * scale_r]]), np.array([[par[R_M] ** 2 * scale_r]])


#: the scalars of :func:`ekf_run`, packed in one float array
(O_DEC, O_TAN_INCL, O_FLAT, O_G, O_H0, O_SQ, O_SR, O_RESET, O_MEAN, O_NOAID, O_COVN,
 N_OPT) = range(12)


@njit(cache=True)
def ekf_run(imu_t, imu_f, imu_w, q_samp, x, P, par, opts, gates, gps_t, gps_p, gps_v, baro_t,
            baro_z, mag_t, mag_m, level_t, gstate, o_x, o_P, o_d, o_nis, o_rej, o_inn, o_reset,
            o_keep, srec=None):
    """Run the filter over the IMU steps of one segment (no gap inside).

    Each measurement is fused at the first step at or after its time of validity, against
    the state moved back to that time (:mod:`uavfusion.filters.gpsins`).  ``opts``
    (:data:`N_OPT`,) holds the scalars (O_*).  A GPS fix rejected after fixes have been
    rejected continuously for more than ``opts[O_RESET]`` seconds (0: never) resets
    position and velocity to it (:func:`reset_to_gps`); ``gstate`` (3,) carries that
    lock-out clock and the reset count across chunks.  ``level_t``: times at which a filter
    without GPS levels with the accelerometer taken as gravity
    (:func:`~uavfusion.filters.gpsins.level_from_gravity`, noise sigma ``opts[O_NOAID]`` and
    the maneuver ``level_variance`` sees),
    so that its tilt stays observable.
    ``q_samp`` (n, 2): the attitude and velocity variance of integrating instantaneous IMU
    samples (:func:`uavfusion.filters.model.sampling_variance`) added at each step.
    ``srec``: None, or the records an RTS smoother needs (:func:`smoother_records`): each
    step's linearization, rows of P, and each accepted update's H, K, S^-1 and y.
    ``o_keep`` (n,) bool: the steps whose state and covariance rows (``o_x``, ``o_P``,
    ``o_d``) are written; a step with a measurement (fused, rejected, or levelling) is
    written too and set True.  The rows of the other steps are left as they were.

    Returns (status, step): 0 ok, 1 non-finite state, 2 covariance not positive definite.
    """
    n = imu_t.shape[0]
    flat = opts[O_FLAT] > 0.5
    g_flat, origin_h = opts[O_G], opts[O_H0]
    scale_q, scale_r, reset_s = opts[O_SQ], opts[O_SR], opts[O_RESET]
    mean_imu = opts[O_MEAN] > 0.5
    ig, ib, im, iff = 0, 0, 0, 0
    w_ie, w_en = np.empty(3), np.empty(3)
    C = np.empty((3, 3))
    F = np.zeros((ND, NS))  # every entry that is not zero is set at every step
    qd = np.zeros(NS)
    A = np.empty((ND, NS))
    cws = cov_workspace()
    uws = update_workspace()
    fn = np.empty(3)
    acc_n = np.zeros(3)
    Hg = np.zeros((6, NS))
    Rg, Rb, Rm = aiding_noise(par, scale_r)
    Hb = np.zeros((1, NS))
    Hm = np.zeros((1, NS))
    h_tilt = np.empty(2)
    Hf = np.zeros((2, NS))
    Rf = np.zeros((2, 2))
    yg = np.empty(6)
    yb = np.empty(1)
    yf = np.empty(2)
    pws = np.empty(PWS)
    cov_n = int(opts[O_COVN])
    qd_acc = np.zeros(NS)
    dt_acc, k_cov = 0.0, 0
    f1, w1 = pws[15:18], pws[21:24]  # the slices propagate returns them in
    for i in range(3):
        f1[i] = imu_f[0, i] - x[XBA + i]
        w1[i] = imu_w[0, i] - x[XBG + i]
    for k in range(n):
        if k > 0:
            dt = imu_t[k] - imu_t[k - 1]
            # an interval-mean sample holds over the interval ending at its stamp
            k0 = k if mean_imu else k - 1
            f1, w1 = propagate(x, imu_f[k0], imu_f[k], imu_w[k0], imu_w[k], dt, flat,
                               g_flat, par, pws)
            # continuous-time error dynamics at the new state
            rn, re = nav_rates(x[0], x[2], x[3], x[4], flat, w_ie, w_en)
            quat_to_dcm(x[6:10], C)
            for i in range(3):
                fn[i] = C[i, 0] * f1[0] + C[i, 1] * f1[1] + C[i, 2] * f1[2]
            if cov_n > 1:
                # the option: P over several steps at once (the process noise of each step
                # summed, F at the interval's end), and at every step with a measurement
                dt_acc += dt
                fill_qd_diag(dt, par, scale_q, qd)
                qd[IMB] = par[Q_MB] * abs(heading_rate(C, w1)) * dt * scale_q
                for i in range(3):
                    qd[IA + i] += q_samp[k, 0]
                    qd[IV + i] += q_samp[k, 1]
                for i in range(NS):
                    qd_acc[i] += qd[i]
                t = imu_t[k] + 1e-9
                if k - k_cov >= cov_n or k == n - 1 or (
                        ig < gps_t.shape[0] and gps_t[ig] <= t) or (
                        ib < baro_t.shape[0] and baro_t[ib] <= t) or (
                        im < mag_t.shape[0] and mag_t[im] <= t) or (
                        iff < level_t.shape[0] and level_t[iff] <= t):
                    fill_F(F, C, fn, f1, w1, w_ie, w_en)
                    ea = np.exp(-dt_acc / par[TAU_G])
                    for i in range(3):  # the Gauss-Markov GPS error over the interval
                        g = par[GM_H] if i < 2 else par[GM_V]
                        qd_acc[IGE + i] = g * g * (1.0 - ea * ea)
                    propagate_cov(P, F, dt_acc, ea, qd_acc, A, cws)
                    qd_acc[:] = 0.0
                    dt_acc = 0.0
                    k_cov = k
            else:
                fill_F(F, C, fn, f1, w1, w_ie, w_en)
                if srec is not None:
                    _record_lin(srec, k, C, f1, w1, w_ie, w_en, dt, par)
                ea = np.exp(-dt / par[TAU_G])
                fill_qd_diag(dt, par, scale_q, qd)
                qd[IMB] = par[Q_MB] * abs(heading_rate(C, w1)) * dt * scale_q
                for i in range(3):
                    qd[IA + i] += q_samp[k, 0]
                    qd[IV + i] += q_samp[k, 1]
                propagate_cov(P, F, dt, ea, qd, A, cws)
            for i in range(NX):
                if not np.isfinite(x[i]):
                    return 1, k
            for i in range(NS):
                if not np.isfinite(P[i, i]):
                    return 2, k
        else:
            quat_to_dcm(x[6:10], C)
            for i in range(3):
                fn[i] = C[i, 0] * f1[0] + C[i, 1] * f1[1] + C[i, 2] * f1[2]
        t = imu_t[k]
        for j in range(3):
            o_nis[k, j] = np.nan
            o_rej[k, j] = False
        for j in range(8):
            o_inn[k, j] = np.nan
        o_reset[k] = False
        if srec is not None:
            srec[6][1] = k
        aided = False
        while ig < gps_t.shape[0] and gps_t[ig] <= t + 1e-9:
            # the navigation-frame acceleration, to move the velocity back to the fix's time
            for i in range(3):
                acc_n[i] = fn[i]
            acc_n[2] += g_flat if flat else gravity(x[0], x[2])
            gps_fix(x, gps_p[ig], gps_v[ig], flat, max(t - gps_t[ig], 0.0), acc_n, yg, Hg)
            aided = True
            nis, ok = _update(x, P, yg, Hg, Rg, gates[0], flat, 0, 0, srec, uws)
            o_nis[k, 0] = nis
            o_rej[k, 0] = o_rej[k, 0] or not ok  # any of the step's fixes
            if ok:
                lockout.accepted(gstate)
            elif lockout.rejected(gstate, t, reset_s):
                reset_to_gps(x, P, yg, Rg, flat)
                o_reset[k] = True
            for i in range(6):
                o_inn[k, i] = yg[i]
            ig += 1
        while ib < baro_t.shape[0] and baro_t[ib] <= t + 1e-9:
            baro_height(x, baro_z[ib], flat, origin_h, max(t - baro_t[ib], 0.0), yb, Hb)
            aided = True
            nis, ok = _update(x, P, yb, Hb, Rb, gates[1], flat, 0, 0, srec, uws)
            o_nis[k, 1] = nis
            o_rej[k, 1] = o_rej[k, 1] or not ok
            o_inn[k, 6] = yb[0]
            ib += 1
        while im < mag_t.shape[0] and mag_t[im] <= t + 1e-9:
            mag_heading(x, mag_m[im], opts[O_DEC], opts[O_TAN_INCL], max(t - mag_t[im], 0.0),
                        heading_rate(C, w1), yb, Hm, h_tilt)
            aided = True
            # the exact row, the tilt considered (Schmidt): the heading corrects no tilt
            Hm[0, IA] = h_tilt[0]
            Hm[0, IA + 1] = h_tilt[1]
            nis, ok = _update(x, P, yb, Hm, Rm, gates[2], flat, IA, IA + 2, srec, uws)
            o_nis[k, 2] = nis
            o_rej[k, 2] = o_rej[k, 2] or not ok
            o_inn[k, 7] = yb[0]
            im += 1
        while iff < level_t.shape[0] and level_t[iff] <= t + 1e-9:
            level_from_gravity(x, imu_f[k], yf, Hf)
            aided = True
            g = g_flat if flat else gravity(x[0], x[2])
            Rf[0, 0] = Rf[1, 1] = level_variance(imu_f[k], g, opts[O_NOAID])
            _update(x, P, yf, Hf, Rf, np.inf, flat, 0, 0, srec, uws)
            iff += 1
        if o_keep[k] or aided:
            o_keep[k] = True
            for i in range(NX):
                o_x[k, i] = x[i]
            for i in range(9):
                for j in range(9):
                    o_P[k, i, j] = P[i, j]
            for i in range(NS):
                o_d[k, i] = P[i, i]
        if srec is not None:
            _record_rows(srec, k, P)
        for i in range(NX):
            if not np.isfinite(x[i]):
                return 1, k
        for i in range(NS):
            if not P[i, i] > 0.0 or not np.isfinite(P[i, i]):
                return 2, k
        if k % 100 == 0 and not _is_pd(P):
            return 2, k
    return 0, n


@dataclass(frozen=True, kw_only=True)
class EkfConfig(FilterConfig):
    type: str = "ekf"
    gyro_bias_noise_scale: float = 1.0  #: multiplies the assumed gyro-bias drift PSD
    accel_bias_noise_scale: float = 1.0
    estimate_scale_factor: bool = True  #: IMU scale-factor and misalignment states
    init_level_sigma_deg: float = 0.5  #: leveling error beyond accelerometer errors
    #: m/s per horizontal axis: the unknown wind an initial heading from the GPS course
    #: allows for (the crab angle, :func:`uavfusion.filters.alignment.heading`); 0: none,
    #: the course is the heading within 3 deg (calm air).  A looser heading costs dead
    #: reckoning in calm air (docs/DESIGN.md, attitude consistency)
    init_wind_sigma_mps: float = 0.0
    #: once GPS fixes have been rejected for this long (s), the next rejected one resets
    #: position and velocity to it (0: never)
    gps_reset_s: float = 5.0
    #: without GPS the accelerometer levels the tilt as gravity; the vehicle's horizontal
    #: acceleration is the noise of that measurement, this sigma (m/s^2)
    no_gps_accel_sigma_mps2: float = 1.0
    #: an option, off by default (1): propagate P once every this many IMU steps (and at
    #: every step with a measurement), the nominal state still at every step; the
    #: covariance step is two thirds of the kernel's time (docs/DESIGN.md, Throughput:
    #: its accuracy cost).  The stored sigmas of the steps between are the last
    #: propagation's; no smoother, and the Python loop (ekf_loop) runs every step
    covariance_steps: int = 1

    def __post_init__(self):
        super().__post_init__()
        positive(self.gyro_bias_noise_scale, "gyro_bias_noise_scale")
        positive(self.accel_bias_noise_scale, "accel_bias_noise_scale")
        non_negative(self.gps_reset_s, "gps_reset_s")
        non_negative(self.init_wind_sigma_mps, "init_wind_sigma_mps")
        positive(self.no_gps_accel_sigma_mps2, "no_gps_accel_sigma_mps2")
        require(isinstance(self.covariance_steps, int) and not isinstance(
            self.covariance_steps, bool) and self.covariance_steps >= 1, "covariance_steps",
            f"must be a whole number of IMU steps, 1 or more, got {self.covariance_steps!r}")


def ins_params(assumed, cfg):
    """The parameter vector (N_PAR,) of the INS kernels (process noise, R, Gauss-Markov
    constants: the ``Q_*``, ``R_*`` indices) from the assumed model and the config's
    scales."""
    par = np.zeros(N_PAR)
    par[Q_G], par[Q_A] = assumed.gyro_sigma, assumed.accel_sigma
    par[Q_BG] = assumed.gyro_bias_psd * cfg.gyro_bias_noise_scale
    par[Q_BA] = assumed.accel_bias_psd * cfg.accel_bias_noise_scale
    sig = noise_sigmas(assumed)
    par[R_GWH], par[R_GWV] = sig["gps_h"], sig["gps_v"]
    par[GM_H], par[GM_V], par[TAU_G] = assumed.gps_gm_h, assumed.gps_gm_v, assumed.gps_tau
    par[R_GV] = sig["gps_vel"]
    par[R_B] = sig["baro"]
    par[Q_BB] = assumed.baro_bias_psd
    par[R_M] = sig["mag"]
    par[Q_MB] = assumed.mag_heading_bias_per_rad
    return par


def initial_filter_state(streams, assumed, cfg):
    """Nominal x (NX,) and P (NS, NS) from the first measurements, and the
    :func:`~uavfusion.filters.alignment.initial_state` they come from."""
    use_mag = "mag" in cfg.sensors
    init = initial_state(streams, assumed, use_mag, wind_sigma=cfg.init_wind_sigma_mps)
    x = np.zeros(NX)
    if streams.flat:
        x[0:3] = init["pos"]
    else:
        x[0:3] = init["llh"]
    x[3:6] = init["vel"]
    x[6:10] = init["q"]
    P = np.zeros((NS, NS))
    sp = init["sig_pos"]
    gm = np.array([assumed.gps_gm_h, assumed.gps_gm_h, assumed.gps_gm_v])
    if cfg.init_pos_sigma_m:
        sp = np.full(3, cfg.init_pos_sigma_m)
    sv = cfg.init_vel_sigma_mps or init["sig_vel"]
    for i in range(3):
        P[IP + i, IP + i] = sp[i] ** 2
        P[IV + i, IV + i] = sv**2
        P[IGE + i, IGE + i] = max(gm[i] ** 2, 1e-12)
        P[IP + i, IGE + i] = P[IGE + i, IP + i] = -min(gm[i] ** 2, 0.999 * sp[i] ** 2)
        P[IBA + i, IBA + i] = max(assumed.accel_bias_init, 1e-6) ** 2
        P[IBG + i, IBG + i] = max(assumed.gyro_bias_init, 1e-8) ** 2
        for j in range(3):
            s = assumed.gyro_scale_init if i == j else assumed.gyro_misalign_init
            s = s if cfg.estimate_scale_factor else 0.0
            P[ISG + 3 * i + j, ISG + 3 * i + j] = max(s, 1e-9) ** 2
            s = assumed.accel_scale_init if i == j else assumed.accel_misalign_init
            s = s if cfg.estimate_scale_factor else 0.0
            P[ISA + 3 * i + j, ISA + 3 * i + j] = max(s, 1e-9) ** 2
    yaw = init["yaw"]
    c, s = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    lv = np.hypot(np.radians(cfg.init_level_sigma_deg), init["sig_level"])
    eps = Rz @ np.diag([lv**2, lv**2, init["sig_yaw"] ** 2]) @ Rz.T
    P[IA:IA + 3, IA:IA + 3] = eps
    if init["f_level"] is not None:
        # Leveling with the uncorrected accelerometer tilts the attitude by J (b_a + M_a f):
        # theta = A dx + eps with dx = estimate - truth = -(b_a, M_a) (estimates start at 0).
        # Without these correlations the filter believes it can tell the tilt from the
        # accelerometer errors, which coordinated flight cannot (docs/DESIGN.md, Filters).
        f = init["f_level"]
        J = leveling_jacobian(f, yaw)
        G = np.zeros((3, 9))
        for i in range(3):
            G[i, 3 * i:3 * i + 3] = f
        A = np.zeros((3, NS))
        A[:, IBA:IBA + 3] = -J
        A[:, ISA:ISA + 9] = -J @ G
        AP = A @ P
        P[IA:IA + 3, :] = AP
        P[:, IA:IA + 3] = AP.T
        P[IA:IA + 3, IA:IA + 3] = AP @ A.T + eps
    P[IBB, IBB] = max(assumed.baro_bias_init, 1e-3) ** 2
    P[IMB, IMB] = max(assumed.mag_heading_bias_init, 1e-4) ** 2
    r_b = noise_sigmas(assumed)["baro"] ** 2 * cfg.measurement_noise_scale
    init["baro_t"] = np.nan
    if init["height_from_baro"]:
        # no GPS: the start height is the baro's, so its error is the baro's, dp_D = db - n
        P[IP + 2, :] = P[:, IP + 2] = 0.0
        P[IP + 2, IP + 2] = P[IBB, IBB] + r_b
        P[IP + 2, IBB] = P[IBB, IP + 2] = P[IBB, IBB]
    elif "baro" in cfg.sensors and streams.baro is not None and len(streams.baro["t"]):
        b = streams.baro
        j = int(np.searchsorted(b["t"], init["t0"] - 1e-9))
        h0 = ellipsoid_height(x, streams.flat, streams.origin[2])
        if j < len(b["t"]) and b["t"][j] <= init["t0"] + 1.0 and prior_contradicted(
                b["alt"][j] - h0, P[IBB, IBB] + P[IP + 2, IP + 2] + r_b, cfg):
            # the first sample contradicts the bias prior (a log's baro can sit hundreds of
            # metres off its GPS height, and every sample would be rejected): the bias from
            # that sample against the fix's height; its error is the sample's noise plus
            # the height's, db = n + dp_D
            x[XBB] = b["alt"][j] - h0
            P[IBB, :] = P[IP + 2, :]
            P[:, IBB] = P[:, IP + 2]
            P[IBB, IBB] = P[IP + 2, IP + 2] + r_b
            init["baro_t"] = float(b["t"][j])
    return x, P, init


@register("ekf", EkfConfig)
class EKF:
    """Loosely coupled error-state GPS/INS EKF (see the module docstring)."""

    #: set True before ``run`` to keep what an RTS smoother needs in
    #: ``Output.extras["smoother"]`` (:mod:`uavfusion.filters.smoother`)
    record_smoother = False
    smoothable = True
    #: the same filter on the Python loop (:class:`uavfusion.filters.ekf_loop.EkfOnLoop`,
    #: which sets itself here when imported, as the pipeline does): it runs a flight with an
    #: aiding sensor the compiled kernel has no code for
    on_loop = None
    runs_on_loop = False
    #: set (Hz) before ``run`` to output only the steps that rate stores
    #: (``pipeline.fusion.output_rows``: each nearest the rate's grid, each with a
    #: measurement, each segment's first and last): the kernel writes no other step's
    #: state and covariance rows (no live chunks, no smoother records)
    output_rate_hz = None

    def __init__(self, config, assumed, rng=None):
        self.config = config
        self.assumed = assumed

    def run(self, streams, on_chunk=None, chunk_s=5.0):
        """Run over all IMU steps, segment by segment (:func:`run_segments`); with
        ``on_chunk``, in chunks of ``chunk_s`` seconds, each handed as an :class:`Output` to
        ``on_chunk`` as soon as it is done (live views)."""
        cfg = self.config
        par = ins_params(self.assumed, cfg)
        opts = run_options(streams, cfg)
        gates = aiding_gates(cfg.gate_prob)

        if self.record_smoother and cfg.covariance_steps != 1:
            raise UavfusionError(f"filter {cfg.name or cfg.type}: the smoother needs the "
                                 "covariance at every step (`covariance_steps` = 1)")
        self._srec = [] if self.record_smoother else None
        if self.record_smoother:
            on_chunk = None  # one chunk a segment: the records' step indices are its own
        loop_only = loop_only_sensors(streams, cfg)
        if loop_only and not self.runs_on_loop:
            # a sensor the kernel has no code for: the same steps on the Python loop
            if EKF.on_loop is None or self.record_smoother:
                raise UavfusionError(
                    f"filter {cfg.filter_id}: the compiled EKF does not fuse "
                    f"{', '.join(loop_only)}" + ("; the RTS smoother needs it, leave them out "
                                                 "of `sensors`" if self.record_smoother else
                                                 "; import uavfusion.filters.ekf_loop"))
            return EKF.on_loop(cfg, self.assumed).run(streams, on_chunk, chunk_s)
        run_segment = self._segment

        def segment(sub, x, P, init, k0, b0, rec, gstate):
            return run_segment(sub, cfg, par, opts, gates, x, P, init, k0, b0, rec, gstate,
                               on_chunk, chunk_s)
        # the Python loop (a sensor the kernel has no code for) writes every row
        rate = None if (on_chunk is not None or self.record_smoother or self.runs_on_loop) \
            else self.output_rate_hz
        out = run_segments(streams, cfg, self.assumed, par, segment, rate)
        if self._srec is not None:
            out.extras["smoother"] = {"kind": "ins", "segments": self._srec,
                                      "flat": bool(streams.flat), "origin": streams.origin}
        return out

    def _segment(self, sub, cfg, par, opts, gates, x, P, init, k0, b0, rec, gstate, on_chunk,
                 chunk_s):
        """Run the IMU steps ``k0:b0`` of one segment into ``rec`` (x and P in place);
        returns (status, the step it ended at)."""
        t = np.ascontiguousarray(rec.t[k0:b0])
        n = len(t)
        aid = aiding_streams(sub, cfg, t[0], init["gps_t"], init["baro_t"])
        gps_t, gps_p, gps_v = aid["gps"]
        baro_t, baro_z, _ = aid["baro"]
        mag_t, mag_m, _ = aid["mag"]
        level_t = levelling_times(rec, t)
        f_m = np.ascontiguousarray(rec.imu["acc"][k0:b0])
        w_m = np.ascontiguousarray(rec.imu["gyr"][k0:b0])
        q_samp = sampling_variance(t, f_m, w_m, opts[O_MEAN] > 0.5, par[Q_A], par[Q_G])
        # chunks of the IMU steps: x and P carry over (the loop updates them in place); a
        # chunk starts one sample early so its first prediction starts where the last ended
        step = n if on_chunk is None else max(2, int(round(chunk_s / np.median(np.diff(t)))))
        a = 0
        while a < n:
            b = min(n, a + step)
            s0 = max(a - 1, 0)
            t_lo = t[s0] + 1e-9 if a > 0 else -np.inf

            def win(tt, *arrs, t_lo=t_lo, t_hi=t[b - 1] + 1e-9):
                m = (tt > t_lo) & (tt <= t_hi)
                return (np.ascontiguousarray(tt[m]), *(np.ascontiguousarray(v[m]) for v in arrs))

            gt, gp, gv = win(gps_t, gps_p, gps_v)
            bt, bz = win(baro_t, baro_z)
            mt, mm = win(mag_t, mag_m)
            (lt,) = win(level_t)
            o = slice(k0 + s0, k0 + b)
            keep = rec.row(k0 + s0)
            srec = None
            if self._srec is not None:
                srec = smoother_records(b - s0, len(gt) + len(bt) + len(mt) + 2 * len(lt))
                self._srec.append((k0 + s0, t[s0:b].copy(), srec))
            status, kk = ekf_run(t[s0:b], f_m[s0:b], w_m[s0:b], q_samp[s0:b], x, P, par, opts,
                                 gates, gt, gp,
                                 gv, bt, bz, mt, mm, lt, gstate, rec.x[o], rec.P[o],
                                 rec.d[o], rec.nis[o], rec.rej[o], rec.inn[o], rec.reset[o],
                                 rec.keep[o], srec)
            if a > 0:  # the overlap row was the last chunk's: keep its update records
                rec.restore(k0 + s0, keep)
            if status:
                return status, k0 + s0 + kk
            if on_chunk is not None:
                on_chunk(rec.output(cfg, sub, slice(k0 + a, k0 + b), ""))
            a = b
        return 0, k0 + n


def run_segments(streams, cfg, assumed, par, segment, output_rate_hz=None):
    """The INS filters' run: the IMU cut at its gaps (:mod:`uavfusion.filters.segments`),
    each segment initialized from its first measurements with the sensor error states
    carried over, and ``segment(sub, x, P, init, k0, b0, rec, gstate)`` running its steps
    ``k0:b0`` into the :class:`Records` ``rec`` (returns ``(status, step)``, status 0 when
    it ran to the end, 1 or 2 when it diverged at ``step``); ``gstate`` is the GPS lock-out
    state (:mod:`uavfusion.filters.lockout`).  Returns the :class:`Output`: every step run,
    or with ``output_rate_hz`` only those :class:`Records` keeps at that rate."""
    imu = streams.imu
    if imu is None or len(imu["t"]) < 2:
        raise UavfusionError(f"filter {cfg.filter_id} needs the IMU")
    rec = Records(imu, output_rate_hz)
    rec.gps_flight = "gps" in cfg.sensors and streams.gps is not None and len(
        streams.gps["t"]) > 0
    t_all = rec.t
    gstate = lockout.new_state()
    status, k_bad, prev = 0, len(t_all), None
    for seg, (a0, b0) in enumerate(imu_segments(t_all, imu["acc"], imu["gyr"])):
        sub = window(streams, t_all[a0], t_all[b0 - 1])
        try:
            x, P, init = initial_filter_state(sub, assumed, cfg)
        except UavfusionError:
            if seg == 0:
                raise
            continue  # a later segment with no fix to start from: left out
        if not np.isfinite(init["gps_t"]) and rec.gps_flight:
            # a GPS flight whose segment has no fix to start from (a gap in an outage):
            # left out; dead reckoning across the gap, with its unknown rotation, diverges
            continue
        if prev is not None:
            gap = t_all[a0] - prev[2]
            carry_sensor_errors(x, P, prev[0], prev[1], gap, par, cfg)
            if init["sig_yaw"] >= np.pi:  # no heading of its own: the last one, loosened
                carry_heading(x, P, prev[0], prev[1], imu["gyr"][a0], gap)
        k0 = a0 + int(np.searchsorted(t_all[a0:b0], init["t0"] - 1e-9))
        if b0 - k0 < 2:
            continue
        rec.segment[k0:b0] = seg
        rec.keep[k0] = rec.keep[b0 - 1] = True
        lockout.accepted(gstate)  # a new segment: no run of rejections
        start = (x.copy(), P.copy(), gstate.copy()) if output_rate_hz is not None else None
        status, kk = segment(sub, x, P, init, k0, b0, rec, gstate)
        if status and start is not None and kk - 1 >= k0 and not rec.keep[kk - 1]:
            # the output ends at the last step before a divergence, as every step's does:
            # the segment again (the same steps, bit for bit) with every row written
            rec.keep[k0:b0] = True
            x[:], P[:], gstate[:] = start
            status, kk = segment(sub, x, P, init, k0, b0, rec, gstate)
        if status:
            k_bad = kk
            break
        prev = (x, P, t_all[b0 - 1])
    diverged = ""
    if status:
        cause = {1: "non-finite state", 2: "covariance not positive definite"}.get(
            status, "numerical failure")
        diverged = f"filter {cfg.filter_id} diverged at t = {t_all[k_bad]:.3f} s: {cause}"
    keep = (rec.segment >= 0) & rec.keep
    keep[k_bad:] = False  # keep what was estimated up to a divergence
    out = rec.output(cfg, streams, keep, diverged)
    out.notes += unaided_notes(streams, cfg) + slow_imu_notes(streams)
    for s in loop_only_sensors(streams, cfg):  # what the model of a sensor leaves out
        if AIDS[s].notes is not None:
            got = assumed.aiding.get(s)
            out.notes += AIDS[s].notes(got if got is not None else AIDS[s].assume(None))
    return out


def aiding_streams(sub, cfg, t0, t_fix0, t_baro0=np.nan):
    """The aiding measurements a segment starting at ``t0`` fuses, as contiguous arrays:
    ``{name: (t, values, values2)}`` for every aiding sensor
    (:attr:`uavfusion.filters.aiding.Aiding.values`: for the GPS the position, NED on a flat
    Earth else lat/lon/h, and the velocity; the baro's height; the magnetometer's field),
    empty when not fused; the fix that initialized the state (at ``t_fix0``) and the baro
    sample that set the baro bias (at ``t_baro0``) are left out."""
    out = {}
    for name, a in AIDS.items():
        s = sub.of(name)
        if s is None or name not in cfg.sensors:
            out[name] = (np.zeros(0), np.zeros((0, *a.value_shape)), np.zeros((0, 3)))
            continue
        m = s["t"] >= t0 - 1e-9
        if name == "gps" and np.isfinite(t_fix0):
            m = s["t"] > t_fix0 + 1e-9
        if name == "baro" and np.isfinite(t_baro0):
            m = s["t"] > t_baro0 + 1e-9
        v, v2 = a.values(s, sub.flat)
        out[name] = (np.ascontiguousarray(s["t"][m]), np.ascontiguousarray(v[m]),
                     np.ascontiguousarray(v2[m]) if len(v2) else np.zeros((0, 3)))
    return out


def loop_only_sensors(streams, cfg):
    """The aiding sensors of ``cfg`` with samples in ``streams`` that the compiled kernel
    has no code for (the EKF then runs on the Python loop, :mod:`uavfusion.filters.ekf_loop`)."""
    return [s for s in cfg.sensors if s in AIDS and not AIDS[s].kernel and
            streams.of(s) is not None]


def levelling_times(rec, t):
    """Times at which a segment over IMU times ``t`` levels with the accelerometer taken as
    gravity: 5 a second when the run has no GPS at all (``rec.gps_flight`` false), else
    none (a GPS outage is dead reckoned)."""
    if rec.gps_flight:
        return np.zeros(0)
    return np.arange(t[0], t[-1] + 1e-9, 0.2)


def prior_contradicted(y, s, cfg):
    """Whether the innovation ``y`` of variance ``s`` lies beyond the filter's 1-dof gate:
    the data contradict the prior (a state is then initialized from the data)."""
    return y * y / s > chi2_gate(cfg.gate_prob, 1)


def run_options(streams, cfg):
    """The scalar options (:data:`N_OPT`,) of :func:`ekf_run` for these streams."""
    opts = np.zeros(N_OPT)
    opts[O_DEC], opts[O_TAN_INCL] = field_angles(streams.mag_field_n)
    opts[O_FLAT] = float(streams.flat)
    opts[O_G], opts[O_H0] = streams.g_flat, streams.origin[2]
    opts[O_SQ], opts[O_SR] = cfg.process_noise_scale, cfg.measurement_noise_scale
    opts[O_RESET] = cfg.gps_reset_s
    opts[O_MEAN] = float(bool(streams.imu.get("interval_mean", False)))
    opts[O_NOAID] = cfg.no_gps_accel_sigma_mps2
    opts[O_COVN] = cfg.covariance_steps
    return opts


def carry_sensor_errors(x, P, x_prev, P_prev, gap_s, par, cfg):
    """Carry the sensor error states (IMU biases and error matrices, baro and heading bias)
    of the segment before a gap into the new one, their covariance grown by the gap's
    process noise and uncorrelated with the re-initialized navigation states."""
    s = slice(IBA, IBB + 1)
    x[XBA:XBB + 1] = x_prev[XBA:XBB + 1]
    x[XMB] = x_prev[XMB]
    qd = np.zeros(NS)
    fill_qd_diag(gap_s, par, cfg.process_noise_scale, qd)
    for ix in (s, slice(IMB, IMB + 1)):
        P[ix, :] = 0.0
        P[:, ix] = 0.0
    P[s, s] = P_prev[s, s] + np.diag(qd[s])
    P[IMB, IMB] = P_prev[IMB, IMB] + par[Q_MB] * np.pi * cfg.process_noise_scale


def carry_heading(x, P, x_prev, P_prev, w_b, gap_s):
    """Give a segment that starts with no heading source (at rest, no magnetometer) the
    heading the last one ended with, its variance grown by what the body rate ``w_b`` (3,)
    at the new start turns in the gap and 5 deg."""
    from uavfusion.filters.gpsins import yaw_of
    from uavfusion.frames.attitude import quat_from_euler_zyx, quat_to_euler_fast

    rpy = quat_to_euler_fast(np.ascontiguousarray(x[6:10][None, :]))[0]
    x[6:10] = quat_from_euler_zyx(rpy[0], rpy[1], yaw_of(x_prev[6:10]))
    i = IA + 2
    P[i, :] = 0.0
    P[:, i] = 0.0
    P[i, i] = P_prev[i, i] + (np.linalg.norm(w_b) * gap_s + np.radians(5.0)) ** 2


#: below this IMU rate (Hz) an INS cannot carry the attitude between samples, even with the
#: sampling noise of its instantaneous samples (filters.model.sampling_variance); the
#: pipeline then picks the KF, and an INS run says so (docs/DESIGN.md, Real logs)
INS_MIN_RATE_HZ = 20.0


def slow_imu_notes(streams):
    """A line for the summary when the IMU is too slow for an INS (below
    :data:`INS_MIN_RATE_HZ`): its estimates are not meaningful."""
    t = streams.imu["t"]
    rate = 1.0 / float(np.median(np.diff(t))) if len(t) > 2 else 0.0
    if rate >= INS_MIN_RATE_HZ:
        return []
    return [f"the IMU is sampled at {rate:.1f} Hz, below the {INS_MIN_RATE_HZ:g} Hz an INS "
            "needs to carry the attitude between samples: these estimates are not "
            "meaningful (the kf fuses GPS and baro alone)"]


def unaided_notes(streams, cfg):
    """What a run without GPS cannot estimate, for the summary."""
    if "gps" in cfg.sensors and streams.gps is not None and len(streams.gps["t"]):
        return []
    return ["no GPS: the horizontal position and velocity are unobservable (dead reckoning "
            "from the start, its covariance unbounded); the tilt is levelled with the "
            "accelerometer taken as gravity, the height and heading come from the baro and "
            "the magnetometer"]


class Records:
    """The per-step outputs of the INS filters over all IMU samples.

    The state, covariance block and diagonal rows (``x``, ``P``, ``d``) are left
    uninitialized: a filter step writes its row whole, and :func:`run_segments` outputs only
    the rows of steps run (``segment >= 0``, before a divergence), so filling 80 MB with
    NaN first (a 10-minute 100 Hz flight) only cost time.  The update records (``nis``,
    ``inn``) are NaN where no update.

    With ``output_rate_hz``, ``keep`` starts as the steps nearest that rate's grid
    (:func:`~uavfusion.filters.base.nearest_grid_steps`); a filter writes the rows of those
    steps and of every step with a measurement, and marks them in ``keep``; each segment's
    first and last step are marked when it starts.  Without, every step is kept.  A
    segment that diverges is run again with every row kept (:func:`run_segments`), so
    that the output ends at the last step before the divergence."""

    def __init__(self, imu, output_rate_hz=None):
        self.imu, self.t = imu, np.asarray(imu["t"])
        n = len(self.t)
        self.keep = np.ones(n, bool) if output_rate_hz is None else nearest_grid_steps(
            self.t, output_rate_hz)
        self.x = np.empty((n, NX))
        self.P = np.empty((n, 9, 9))
        self.d = np.empty((n, NS))
        self.inn_at, width = innovation_columns(AIDING)
        self.nis = np.full((n, len(AIDING)), np.nan)
        self.rej = np.zeros((n, len(AIDING)), bool)
        self.inn = np.full((n, width), np.nan)
        self.reset = np.zeros(n, bool)
        self.segment = np.full(n, -1, np.int64)
        self.gps_flight = True  #: the run fuses GPS (else it levels against gravity)

    def row(self, k):
        return (self.nis[k].copy(), self.rej[k].copy(), self.inn[k].copy(), bool(self.reset[k]))

    def restore(self, k, row):
        self.nis[k], self.rej[k], self.inn[k], self.reset[k] = row

    def output(self, cfg, streams, rows, diverged):
        """An :class:`Output` of the rows ``rows`` (a slice or a boolean mask; a mask of one
        run of rows is taken as a slice, views rather than copies)."""
        if not isinstance(rows, slice):
            k = np.flatnonzero(rows)
            if len(k) == 0 or k[-1] - k[0] + 1 == len(k):
                rows = slice(k[0], k[-1] + 1) if len(k) else slice(0, 0)
        out = ins_output(cfg, streams, self.t[rows], self.x[rows], self.P[rows], self.d[rows],
                         self.nis[rows], self.rej[rows], self.inn[rows], diverged)
        out.extras["gps_reset"] = self.reset[rows]
        out.extras["segment"] = self.segment[rows]
        return out


def _output_states():
    out = {}
    for name, ix, iP in (("acc_bias", XBA, IBA), ("gyr_bias", XBG, IBG),
                         ("gps_err", XGE, IGE)):
        for j, a in enumerate("ned" if name == "gps_err" else "xyz"):
            out[f"{name}_{a}"] = (ix + j, iP + j)
    for j, a in enumerate("xyz"):
        out[f"gyr_scale_{a}"] = (XM + 4 * j, ISG + 4 * j)
        out[f"acc_scale_{a}"] = (XMA + 4 * j, ISA + 4 * j)
    out["baro_bias"] = (XBB, IBB)
    out["mag_heading_bias"] = (XMB, IMB)
    return out


#: the sensor-error states an INS run outputs (``Output.biases``): name -> (index in the
#: nominal state, index in the error state)
OUTPUT_STATES = _output_states()


def ins_output(cfg, streams, t, X, P, D, nis, rej, inn, diverged):
    """An :class:`Output` from nominal states X (n, 39), P blocks and update records."""
    if streams.flat:
        pos = X[:, 0:3]
    else:
        lat0, lon0, h0 = streams.origin
        pos = E.geodetic_to_ned(X[:, 0], X[:, 1], X[:, 2], lat0, lon0, h0)
    def sd(i):  # the sigma of error state i (only those output: D holds all NS)
        return np.sqrt(D[:, i])

    biases = {name: (X[:, ix], sd(iP)) for name, (ix, iP) in OUTPUT_STATES.items()}
    out = Output(t=t, pos_n=pos, vel_n=X[:, 3:6], q_nb=X[:, 6:10], P=P, biases=biases,
                 diverged=diverged)
    at, _ = innovation_columns(AIDING)
    for j, s in enumerate(AIDING):
        if s in cfg.sensors and streams.aiding.get(s) is not None:
            out.nis[s] = nis[:, j]
            out.rejected[s] = rej[:, j]
            for c, nm in enumerate(AIDS[s].innovations):
                out.innovations[nm] = inn[:, at[j] + c]
    return out
