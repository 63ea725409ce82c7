"""IMU (accelerometer + gyroscope) error model.

For each of the gyro (input: truth ``gyr_*``, rad/s) and the accelerometer (truth ``acc_*``,
m/s^2, specific force)::

    y = saturate_quantize( (I + S + M) x(t - latency) + b(t) + n(t) )
    b(t) = b_turn_on + b_gauss_markov(t) + b_random_walk(t)

``b`` is the true bias, stored beside the measurement (``gyr_bias_*``, ``acc_bias_*``).
Every error term draws from its own child of ``rng``, so switching one term on or off does
not change the others' draws.

Densities (``*_noise_density``, ``*_random_walk``) follow ``noise_density_convention``:
``"allan"`` (the default, IEEE Std 952's coefficients: the Allan deviation of the white
noise is ``N / sqrt(tau)``, i.e. ``N^2`` is its two-sided PSD, per-sample sigma
``N / sqrt(dt)``) or ``"one_sided"`` (``N^2`` a one-sided PSD, twice the two-sided one:
the model uses ``N / sqrt(2)``).

The in-run bias is given as datasheets quote it, by its Allan bias instability ``B`` (the
floor of the Allan deviation, rad/s or m/s^2) and the averaging time ``tau_B`` at which the
floor is reached.  It is simulated as the first-order Gauss-Markov process with that Allan
curve: a Gauss-Markov process of std ``sigma`` and correlation time ``T`` has the Allan
maximum ``GM_ADEV_PEAK * sigma`` at ``tau = GM_TAU_PEAK * T``, so ``sigma = B / 0.6174``,
``T = tau_B / 1.8926`` (:meth:`ImuParams.gauss_markov`).
"""

from dataclasses import dataclass

import numpy as np

from uavfusion.frames.config import non_negative, positive, require
from uavfusion.sensors import SensorModel, noise

DEG = np.pi / 180.0
G0 = 9.80665


#: A first-order Gauss-Markov process of std ``sigma`` and correlation time ``T`` has the
#: Allan variance ``sigma^2 (2x - 3 + 4 exp(-x) - exp(-2x)) / x^2`` at ``x = tau / T``; its
#: maximum (the "bias instability" an Allan plot shows) is ``GM_ADEV_PEAK * sigma`` (the
#: deviation) at ``tau = GM_TAU_PEAK * T``.
GM_ADEV_PEAK = 0.61736
GM_TAU_PEAK = 1.8926
DENSITY_CONVENTIONS = {"allan": 1.0, "one_sided": 1.0 / np.sqrt(2.0)}


@dataclass(frozen=True, kw_only=True)
class ImuParams:
    """True IMU error parameters (SI).  Zero means the term is off; range 0 means no clip.

    Densities are in ``noise_density_convention`` (see the module); the in-run bias is given
    by its Allan bias instability and the averaging time of that floor, and simulated as
    the Gauss-Markov process :meth:`gauss_markov` returns.
    """

    gyro_noise_density: float = 0.0  #: rad/s/sqrt(Hz) (angle random walk)
    gyro_bias_sigma: float = 0.0  #: rad/s, turn-on bias drawn per seed
    gyro_bias_instability: float = 0.0  #: rad/s, Allan bias instability (the ADEV floor)
    gyro_bias_instability_tau_s: float = 1000.0  #: s, averaging time of that floor
    gyro_random_walk: float = 0.0  #: rad/s^2/sqrt(Hz) (rate random walk)
    gyro_scale_factor_sigma: float = 0.0  #: dimensionless
    gyro_misalignment_sigma: float = 0.0  #: rad
    gyro_resolution: float = 0.0  #: rad/s per LSB
    gyro_range: float = 0.0  #: rad/s
    accel_noise_density: float = 0.0  #: m/s^2/sqrt(Hz) (velocity random walk)
    accel_bias_sigma: float = 0.0  #: m/s^2
    accel_bias_instability: float = 0.0  #: m/s^2, Allan bias instability
    accel_bias_instability_tau_s: float = 1500.0  #: s
    accel_random_walk: float = 0.0  #: m/s^3/sqrt(Hz)
    accel_scale_factor_sigma: float = 0.0
    accel_misalignment_sigma: float = 0.0  #: rad
    accel_resolution: float = 0.0  #: m/s^2 per LSB
    accel_range: float = 0.0  #: m/s^2
    latency_s: float = 0.0  #: s
    #: "allan" (IEEE 952: ADEV(1 s) = N, two-sided root PSD) or "one_sided" (root of the
    #: one-sided PSD, sqrt(2) times the former for the same noise)
    noise_density_convention: str = "allan"
    #: the Gauss-Markov bias starts at 0 (as Gazebo's IMU plugin) instead of stationary
    bias_gm_from_zero: bool = False

    def __post_init__(self):
        for name in self.__dataclass_fields__:
            if name == "noise_density_convention":
                require(self.noise_density_convention in DENSITY_CONVENTIONS, name,
                        f"must be one of {', '.join(DENSITY_CONVENTIONS)}, got "
                        f"{self.noise_density_convention!r}")
            elif name == "bias_gm_from_zero":
                require(isinstance(self.bias_gm_from_zero, bool), name,
                        f"must be true or false, got {self.bias_gm_from_zero!r}")
            elif name.endswith("_tau_s"):
                positive(getattr(self, name), name)
            else:
                non_negative(getattr(self, name), name)

    def white_density(self, kind):
        """White-noise density of ``kind`` ("gyro" or "accel") in the Allan convention
        (per-sample sigma ``density / sqrt(dt)``)."""
        return getattr(self, f"{kind}_noise_density") * DENSITY_CONVENTIONS[
            self.noise_density_convention]

    def random_walk_density(self, kind):
        """Bias random-walk density of ``kind`` in the Allan convention (the bias gains
        ``density^2 dt`` of variance a step)."""
        return getattr(self, f"{kind}_random_walk") * DENSITY_CONVENTIONS[
            self.noise_density_convention]

    def gauss_markov(self, kind):
        """``(sigma, T)`` of the Gauss-Markov bias of ``kind`` whose Allan floor is its
        ``bias_instability`` at ``bias_instability_tau_s``: ``B / GM_ADEV_PEAK`` and
        ``tau_B / GM_TAU_PEAK`` (sigma in the bias's unit, T in s)."""
        return (getattr(self, f"{kind}_bias_instability") / GM_ADEV_PEAK,
                getattr(self, f"{kind}_bias_instability_tau_s") / GM_TAU_PEAK)


