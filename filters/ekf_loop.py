"""The EKF's steps on the shared fusion loop (:func:`uavfusion.filters.loop.run_steps`).

:class:`EkfOnLoop` is the EKF of :mod:`uavfusion.filters.ekf` with its step loop written in
Python around the same compiled pieces (the strapdown step, F, the covariance propagation,
the Joseph update with its gate, the reset to GPS): the loop every filter shares, with the
EKF's predict and update plugged in.  It computes what the compiled kernel
:func:`~uavfusion.filters.ekf.ekf_run` computes, in the same order (the tests hold the two
equal), at several times its cost a step (docs/DESIGN.md, Filters); it is the reference
the kernel is checked against, the EKF of a flight with an aiding sensor the kernel has no
code for (:attr:`uavfusion.filters.ekf.EKF.on_loop`) and the place to try a measurement
model before it goes into the kernel.  It keeps no smoother records and runs a segment in
one piece (a live view gets each segment whole).
"""

import numpy as np

from uavfusion.filters import ekf as K
from uavfusion.filters.gpsins import level_from_gravity, level_variance
from uavfusion.filters.ins import gravity, nav_rates, quat_to_dcm
from uavfusion.filters.ins_steps import InsSteps


class EkfOnLoop(K.EKF):
    """The EKF (same config, model and output) run on the shared Python loop."""

    smoothable = False  #: it keeps no smoother records
    runs_on_loop = True

    def _segment(self, sub, cfg, par, opts, gates, x, P, init, k0, b0, rec, gstate, on_chunk,
                 chunk_s):
        status, k = _EkfSteps(sub, cfg, par, opts, self.assumed, x, P, init, k0, b0, rec).run(
            gates, gstate)
        if status:
            return status, k0 + k
        if on_chunk is not None:  # a live view gets the segment whole
            on_chunk(rec.output(cfg, sub, slice(k0, b0), ""))
        return 0, b0


class _EkfSteps(InsSteps):
    """The EKF's predict and update (:class:`~uavfusion.filters.loop.Steps`) over the IMU
    samples ``k0:b0`` of one segment; ``x`` (NX,) and ``P`` (NS, NS) are updated in place."""

    def __init__(self, sub, cfg, par, opts, assumed, x, P, init, k0, b0, rec):
        super().__init__(sub, cfg, par, opts, assumed, x, init, k0, b0, rec)
        self.P = P
        self.F, self.A = np.zeros((K.ND, K.NS)), np.empty((K.ND, K.NS))
        self.qd, self.pws = np.zeros(K.NS), np.empty(K.PWS)
        self.w_ie, self.w_en, self.fn = np.empty(3), np.empty(3), np.empty(3)
        self.f1 = self.f_m[0] - x[K.XBA:K.XBA + 3]
        self.w1 = self.w_m[0] - x[K.XBG:K.XBG + 3]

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
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(np.diagonal(self.P)))):
            raise np.linalg.LinAlgError("non-finite state or covariance")  # as the kernel

    def begin_step(self, k):
        if k == 0:
            quat_to_dcm(self.x[6:10], self.C)
            self._rotate_f()

    def gps_acc_n(self):
        acc_n = self.fn.copy()
        acc_n[2] += self.g_flat if self.flat else gravity(self.x[0], self.x[2])
        return acc_n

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


K.EKF.on_loop = EkfOnLoop
