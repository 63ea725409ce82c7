"""Error-state EKF for loosely coupled GPS/INS in local-level NED.

Plain numpy compiled with numba rather than filterpy's ``ExtendedKalmanFilter``: the INS
nominal state (quaternion, lat/lon/h) is not a vector filterpy can add a correction to, the
error state has to be reset after every update, and filterpy's per-step Python bookkeeping
alone costs ~85-115 us here against a 50 us budget.  The equations follow filterpy's names
(x, P, F, Q, H, R, K, y, S).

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

Updates: GPS position + velocity (6), baro altitude (1), magnetometer heading (1); Joseph
form, chi-square gate on the NIS, error reset into the nominal after each update.
"""

from dataclasses import dataclass

import numpy as np
from numba import njit

from uavfusion.filters.base import FilterConfig, Output, chi2_gate, register
from uavfusion.filters.init import initial_state, leveling_jacobian
from uavfusion.filters.ins import WS, ins_step, nav_rates, quat_to_dcm, radii_h, rotvec_mul_quat
from uavfusion.frames import earth as E
from uavfusion.frames.config import non_negative, positive

NS = 38
IP, IV, IA, IBA, IBG, ISG, ISA, IBB, IGE, IMB = 0, 3, 6, 9, 12, 15, 24, 33, 34, 37
# nominal layout (39): pos 0-2, vel 3-5, q 6-9, ba 10-12, bg 13-15, M 16-24, Ma 25-33,
# bb 34, ge 35-37, mb 38
NX = 39
XBA, XBG, XM, XMA, XBB, XGE, XMB = 10, 13, 16, 25, 34, 35, 38
# parameter vector layout
(Q_G, Q_A, Q_BG, Q_BA, R_GWH, R_GWV, GM_H, GM_V, TAU_G, R_GV, R_B, Q_BB, R_M, Q_MB,
 N_PAR) = range(15)

_A = E.A


@njit(cache=True)
def _correct(x, dx, flat):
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
    for i in range(24):
        x[XBA + i] -= dx[IBA + i]
    x[XBB] -= dx[IBB]
    for i in range(3):
        x[XGE + i] -= dx[IGE + i]
    x[XMB] -= dx[IMB]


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
def propagate(x, fm0, fm1, wm0, wm1, dt, flat, g_flat, par, ws=None):
    """Propagate the nominal x (39,) in place with raw IMU samples, correcting them with
    x's own biases and error matrices; returns the corrected (f1, w1) for F.  ``ws``: an
    optional scratch array of :data:`PWS` floats."""
    if ws is None:
        ws = np.empty(PWS)
    u0, u1, a0, a1 = ws[0:3], ws[3:6], ws[6:9], ws[9:12]
    f0, f1, w0, w1 = ws[12:15], ws[15:18], ws[18:21], ws[21:24]
    # w = (I + M)^-1 (w_m - bg) ~ (I - M)(w_m - bg), the same for f
    for i in range(3):
        u0[i] = wm0[i] - x[XBG + i]
        u1[i] = wm1[i] - x[XBG + i]
        a0[i] = fm0[i] - x[XBA + i]
        a1[i] = fm1[i] - x[XBA + i]
    for i in range(3):
        w0[i], w1[i], f0[i], f1[i] = u0[i], u1[i], a0[i], a1[i]
        for j in range(3):
            w0[i] -= x[XM + 3 * i + j] * u0[j]
            w1[i] -= x[XM + 3 * i + j] * u1[j]
            f0[i] -= x[XMA + 3 * i + j] * a0[j]
            f1[i] -= x[XMA + 3 * i + j] * a1[j]
    xt = ws[24:34]
    ins_step(x[0:10], f0, f1, w0, w1, dt, flat, g_flat, xt, ws[34:])
    for i in range(10):  # loops, not slice assignments: numba's shape-error code
        x[i] = xt[i]  # for those costs seconds of compilation
    ea = np.exp(-dt / par[TAU_G])
    for i in range(3):
        x[XGE + i] *= ea  # the estimate of a Gauss-Markov error decays too
    return f1, w1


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


