"""Pitot-static airspeed sensor: differential pressure with noise, bias and scale factor.

The pitot points along body x: the true airspeed it sees is ``u = (C_bn v_air_n)_x``
(floored at 0), with ``v_air_n`` the truth's air-relative velocity (``vel_air_*``; the
ground velocity in a truth without them).  The differential (dynamic) pressure
``q = rho(h) u^2 / 2`` (ISA density) is measured as ``q_m = (1 + scale) q + bias + noise``
and converted back as ``airspeed = sqrt(2 max(q_m, 0) / rho_0)`` with the sea-level density
(an indicated airspeed) or with ``rho(h)`` (``true_airspeed = true``).  The bias is
``bias_pa`` plus a per-seed draw of ``bias_sigma_pa``; the scale is ``scale`` plus a draw of
``scale_sigma``.  Defaults: an MS4525DO-class digital sensor.
"""

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from uavfusion.frames.config import non_negative
from uavfusion.sensors import SensorModel, noise
from uavfusion.sensors.baro import L0, R_AIR, T0, isa_pressure

RHO0 = 1.225  # kg/m^3, ISA sea level


def isa_density(h):
    """ISA troposphere density (kg/m^3) at altitude ``h`` (m)."""
    return isa_pressure(h) / (R_AIR * (T0 - L0 * np.asarray(h)))


@dataclass(frozen=True, kw_only=True)
class AirspeedParams:
    noise_sigma_pa: float = 1.0  #: Pa, white
    bias_pa: float = 0.0  #: Pa, constant
    bias_sigma_pa: float = 2.0  #: Pa, per-seed draw (zeroing at power-up)
    scale: float = 0.0  #: fraction, constant (the pitot's calibration)
    scale_sigma: float = 0.02  #: fraction, per-seed draw
    latency_s: float = 0.0
    true_airspeed: bool = False  #: convert with the ISA density at altitude, not rho_0

    def __post_init__(self):
        for name in ("noise_sigma_pa", "bias_sigma_pa", "scale_sigma", "latency_s"):
            non_negative(getattr(self, name), name)


def simulate(truth, params, rng):
    """Dense airspeed output: ``t``, ``airspeed`` (m/s), ``diff_pressure`` (Pa), the true
    ``bias`` (Pa) and the true body-x airspeed ``airspeed_true`` (m/s)."""
    t = np.asarray(truth["t"], float)
    n = len(t)
    r_noise, r_bias, r_scale = rng.spawn(3)
    cols = ("vel_air_n", "vel_air_e", "vel_air_d") if "vel_air_n" in truth else (
        "vel_n", "vel_e", "vel_d")
    v_air = np.stack([np.asarray(truth[c], float) for c in cols], axis=1)
    q_nb = np.stack([np.asarray(truth[c], float) for c in ("q_x", "q_y", "q_z", "q_w")], 1)
    u = np.maximum(Rotation.from_quat(q_nb).inv().apply(v_air)[:, 0], 0.0)
    h = np.asarray(truth["alt"], float)
    rho = isa_density(h)
    q = noise.delayed(t, 0.5 * rho * u * u, params.latency_s)
    scale = params.scale + noise.turn_on(r_scale, 1, params.scale_sigma)[0]
    bias = params.bias_pa + noise.turn_on(r_bias, 1, params.bias_sigma_pa)[0]
    qm = (1.0 + scale) * q + bias + noise.white_sigma(r_noise, n, 1, params.noise_sigma_pa)[:, 0]
    rho_conv = rho if params.true_airspeed else RHO0
    return {"t": t, "airspeed": np.sqrt(2.0 * np.maximum(qm, 0.0) / rho_conv),
            "diff_pressure": qm, "bias": np.full(n, bias), "airspeed_true": u}


MODEL = SensorModel(AirspeedParams, simulate, {}, rate_hz=None, order=4,
                    columns=("t", "airspeed"))
