"""Error-state UKF: the EKF's 38-state GPS/INS model through filterpy's
``UnscentedKalmanFilter`` with Merwe scaled sigma points.

The UKF's state is the error of a nominal INS state (estimate minus truth).  Each sigma
point is a hypothesis of that error; the process model turns it into the hypothesised true
state (nominal ⊖ error, the attitude composed as a quaternion), propagates it through the
strapdown mechanization with the IMU corrected by the hypothesis' own biases and error
matrices, and expresses it again as an error against the propagated nominal.  Means are
taken in that tangent space and folded into the nominal by quaternion composition after
each update (``state_add`` composes rotations): quaternions are never averaged as vectors.

Speed: filterpy calls ``fx`` once per sigma point (77 here, ~1.3 ms a step for 15 states)
and loops in Python to build sigma points (124 us a call here) and cross variances
(650 us an update).  The prediction (Cholesky, Merwe sigma points, propagation, unscented
transform with filterpy's weights) runs as one numba call, without filterpy's re-draw of
sigma points after it (done only before an update); the update uses filterpy's UKF object
with its sigma points, measurement sigma points and cross variance built vectorized with
filterpy's own formulas.
"""

from dataclasses import dataclass

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
from numba import njit
from scipy.spatial.transform import Rotation

from uavfusion.filters import ekf as K
from uavfusion.filters.base import chi2_gate, register
from uavfusion.filters.ins import quat_to_dcm, radii_h, rotvec_mul_quat
from uavfusion.frames import UavfusionError
from uavfusion.frames import earth as E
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


