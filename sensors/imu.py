"""IMU (accelerometer + gyroscope) error model.

For each of the gyro (input: truth ``gyr_*``, rad/s) and the accelerometer (truth ``acc_*``,
m/s^2, specific force)::

    y = saturate_quantize( (I + S + M) x(t - latency) + b(t) + n(t) )
    b(t) = b_turn_on + b_gauss_markov(t) + b_random_walk(t)

``b`` is the true bias, stored beside the measurement (``gyr_bias_*``, ``acc_bias_*``).
Every error term draws from its own child of ``rng``, so switching one term on or off does
not change the others' draws.
"""

from dataclasses import dataclass

import numpy as np

from uavfusion.frames.config import non_negative, positive
from uavfusion.sensors import noise

DEG = np.pi / 180.0
G0 = 9.80665


@dataclass(frozen=True, kw_only=True)
class ImuParams:
    """True IMU error parameters (SI).  Zero means the term is off; range 0 means no clip."""

    gyro_noise_density: float = 0.0  #: rad/s/sqrt(Hz) (angle random walk)
    gyro_bias_sigma: float = 0.0  #: rad/s, turn-on bias drawn per seed
    gyro_bias_instability: float = 0.0  #: rad/s, Gauss-Markov sigma
    gyro_bias_tau_s: float = 500.0  #: s, its correlation time
    gyro_random_walk: float = 0.0  #: rad/s^2/sqrt(Hz) (rate random walk)
    gyro_scale_factor_sigma: float = 0.0  #: dimensionless
    gyro_misalignment_sigma: float = 0.0  #: rad
    gyro_resolution: float = 0.0  #: rad/s per LSB
    gyro_range: float = 0.0  #: rad/s
    accel_noise_density: float = 0.0  #: m/s^2/sqrt(Hz) (velocity random walk)
    accel_bias_sigma: float = 0.0  #: m/s^2
    accel_bias_instability: float = 0.0  #: m/s^2
    accel_bias_tau_s: float = 800.0  #: s
    accel_random_walk: float = 0.0  #: m/s^3/sqrt(Hz)
    accel_scale_factor_sigma: float = 0.0
    accel_misalignment_sigma: float = 0.0  #: rad
    accel_resolution: float = 0.0  #: m/s^2 per LSB
    accel_range: float = 0.0  #: m/s^2
    latency_s: float = 0.0  #: s

    def __post_init__(self):
        for name in self.__dataclass_fields__:
            if name.endswith("_tau_s"):
                positive(getattr(self, name), name)
            else:
                non_negative(getattr(self, name), name)


def _lsb(full_scale, bits=16):
    return full_scale / 2 ** (bits - 1)


