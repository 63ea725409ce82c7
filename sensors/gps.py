"""GPS receiver error model (position and velocity fixes, loosely coupled).

Position error per NED axis = first-order Gauss-Markov (sigma ``pos_sigma_h_m`` north/east,
``pos_sigma_v_m`` down, correlation ``pos_tau_s``) + white (``pos_white_h_m``,
``pos_white_v_m``); velocity error white ``vel_sigma_mps``.  The fix reports the truth of
``latency_s`` earlier.  ``eph`` / ``epv`` are the receiver's claimed 1-sigma horizontal
(per axis) and vertical accuracies: the root-sum-square of its two error terms.
"""

from dataclasses import dataclass

import numpy as np

from uavfusion.frames import earth as E
from uavfusion.frames.config import non_negative, positive
from uavfusion.sensors import SensorModel, noise


@dataclass(frozen=True, kw_only=True)
class GpsParams:
    pos_sigma_h_m: float = 1.5  #: m, Gauss-Markov sigma, north and east
    pos_sigma_v_m: float = 2.5  #: m, down
    pos_tau_s: float = 60.0  #: s
    pos_white_h_m: float = 1.5  #: m, white per fix
    pos_white_v_m: float = 3.0  #: m
    vel_sigma_mps: float = 0.1  #: m/s, white per axis
    latency_s: float = 0.0  #: s

    def __post_init__(self):
        for name in self.__dataclass_fields__:
            (positive if name == "pos_tau_s" else non_negative)(getattr(self, name), name)


def simulate(truth, params, rng):
    """Dense GPS fixes (n,) with ``lat, lon`` (deg), ``alt`` (m), ``pos_*``, ``vel_*``,
    ``eph, epv`` (m), and the true position error ``err_n, err_e, err_d`` (m)."""
    t = np.asarray(truth["t"], float)
    dt = float(np.median(np.diff(t)))
    n = len(t)
    r_gm, r_white, r_vel = rng.spawn(3)
    sig_gm = np.array([params.pos_sigma_h_m] * 2 + [params.pos_sigma_v_m])
    sig_w = np.array([params.pos_white_h_m] * 2 + [params.pos_white_v_m])
    err = noise.gauss_markov(r_gm, n, 3, 1.0, params.pos_tau_s, dt) * sig_gm
    err += noise.white_sigma(r_white, n, 3, 1.0) * sig_w
    cols = ["pos_n", "pos_e", "pos_d", "vel_n", "vel_e", "vel_d", "lat", "lon", "alt"]
    tr = noise.delayed(t, np.column_stack([truth[c] for c in cols]), params.latency_s)
    pos = tr[:, 0:3] + err
    vel = tr[:, 3:6] + noise.white_sigma(r_vel, n, 3, params.vel_sigma_mps)
    out = {"t": t, **_geodetic(tr[:, 6:9], err)}
    out.update({c: pos[:, i] for i, c in enumerate(cols[:3])})
    out.update({c: vel[:, i] for i, c in enumerate(cols[3:6])})
    out["eph"] = np.full(n, float(np.hypot(params.pos_sigma_h_m, params.pos_white_h_m)))
    out["epv"] = np.full(n, float(np.hypot(params.pos_sigma_v_m, params.pos_white_v_m)))
    out.update({f"err_{a}": err[:, i] for i, a in enumerate("ned")})
    return out


def _geodetic(llh, err):
    """lat, lon (deg) and alt (m) of the truth ``llh`` (deg, deg, m; n x 3) moved by the
    NED position error ``err`` (n x 3, m)."""
    lat = np.radians(llh[:, 0])
    r_n, r_e = E.radii(lat)
    h = llh[:, 2]
    return {"lat": np.degrees(lat + err[:, 0] / (r_n + h)),
            "lon": llh[:, 1] + np.degrees(err[:, 1] / ((r_e + h) * np.cos(lat))),
            "alt": h - err[:, 2]}


def geodetic(t, truth, latency_s, pos):
    """The ``lat, lon`` (deg) and ``alt`` (m) :func:`simulate` gives fixes at times ``t``
    (s, truth sample times) whose NED position is ``pos`` (n x 3, m): the truth
    ``latency_s`` earlier moved by the fix's error ``pos`` less that truth (a generation
    stores ``pos_*`` only: datasets.schema.DERIVED)."""
    cols = ["pos_n", "pos_e", "pos_d", "lat", "lon", "alt"]
    tr = np.column_stack([np.interp(np.asarray(t, float) - latency_s, truth["t"], truth[c])
                          for c in cols])
    return _geodetic(tr[:, 3:6], np.asarray(pos, float) - tr[:, 0:3])


MODEL = SensorModel(
    GpsParams, simulate, {}, rate_hz=5.0, order=1,
    columns=("t", "lat", "lon", "alt", "pos_n", "pos_e", "pos_d", "vel_n", "vel_e", "vel_d",
             "eph", "epv"),
    float32=frozenset({"pos_n", "pos_e", "pos_d", "alt", "vel_n", "vel_e", "vel_d", "eph", "epv",
                       "err_n", "err_e", "err_d"}),
    # m/s: float32's resolution at 8-16 m/s (the filters' velocity updates are sensitive:
    # 1e-4 moved the racetrack EKF's RMSE by 1.5e-4, this by 6e-6)
    fixed_point={"pos_n": 1e-4, "pos_e": 1e-4, "pos_d": 1e-4,
                 "vel_n": 1e-6, "vel_e": 1e-6, "vel_d": 1e-6})
