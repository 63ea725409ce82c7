"""The EKF's steps on the shared fusion loop (:func:`uavfusion.filters.loop.run_steps`).

:class:`EkfOnLoop` is the EKF of :mod:`uavfusion.filters.ekf` with its step loop written in
Python around the same compiled pieces (the strapdown step, F, the covariance propagation,
the Joseph update with its gate, the reset to GPS): the loop every filter shares, with the
EKF's predict and update plugged in.  It computes what the compiled kernel
:func:`~uavfusion.filters.ekf.ekf_run` computes, in the same order (the tests hold the two
equal), at about ten times its cost a step; it is the reference the kernel is checked
against and the place to try a measurement model before it goes into the kernel.  It keeps
no smoother records and runs a segment in one piece (no live chunks).
"""

import numpy as np

from uavfusion.filters import ekf as K
from uavfusion.filters.base import AIDING
from uavfusion.filters.gpsins import (
    baro_height,
    gps_fix,
    level_from_gravity,
    level_variance,
    mag_heading,
)
from uavfusion.filters.ins import gravity, nav_rates, quat_to_dcm
from uavfusion.filters.loop import Buffers, Steps, run_steps
from uavfusion.filters.model import sampling_variance
from uavfusion.filters.ukf import INN_AT


class EkfOnLoop(K.EKF):
    """The EKF (same config, model and output) run on the shared Python loop."""

    def run(self, streams):
        """Fuse ``streams`` into an :class:`~uavfusion.filters.base.Output`."""
        return super().run(streams)

    def _segment(self, sub, cfg, par, opts, gates, x, P, init, k0, b0, rec, gstate, on_chunk,
                 chunk_s):
        steps = _EkfSteps(sub, cfg, par, opts, x, P, init, k0, b0, rec)
        pending = [(steps.aid[s][0], range(len(steps.aid[s][0]))) for s in AIDING]
        buf = Buffers(rec.nis, rec.rej, rec.reset, rec.inn, INN_AT)
        status, k = run_steps(steps, steps.t, pending, gates, AIDING.index("gps"),
                              opts[K.O_RESET], gstate, buf, k0=k0, tol=1e-9)
        return (status, k0 + k) if status else (0, b0)