#: Presets with their sources.  Turn-on biases are residuals after the power-on / factory
#: calibration an autopilot applies, not raw datasheet offsets.
PRESETS = {
    # InvenSense MPU-6000 class; ARW and bias instability from Allan analyses of the part
    # (0.30 deg/sqrt(h), 4.6 deg/h @ tau 500 s; accel 0.24 mg/sqrt(Hz), 36 ug @ 800 s).
    # Datasheet: sensitivity tolerance +-3 %, cross-axis +-2 %, +-2000 deg/s and +-16 g at
    # 16 bits as PX4 configures it.  Turn-on gyro bias 0.1 deg/s: what is left after the
    # stationary gyro calibration PX4 and ArduPilot run at boot (the raw zero-rate offset
    # is +-20 deg/s); accel 10 mg after the autopilot's accelerometer calibration.
    "consumer": dict(
        gyro_noise_density=0.30 * DEG / 60.0, gyro_bias_sigma=0.1 * DEG,
        gyro_bias_instability=4.6 * DEG / 3600.0, gyro_bias_tau_s=500.0,
        gyro_scale_factor_sigma=0.01, gyro_misalignment_sigma=0.005,
        gyro_resolution=_lsb(2000 * DEG), gyro_range=2000 * DEG,
        accel_noise_density=0.24e-3 * G0, accel_bias_sigma=10e-3 * G0,
        accel_bias_instability=36e-6 * G0, accel_bias_tau_s=800.0,
        accel_scale_factor_sigma=0.01, accel_misalignment_sigma=0.005,
        accel_resolution=_lsb(16 * G0), accel_range=16 * G0,
    ),
    # Analog Devices ADIS16448 as PX4's simulation models it (gazebo imu plugin defaults):
    # gyro 3.4e-4 rad/s/sqrt(Hz), bias random walk 3.9e-5 rad/s^2/sqrt(Hz), turn-on 0.5 deg/s;
    # accel 4e-3 m/s^2/sqrt(Hz), 6e-3 m/s^3/sqrt(Hz), turn-on 20 mg.  Range: datasheet
    # +-1000 deg/s, +-18 g.
    "industrial": dict(
        gyro_noise_density=3.4e-4, gyro_bias_sigma=0.5 * DEG, gyro_random_walk=3.9e-5,
        gyro_scale_factor_sigma=0.005, gyro_misalignment_sigma=0.001,
        gyro_range=1000 * DEG,
        accel_noise_density=4e-3, accel_bias_sigma=20e-3 * G0, accel_random_walk=6e-3,
        accel_scale_factor_sigma=0.005, accel_misalignment_sigma=0.001,
        accel_range=18 * G0,
    ),
    # Analog Devices ADIS16488 class (tactical MEMS): ARW 0.3 deg/sqrt(h), in-run bias
    # 6.5 deg/h; accel VRW 0.029 m/s/sqrt(h), in-run bias 0.1 mg (datasheet).
    "tactical": dict(
        gyro_noise_density=0.3 * DEG / 60.0, gyro_bias_sigma=0.05 * DEG,
        gyro_bias_instability=6.5 * DEG / 3600.0, gyro_bias_tau_s=300.0,
        gyro_scale_factor_sigma=0.001, gyro_misalignment_sigma=0.0005,
        gyro_range=450 * DEG,
        accel_noise_density=0.029 / 60.0, accel_bias_sigma=2e-3 * G0,
        accel_bias_instability=0.1e-3 * G0, accel_bias_tau_s=300.0,
        accel_scale_factor_sigma=0.001, accel_misalignment_sigma=0.0005,
        accel_range=18 * G0,
    ),
    # Honeywell HG9900 class (navigation grade RLG): ARW 0.002 deg/sqrt(h), gyro bias
    # stability 0.003 deg/h (datasheet; the 0.1 deg/h in our field notes is tactical-grade
    # RLG territory), accel bias 25 ug, scale factors 5 ppm gyro / 100 ppm accel.
    "navigation": dict(
        gyro_noise_density=0.002 * DEG / 60.0, gyro_bias_sigma=0.003 * DEG / 3600.0,
        gyro_bias_instability=0.003 * DEG / 3600.0, gyro_bias_tau_s=3600.0,
        gyro_scale_factor_sigma=5e-6, gyro_misalignment_sigma=5e-6,
        accel_noise_density=10e-6 * G0, accel_bias_sigma=25e-6 * G0,
        accel_bias_instability=10e-6 * G0, accel_bias_tau_s=3600.0,
        accel_scale_factor_sigma=100e-6, accel_misalignment_sigma=10e-6,
    ),
}


def _axis_errors(rng, x, p, kind, dt):
    """One triad (``kind`` = "gyro" or "accel"): returns (measurement, true bias)."""
    g = {k: getattr(p, f"{kind}_{k}") for k in (
        "noise_density", "bias_sigma", "bias_instability", "bias_tau_s", "random_walk",
        "scale_factor_sigma", "misalignment_sigma", "resolution", "range")}
    r_ton, r_gm, r_rw, r_white, r_sm = rng.spawn(5)
    n = len(x)
    bias = (noise.turn_on(r_ton, 3, g["bias_sigma"])
            + noise.gauss_markov(r_gm, n, 3, g["bias_instability"], g["bias_tau_s"], dt)
            + noise.random_walk(r_rw, n, 3, g["random_walk"], dt))
    M = noise.scale_misalignment(r_sm, g["scale_factor_sigma"], g["misalignment_sigma"])
    y = x @ M.T + bias + noise.white(r_white, n, 3, g["noise_density"], dt)
    y = noise.quantize(noise.saturate(y, g["range"]), g["resolution"])
    return y, bias


def simulate(truth, params, rng):
    """Dense IMU measurements for every truth sample.

    Parameters
    ----------
    truth : dict of ndarray (n,)
        Needs ``t``, ``gyr_x..z`` (rad/s) and ``acc_x..z`` (m/s^2).
    params : ImuParams
    rng : numpy.random.Generator

    Returns
    -------
    dict of ndarray (n,)
        ``t, acc_x..z, gyr_x..z`` and the true ``acc_bias_x..z, gyr_bias_x..z``.
    """
    t = np.asarray(truth["t"], float)
    dt = float(np.median(np.diff(t)))
    w = noise.delayed(t, np.column_stack([truth[f"gyr_{a}"] for a in "xyz"]), params.latency_s)
    f = noise.delayed(t, np.column_stack([truth[f"acc_{a}"] for a in "xyz"]), params.latency_s)
    r_gyro, r_accel = rng.spawn(2)
    gyr, b_g = _axis_errors(r_gyro, w, params, "gyro", dt)
    acc, b_a = _axis_errors(r_accel, f, params, "accel", dt)
    out = {"t": t}
    out.update({f"acc_{a}": acc[:, i] for i, a in enumerate("xyz")})
    out.update({f"gyr_{a}": gyr[:, i] for i, a in enumerate("xyz")})
    out.update({f"acc_bias_{a}": b_a[:, i] for i, a in enumerate("xyz")})
    out.update({f"gyr_bias_{a}": b_g[:, i] for i, a in enumerate("xyz")})
    return out