@njit(cache=True)
def _is_pd(P):
    return cholesky(P, np.zeros(P.shape))


ND = 9  #: error dynamics: only the rows of dp, dv and dtheta of F are not zero


@njit(cache=True)
def propagate_cov(P, F, dt, ea, qd, A):
    """``P <- Phi P Phi^T + diag(qd)`` in place, ``Phi = I + F dt`` except for the
    GPS-error diagonal ``ea``, for this filter's F: zero outside its first :data:`ND` rows.

    The dense product costs 2 NS^3 = 110k multiply-adds a step; this one about 4k: below
    ND, the rows of Phi are the identity or (ge) a scale, and F's rows are sparse.

    Parameters
    ----------
    P : (NS, NS) symmetric covariance, updated in place.
    F : (ND, NS) the first rows of the continuous error dynamics.
    dt : step (s).  ea : exp(-dt / tau) of the GPS error.  qd : (NS,) process noise.
    A : (ND, NS) scratch.
    """
    n = P.shape[0]  # a run-time trip count: LLVM vectorizes it (a constant one it unrolls)
    # A = Phi[:ND] P
    for r in range(ND):
        for j in range(n):
            A[r, j] = P[r, j]
        for k in range(n):
            f = F[r, k] * dt
            if f != 0.0:
                for j in range(n):
                    A[r, j] += f * P[k, j]
    # the top-left block A Phi[:ND]^T, symmetric
    for i in range(ND):
        for c in range(i + 1):
            s = A[i, c]
            for k in range(n):
                f = F[c, k] * dt
                if f != 0.0:
                    s += f * A[i, k]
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
def _times_ht(M, H):
    """``M H^T`` (n, m) for M (n, NS) and a sparse H (m, NS): only H's entries that are
    not zero cost work."""
    n, m = M.shape[0], H.shape[0]
    out = np.zeros((n, m))
    for r in range(m):
        for k in range(NS):
            h = H[r, k]
            if h != 0.0:
                for i in range(n):
                    out[i, r] += M[i, k] * h
    return out


@njit(cache=True)
def _update(x, P, y, H, R, gate, flat):
    """Kalman update with NIS gate, Joseph form; returns (nis, accepted).

    ``(I - K H) P (I - K H)^T + K R K^T`` is evaluated as ``B - (B H^T - K R) K^T`` with
    ``B = P - K (H P)``: the same products grouped for a sparse H (m, NS), 2 m NS^2
    multiply-adds instead of 4 NS^3."""
    m = y.shape[0]
    PHt = _times_ht(P, H)
    S = np.empty((m, m))
    for r in range(m):
        for c in range(m):
            s = R[r, c]
            for k in range(NS):
                h = H[r, k]
                if h != 0.0:
                    s += h * PHt[k, c]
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
    K = np.zeros((NS, m))
    for i in range(NS):
        for c in range(m):
            s = 0.0
            for r in range(m):
                s += PHt[i, r] * Si[r, c]
            K[i, c] = s
    dx = np.zeros(NS)
    for i in range(NS):
        for r in range(m):
            dx[i] += K[i, r] * y[r]
    # B = P - K (H P), with H P = PHt^T (P symmetric)
    B = P.copy()
    for i in range(NS):
        for r in range(m):
            kr = K[i, r]
            for j in range(NS):
                B[i, j] -= kr * PHt[j, r]
    # D = B H^T - K R
    D = _times_ht(B, H)
    for i in range(NS):
        for r in range(m):
            s = 0.0
            for c in range(m):
                s += K[i, c] * R[c, r]
            D[i, r] -= s
    # P = (Pn + Pn^T) / 2 with Pn = B - D K^T
    for i in range(NS):
        for j in range(i + 1):
            a = B[i, j]
            b = B[j, i]
            for r in range(m):
                a -= D[i, r] * K[j, r]
                b -= D[j, r] * K[i, r]
            P[i, j] = P[j, i] = 0.5 * (a + b)
    _correct(x, dx, flat)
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
    _correct(x, dx, flat)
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


