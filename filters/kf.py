"""Linear Kalman filter baseline on GPS + baro, no IMU (filterpy ``KalmanFilter``).

State (10): position (3) and velocity (3) in the origin tangent plane (NED m, m/s), the
GPS Gauss-Markov position error (3) and the baro bias (1).  Constant-velocity model driven
by white acceleration of PSD ``accel_psd`` (m^2/s^3).  The first GPS fix initializes the
state; the filter then steps at every later GPS fix and baro sample; updates use
filterpy's Joseph-form ``update`` after a chi-square gate.  A filter locked out by its gate
resets to a fix (``gps_reset_s``, :class:`~uavfusion.filters.kinematic.GpsReset`); the
resets are ``extras["gps_reset"]``, a boolean per step.  The output's velocity is in the
local-level NED frame at the estimated position (:mod:`uavfusion.filters.kinematic`).
"""

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from filterpy.kalman import KalmanFilter

from uavfusion.filters.base import FilterConfig, Output, chi2_gate, register
from uavfusion.filters.kinematic import (
    GpsReset,
    curvature_drop,
    cv_matrices,
    events,
    local_level_output,
    measurement,
    reset_to_fix,
    tangent_velocity,
)
from uavfusion.frames import UavfusionError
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


def transition(dt, cfg, assumed):
    """F and Q of the 10-state model over dt.  The white acceleration's PSD is the config's
    ``accel_psd``, or the maneuvers the assumed model measured in a log's GPS velocity
    (``AssumedModel.maneuver_psd``) where those are harder."""
    psd = max(cfg.accel_psd, assumed.maneuver_psd)
    F1, Q1 = cv_matrices(dt, psd * cfg.process_noise_scale)
    F, Q = np.eye(10), np.zeros((10, 10))
    for i in range(3):
        ix = [i, 3 + i]
        F[np.ix_(ix, ix)] = F1
        Q[np.ix_(ix, ix)] = Q1
    a = np.exp(-dt / assumed.gps_tau)
    gm = np.array([assumed.gps_gm_h, assumed.gps_gm_h, assumed.gps_gm_v])
    for i in range(3):
        F[6 + i, 6 + i] = a
        Q[6 + i, 6 + i] = gm[i] ** 2 * (1 - a * a)
    Q[9, 9] = assumed.baro_bias_psd * dt * cfg.process_noise_scale
    return F, Q


def initial(streams, assumed, cfg):
    """x0, P0 from the first GPS fix (errors correlated with the GM state as for the EKF)."""
    gps = streams.gps
    x = np.zeros(10)
    x[0:3], x[3:6] = gps["pos"][0], tangent_velocity(streams)[0]
    gm = np.array([assumed.gps_gm_h, assumed.gps_gm_h, assumed.gps_gm_v])
    wh = np.array([assumed.gps_pos_white_h, assumed.gps_pos_white_h, assumed.gps_pos_white_v])
    sp = np.sqrt(gm**2 + wh**2)
    if cfg.init_pos_sigma_m:
        sp = np.full(3, cfg.init_pos_sigma_m)
    sv = cfg.init_vel_sigma_mps or max(assumed.gps_vel_sigma, 0.05)
    P = np.zeros((10, 10))
    for i in range(3):
        P[i, i] = sp[i] ** 2
        P[3 + i, 3 + i] = sv**2
        P[6 + i, 6 + i] = max(gm[i] ** 2, 1e-12)
        P[i, 6 + i] = P[6 + i, i] = -min(gm[i] ** 2, 0.999 * sp[i] ** 2)
    P[9, 9] = max(assumed.baro_bias_init, 1e-3) ** 2
    t0 = float(gps["t"][0])
    j = first_baro(streams, cfg, t0)
    r_b = max(assumed.baro_sigma, 1e-3) ** 2 * cfg.measurement_noise_scale
    z = None if j is None else (
        streams.baro["alt"][j] - streams.origin[2] - curvature_drop(x[:3])[0])
    if z is not None and (z + x[2]) ** 2 / (P[9, 9] + P[2, 2] + r_b) > chi2_gate(
            cfg.gate_prob, 1):
        # the first sample contradicts the bias prior (a PX4 log's baro sits 203 m below
        # its GPS height: with a zero bias and a 30 m prior every sample was rejected): the
        # bias from that sample against the fix's height; its error is the sample's noise
        # plus the height's, db = n + dp_D
        x[9] = z + x[2]
        P[9, :] = P[2, :]
        P[:, 9] = P[:, 2]
        P[9, 9] = P[2, 2] + r_b
        return x, P, t0, j
    return x, P, t0, None


def first_baro(streams, cfg, t0, within_s=1.0):
    """Index of the baro sample that may set the initial baro bias: the first at or after
    ``t0`` (s), within ``within_s``, when the filter fuses the baro; else None."""
    b = streams.baro
    if b is None or "baro" not in cfg.sensors or not len(b["t"]):
        return None
    j = int(np.searchsorted(b["t"], t0 - 1e-9))
    return j if j < len(b["t"]) and b["t"][j] <= t0 + within_s else None


