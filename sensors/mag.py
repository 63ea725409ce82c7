"""Three-axis magnetometer: the Earth field rotated into the body, with iron and noise.

``m_n = F [cos I cos D, cos I sin D, sin I]`` from declination ``D``, inclination ``I``
(positive down) and intensity ``F``; ``mag = S C_bn m_n + b_hard + n`` with the soft-iron
matrix ``S = I + sym(N(0, soft_iron_sigma))`` and hard iron ``b_hard`` (fixed plus a per-seed
draw).  Output in tesla; the true hard iron beside it (``mag_bias_*``).
"""

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from uavfusion.frames.config import non_negative, require
from uavfusion.sensors import SensorModel, noise


@dataclass(frozen=True, kw_only=True)
class MagParams:
    declination_deg: float = 1.2  #: deg, east of true north
    inclination_deg: float = 55.0  #: deg, down
    intensity_ut: float = 45.0  #: micro tesla
    noise_sigma_ut: float = 0.3  #: micro tesla, white per sample
    hard_iron_ut: tuple = (0.0, 0.0, 0.0)  #: micro tesla, fixed
    hard_iron_sigma_ut: float = 1.0  #: micro tesla, per-seed draw
    soft_iron_sigma: float = 0.01  #: dimensionless
    latency_s: float = 0.0

    def __post_init__(self):
        require(-90 <= self.inclination_deg <= 90, "inclination_deg", "must be in [-90, 90]")
        require(len(self.hard_iron_ut) == 3, "hard_iron_ut", "must be three numbers [x, y, z]")
        for name in ("intensity_ut", "noise_sigma_ut", "hard_iron_sigma_ut", "soft_iron_sigma",
                     "latency_s"):
            non_negative(getattr(self, name), name)

    def field_n(self):
        """The Earth field in NED (T)."""
        d, i = np.radians(self.declination_deg), np.radians(self.inclination_deg)
        return self.intensity_ut * 1e-6 * np.array([np.cos(i) * np.cos(d),
                                                    np.cos(i) * np.sin(d), np.sin(i)])


def simulate(truth, params, rng):
    """Dense magnetometer output ``t, mag_x..z`` (T) and true hard iron ``mag_bias_x..z``."""
    t = np.asarray(truth["t"], float)
    n = len(t)
    r_hard, r_soft, r_noise = rng.spawn(3)
    q = noise.delayed(t, np.column_stack([truth[c] for c in ("q_x", "q_y", "q_z", "q_w")]),
                      params.latency_s)
    m_b = Rotation.from_quat(q).inv().apply(params.field_n())
    A = r_soft.standard_normal((3, 3)) * params.soft_iron_sigma
    S = np.eye(3) + 0.5 * (A + A.T)
    hard = (np.asarray(params.hard_iron_ut, float) + noise.turn_on(
        r_hard, 3, params.hard_iron_sigma_ut)) * 1e-6
    m = m_b @ S.T + hard + noise.white_sigma(r_noise, n, 3, params.noise_sigma_ut * 1e-6)
    out = {"t": t}
    out.update({f"mag_{a}": m[:, i] for i, a in enumerate("xyz")})
    out.update({f"mag_bias_{a}": np.full(n, hard[i]) for i, a in enumerate("xyz")})
    return out


MODEL = SensorModel(
    MagParams, simulate, {}, rate_hz=10.0, order=3,
    columns=("t", "mag_x", "mag_y", "mag_z"),
    float32=frozenset(f"{q}_{a}" for q in ("mag", "mag_bias") for a in "xyz"),
    fixed_point={f"mag_{a}": 1e-10 for a in "xyz"})  # T: 1e-4 uT, the noise is 0.3 uT