class _UKF(UnscentedKalmanFilter):
    """filterpy's UKF with its per-sigma-point loops vectorized (same formulas)."""

    def redraw(self):
        self.sigmas_f = merwe_sigmas(self.x, self.P, self.points_fn.alpha**2 * (
            self.points_fn.n + self.points_fn.kappa))

    def cross_variance(self, x, z, sigmas_f, sigmas_h):
        return (self.Wc[:, None] * (sigmas_f - x)).T @ (sigmas_h - z)

    def update_with(self, z, R, sigmas_h, zp, S):
        """filterpy's ``update`` given the measurement sigma points already computed."""
        self.sigmas_h, self.S = sigmas_h, S
        self.SI = np.linalg.inv(S)
        self.K = self.cross_variance(self.x, zp, self.sigmas_f, sigmas_h) @ self.SI
        self.y = z - zp
        self.x = self.state_add(self.x, self.K @ self.y)
        self.P = self.P - self.K @ S @ self.K.T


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

    def __init__(self, config, assumed, rng=None):
        self.config, self.assumed = config, assumed

    def run(self, streams):
        cfg = self.config
        imu = streams.imu
        if imu is None or len(imu["t"]) < 2:
            raise UavfusionError(f"filter {cfg.filter_id} needs the IMU")
        x, P0, init = K.initial_filter_state(streams, self.assumed, cfg)
        par = K._params(self.assumed, cfg)
        pts = MerweScaledSigmaPoints(K.NS, alpha=cfg.alpha, beta=cfg.beta, kappa=cfg.kappa)
        scale = cfg.alpha**2 * (K.NS + cfg.kappa)  # lambda + n
        ukf = _UKF(dim_x=K.NS, dim_z=6, dt=0.01, hx=None, fx=None, points=pts)
        ukf.state_add = state_add
        ukf.x, ukf.P = np.zeros(K.NS), P0.copy()
        k0 = int(np.searchsorted(imu["t"], init["t0"]))
        t = imu["t"][k0:]
        f_m, w_m = np.ascontiguousarray(imu["acc"][k0:]), np.ascontiguousarray(imu["gyr"][k0:])
        n = len(t)
        flat, g = streams.flat, streams.g_flat
        gates = (chi2_gate(cfg.gate_prob, 6), chi2_gate(cfg.gate_prob, 1),
                 chi2_gate(cfg.gate_prob, 1))
        s_r = cfg.measurement_noise_scale
        Rg = np.diag([par[K.R_GWH] ** 2] * 2 + [par[K.R_GWV] ** 2] + [par[K.R_GV] ** 2] * 3) * s_r
        Rb = np.array([[par[K.R_B] ** 2 * s_r]])
        Rm = np.array([[par[K.R_M] ** 2 * s_r]])
        mag_dec = 0.0 if streams.mag_field_n is None else float(
            np.arctan2(streams.mag_field_n[1], streams.mag_field_n[0]))
        aid = {s: getattr(streams, s) if s in cfg.sensors else None for s in ("gps", "baro",
                                                                              "mag")}
        ptr = {s: (0 if aid[s] is None else int(np.searchsorted(aid[s]["t"], t[0] - 1e-9)))
               for s in aid}
        X, Pb = np.full((n, K.NX), np.nan), np.full((n, 9, 9), np.nan)
        D = np.full((n, K.NS), np.nan)
        nis, rej = np.full((n, 3), np.nan), np.zeros((n, 3), bool)
        inn = np.full((n, 8), np.nan)
        # the process noise of each distinct step (to 1 ns)
        dts, step = np.unique(np.round(np.diff(t), 9), return_inverse=True)
        Qs = np.zeros((len(dts), K.NS, K.NS))
        for i, dt in enumerate(dts):
            K.fill_qd(dt, par, cfg.process_noise_scale, Qs[i])
        diverged, last = "", n
        t_ok = t[0]  # the last accepted GPS fix (the start counts as one)
        C = np.empty((3, 3))
        try:
            for k in range(n):
                if k > 0:
                    ukf.x, ukf.P = predict_numba(ukf.x, ukf.P, x, ukf.Wm, ukf.Wc, scale,
                                                 Qs[step[k - 1]], f_m[k - 1], f_m[k],
                                                 w_m[k - 1], w_m[k], t[k] - t[k - 1], flat, g,
                                                 par)
                    if par[K.Q_MB] > 0:  # the heading bias walks as the vehicle turns
                        quat_to_dcm(x[6:10], C)
                        ukf.P[K.IMB, K.IMB] += (par[K.Q_MB] * abs(K.heading_rate(C, w_m[k]))
                                                * (t[k] - t[k - 1]) * cfg.process_noise_scale)
                for j, s in enumerate(("gps", "baro", "mag")):
                    a = aid[s]
                    while a is not None and ptr[s] < len(a["t"]) and a["t"][ptr[s]] <= t[k] + 1e-9:
                        i = ptr[s]
                        ptr[s] += 1
                        z, hx, R = self._measurement(s, a, i, x, streams, Rg, Rb, Rm, mag_dec)
                        ukf.redraw()
                        zs = hx(ukf.sigmas_f)
                        zp, S = ut(zs, ukf.Wm, ukf.Wc, R)
                        y = z - zp
                        d2 = float(y @ np.linalg.solve(S, y))
                        nis[k, j] = d2
                        inn[k, (0 if s == "gps" else 6 if s == "baro" else 7):][:len(z)] = z
                        if d2 > gates[j]:
                            rej[k, j] = True
                            if s == "gps" and cfg.gps_reset_s and t[k] - t_ok > cfg.gps_reset_s:
                                # locked out by the gate: reset to the fix (filters.ekf)
                                K._correct(x, ukf.x, flat)
                                ukf.x = np.zeros(K.NS)
                                z, _, _ = self._measurement(s, a, i, x, streams, Rg, Rb, Rm,
                                                            mag_dec)
                                K.reset_to_gps(x, ukf.P, z, R, flat)
                                t_ok = t[k]
                            continue
                        if s == "gps":
                            t_ok = t[k]
                        ukf.update_with(z, R, zs, zp, S)
                        ukf.P = 0.5 * (ukf.P + ukf.P.T)
                        K._correct(x, ukf.x, flat)  # fold the error into the nominal
                        ukf.x = np.zeros(K.NS)
                if not record(x, ukf.x, ukf.P, flat, k, X, Pb, D):
                    raise np.linalg.LinAlgError("non-finite state or covariance")
        except np.linalg.LinAlgError as exc:
            diverged = f"filter {cfg.filter_id} diverged at t = {t[k]:.3f} s: {exc}"
            last = k
        return K.ins_output(cfg, streams, t[:last], X[:last], Pb[:last], D[:last], nis[:last],
                            rej[:last], inn[:last], diverged)

    @staticmethod
    def _measurement(s, a, i, x, streams, Rg, Rb, Rm, mag_dec):
        """Relative measurement z - h(nominal) and the error hypothesis' predicted one."""
        if s == "gps":
            if streams.flat:
                dp = a["pos"][i] - x[0:3]
            else:
                lat, h = x[0], x[2]
                r_n, r_e = E.radii(lat)
                llh = a["llh"][i]
                dp = np.array([(llh[0] - lat) * (r_n + h),
                               (llh[1] - x[1]) * (r_e + h) * np.cos(lat), -(llh[2] - h)])
            z = np.concatenate([dp - x[K.XGE:K.XGE + 3], a["vel"][i] - x[3:6]])

            def hx(sg):  # (m, 38) -> (m, 6)
                return np.hstack([-sg[:, K.IP:K.IP + 3] - sg[:, K.IGE:K.IGE + 3],
                                  -sg[:, K.IV:K.IV + 3]])
            return z, hx, Rg
        if s == "baro":
            hh = x[2] if not streams.flat else streams.origin[2] - x[2] + (
                x[0] ** 2 + x[1] ** 2) / (2 * E.A)
            z = np.array([a["alt"][i] - hh - x[K.XBB]])

            def hx(sg):
                return (sg[:, K.IP + 2] - sg[:, K.IBB])[:, None]
            return z, hx, Rb
        q = Rotation.from_quat(x[6:10])
        yaw, pitch, roll = q.as_euler("ZYX")
        m = a["mag"][i]
        cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
        mx = cp * m[0] + sp * sr * m[1] + sp * cr * m[2]
        my = cr * m[1] - sr * m[2]
        psi_m = mag_dec - np.arctan2(my, mx)
        z = np.array([(psi_m - yaw - x[K.XMB] + np.pi) % (2 * np.pi) - np.pi])

        def hx(sg):
            qt = Rotation.from_rotvec(-sg[:, K.IA:K.IA + 3]) * q
            dy = qt.as_euler("ZYX")[:, 0] - yaw
            return ((dy + np.pi) % (2 * np.pi) - np.pi - sg[:, K.IMB])[:, None]
        return z, hx, Rm
