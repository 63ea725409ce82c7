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
are re-drawn only before an update.  The steps (:class:`_UkfSteps`) run on the shared
fusion loop (:func:`uavfusion.filters.loop.run_steps`: gating, lock-out resets, buffers);
segments, resets, time of validity and the no-GPS levelling are the EKF's
(:func:`uavfusion.filters.ekf.run_segments`).
"""

from dataclasses import dataclass

import numpy as np

from uavfusion.filters import ekf as K
from uavfusion.filters.base import aiding_gates, register
from uavfusion.filters.gpsins import (
    gps_fix,
    level_from_gravity,
    level_variance,
)
from uavfusion.filters.ins import (
    gravity,
    hamilton,
    quat_rotvec,
    quat_to_dcm,
    radii_h,
    rotvec_mul_quat,
)
from uavfusion.filters.ins_steps import InsSteps
from uavfusion.frames.config import positive
from uavfusion.frames.jit import njit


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
    d[6], d[7], d[8] = quat_rotvec(*hamilton(xe[6], xe[7], xe[8], xe[9],
                                             -xt[6], -xt[7], -xt[8], xt[9]))
    for i in range(K.NIMU):
        d[K.IBA + i] = xe[K.XBA + i] - xt[K.XBA + i]
    d[K.IBB] = xe[K.XBB] - xt[K.XBB]
    for i in range(3):
        d[K.IGE + i] = xe[K.XGE + i] - xt[K.XGE + i]
    d[K.IMB] = xe[K.XMB] - xt[K.XMB]


@njit(cache=True)
def propagate_sigmas(S, x, fm0, fm1, wm0, wm1, dt, flat, g_flat, par):
    """Propagate every error hypothesis S (m, 38) and the nominal x (in place), each with
    the IMU corrected by its own errors (:func:`uavfusion.filters.ekf.imu_correct`); returns
    the propagated errors against the propagated nominal (m, 38)."""
    m = S.shape[0]
    states = np.empty((m, K.NX))
    ws = np.empty(K.PWS)
    for i in range(m):
        for j in range(K.NX):  # loops, not slice assignments (see filters.ekf)
            states[i, j] = x[j]
        K.correct_nominal(states[i], S[i], flat)  # the hypothesised truth: x ⊖ error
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
    K.correct_nominal(est, xe, flat)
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
    r = quat_rotvec(b[0], b[1], b[2], b[3])
    for i in range(3):
        out[K.IA + i] = -r[i]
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
        par = K.ins_params(self.assumed, cfg)
        opts = K.run_options(streams, cfg)
        self._srec = [] if self.record_smoother else None

        def segment(sub, x, P, init, k0, b0, rec, gstate):
            return self._segment(sub, cfg, par, opts, x, P, init, k0, b0, rec, gstate)
        out = K.run_segments(streams, cfg, self.assumed, par, segment)
        if self._srec is not None:
            out.extras["smoother"] = {"kind": "ins", "segments": self._srec,
                                      "flat": bool(streams.flat), "origin": streams.origin}
        return out

    def _segment(self, sub, cfg, par, opts, x, P, init, k0, b0, rec, gstate):
        """The UKF over the IMU steps ``k0:b0`` of one segment (see ``filters.ekf``) on the
        shared loop (:func:`~uavfusion.filters.loop.run_steps`)."""
        steps = _UkfSteps(sub, cfg, par, opts, self.assumed, x, P, init, k0, b0, rec, self._srec)
        gates = aiding_gates(cfg.gate_prob)
        status, k = steps.run(gates, gstate)
        if status:
            return status, k0 + k
        K.correct_nominal(x, steps.ukf.x, sub.flat)  # the segment's end state, for the next one
        P[:, :] = steps.ukf.P
        return 0, b0


class _UkfSteps(InsSteps):
    """The UKF's steps (:class:`~uavfusion.filters.loop.Steps`) over the IMU samples
    ``k0:b0`` of one segment: the nominal INS state ``x`` (NX,) propagated with the IMU and
    the error's sigma points (:func:`predict_numba`); the measurements are the
    :mod:`uavfusion.filters.gpsins` models, linear in the error state, so a sigma point's
    predicted measurement is ``H`` times it; each update is folded into the nominal."""

    def __init__(self, sub, cfg, par, opts, assumed, x, P, init, k0, b0, rec, srecs):
        super().__init__(sub, cfg, par, opts, assumed, x, init, k0, b0, rec)
        self.scale = cfg.alpha**2 * (K.NS + cfg.kappa)  # lambda + n
        self.ukf = UnscentedError(clamp_yaw(P, self.scale), cfg.alpha, cfg.beta, cfg.kappa)
        t, self.g = self.t, sub.g_flat
        self.Hf = np.zeros((2, K.NS))
        # the process noise of each distinct step (to 1 ns)
        dts, self.step = np.unique(np.round(np.diff(t), 9), return_inverse=True)
        self.Qs = np.zeros((len(dts), K.NS, K.NS))
        for i, dt in enumerate(dts):
            K.fill_qd(dt, par, cfg.process_noise_scale, self.Qs[i])
        self.acc_n = np.zeros(3)
        self.w1 = self.w_m[0]
        self.srec = None
        if srecs is not None:  # the EKF's records: its linearization at this estimate
            self.srec = K.smoother_records(
                len(t), sum(len(a[0]) for a in self.aid.values()) + len(self.level_t))
            srecs.append((k0, np.array(t), self.srec))

    def advance(self, k):
        par, x, w_m, f_m, ukf = self.par, self.x, self.w_m, self.f_m, self.ukf
        dt = self.t[k] - self.t[k - 1]
        a = k if self.mean else k - 1
        Q = self.Qs[self.step[k - 1]]
        if not self.mean or par[K.Q_MB] > 0:
            qd = np.zeros(K.NS)
            qd[K.IA:K.IA + 3] = self.q_samp[k, 0]
            qd[K.IV:K.IV + 3] = self.q_samp[k, 1]
            if par[K.Q_MB] > 0:  # the heading bias walks as the vehicle turns
                quat_to_dcm(x[6:10], self.C)
                qd[K.IMB] = (par[K.Q_MB] * abs(K.heading_rate(self.C, w_m[k])) * dt
                             * self.cfg.process_noise_scale)
            Q = Q + np.diag(qd)
        ukf.x, ukf.P = predict_numba(ukf.x, ukf.P, x, ukf.Wm, ukf.Wc, self.scale, Q, f_m[a],
                                     f_m[k], w_m[a], w_m[k], dt, self.flat, self.g, par)
        self.w1 = w_m[k] - x[K.XBG:K.XBG + 3]
        if self.srec is not None:
            K.record_linearization(self.srec, k, x, f_m[k], w_m[k], dt, self.flat, par)

    def begin_step(self, k):
        x = self.x
        if self.srec is not None:
            self.srec[6][1] = k
        quat_to_dcm(x[6:10], self.C)
        self.acc_n[:] = self.C @ (self.f_m[k] - x[K.XBA:K.XBA + 3])
        self.g_k = self.g if self.flat else gravity(x[0], x[2])
        self.acc_n[2] += self.g_k

    def gps_acc_n(self):
        return self.acc_n

    def gated_update(self, z, H, R, gate, consider):
        ukf = self.ukf
        ukf.redraw()
        zs = ukf.sigmas_f @ H.T  # the models are linear in the error
        zp, S = ut(zs, ukf.Wm, ukf.Wc, R)
        y = z - zp
        d2 = float(y @ np.linalg.solve(S, y))
        if d2 > gate:
            return d2, False
        self._update(z, R, zs, zp, S, consider, H)
        return d2, True

    def lockout_reset(self, z, R, j, i, k):
        """Reset to the fix (:func:`uavfusion.filters.ekf.reset_to_gps`)."""
        x, ukf = self.x, self.ukf
        K.correct_nominal(x, ukf.x, self.flat)
        ukf.x = np.zeros(K.NS)
        at, av, av2 = self.aid["gps"]
        gps_fix(x, av[i], av2[i], self.flat, max(self.t[k] - at[i], 0.0), self.acc_n, z,
                self.H["gps"])
        K.reset_to_gps(x, ukf.P, z, R, self.flat)

    def end_step(self, k):
        ukf, f_m, lt = self.ukf, self.f_m, self.level_t
        while self.i_level < len(lt) and lt[self.i_level] <= self.t[k] + 1e-9:
            self.i_level += 1
            z = np.empty(2)
            level_from_gravity(self.x, f_m[k], z, self.Hf)
            Rf = np.eye(2) * level_variance(f_m[k], self.g_k, self.opts[K.O_NOAID])
            ukf.redraw()
            zs = ukf.sigmas_f @ self.Hf.T
            zp, S = ut(zs, ukf.Wm, ukf.Wc, Rf)
            self._update(z, Rf, zs, zp, S, None, self.Hf)
        if self.srec is not None:
            K._record_rows(self.srec, k, ukf.P)

    def record(self, k):
        rec = self.rec
        return record(self.x, self.ukf.x, self.ukf.P, self.flat, self.k0 + k, rec.x, rec.P,
                      rec.d)

    def _update(self, z, R, zs, zp, S, consider, H):
        ukf = self.ukf
        ukf.update_with(z, R, zs, zp, S, consider)
        # P follows the turned nominal, not after the heading update (ekf.rotate_attitude_cov)
        turn = ukf.x[K.IA:K.IA + 3] if consider is None else np.zeros(3)
        if self.srec is not None:  # the models are linear in the error: H is the update's
            K._record_update(self.srec, ukf.y, H, ukf.K, np.linalg.inv(S), turn)
        ukf.P = 0.5 * (ukf.P + ukf.P.T)
        K.rotate_attitude_cov(ukf.P, turn)
        K.correct_nominal(self.x, ukf.x, self.flat)  # fold the error into the nominal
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
