"""The INS filters' steps on the shared fusion loop: what the EKF's and the UKF's steps have
in common (:class:`InsSteps`).

Over the IMU samples ``k0:b0`` of one segment: the IMU arrays, the sampling variance of
instantaneous samples, the aiding measurements the segment fuses and the levelling times
(:mod:`uavfusion.filters.ekf`), each sensor's R, and :meth:`InsSteps.measure`, the shared
models of :mod:`uavfusion.filters.gpsins` evaluated at the nominal state ``x`` (the
magnetometer's heading with the tilt considered).  A filter adds its prediction and update
(:class:`~uavfusion.filters.loop.Steps`).
"""

import numpy as np

from uavfusion.filters import ekf as K
from uavfusion.filters.aiding import REGISTRY as AIDS
from uavfusion.filters.base import AIDING
from uavfusion.filters.loop import Buffers, Steps, run_steps
from uavfusion.filters.model import sampling_variance


class InsSteps(Steps):
    """The shared part of an INS filter's steps over the IMU samples ``k0:b0`` of one
    segment (``rec``: the run's :class:`~uavfusion.filters.ekf.Records`); the nominal state
    ``x`` (NX,) is updated in place.  A subclass sets ``C`` (3, 3) and ``w1`` (3,) (the
    attitude and corrected body rate of the step) and supplies :meth:`gps_acc_n`.

    What the measurement models read (:attr:`uavfusion.filters.aiding.Aiding.measure`):
    ``x``, ``C``, ``w1``, ``flat``, ``origin_h`` (m), ``dec`` and ``tan_incl`` (the field's
    declination and the tangent of its inclination), ``assumed``, :meth:`gps_acc_n` and
    :meth:`heading_rate`."""

    def __init__(self, sub, cfg, par, opts, assumed, x, init, k0, b0, rec):
        self.cfg, self.par, self.opts, self.x, self.k0, self.rec = cfg, par, opts, x, k0, rec
        self.assumed = assumed
        self.t = t = np.ascontiguousarray(rec.t[k0:b0])
        self.f_m = f_m = np.ascontiguousarray(rec.imu["acc"][k0:b0])
        self.w_m = w_m = np.ascontiguousarray(rec.imu["gyr"][k0:b0])
        self.flat, self.g_flat = opts[K.O_FLAT] > 0.5, opts[K.O_G]
        self.origin_h, self.dec, self.tan_incl = opts[K.O_H0], opts[K.O_DEC], opts[K.O_TAN_INCL]
        self.mean = opts[K.O_MEAN] > 0.5
        self.q_samp = sampling_variance(t, f_m, w_m, self.mean, par[K.Q_A], par[K.Q_G])
        self.aid = K.aiding_streams(sub, cfg, t[0], init["gps_t"], init["baro_t"])
        self.level_t, self.i_level = K.levelling_times(rec, t), 0
        # R: the kernel's sensors' from its parameters, the others' from their assumed model
        self.R = dict(zip((s for s, a in AIDS.items() if a.kernel),
                          K.aiding_noise(par, opts[K.O_SR]), strict=True))
        for s, a in AIDS.items():
            if not a.kernel:
                self.R[s] = a.noise(self.assumed_of(s), opts[K.O_SR])
        self.H = {s: np.zeros((a.dim, K.NS)) for s, a in AIDS.items()}
        self.C = np.empty((3, 3))

    def gps_acc_n(self):
        """The navigation-frame acceleration (3,) that moves the velocity back to a fix's
        time."""
        raise NotImplementedError

    def assumed_of(self, name):
        """What the filter assumes of aiding sensor ``name`` without fields of its own
        (:attr:`uavfusion.filters.aiding.Aiding.assume`): the assumed model's entry, else
        the sensor's defaults (a model built without its params)."""
        got = self.assumed.aiding.get(name)
        return got if got is not None else AIDS[name].assume(None)

    def heading_rate(self):
        """The heading's rate (rad/s) at the step's attitude and body rate."""
        return K.heading_rate(self.C, self.w1)

    def measure(self, j, i, k):
        s = AIDING[j]
        at, av, av2 = self.aid[s]
        a, H = AIDS[s], self.H[s]
        z = np.empty(a.dim)
        consider = a.measure(self, av[i], av2[i] if len(av2) else None,
                             max(self.t[k] - at[i], 0.0), z, H)
        return z, H, self.R[s], consider

    def run(self, gates, gstate):
        """Run the loop over the segment into ``rec``; returns the loop's ``(status, k)``."""
        rec = self.rec
        pending = [(self.aid[s][0], range(len(self.aid[s][0]))) for s in AIDING]
        buf = Buffers(rec.nis, rec.rej, rec.reset, rec.inn, rec.inn_at)
        return run_steps(self, self.t, pending, gates, AIDING.index("gps"),
                         self.opts[K.O_RESET], gstate, buf, k0=self.k0, tol=1e-9)