@njit(cache=True)
def ekf_run(imu_t, imu_f, imu_w, x, P, par, gps_t, gps_p, gps_v, baro_t, baro_z, mag_t, mag_m,
            mag_dec, flat, g_flat, origin_h, gates, scale_q, scale_r, reset_s, t_ok,
            o_x, o_P, o_d, o_nis, o_rej, o_inn):
    """Run the filter over all IMU steps.  Returns (status, step): 0 ok, 1 non-finite state,
    2 covariance not positive definite.  ``t_ok`` (1,) holds the time of the last accepted
    GPS fix (carried from chunk to chunk); a fix rejected more than ``reset_s`` after it
    resets position and velocity (:func:`reset_to_gps`; 0: never)."""
    n = imu_t.shape[0]
    ig, ib, im = 0, 0, 0
    w_ie, w_en = np.empty(3), np.empty(3)
    C = np.empty((3, 3))
    F = np.zeros((ND, NS))  # every entry that is not zero is set at every step
    qd = np.zeros(NS)
    A = np.empty((ND, NS))
    fn = np.empty(3)
    Hg = np.zeros((6, NS))
    for i in range(3):
        Hg[i, IP + i] = -1.0
        Hg[i, IGE + i] = -1.0
        Hg[3 + i, IV + i] = -1.0
    Rg = np.zeros((6, 6))
    Rg[0, 0] = Rg[1, 1] = par[R_GWH] ** 2 * scale_r
    Rg[2, 2] = par[R_GWV] ** 2 * scale_r
    for i in range(3, 6):
        Rg[i, i] = par[R_GV] ** 2 * scale_r
    Hb = np.zeros((1, NS))
    Hb[0, IP + 2] = 1.0
    Hb[0, IBB] = -1.0
    Rb = np.array([[par[R_B] ** 2 * scale_r]])
    Hm = np.zeros((1, NS))
    Rm = np.array([[par[R_M] ** 2 * scale_r]])
    yg = np.empty(6)
    yb = np.empty(1)
    pws = np.empty(PWS)
    for k in range(n):
        if k > 0:
            dt = imu_t[k] - imu_t[k - 1]
            f1, w1 = propagate(x, imu_f[k - 1], imu_f[k], imu_w[k - 1], imu_w[k], dt, flat,
                               g_flat, par, pws)
            # continuous-time error dynamics at the new state
            rn, re = nav_rates(x[0], x[2], x[3], x[4], flat, w_ie, w_en)
            quat_to_dcm(x[6:10], C)
            for i in range(3):
                fn[i] = C[i, 0] * f1[0] + C[i, 1] * f1[1] + C[i, 2] * f1[2]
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
            ea = np.exp(-dt / par[TAU_G])
            fill_qd_diag(dt, par, scale_q, qd)
            qd[IMB] = par[Q_MB] * abs(heading_rate(C, w1)) * dt * scale_q
            propagate_cov(P, F, dt, ea, qd, A)
            for i in range(NX):
                if not np.isfinite(x[i]):
                    return 1, k
            for i in range(NS):
                if not np.isfinite(P[i, i]):
                    return 2, k
        t = imu_t[k]
        for j in range(3):
            o_nis[k, j] = np.nan
            o_rej[k, j] = False
        for j in range(8):
            o_inn[k, j] = np.nan
        while ig < gps_t.shape[0] and gps_t[ig] <= t + 1e-9:
            if flat:
                for i in range(3):
                    yg[i] = gps_p[ig, i] - x[i] - x[XGE + i]
            else:
                lat, h = x[0], x[2]
                rn, re = radii_h(lat, h)
                yg[0] = (gps_p[ig, 0] - lat) * rn - x[XGE]
                yg[1] = (gps_p[ig, 1] - x[1]) * re * np.cos(lat) - x[XGE + 1]
                yg[2] = -(gps_p[ig, 2] - h) - x[XGE + 2]
            for i in range(3):
                yg[3 + i] = gps_v[ig, i] - x[3 + i]
            nis, ok = _update(x, P, yg, Hg, Rg, gates[0], flat)
            o_nis[k, 0] = nis
            o_rej[k, 0] = not ok
            if ok:
                t_ok[0] = t
            elif reset_s > 0.0 and t - t_ok[0] > reset_s:
                reset_to_gps(x, P, yg, Rg, flat)
                t_ok[0] = t
            for i in range(6):
                o_inn[k, i] = yg[i]
            ig += 1
        while ib < baro_t.shape[0] and baro_t[ib] <= t + 1e-9:
            if flat:
                hh = origin_h - x[2] + (x[0] ** 2 + x[1] ** 2) / (2.0 * _A)
            else:
                hh = x[2]
            yb[0] = baro_z[ib] - hh - x[XBB]
            nis, ok = _update(x, P, yb, Hb, Rb, gates[1], flat)
            o_nis[k, 1] = nis
            o_rej[k, 1] = not ok
            o_inn[k, 6] = yb[0]
            ib += 1
        while im < mag_t.shape[0] and mag_t[im] <= t + 1e-9:
            quat_to_dcm(x[6:10], C)
            yaw = np.arctan2(C[1, 0], C[0, 0])
            pitch = -np.arcsin(min(1.0, max(-1.0, C[2, 0])))
            roll = np.arctan2(C[2, 1], C[2, 2])
            cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
            m = mag_m[im]
            mx = cp * m[0] + sp * sr * m[1] + sp * cr * m[2]
            my = cr * m[1] - sr * m[2]
            psi_m = mag_dec - np.arctan2(my, mx)
            d = psi_m - yaw - x[XMB]
            yb[0] = (d + np.pi) % (2.0 * np.pi) - np.pi
            tp = np.tan(pitch)
            Hm[0, IA + 0] = -np.cos(yaw) * tp
            Hm[0, IA + 1] = -np.sin(yaw) * tp
            Hm[0, IA + 2] = -1.0
            Hm[0, IMB] = -1.0
            nis, ok = _update(x, P, yb, Hm, Rm, gates[2], flat)
            o_nis[k, 2] = nis
            o_rej[k, 2] = not ok
            o_inn[k, 7] = yb[0]
            im += 1
        for i in range(NX):
            o_x[k, i] = x[i]
        for i in range(9):
            for j in range(9):
                o_P[k, i, j] = P[i, j]
        for i in range(NS):
            o_d[k, i] = P[i, i]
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
    #: a GPS fix rejected this long (s) after the last accepted one resets position and
    #: velocity to it (0: never)
    gps_reset_s: float = 5.0

    def __post_init__(self):
        super().__post_init__()
        positive(self.gyro_bias_noise_scale, "gyro_bias_noise_scale")
        positive(self.accel_bias_noise_scale, "accel_bias_noise_scale")
        non_negative(self.gps_reset_s, "gps_reset_s")


