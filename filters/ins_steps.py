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
from uavfusion.filters.base import AIDING
from uavfusion.filters.gpsins import baro_height, gps_fix, mag_heading
from uavfusion.filters.loop import Buffers, Steps, run_steps
from uavfusion.filters.model import sampling_variance

#: the first column of each aiding sensor's innovations in the INS records (gps 6 wide,
#: baro 1, mag 1), in :data:`~uavfusion.filters.base.AIDING` order
INN_AT = (0, 6, 7)


class InsSteps(Steps):
    """The shared part of an INS filter's steps over the IMU samples ``k0:b0`` of one
    segment (``rec``: the run's :class:`~uavfusion.filters.ekf.Records`); the nominal state
    ``x`` (NX,) is updated in place.  A subclass sets ``C`` (3, 3) and ``w1`` (3,) (the
    attitude and corrected body rate of the step) and supplies :meth:`gps_acc_n`."""

    def __init__(self, sub, cfg, par, opts, x, init, k0, b0, rec):
        self.cfg, self.par, self.opts, self.x, self.k0, self.rec = cfg, par, opts, x, k0, rec
        self.t = t = np.ascontiguousarray(rec.t[k0:b0])
        self.f_m = f_m = np.ascontiguousarray(rec.imu["acc"][k0:b0])
        self.w_m = w_m = np.ascontiguousarray(rec.imu["gyr"][k0:b0])
        self.flat, self.g_flat = opts[K.O_FLAT] > 0.5, opts[K.O_G]
        self.mean = opts[K.O_MEAN] > 0.5
        self.q_samp = sampling_variance(t, f_m, w_m, self.mean, par[K.Q_A], par[K.Q_G])
        self.aid = K.aiding_streams(sub, cfg, t[0], init["gps_t"], init["baro_t"])
        self.level_t, self.i_level = K.levelling_times(rec, t), 0
        self.R = dict(zip(AIDING, K.aiding_noise(par, opts[K.O_SR]), strict=True))
        self.H = {s: np.zeros((6 if s == "gps" else 1, K.NS)) for s in AIDING}
        self.C, self.h_tilt = np.empty((3, 3)), np.empty(2)

    def gps_acc_n(self):
        """The navigation-frame acceleration (3,) that moves the velocity back to a fix's
        time."""
        raise NotImplementedError

    def measure(self, j, i, k):
        s, x = AIDING[j], self.x
        at, av, av2 = self.aid[s]
        late = max(self.t[k] - at[i], 0.0)
        z, H = np.empty(6 if s == "gps" else 1), self.H[s]
        if s == "gps":
            gps_fix(x, av[i], av2[i], self.flat, late, self.gps_acc_n(), z, H)
            return z, H, self.R[s], None
        if s == "baro":
            baro_height(x, av[i], self.flat, self.opts[K.O_H0], late, z, H)
            return z, H, self.R[s], None
        mag_heading(x, av[i], self.opts[K.O_DEC], self.opts[K.O_TAN_INCL], late,
                    K.heading_rate(self.C, self.w1), z, H, self.h_tilt)
        H[0, K.IA], H[0, K.IA + 1] = self.h_tilt  # the exact row, the tilt considered
        return z, H, self.R[s], (K.IA, K.IA + 2)

    def run(self, gates, gstate):
        """Run the loop over the segment into ``rec``; returns the loop's ``(status, k)``."""
        rec = self.rec
        pending = [(self.aid[s][0], range(len(self.aid[s][0]))) for s in AIDING]
        buf = Buffers(rec.nis, rec.rej, rec.reset, rec.inn, INN_AT)
        return run_steps(self, self.t, pending, gates, AIDING.index("gps"),
                         self.opts[K.O_RESET], gstate, buf, k0=self.k0, tol=1e-9)