def _lsb(full_scale, bits=16):
    return full_scale / 2 ** (bits - 1)


def _as_allan(sigma, tau):
    """The Allan bias instability and its averaging time of a Gauss-Markov bias of std
    ``sigma`` and correlation time ``tau`` (s): preset keys for a source that quotes the
    process itself."""
    return GM_ADEV_PEAK * sigma, GM_TAU_PEAK * tau


_IND_G = _as_allan(3.8785e-5 * np.sqrt(1000.0 / 2.0), 1000.0)
_IND_A = _as_allan(6.0e-3 * np.sqrt(300.0 / 2.0), 300.0)


#: Presets with their sources.  Turn-on biases are residuals after the power-on / factory
#: calibration an autopilot applies, not raw datasheet offsets.  Bias instabilities are
#: Allan floors (``*_bias_instability`` at ``*_bias_instability_tau_s``); densities are in
#: the Allan convention.
PRESETS = {
    # InvenSense MPU-6000 class; ARW and bias instability from Allan analyses of the part
    # (0.30 deg/sqrt(h), floor 4.6 deg/h at tau 500 s; accel 0.24 mg/sqrt(Hz), floor 36 ug
    # at 800 s: Gauss-Markov sigma 7.5 deg/h, T 264 s; 58 ug, T 423 s).
    # Datasheet: sensitivity tolerance +-3 %, cross-axis +-2 %, +-2000 deg/s and +-16 g at
    # 16 bits as PX4 configures it.  Turn-on gyro bias 0.1 deg/s: what is left after the
    # stationary gyro calibration PX4 and ArduPilot run at boot (the raw zero-rate offset
    # is +-20 deg/s); accel 10 mg after the autopilot's accelerometer calibration.
    "consumer": dict(
        gyro_noise_density=0.30 * DEG / 60.0, gyro_bias_sigma=0.1 * DEG,
        gyro_bias_instability=4.6 * DEG / 3600.0, gyro_bias_instability_tau_s=500.0,
        gyro_scale_factor_sigma=0.01, gyro_misalignment_sigma=0.005,
        gyro_resolution=_lsb(2000 * DEG), gyro_range=2000 * DEG,
        accel_noise_density=0.24e-3 * G0, accel_bias_sigma=10e-3 * G0,
        accel_bias_instability=36e-6 * G0, accel_bias_instability_tau_s=800.0,
        accel_scale_factor_sigma=0.01, accel_misalignment_sigma=0.005,
        accel_resolution=_lsb(16 * G0), accel_range=16 * G0,
    ),
    # Analog Devices ADIS16448 as PX4's simulation models it (the Gazebo IMU plugin's
    # defaults, gazebo_imu_plugin.h of PX4-SITL_gazebo): gyro noise 3.4e-4 rad/s/sqrt(Hz)
    # (the plugin draws N / sqrt(dt): the Allan convention), a Gauss-Markov bias driven by
    # 3.8785e-5 rad/s^2/sqrt(Hz) with correlation time 1000 s (std 8.7e-4 rad/s), turn-on
    # 0.5 deg/s; accel 4e-3 m/s^2/sqrt(Hz), 6e-3 m/s^3/sqrt(Hz) with 300 s (std 0.073 m/s^2),
    # turn-on 20e-3 * 9.8 m/s^2.  The plugin starts the Gauss-Markov bias at zero.  Range:
    # datasheet +-1000 deg/s, +-18 g.
    "industrial": dict(
        gyro_noise_density=3.4e-4, gyro_bias_sigma=0.5 * DEG,
        gyro_bias_instability=_IND_G[0], gyro_bias_instability_tau_s=_IND_G[1],
        gyro_scale_factor_sigma=0.005, gyro_misalignment_sigma=0.001,
        gyro_range=1000 * DEG,
        accel_noise_density=4e-3, accel_bias_sigma=20e-3 * 9.8,
        accel_bias_instability=_IND_A[0], accel_bias_instability_tau_s=_IND_A[1],
        accel_scale_factor_sigma=0.005, accel_misalignment_sigma=0.001,
        accel_range=18 * G0, bias_gm_from_zero=True,
    ),
    # Analog Devices ADIS16488 class (tactical MEMS): ARW 0.3 deg/sqrt(h), in-run bias
    # stability 6.5 deg/h; accel VRW 0.029 m/s/sqrt(h), in-run bias 0.1 mg (datasheet Allan
    # floors).  The datasheet gives no averaging time: ours is that of a 300 s correlation.
    "tactical": dict(
        gyro_noise_density=0.3 * DEG / 60.0, gyro_bias_sigma=0.05 * DEG,
        gyro_bias_instability=6.5 * DEG / 3600.0,
        gyro_bias_instability_tau_s=GM_TAU_PEAK * 300.0,
        gyro_scale_factor_sigma=0.001, gyro_misalignment_sigma=0.0005,
        gyro_range=450 * DEG,
        accel_noise_density=0.029 / 60.0, accel_bias_sigma=2e-3 * G0,
        accel_bias_instability=0.1e-3 * G0, accel_bias_instability_tau_s=GM_TAU_PEAK * 300.0,
        accel_scale_factor_sigma=0.001, accel_misalignment_sigma=0.0005,
        accel_range=18 * G0,
    ),
    # Honeywell HG9900 class (navigation grade RLG): ARW 0.002 deg/sqrt(h), gyro bias
    # stability 0.003 deg/h (datasheet; the 0.1 deg/h in our field notes is tactical-grade
    # RLG territory), accel bias 25 ug, scale factors 5 ppm gyro / 100 ppm accel.  Averaging
    # time: that of a 3600 s correlation (not in the datasheet).
    "navigation": dict(
        gyro_noise_density=0.002 * DEG / 60.0, gyro_bias_sigma=0.003 * DEG / 3600.0,
        gyro_bias_instability=0.003 * DEG / 3600.0,
        gyro_bias_instability_tau_s=GM_TAU_PEAK * 3600.0,
        gyro_scale_factor_sigma=5e-6, gyro_misalignment_sigma=5e-6,
        accel_noise_density=10e-6 * G0, accel_bias_sigma=25e-6 * G0,
        accel_bias_instability=10e-6 * G0, accel_bias_instability_tau_s=GM_TAU_PEAK * 3600.0,
        accel_scale_factor_sigma=100e-6, accel_misalignment_sigma=10e-6,
    ),
}