def _params(assumed, cfg):
    par = np.zeros(N_PAR)
    par[Q_G], par[Q_A] = assumed.gyro_sigma, assumed.accel_sigma
    par[Q_BG] = assumed.gyro_bias_psd * cfg.gyro_bias_noise_scale
    par[Q_BA] = assumed.accel_bias_psd * cfg.accel_bias_noise_scale
    par[R_GWH], par[R_GWV] = max(assumed.gps_pos_white_h, 1e-3), max(assumed.gps_pos_white_v,
                                                                      1e-3)
    par[GM_H], par[GM_V], par[TAU_G] = assumed.gps_gm_h, assumed.gps_gm_v, assumed.gps_tau
    par[R_GV] = max(assumed.gps_vel_sigma, 1e-3)
    par[R_B] = max(assumed.baro_sigma, 1e-3)
    par[Q_BB] = assumed.baro_bias_psd
    par[R_M] = max(assumed.mag_heading_sigma, 1e-4)
    par[Q_MB] = assumed.mag_heading_bias_per_rad
    return par


def initial_filter_state(streams, assumed, cfg):
    """Nominal x (24,) and P (23, 23) from the first measurements."""
    use_mag = "mag" in cfg.sensors
    init = initial_state(streams, assumed, use_mag)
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
    lv = np.radians(cfg.init_level_sigma_deg)
    eps = Rz @ np.diag([lv**2, lv**2, init["sig_yaw"] ** 2]) @ Rz.T
    P[IA:IA + 3, IA:IA + 3] = eps
    if init["f_level"] is not None:
        # Leveling with the uncorrected accelerometer tilts the attitude by J (b_a + M_a f):
        # theta = A dx + eps with dx = estimate - truth = -(b_a, M_a) (estimates start at 0).
        # Without these correlations the filter believes it can tell the tilt from the
        # accelerometer errors, which coordinated flight cannot (NEES 21 instead of 9).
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
    return x, P, init


