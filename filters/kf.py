"""Linear Kalman filter baseline on GPS + baro, no IMU (filterpy ``KalmanFilter``).

State (10): position (3) and velocity (3) in the origin tangent plane (NED m, m/s), the
GPS Gauss-Markov position error (3) and the baro bias (1).  Constant-velocity model driven
by white acceleration of PSD ``accel_psd`` (m^2/s^3) (the shared model,
:mod:`uavfusion.filters.kinematic`).  The first GPS fix initializes the state; the filter
then steps at every later GPS fix and baro sample (the shared loop,
:mod:`uavfusion.filters.loop`); updates use filterpy's Joseph-form ``update`` after a
chi-square gate.  A filter locked out by its gate
resets to a fix (``gps_reset_s``, :mod:`uavfusion.filters.lockout`); the
resets are ``extras["gps_reset"]``, a boolean per step.  The output's velocity is in the
local-level NED frame at the estimated position (:mod:`uavfusion.filters.kinematic`).
"""

from dataclasses import dataclass
from typing import ClassVar

from uavfusion.filters.base import FilterConfig, register
from uavfusion.filters.loop import KinematicFilter
from uavfusion.frames.config import non_negative, positive


@dataclass(frozen=True, kw_only=True)
class KfConfig(FilterConfig):
    type: str = "kf"
    sensors: tuple = ("gps", "baro")
    fusable: ClassVar[tuple] = ("gps", "baro")  #: no IMU, no magnetometer
    accel_psd: float = 2.0  #: white-acceleration PSD (m^2/s^3): how hard the vehicle maneuvers
    #: GPS fixes rejected without a break for this long (s), counted from the first
    #: rejected one after the last accepted fix, reset position and velocity to the next
    #: rejected one (0: never)
    gps_reset_s: float = 5.0

    def __post_init__(self):
        super().__post_init__()
        positive(self.accel_psd, "accel_psd")
        non_negative(self.gps_reset_s, "gps_reset_s")


@register("kf", KfConfig)
class KF(KinematicFilter):
    """Constant-velocity Kalman filter on GPS and baro (see the module docstring): filterpy's
    ``KalmanFilter`` steps on the shared loop (:class:`~uavfusion.filters.loop.KinematicFilter`)."""

    def initialize(self, x, P):
        from filterpy.kalman import KalmanFilter  # scipy.stats with it: imported when used

        self.kf = KalmanFilter(dim_x=10, dim_z=6)
        self.kf.x, self.kf.P = x.copy(), P.copy()

    @property
    def x(self):
        return self.kf.x

    @property
    def P(self):
        return self.kf.P

    def predict(self, F, Q):
        self.kf.predict(F=F, Q=Q)

    def update(self, z, H, R):
        self.kf.update(z, R=R, H=H)

