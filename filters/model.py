"""The filter's assumed noise model, kept apart from the sensors' true parameters.

By default a filter assumes the parameters the generation was made with (read from the
measurement files' metadata); a filter config scales or overrides them, so a mismatched
filter can be studied.  Conversions from the sensor parameters:

* IMU white noise: the dense generation draws ``sigma = density / sqrt(dt_dense)`` per
  sample, and rate selection keeps samples (it does not average them), so the per-sample
  sigma a filter sees is that of the dense rate; quantization adds ``LSB^2 / 12``.
* bias drift: a random walk of PSD ``K^2 + 2 sigma_bi^2 / tau`` (rate random walk plus the
  short-term growth of the Gauss-Markov instability); initial variance
  ``sigma_turn_on^2 + sigma_bi^2``.
* GPS: white position and velocity noise in R, the Gauss-Markov part as states.
* baro: white noise plus quantization ``q^2 / 12`` in R; bias initial variance
  ``bias_m^2 + bias_sigma^2 + drift_sigma^2``, drift as a random walk ``2 sigma_d^2 / tau``.
* latency: each sensor's ``latency_s``; the pipeline fuses every measurement at its time
  of validity, the stamp less the latency (``pipeline.fusion.load_streams``).
"""

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class AssumedModel:
    gyro_sigma: float  #: rad/s per IMU sample
    accel_sigma: float  #: m/s^2 per IMU sample
    gyro_bias_psd: float  #: (rad/s)^2/s
    accel_bias_psd: float  #: (m/s^2)^2/s
    gyro_bias_init: float  #: rad/s (1 sigma)
    accel_bias_init: float  #: m/s^2
    gyro_scale_init: float  #: 1 sigma, dimensionless
    gyro_misalign_init: float  #: 1 sigma, rad
    accel_scale_init: float
    accel_misalign_init: float
    gps_pos_white_h: float  #: m
    gps_pos_white_v: float
    gps_gm_h: float  #: m
    gps_gm_v: float
    gps_tau: float  #: s
    gps_vel_sigma: float  #: m/s
    baro_sigma: float  #: m
    baro_bias_init: float  #: m
    baro_bias_psd: float  #: m^2/s
    mag_heading_sigma: float  #: rad, one heading: the noise over the horizontal field
    mag_heading_bias_init: float  #: rad
    #: rad^2 per rad of heading change: the iron's heading error follows the heading, so
    #: the heading bias walks as the vehicle turns (and stays while it does not)
    mag_heading_bias_per_rad: float = 0.0
    imu_latency: float = 0.0  #: s, from the stamp back to the time of validity
    gps_latency: float = 0.0  #: s
    baro_latency: float = 0.0  #: s
    mag_latency: float = 0.0  #: s


def assumed_from_params(imu, gps, baro, mag, dense_dt):
    """The default assumed model for params dataclasses of the generation (any may be None)."""
    def white(density, resolution):
        return float(np.sqrt(density**2 / dense_dt + resolution**2 / 12.0))

    def drift(k, bi, tau):
        return float(k**2 + 2.0 * bi**2 / tau)

    kw = {}
    if imu is not None:
        kw.update(
            gyro_sigma=white(imu.gyro_noise_density, imu.gyro_resolution),
            accel_sigma=white(imu.accel_noise_density, imu.accel_resolution),
            gyro_bias_psd=drift(imu.gyro_random_walk, imu.gyro_bias_instability,
                                imu.gyro_bias_tau_s),
            accel_bias_psd=drift(imu.accel_random_walk, imu.accel_bias_instability,
                                 imu.accel_bias_tau_s),
            gyro_bias_init=float(np.hypot(imu.gyro_bias_sigma, imu.gyro_bias_instability)),
            accel_bias_init=float(np.hypot(imu.accel_bias_sigma, imu.accel_bias_instability)),
            gyro_scale_init=float(imu.gyro_scale_factor_sigma),
            gyro_misalign_init=float(imu.gyro_misalignment_sigma),
            accel_scale_init=float(imu.accel_scale_factor_sigma),
            accel_misalign_init=float(imu.accel_misalignment_sigma),
        )
    else:
        kw.update(gyro_sigma=1e-3, accel_sigma=1e-2, gyro_bias_psd=1e-10, accel_bias_psd=1e-8,
                  gyro_bias_init=1e-2, accel_bias_init=0.1, gyro_scale_init=0.0,
                  gyro_misalign_init=0.0, accel_scale_init=0.0, accel_misalign_init=0.0)
    if gps is not None:
        kw.update(gps_pos_white_h=gps.pos_white_h_m, gps_pos_white_v=gps.pos_white_v_m,
                  gps_gm_h=gps.pos_sigma_h_m, gps_gm_v=gps.pos_sigma_v_m,
                  gps_tau=gps.pos_tau_s, gps_vel_sigma=gps.vel_sigma_mps)
    else:
        kw.update(gps_pos_white_h=2.5, gps_pos_white_v=4.0, gps_gm_h=0.0, gps_gm_v=0.0,
                  gps_tau=60.0, gps_vel_sigma=0.1)
    if baro is not None:
        kw.update(baro_sigma=float(np.sqrt(baro.noise_sigma_m**2 + baro.quantization_m**2 / 12)),
                  baro_bias_init=float(np.sqrt(baro.bias_m**2 + baro.bias_sigma_m**2
                                               + baro.drift_sigma_m**2)),
                  baro_bias_psd=float(2.0 * baro.drift_sigma_m**2 / baro.drift_tau_s))
    else:
        kw.update(baro_sigma=1.0, baro_bias_init=5.0, baro_bias_psd=1e-3)
    if mag is not None:
        h = mag.intensity_ut * np.cos(np.radians(mag.inclination_deg))  # horizontal field
        iron = np.hypot(mag.hard_iron_sigma_ut, np.linalg.norm(mag.hard_iron_ut)) / max(h, 1e-3)
        kw.update(mag_heading_sigma=float(max(mag.noise_sigma_ut / max(h, 1e-3), 1e-3)),
                  mag_heading_bias_per_rad=float(iron**2 + (2 * mag.soft_iron_sigma) ** 2),
                  mag_heading_bias_init=float(np.hypot(
                      np.hypot(mag.hard_iron_sigma_ut, np.linalg.norm(mag.hard_iron_ut)) / max(
                          h, 1e-3), 2 * mag.soft_iron_sigma) + 1e-3))
    else:
        kw.update(mag_heading_sigma=np.radians(2.0), mag_heading_bias_init=np.radians(3.0))
    for name, p in (("imu", imu), ("gps", gps), ("baro", baro), ("mag", mag)):
        kw[f"{name}_latency"] = float(p.latency_s) if p is not None else 0.0
    return AssumedModel(**kw)
