"""Downward rangefinder (lidar or radar altimeter) over level ground.

``range = quantize((1 + s) r(t - latency) + noise, quantization_m)`` with the true range
``r = (h - ground_alt_m) / c`` along the body z axis, ``h`` the truth's height above the
ellipsoid, ``c = C_nb[2, 2]`` the body z axis's down component, ``s`` a per-seed scale
factor error.  No return (NaN) where the beam does not reach the ground within
``[min_range_m, max_range_m]`` or is tilted beyond ``max_tilt_deg``: a sensor for the
approach, flare and touchdown, and for hovering multirotors.
"""

from dataclasses import dataclass

import numpy as np

from uavfusion.frames.config import non_negative, positive, require
from uavfusion.sensors import SensorModel, noise


@dataclass(frozen=True, kw_only=True)
class RangefinderParams:
    noise_sigma_m: float = 0.025  #: m, white (LIDAR-Lite v3 class)
    #: per-seed scale factor error, 1 sigma; the filters do not estimate it (a run whose
    #: generation has one says so: its heights are then overconfident)
    scale_sigma: float = 0.0
    min_range_m: float = 0.1
    max_range_m: float = 40.0
    max_tilt_deg: float = 45.0  #: no return beyond this tilt of the beam
    ground_alt_m: float = 0.0  #: m above the ellipsoid: the level ground the beam sees
    quantization_m: float = 0.01
    latency_s: float = 0.0

    def __post_init__(self):
        for name in ("noise_sigma_m", "scale_sigma", "min_range_m", "quantization_m",
                     "latency_s"):
            non_negative(getattr(self, name), name)
        positive(self.max_range_m, "max_range_m")
        require(self.min_range_m < self.max_range_m, "min_range_m",
                f"must be below max_range_m ({self.max_range_m}), got {self.min_range_m}")
        require(0.0 < self.max_tilt_deg < 90.0, "max_tilt_deg",
                f"must be in (0, 90) deg, got {self.max_tilt_deg}")


def true_range(truth, ground_alt_m):
    """The range (m) along the body z axis to level ground at ``ground_alt_m`` and the
    beam's ``cos`` of tilt, from the truth's height and attitude (NaN where the beam points
    up or the vehicle is below the ground)."""
    from scipy.spatial.transform import Rotation

    q = np.column_stack([truth[k] for k in ("q_x", "q_y", "q_z", "q_w")])
    c = Rotation.from_quat(q).as_matrix()[:, 2, 2]
    a = np.asarray(truth["alt"], float) - ground_alt_m
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where((c > 0) & (a >= 0), a / c, np.nan)
    return r, c


def simulate(truth, params, rng):
    """Dense rangefinder output: ``t``, ``range`` (m, NaN: no return) and the true ``agl``
    (m, the height above the ground)."""
    t = np.asarray(truth["t"], float)
    r_noise, r_scale = rng.spawn(2)
    r, c = true_range(truth, params.ground_alt_m)
    r = noise.delayed(t, r, params.latency_s)
    c = noise.delayed(t, c, params.latency_s)
    s = noise.turn_on(r_scale, 1, params.scale_sigma)[0]
    meas = noise.quantize((1.0 + s) * r + noise.white_sigma(r_noise, len(t), 1,
                                                            params.noise_sigma_m)[:, 0],
                          params.quantization_m)
    ok = (r >= params.min_range_m) & (r <= params.max_range_m) & (
        c >= np.cos(np.radians(params.max_tilt_deg)))
    return {"t": t, "range": np.where(ok, meas, np.nan),
            "agl": np.asarray(truth["alt"], float) - params.ground_alt_m}


MODEL = SensorModel(RangefinderParams, simulate, {}, rate_hz=20.0, order=5,
                    columns=("t", "range"), float32=frozenset({"range", "agl"}))