def measurement_models(assumed, cfg):
    """H and R of a GPS fix (6) and a baro sample (1)."""
    Hg = np.zeros((6, 10))
    for i in range(3):
        Hg[i, i] = Hg[i, 6 + i] = 1.0
        Hg[3 + i, 3 + i] = 1.0
    s = cfg.measurement_noise_scale
    Rg = np.diag([assumed.gps_pos_white_h**2] * 2 + [assumed.gps_pos_white_v**2]
                 + [assumed.gps_vel_sigma**2] * 3) * s + np.eye(6) * 1e-9
    Hb = np.zeros((1, 10))
    Hb[0, 2], Hb[0, 9] = -1.0, 1.0
    Rb = np.array([[max(assumed.baro_sigma, 1e-3) ** 2 * s]])
    return (Hg, Rg), (Hb, Rb)


def kinematic_output(cfg, streams, t, X, P, nis, rej, resets):
    """An :class:`Output` of the 10-state kinematic filters (no attitude): the tangent-plane
    states ``X`` (n, 10) and covariances ``P`` (n, 10, 10) at the step times ``t`` (n,),
    with the velocity in local-level NED; ``resets`` (n,) bool: the steps that reset to a
    GPS fix (``extras["gps_reset"]``)."""
    n = len(t)
    vel_n, P6 = local_level_output(streams, X, P)
    P9 = np.full((n, 9, 9), np.nan)
    P9[:, :6, :6] = P6
    sd = np.sqrt(np.abs(np.diagonal(P, axis1=1, axis2=2)))
    biases = {f"gps_err_{a}": (X[:, 6 + i], sd[:, 6 + i]) for i, a in enumerate("ned")}
    biases["baro_bias"] = (X[:, 9], sd[:, 9])
    out = Output(t=t, pos_n=X[:, 0:3], vel_n=vel_n, q_nb=np.full((n, 4), np.nan), P=P9,
                 biases=biases)
    for j, s in enumerate(("gps", "baro")):
        if s in cfg.sensors and getattr(streams, s) is not None:
            out.nis[s], out.rejected[s] = nis[:, j], rej[:, j]
    out.extras["gps_reset"] = np.asarray(resets, bool)
    return out


@register("kf", KfConfig)
class KF:
    """Constant-velocity Kalman filter on GPS and baro (see the module docstring)."""

    #: set True before ``run`` to keep each step's F, Q and full x, P for an RTS smoother
    #: (:mod:`uavfusion.filters.smoother`)
    record_smoother = False

    def __init__(self, config, assumed, rng=None):
        self.config, self.assumed = config, assumed

    def run(self, streams):
        cfg, am = self.config, self.assumed
        if streams.gps is None or "gps" not in cfg.sensors:
            raise UavfusionError(f"filter {cfg.filter_id} needs GPS")
        x0, P0, t0, baro0 = initial(streams, am, cfg)
        kf = KalmanFilter(dim_x=10, dim_z=6)
        kf.x, kf.P = x0.copy(), P0.copy()
        models = measurement_models(am, cfg)
        vel_t = tangent_velocity(streams)
        gates = (chi2_gate(cfg.gate_prob, 6), chi2_gate(cfg.gate_prob, 1))
        ev, times = events(streams, cfg.sensors, t0, baro0)
        n = len(times)
        X, P = np.empty((n, 10)), np.empty((n, 10, 10))
        nis, rej = np.full((n, 2), np.nan), np.zeros((n, 2), bool)
        resets, lockout = np.zeros(n, bool), GpsReset(cfg.gps_reset_s)
        k, t_prev, j, trans = -1, t0, 0, {}
        Fs = np.tile(np.eye(10), (n, 1, 1)) if self.record_smoother else None
        Qs = np.zeros((n, 10, 10)) if self.record_smoother else None
        for t in times:
            k += 1
            dt = t - t_prev
            if dt > 0:
                key = round(dt, 9)  # a few distinct steps: F and Q once each (as the PF)
                if key not in trans:
                    trans[key] = transition(dt, cfg, am)
                F, Q = trans[key]
                kf.predict(F=F, Q=Q)
                if Fs is not None:
                    Fs[k], Qs[k] = F, Q
            t_prev = t
            while j < len(ev) and ev[j][0] == t:
                _, which, i = ev[j]
                j += 1
                z, H, R = measurement(streams, which, i, vel_t, kf.x[:3], models)
                y = z - H @ kf.x
                S = H @ kf.P @ H.T + R
                d2 = float(y @ np.linalg.solve(S, y))
                nis[k, which] = d2
                if d2 > gates[which]:
                    rej[k, which] = True
                    if which == 0 and lockout.rejected(t):
                        kf.x, kf.P = reset_to_fix(kf.x, kf.P, z, R, am)
                        resets[k] = True
                    continue
                if which == 0:
                    lockout.accepted()
                kf.update(z, R=R, H=H)
            X[k], P[k] = kf.x, kf.P
        out = kinematic_output(cfg, streams, np.array(times), X, P, nis, rej, resets)
        if Fs is not None:
            out.extras["smoother"] = {
                "kind": "kf", "X": X, "P": P, "F": Fs, "Q": Qs, "resets": resets,
                "output": lambda Xs, Ps: kinematic_output(
                    cfg, streams, np.array(times), Xs, Ps, np.full_like(nis, np.nan),
                    np.zeros_like(rej), resets)}
        return out
