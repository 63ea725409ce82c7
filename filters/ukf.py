"""Error-state UKF: the EKF's 38-state GPS/INS model with Van der Merwe's scaled sigma
points (filterpy's weights and names, :class:`UnscentedError`).

The UKF's state is the error of a nominal INS state (estimate minus truth).  Each sigma
point is a hypothesis of that error; the process model turns it into the hypothesised true
state (nominal ⊖ error, the attitude composed as a quaternion), propagates it through the
strapdown mechanization with the IMU corrected by the hypothesis' own biases and error
matrices, and expresses it again as an error against the propagated nominal.  Means are
taken in that tangent space and folded into the nominal by quaternion composition after
each update (``state_add`` composes rotations): quaternions are never averaged as vectors.

The measurements are the shared models of :mod:`uavfusion.filters.gpsins`, linear in the
error state: a sigma point's predicted measurement is ``H`` times it.  The prediction
(Cholesky, sigma points, propagation, unscented transform) is one numba call; sigma points
are re-drawn only before an update.  Segments, resets, time of validity and the no-GPS
levelling are the EKF's (:func:`uavfusion.filters.ekf.run_segments`).
"""

from dataclasses import dataclass

import numpy as np
from numba import njit

from uavfusion.filters import ekf as K
from uavfusion.filters import lockout
from uavfusion.filters.base import AIDING, chi2_gate, register
from uavfusion.filters.gpsins import (
    baro_height,
    gps_fix,
    level_from_gravity,
    level_variance,
    mag_heading,
)
from uavfusion.filters.ins import gravity, quat_to_dcm, radii_h, rotvec_mul_quat
from uavfusion.filters.model import sampling_variance
from uavfusion.frames.config import positive


@njit(cache=True)
def _diff(xe, xt, flat, d):
    """d = xe ⊖^-1 xt: the error (estimate minus truth) of xt seen from xe."""
    if flat:
        for i in range(3):
            d[i] = xe[i] - xt[i]
    else:
        lat = xe[0]
        rn, re = radii_h(lat, xe[2])
        d[0] = (xe[0] - xt[0]) * rn
        d[1] = (xe[1] - xt[1]) * re * np.cos(lat)
        d[2] = -(xe[2] - xt[2])
    for i in range(3):
        d[3 + i] = xe[3 + i] - xt[3 + i]
    # exp(theta) = q_e (x) q_t^-1
    ex, ey, ez, ew = xe[6], xe[7], xe[8], xe[9]
    tx, ty, tz, tw = -xt[6], -xt[7], -xt[8], xt[9]
    qx = ew * tx + ex * tw + ey * tz - ez * ty
    qy = ew * ty - ex * tz + ey * tw + ez * tx
    qz = ew * tz + ex * ty - ey * tx + ez * tw
    qw = ew * tw - ex * tx - ey * ty - ez * tz
    if qw < 0:
        qx, qy, qz, qw = -qx, -qy, -qz, -qw
    s = np.sqrt(qx * qx + qy * qy + qz * qz)
    a = 2.0 * np.arctan2(s, qw)
    f = a / s if s > 1e-12 else 2.0
    d[6], d[7], d[8] = qx * f, qy * f, qz * f
    for i in range(24):
        d[K.IBA + i] = xe[K.XBA + i] - xt[K.XBA + i]
    d[K.IBB] = xe[K.XBB] - xt[K.XBB]
    for i in range(3):
        d[K.IGE + i] = xe[K.XGE + i] - xt[K.XGE + i]
    d[K.IMB] = xe[K.XMB] - xt[K.XMB]


@njit(cache=True)
def propagate_sigmas(S, x, fm0, fm1, wm0, wm1, dt, flat, g_flat, par):
    """Propagate every error hypothesis S (m, 38) and the nominal x (in place); returns the
    propagated errors against the propagated nominal (m, 38)."""
    m = S.shape[0]
    states = np.empty((m, K.NX))
    ws = np.empty(K.PWS)
    for i in range(m):
        for j in range(K.NX):  # loops, not slice assignments (see filters.ekf)
            states[i, j] = x[j]
        K._correct(states[i], S[i], flat)  # the hypothesised truth: x ⊖ error
        K.propagate(states[i], fm0, fm1, wm0, wm1, dt, flat, g_flat, par, ws)
    K.propagate(x, fm0, fm1, wm0, wm1, dt, flat, g_flat, par, ws)
    out = np.empty_like(S)
    d = np.empty(K.NS)
    for i in range(m):
        _diff(x, states[i], flat, d)
        for j in range(K.NS):
            out[i, j] = d[j]
    return out