def _axis_errors(rng, x, p, kind, dt):
    """One triad (``kind`` = "gyro" or "accel"): returns (measurement, true bias)."""
    g = {k: getattr(p, f"{kind}_{k}") for k in (
        "bias_sigma", "scale_factor_sigma", "misalignment_sigma", "resolution", "range")}
    gm_sigma, gm_tau = p.gauss_markov(kind)
    r_ton, r_gm, r_rw, r_white, r_sm = rng.spawn(5)
    n = len(x)
    bias = (noise.turn_on(r_ton, 3, g["bias_sigma"])
            + noise.gauss_markov(r_gm, n, 3, gm_sigma, gm_tau, dt,
                                 stationary=not p.bias_gm_from_zero)
            + noise.random_walk(r_rw, n, 3, p.random_walk_density(kind), dt))
    M = noise.scale_misalignment(r_sm, g["scale_factor_sigma"], g["misalignment_sigma"])
    y = x @ M.T + bias + noise.white(r_white, n, 3, p.white_density(kind), dt)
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


MODEL = SensorModel(
    ImuParams, simulate, PRESETS, rate_hz=100.0, order=0,
    columns=("t", "acc_x", "acc_y", "acc_z", "gyr_x", "gyr_y", "gyr_z"),
    float32=frozenset(f"{q}_{a}" for q in ("acc", "gyr", "acc_bias", "gyr_bias") for a in "xyz"),
    fixed_point={
        **{f"acc_{a}": ("exact", "accel_resolution", None) for a in "xyz"},
        **{f"gyr_{a}": ("exact", "gyro_resolution", None) for a in "xyz"},
        **{f"acc_bias_{a}": ("of", "accel_bias_instability", 1e-2, 1e-5) for a in "xyz"},
        **{f"gyr_bias_{a}": ("of", "gyro_bias_instability", 1e-2, 1e-7) for a in "xyz"}})