class _EkfSteps(Steps):
    """The EKF's predict and update (:class:`~uavfusion.filters.loop.Steps`) over the IMU
    samples ``k0:b0`` of one segment; ``x`` (NX,) and ``P`` (NS, NS) are updated in place."""

    def __init__(self, sub, cfg, par, opts, x, P, init, k0, b0, rec):
        self.par, self.opts, self.x, self.P, self.k0, self.rec = par, opts, x, P, k0, rec
        self.t = t = np.ascontiguousarray(rec.t[k0:b0])
        self.f_m = f_m = np.ascontiguousarray(rec.imu["acc"][k0:b0])
        self.w_m = w_m = np.ascontiguousarray(rec.imu["gyr"][k0:b0])
        self.flat, self.g_flat = opts[K.O_FLAT] > 0.5, opts[K.O_G]
        self.mean = opts[K.O_MEAN] > 0.5
        self.q_samp = sampling_variance(t, f_m, w_m, self.mean, par[K.Q_A], par[K.Q_G])
        self.aid = K.aiding_streams(sub, cfg, t[0], init["gps_t"], init["baro_t"])
        self.level_t, self.i_level = K.levelling_times(rec, t), 0
        s_r = opts[K.O_SR]
        self.R = {
            "gps": np.diag([par[K.R_GWH] ** 2] * 2 + [par[K.R_GWV] ** 2]
                           + [par[K.R_GV] ** 2] * 3) * s_r,
            "baro": np.array([[par[K.R_B] ** 2 * s_r]]),
            "mag": np.array([[par[K.R_M] ** 2 * s_r]])}
        self.H = {s: np.zeros((6 if s == "gps" else 1, K.NS)) for s in AIDING}
        self.C, self.F = np.empty((3, 3)), np.zeros((K.ND, K.NS))
        self.A, self.qd = np.empty((K.ND, K.NS)), np.zeros(K.NS)
        self.w_ie, self.w_en, self.fn = np.empty(3), np.empty(3), np.empty(3)
        self.h_tilt, self.pws = np.empty(2), np.empty(K.PWS)
        self.f1 = f_m[0] - x[K.XBA:K.XBA + 3]
        self.w1 = w_m[0] - x[K.XBG:K.XBG + 3]

    def _rotate_f(self):
        """The specific force in n, summed in the kernel's order."""
        C, f1 = self.C, self.f1
        for i in range(3):
            self.fn[i] = C[i, 0] * f1[0] + C[i, 1] * f1[1] + C[i, 2] * f1[2]

    def advance(self, k):
        x, par, f_m, w_m = self.x, self.par, self.f_m, self.w_m
        dt = self.t[k] - self.t[k - 1]
        a = k if self.mean else k - 1  # an interval-mean sample holds over its interval
        self.f1, self.w1 = K.propagate(x, f_m[a], f_m[k], w_m[a], w_m[k], dt, self.flat,
                                       self.g_flat, par, self.pws)
        nav_rates(x[0], x[2], x[3], x[4], self.flat, self.w_ie, self.w_en)
        quat_to_dcm(x[6:10], self.C)
        self._rotate_f()
        K.fill_F(self.F, self.C, self.fn, self.f1, self.w1, self.w_ie, self.w_en)
        ea = np.exp(-dt / par[K.TAU_G])
        qd, scale_q = self.qd, self.opts[K.O_SQ]
        K.fill_qd_diag(dt, par, scale_q, qd)
        qd[K.IMB] = par[K.Q_MB] * abs(K.heading_rate(self.C, self.w1)) * dt * scale_q
        for i in range(3):
            qd[K.IA + i] += self.q_samp[k, 0]
            qd[K.IV + i] += self.q_samp[k, 1]
        K.propagate_cov(self.P, self.F, dt, ea, qd, self.A)

    def begin_step(self, k):
        if k == 0:
            quat_to_dcm(self.x[6:10], self.C)
            self._rotate_f()

    def measure(self, j, i, k):
        s, x = AIDING[j], self.x
        at, av, av2 = self.aid[s]
        late = max(self.t[k] - at[i], 0.0)
        z, H = np.empty(6 if s == "gps" else 1), self.H[s]
        if s == "gps":
            acc_n = self.fn.copy()  # to move the velocity back to the fix's time
            acc_n[2] += self.g_flat if self.flat else gravity(x[0], x[2])
            gps_fix(x, av[i], av2[i], self.flat, late, acc_n, z, H)
            return z, H, self.R[s], None
        if s == "baro":
            baro_height(x, av[i], self.flat, self.opts[K.O_H0], late, z, H)
            return z, H, self.R[s], None
        mag_heading(x, av[i], self.opts[K.O_DEC], self.opts[K.O_TAN_INCL], late,
                    K.heading_rate(self.C, self.w1), z, H, self.h_tilt)
        H[0, K.IA], H[0, K.IA + 1] = self.h_tilt  # the exact row, the tilt considered
        return z, H, self.R[s], (K.IA, K.IA + 2)

    def gated_update(self, z, H, R, gate, consider):
        lo, hi = consider if consider is not None else (0, 0)
        return K._update(self.x, self.P, z, H, R, gate, self.flat, lo, hi, None)

    def lockout_reset(self, z, R, j, i, k):
        K.reset_to_gps(self.x, self.P, z, R, self.flat)

    def end_step(self, k):
        x, lt = self.x, self.level_t
        while self.i_level < len(lt) and lt[self.i_level] <= self.t[k] + 1e-9:
            self.i_level += 1
            z, H = np.empty(2), np.zeros((2, K.NS))
            level_from_gravity(x, self.f_m[k], z, H)
            g = self.g_flat if self.flat else gravity(x[0], x[2])
            R = np.eye(2) * level_variance(self.f_m[k], g, self.opts[K.O_NOAID])
            K._update(x, self.P, z, H, R, np.inf, self.flat, 0, 0, None)

    def record(self, k):
        kk, x, P, rec = self.k0 + k, self.x, self.P, self.rec
        rec.x[kk] = x
        rec.P[kk] = P[:9, :9]
        rec.d[kk] = np.diagonal(P)
        d = np.diagonal(P)
        ok = bool(np.all(np.isfinite(x)) and np.all(np.isfinite(d)) and np.all(d > 0.0))
        return ok and (k % 100 != 0 or K._is_pd(P))