@njit(cache=True)
def merwe_sigmas(xe, P, scale):
    """Merwe sigma points in filterpy's layout: x, x + rows of chol(scale P)^T, x - ..."""
    n = xe.shape[0]
    L = np.linalg.cholesky(scale * P)
    S = np.empty((2 * n + 1, n))
    for i in range(n):
        S[0, i] = xe[i]
    for k in range(n):
        for i in range(n):
            S[1 + k, i] = xe[i] + L[i, k]
            S[1 + n + k, i] = xe[i] - L[i, k]
    return S


@njit(cache=True)
def predict_numba(xe, P, x, Wm, Wc, scale, Q, fm0, fm1, wm0, wm1, dt, flat, g_flat, par):
    """The UKF prediction in one call: Merwe sigma points of (xe, P), their propagation, and
    the unscented transform with filterpy's weights.  Propagates the nominal x in place;
    returns (xe', P')."""
    S = merwe_sigmas(xe, P, scale)
    F = propagate_sigmas(S, x, fm0, fm1, wm0, wm1, dt, flat, g_flat, par)
    m = Wm @ F
    Y = F - m
    Pn = (Y.T * Wc) @ Y + Q
    return m, 0.5 * (Pn + Pn.T)


@njit(cache=True)
def record(x, xe, P, flat, k, X, Pb, D):
    """Row k of the outputs: the estimate (nominal x with the error xe folded in), the
    (9, 9) block and the diagonal of P; returns False if x or P is not finite or P's
    diagonal not positive (the filter diverged)."""
    est = x.copy()
    K._correct(est, xe, flat)
    ok = True
    for i in range(K.NX):
        X[k, i] = est[i]
        ok = ok and np.isfinite(est[i]) and np.isfinite(x[i])
    for i in range(9):
        for j in range(9):
            Pb[k, i, j] = P[i, j]
    for i in range(K.NS):
        D[k, i] = P[i, i]
        ok = ok and P[i, i] > 0.0
        for j in range(K.NS):
            ok = ok and np.isfinite(P[i, j])
    return ok


@njit(cache=True)
def state_add(x, dx):
    """x ⊕ dx for error states: the attitude errors compose as rotations,
    exp(-x') = exp(-dx) exp(-x); the rest adds."""
    out = x + dx
    q = np.array([0.0, 0.0, 0.0, 1.0])
    a = np.empty(4)
    b = np.empty(4)
    rotvec_mul_quat(-x[K.IA], -x[K.IA + 1], -x[K.IA + 2], q, a)  # exp(-x)
    rotvec_mul_quat(-dx[K.IA], -dx[K.IA + 1], -dx[K.IA + 2], a, b)  # exp(-dx) exp(-x)
    if b[3] < 0:
        b = -b
    s = np.sqrt(b[0] ** 2 + b[1] ** 2 + b[2] ** 2)
    f = 2.0 * np.arctan2(s, b[3]) / s if s > 1e-12 else 2.0
    for i in range(3):
        out[K.IA + i] = -b[i] * f
    return out


def ut(sigmas, Wm, Wc, noise_cov):
    """filterpy's ``unscented_transform`` for plain residuals, without its ``diag(Wc)``
    product of size (2n+1)^2."""
    x = Wm @ sigmas
    y = sigmas - x
    return x, (Wc[:, None] * y).T @ y + noise_cov


