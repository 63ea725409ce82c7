"""Barometric altimeter, in the paper's order: noise, then bias, then quantization.

``alt = quantize(h(t - latency) + noise + bias + drift(t), quantization_m)`` where the bias
is ``bias_m`` plus a per-seed draw of std ``bias_sigma_m`` (the sea-level pressure the
device assumes is off) and the drift a Gauss-Markov process (``drift_sigma_m``,
``drift_tau_s``).  ``pressure`` (Pa) is the ISA pressure at the unquantized altitude.
"""

from dataclasses import dataclass

import numpy as np

from uavfusion.frames.config import non_negative, positive
from uavfusion.sensors import SensorModel, noise

P0, T0, L0, G0, R_AIR = 101325.0, 288.15, 0.0065, 9.80665, 287.05287


def isa_pressure(h):
    """ISA troposphere pressure (Pa) at geopotential-ish altitude ``h`` (m)."""
    return P0 * (1.0 - L0 * np.asarray(h) / T0) ** (G0 / (R_AIR * L0))


def isa_altitude(p):
    """Inverse of :func:`isa_pressure`: altitude (m) of an ISA pressure (Pa)."""
    return T0 / L0 * (1.0 - (np.asarray(p) / P0) ** (R_AIR * L0 / G0))


@dataclass(frozen=True, kw_only=True)
class BaroParams:
    noise_sigma_m: float = 0.2  #: m, white (MS5611 class)
    bias_m: float = 0.0  #: m, constant
    bias_sigma_m: float = 2.0  #: m, per-seed draw
    drift_sigma_m: float = 1.0  #: m, Gauss-Markov sigma (~10 m/h class drift)
    drift_tau_s: float = 300.0  #: s
    quantization_m: float = 0.0  #: m, output step (the paper used 50 m: see filters.model)
    latency_s: float = 0.0

    def __post_init__(self):
        for name in self.__dataclass_fields__:
            if name == "drift_tau_s":
                positive(self.drift_tau_s, name)
            elif name != "bias_m":
                non_negative(getattr(self, name), name)


def simulate(truth, params, rng):
    """Dense baro output: ``t, alt`` (m), ``pressure`` (Pa) and the true ``bias`` (m)."""
    t = np.asarray(truth["t"], float)
    dt = float(np.median(np.diff(t)))
    n = len(t)
    r_noise, r_bias, r_drift = rng.spawn(3)
    h = noise.delayed(t, np.asarray(truth["alt"], float), params.latency_s)
    noisy = h + noise.white_sigma(r_noise, n, 1, params.noise_sigma_m)[:, 0]
    bias = params.bias_m + noise.turn_on(r_bias, 1, params.bias_sigma_m)[0] + \
        noise.gauss_markov(r_drift, n, 1, params.drift_sigma_m, params.drift_tau_s, dt)[:, 0]
    biased = noisy + bias
    return {"t": t, "alt": noise.quantize(biased, params.quantization_m),
            "pressure": isa_pressure(biased), "bias": bias}


MODEL = SensorModel(
    BaroParams, simulate, {}, rate_hz=10.0, order=2,
    columns=("t", "alt"), float32=frozenset({"pressure", "bias"}),
    fixed_point={"alt": ("exact", "quantization_m", 1e-4), "bias": 1e-4, "pressure": 1e-3})