@register("ekf", EkfConfig)
class EKF:
    """Loosely coupled error-state GPS/INS EKF (see the module docstring)."""

    def __init__(self, config, assumed, rng=None):
        self.config = config
        self.assumed = assumed

    def run(self, streams, on_chunk=None, chunk_s=5.0):
        """Run over all IMU steps; with ``on_chunk``, in chunks of ``chunk_s`` seconds, each
        handed as an :class:`Output` to ``on_chunk`` as soon as it is done (live views)."""
        cfg = self.config
        imu = streams.imu
        if imu is None or len(imu["t"]) < 2:
            from uavfusion.frames import UavfusionError

            raise UavfusionError(f"filter {cfg.filter_id} needs the IMU")
        x, P, init = initial_filter_state(streams, self.assumed, cfg)
        k0 = int(np.searchsorted(imu["t"], init["t0"]))
        t = np.ascontiguousarray(imu["t"][k0:])
        n = len(t)
        empty1, empty3 = np.zeros(0), np.zeros((0, 3))

        def aid(name, key, key2=None):
            s = getattr(streams, name)
            if s is None or name not in cfg.sensors or len(s["t"]) == 0:
                return empty1, (empty1 if name == "baro" else empty3), empty3
            m = s["t"] >= t[0] - 1e-9
            a = np.ascontiguousarray(s[key][m])
            b = np.ascontiguousarray(s[key2][m]) if key2 else empty3
            return np.ascontiguousarray(s["t"][m]), a, b

        gps_t, gps_p, gps_v = aid("gps", "pos" if streams.flat else "llh", "vel")
        baro_t, baro_z, _ = aid("baro", "alt")
        mag_t, mag_m, _ = aid("mag", "mag")
        mag_dec = 0.0 if streams.mag_field_n is None else float(
            np.arctan2(streams.mag_field_n[1], streams.mag_field_n[0]))
        gates = np.array([chi2_gate(cfg.gate_prob, 6), chi2_gate(cfg.gate_prob, 1),
                          chi2_gate(cfg.gate_prob, 1)])
        o_x = np.full((n, NX), np.nan)
        o_P = np.full((n, 9, 9), np.nan)
        o_d = np.full((n, NS), np.nan)
        o_nis = np.full((n, 3), np.nan)
        o_rej = np.zeros((n, 3), bool)
        o_inn = np.full((n, 8), np.nan)
        f_m = np.ascontiguousarray(imu["acc"][k0:])
        w_m = np.ascontiguousarray(imu["gyr"][k0:])
        par = _params(self.assumed, cfg)
        # chunks of the IMU steps: x and P carry over (the loop updates them in place); a
        # chunk starts one sample early so its first prediction starts where the last ended
        step = n if on_chunk is None else max(2, int(round(chunk_s / np.median(np.diff(t)))))
        a, status, k = 0, 0, n
        t_ok = np.array([t[0]])  # the last accepted GPS fix (the start counts as one)
        while a < n:
            b = min(n, a + step)
            s0 = max(a - 1, 0)
            t_lo = t[s0] + 1e-9 if a > 0 else -np.inf

            def win(tt, *arrs, t_lo=t_lo, t_hi=t[b - 1] + 1e-9):
                m = (tt > t_lo) & (tt <= t_hi)
                return (np.ascontiguousarray(tt[m]), *(np.ascontiguousarray(v[m]) for v in arrs))

            gt, gp, gv = win(gps_t, gps_p, gps_v) if len(gps_t) else (gps_t, gps_p, gps_v)
            bt, bz = win(baro_t, baro_z) if len(baro_t) else (baro_t, baro_z)
            mt, mm = win(mag_t, mag_m) if len(mag_t) else (mag_t, mag_m)
            sl = slice(s0, b)
            keep = (o_nis[s0].copy(), o_rej[s0].copy(), o_inn[s0].copy())
            status, kk = ekf_run(t[sl], f_m[sl], w_m[sl], x, P, par, gt, gp, gv, bt, bz, mt,
                                 mm, mag_dec, streams.flat, streams.g_flat, streams.origin[2],
                                 gates, cfg.process_noise_scale, cfg.measurement_noise_scale,
                                 cfg.gps_reset_s, t_ok, o_x[sl], o_P[sl], o_d[sl], o_nis[sl],
                                 o_rej[sl], o_inn[sl])
            if a > 0:  # the overlap row was the last chunk's: keep its update records
                o_nis[s0], o_rej[s0], o_inn[s0] = keep
            if status:
                k = s0 + kk
                break
            if on_chunk is not None:
                on_chunk(ins_output(cfg, streams, t[a:b], o_x[a:b], o_P[a:b], o_d[a:b],
                                    o_nis[a:b], o_rej[a:b], o_inn[a:b], ""))
            a = b
        diverged = ""
        if status:
            cause = "non-finite state" if status == 1 else "covariance not positive definite"
            diverged = f"filter {cfg.filter_id} diverged at t = {t[k]:.3f} s: {cause}"
            n = k  # keep what was estimated up to then
        return ins_output(cfg, streams, t[:n], o_x[:n], o_P[:n], o_d[:n], o_nis[:n],
                          o_rej[:n], o_inn[:n], diverged)