def merwe_weights(n, alpha, beta, kappa):
    """Van der Merwe's scaled sigma-point weights ``(Wm, Wc)`` (2n+1,) each, the formulas of
    filterpy's ``MerweScaledSigmaPoints``: ``lambda = alpha^2 (n + kappa) - n``, the centre
    ``lambda / (n + lambda)`` (plus ``1 - alpha^2 + beta`` for the covariance), the others
    ``1 / (2 (n + lambda))``."""
    lam = alpha**2 * (n + kappa) - n
    Wm = np.full(2 * n + 1, 0.5 / (n + lam))
    Wc = Wm.copy()
    Wm[0] = lam / (n + lam)
    Wc[0] = lam / (n + lam) + (1.0 - alpha**2 + beta)
    return Wm, Wc


class UnscentedError:
    """The UKF's error state: mean ``x`` (NS,), covariance ``P``, its sigma points and the
    unscented update (filterpy's names: ``K``, ``y``, ``S``).  Not filterpy's
    ``UnscentedKalmanFilter``: it calls ``fx`` and ``hx`` once per sigma point in Python and
    loops to build sigma points and cross variances (~1.3 ms a step for 15 states); here
    the prediction is one numba call (:func:`predict_numba`) and the rest is vectorized."""

    def __init__(self, P, alpha, beta, kappa):
        self.x, self.P = np.zeros(P.shape[0]), P
        self.Wm, self.Wc = merwe_weights(P.shape[0], alpha, beta, kappa)
        self.scale = alpha**2 * (P.shape[0] + kappa)  # n + lambda
        self.sigmas_f = None

    def redraw(self):
        self.sigmas_f = merwe_sigmas(self.x, self.P, self.scale)

    def update_with(self, z, R, sigmas_h, zp, S, consider=None):
        """The update given the measurement sigma points ``sigmas_h`` and their unscented
        mean ``zp`` and covariance ``S`` (R included).  ``consider = (lo, hi)``: those states
        are considered (Schmidt), their gain rows zeroed and the covariance updated for
        that gain, ``P - K Pxz^T - Pxz K^T + K S K^T``."""
        SI = np.linalg.inv(S)
        Pxz = (self.Wc[:, None] * (self.sigmas_f - self.x)).T @ (sigmas_h - zp)
        self.K = Pxz @ SI
        self.y = z - zp
        if consider is None:
            self.x = state_add(self.x, self.K @ self.y)
            self.P = self.P - self.K @ S @ self.K.T
            return
        self.K[consider[0]:consider[1]] = 0.0
        self.x = state_add(self.x, self.K @ self.y)
        KPxz = self.K @ Pxz.T
        self.P = self.P - KPxz - KPxz.T + self.K @ S @ self.K.T


@dataclass(frozen=True, kw_only=True)
class UkfConfig(K.EkfConfig):
    type: str = "ukf"
    alpha: float = 1.0  #: Merwe spread; with kappa = 0 all weights are positive
    beta: float = 2.0
    kappa: float = 0.0

    def __post_init__(self):
        super().__post_init__()
        positive(self.alpha, "alpha")


@register("ukf", UkfConfig)
class UKF:
    """Unscented error-state GPS/INS filter (see the module docstring)."""

    #: set True before ``run`` to keep what an RTS smoother needs (as the EKF's)
    record_smoother = False
    smoothable = True

    def __init__(self, config, assumed, rng=None):
        self.config, self.assumed = config, assumed

    def run(self, streams):
        cfg = self.config
        par = K._params(self.assumed, cfg)
        opts = K.run_options(streams, cfg)
        scale = cfg.alpha**2 * (K.NS + cfg.kappa)  # lambda + n
        self._srec = [] if self.record_smoother else None

        def segment(sub, x, P, init, k0, b0, rec, gstate):
            return self._segment(sub, cfg, par, opts, scale, x, P, init, k0, b0, rec, gstate)
        out = K.run_segments(streams, cfg, self.assumed, par, segment)
        if self._srec is not None:
            out.extras["smoother"] = {"kind": "ins", "segments": self._srec,
                                      "flat": bool(streams.flat), "origin": streams.origin}
        return out

    def _segment(self, sub, cfg, par, opts, scale, x, P, init, k0, b0, rec, gstate):
        """The UKF over the IMU steps ``k0:b0`` of one segment (see ``filters.ekf``)."""
        ukf = UnscentedError(clamp_yaw(P, scale), cfg.alpha, cfg.beta, cfg.kappa)
        t = rec.t[k0:b0]
        f_m = np.ascontiguousarray(rec.imu["acc"][k0:b0])
        w_m = np.ascontiguousarray(rec.imu["gyr"][k0:b0])
        n = len(t)
        flat, g, mean = sub.flat, sub.g_flat, opts[K.O_MEAN] > 0.5
        q_samp = sampling_variance(t, f_m, w_m, mean, par[K.Q_A], par[K.Q_G])
        gates = (chi2_gate(cfg.gate_prob, 6), chi2_gate(cfg.gate_prob, 1),
                 chi2_gate(cfg.gate_prob, 1))
        s_r = cfg.measurement_noise_scale
        Rg = np.diag([par[K.R_GWH] ** 2] * 2 + [par[K.R_GWV] ** 2] + [par[K.R_GV] ** 2] * 3) * s_r
        Rb = np.array([[par[K.R_B] ** 2 * s_r]])
        aid = K.aiding_streams(sub, cfg, t[0], init["gps_t"], init["baro_t"])
        level_t = K.levelling_times(rec, t)
        ptr = dict.fromkeys(aid, 0)
        ptr["level"] = 0
        Hf = np.zeros((2, K.NS))
        # the process noise of each distinct step (to 1 ns)
        dts, step = np.unique(np.round(np.diff(t), 9), return_inverse=True)
        Qs = np.zeros((len(dts), K.NS, K.NS))
        for i, dt in enumerate(dts):
            K.fill_qd(dt, par, cfg.process_noise_scale, Qs[i])
        C = np.empty((3, 3))
        H = {"gps": np.zeros((6, K.NS)), "baro": np.zeros((1, K.NS)), "mag": np.zeros((1, K.NS))}
        h_tilt, acc_n = np.empty(2), np.zeros(3)
        w1 = w_m[0]
        srec = None
        if self._srec is not None:  # the EKF's records: its linearization at this estimate
            srec = K.smoother_records(n, sum(len(a[0]) for a in aid.values()) + len(level_t))
            self._srec.append((k0, np.array(t), srec))
        try:
            for k in range(n):
                kk = k0 + k
                if k > 0:
                    dt = t[k] - t[k - 1]
                    a = k if mean else k - 1
                    Q = Qs[step[k - 1]]
                    if not mean or par[K.Q_MB] > 0:
                        qd = np.zeros(K.NS)
                        qd[K.IA:K.IA + 3] = q_samp[k, 0]
                        qd[K.IV:K.IV + 3] = q_samp[k, 1]
                        if par[K.Q_MB] > 0:  # the heading bias walks as the vehicle turns
                            quat_to_dcm(x[6:10], C)
                            qd[K.IMB] = (par[K.Q_MB] * abs(K.heading_rate(C, w_m[k])) * dt
                                         * cfg.process_noise_scale)
                        Q = Q + np.diag(qd)
                    ukf.x, ukf.P = predict_numba(ukf.x, ukf.P, x, ukf.Wm, ukf.Wc, scale, Q,
                                                 f_m[a], f_m[k], w_m[a], w_m[k], dt, flat, g,
                                                 par)
                    w1 = w_m[k] - x[K.XBG:K.XBG + 3]
                    if srec is not None:
                        K.record_linearization(srec, k, x, f_m[k], w_m[k], dt, flat, par)
                if srec is not None:
                    srec[6][1] = k
                quat_to_dcm(x[6:10], C)
                acc_n[:] = C @ (f_m[k] - x[K.XBA:K.XBA + 3])
                g_k = g if flat else gravity(x[0], x[2])
                acc_n[2] += g_k
                for j, s in enumerate(AIDING):
                    at, av, av2 = aid[s]
                    while ptr[s] < len(at) and at[ptr[s]] <= t[k] + 1e-9:
                        i = ptr[s]
                        ptr[s] += 1
                        late = max(t[k] - at[i], 0.0)
                        z, Hs = np.empty(6 if s == "gps" else 1), H[s]
                        if s == "gps":
                            gps_fix(x, av[i], av2[i], flat, late, acc_n, z, Hs)
                            R = Rg
                        elif s == "baro":
                            baro_height(x, av[i], flat, opts[K.O_H0], late, z, Hs)
                            R = Rb
                        else:
                            mag_heading(x, av[i], opts[K.O_DEC], opts[K.O_TAN_INCL], late,
                                        K.heading_rate(C, w1), z, Hs, h_tilt)
                            Hs[0, K.IA:K.IA + 2] = h_tilt  # exact row, the tilt considered
                            R = np.array([[par[K.R_M] ** 2 * s_r]])
                        ukf.redraw()
                        zs = ukf.sigmas_f @ Hs.T  # the models are linear in the error
                        zp, S = ut(zs, ukf.Wm, ukf.Wc, R)
                        y = z - zp
                        d2 = float(y @ np.linalg.solve(S, y))
                        rec.nis[kk, j] = d2
                        rec.inn[kk, (0 if s == "gps" else 6 if s == "baro" else 7):][:len(z)] = z
                        if d2 > gates[j]:
                            rec.rej[kk, j] = True
                            if s == "gps" and lockout.rejected(gstate, t[k],
                                                                 float(cfg.gps_reset_s)):
                                K._correct(x, ukf.x, flat)  # reset to the fix (filters.ekf)
                                ukf.x = np.zeros(K.NS)
                                gps_fix(x, av[i], av2[i], flat, late, acc_n, z, Hs)
                                K.reset_to_gps(x, ukf.P, z, R, flat)
                                rec.reset[kk] = True
                            continue
                        if s == "gps":
                            lockout.accepted(gstate)
                        self._update(ukf, x, z, R, zs, zp, S, flat,
                                     (K.IA, K.IA + 2) if s == "mag" else None, srec, Hs)
                while ptr["level"] < len(level_t) and level_t[ptr["level"]] <= t[k] + 1e-9:
                    ptr["level"] += 1
                    z = np.empty(2)
                    level_from_gravity(x, f_m[k], z, Hf)
                    Rf = np.eye(2) * level_variance(f_m[k], g_k, opts[K.O_NOAID])
                    ukf.redraw()
                    zs = ukf.sigmas_f @ Hf.T
                    zp, S = ut(zs, ukf.Wm, ukf.Wc, Rf)
                    self._update(ukf, x, z, Rf, zs, zp, S, flat, None, srec, Hf)
                if srec is not None:
                    K._record_rows(srec, k, ukf.P)
                if not record(x, ukf.x, ukf.P, flat, kk, rec.x, rec.P, rec.d):
                    raise np.linalg.LinAlgError("non-finite state or covariance")
        except np.linalg.LinAlgError:
            return 3, kk
        K._correct(x, ukf.x, flat)  # the segment's end state, for the next one
        P[:, :] = ukf.P
        return 0, b0

    @staticmethod
    def _update(ukf, x, z, R, zs, zp, S, flat, consider=None, srec=None, H=None):
        ukf.update_with(z, R, zs, zp, S, consider)
        if srec is not None:  # the models are linear in the error: H is the update's
            K._record_update(srec, ukf.y, H, ukf.K, np.linalg.inv(S))
        ukf.P = 0.5 * (ukf.P + ukf.P.T)
        K.rotate_attitude_cov(ukf.P, ukf.x[K.IA:K.IA + 3])  # P follows the turned nominal
        K._correct(x, ukf.x, flat)  # fold the error into the nominal
        ukf.x = np.zeros(K.NS)


def clamp_yaw(P, scale):
    """P with the yaw variance shrunk (its correlations kept) so that no sigma point
    reaches half a turn: ``sqrt(scale P_yy) <= 0.9 pi`` (an unknown heading would wrap)."""
    P = P.copy()
    i = K.IA + 2
    top = (0.9 * np.pi) ** 2 / scale
    if P[i, i] > top:
        f = np.sqrt(top / P[i, i])
        P[i, :] *= f
        P[:, i] *= f
    return P