def ins_output(cfg, streams, t, X, P, D, nis, rej, inn, diverged):
    """An :class:`Output` from nominal states X (n, 39), P blocks and update records."""
    if streams.flat:
        pos = X[:, 0:3]
    else:
        lat0, lon0, h0 = streams.origin
        pos = E.geodetic_to_ned(X[:, 0], X[:, 1], X[:, 2], lat0, lon0, h0)
    sd = np.sqrt(D)
    biases = {}
    for name, ix, iP in (("acc_bias", XBA, IBA), ("gyr_bias", XBG, IBG),
                         ("gps_err", XGE, IGE)):
        for j, a in enumerate("ned" if name == "gps_err" else "xyz"):
            biases[f"{name}_{a}"] = (X[:, ix + j], sd[:, iP + j])
    for j, a in enumerate("xyz"):
        biases[f"gyr_scale_{a}"] = (X[:, XM + 4 * j], sd[:, ISG + 4 * j])
        biases[f"acc_scale_{a}"] = (X[:, XMA + 4 * j], sd[:, ISA + 4 * j])
    biases["baro_bias"] = (X[:, XBB], sd[:, IBB])
    biases["mag_heading_bias"] = (X[:, XMB], sd[:, IMB])
    out = Output(t=t, pos_n=pos, vel_n=X[:, 3:6], q_nb=X[:, 6:10], P=P, biases=biases,
                 diverged=diverged)
    for j, s in enumerate(("gps", "baro", "mag")):
        if s in cfg.sensors and getattr(streams, s) is not None:
            out.nis[s] = nis[:, j]
            out.rejected[s] = rej[:, j]
    names = ["gps_innov_pos_n", "gps_innov_pos_e", "gps_innov_pos_d", "gps_innov_vel_n",
             "gps_innov_vel_e", "gps_innov_vel_d", "baro_innov", "mag_innov"]
    for j, nm in enumerate(names):
        if nm.split("_")[0] in out.nis:
            out.innovations[nm] = inn[:, j]
    return out
