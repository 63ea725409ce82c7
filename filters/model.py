"""The filter's assumed noise model, kept apart from the sensors' true parameters.

By default a filter assumes the parameters the generation was made with (read from the
measurement files' metadata); a filter config scales or overrides them, so a mismatched
filter can be studied.  Conversions from the sensor parameters:

* IMU white noise: the dense generation draws ``sigma = N / sqrt(dt_dense)`` per sample
  (``N`` the Allan-convention density, :meth:`ImuParams.white_density`), and the selection
  decimates by integration (``sensors.select.select_imu``): each IMU sample the filter reads
  is the mean over its interval ``dt_imu``, so its sigma is ``N / sqrt(dt_imu)``, the same
  whatever rate the truth was integrated at.  Quantization of the dense samples (LSB ``q``)
  adds ``q^2 / 12`` a dense sample when the noise dithers it (dense sigma at least ``q/2``:
  the rounding errors are then uniform and independent), which the mean divides by
  ``dt_imu / dt_dense``; below that the rounding error follows the signal and does not
  average out, and ``q^2 / 12`` is kept whole.
* bias drift: a random walk of PSD ``K^2 + 2 sigma_gm^2 / T`` (rate random walk plus the
  short-term growth of the Gauss-Markov bias, whose ``sigma_gm = B / 0.6174`` and
  ``T = tau_B / 1.8926`` follow from the Allan bias instability, ``ImuParams.gauss_markov``);
  initial variance ``sigma_turn_on^2 + sigma_gm^2`` (``sigma_turn_on^2`` alone when the
  Gauss-Markov bias starts at zero).
* GPS: white position and velocity noise in R, the Gauss-Markov part as states.
* baro: white noise plus quantization in R; bias initial variance
  ``bias_m^2 + bias_sigma^2 + drift_sigma^2``, drift as a random walk ``2 sigma_d^2 / tau``.
  A quantization step ``q`` up to twice the noise sigma is dithered by the noise: its error
  is uniform and white, ``q^2 / 12`` in R.  A coarser step makes an error that is a
  deterministic sawtooth of the altitude within ``+-q/2``: constant in level flight (a
  bias), changing at each step crossed in a climb.  The model then takes its bound as one
  sigma, ``(q / 2)^2`` in R, and adds ``q^2 / 12`` to the bias's initial variance; the baro's
  NIS in such a run is no consistency test (the error is not white), and the examples keep
  ``q`` below the noise.
* latency: each sensor's ``latency_s``; the pipeline fuses every measurement at its time
  of validity, the stamp less the latency (``pipeline.fusion.load_streams``).
"""

from dataclasses import dataclass, field

import numpy as np

from uavfusion.filters import gpsins  # noqa: F401  (registers the aiding sensors)
from uavfusion.filters.aiding import REGISTRY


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
    #: m^2/s^3: the white-acceleration PSD the vehicle's maneuvers need (an imported log's,
    #: from its GPS velocity: :func:`maneuver_psd`; 0 for a simulated flight)
    maneuver_psd: float = 0.0
    imu_latency: float = 0.0  #: s, from the stamp back to the time of validity
    gps_latency: float = 0.0  #: s
    baro_latency: float = 0.0  #: s
    mag_latency: float = 0.0  #: s
    #: sensor -> what the filter assumes of an aiding sensor without fields of its own
    #: (:attr:`uavfusion.filters.aiding.Aiding.assume`: ``latency`` and its noise)
    aiding: dict = field(default_factory=dict)

    def latency(self, name):
        """The latency (s) of sensor ``name``: its stamps less its times of validity."""
        if name in self.aiding:
            return float(self.aiding[name].get("latency", 0.0))
        return float(getattr(self, f"{name}_latency", 0.0))


def assumed_from_params(imu, gps, baro, mag, dense_dt, imu_dt=None, others=None):
    """The default assumed model for params dataclasses of the generation (any may be None).

    Parameters
    ----------
    imu, gps, baro, mag : params dataclass or None
    others : dict, optional
        Sensor name -> params dataclass or None, for the aiding sensors without fields of
        their own (``Aiding.assume`` makes their entry of ``aiding``).
    dense_dt : float
        Sample interval of the dense IMU generation (s).
    imu_dt : float, optional
        Interval of the IMU stream the filter reads (s), each sample the mean over it
        (``sensors.select.INTERVAL``); ``dense_dt`` when not given (every dense sample).
    """
    imu_dt = dense_dt if imu_dt is None else max(float(imu_dt), dense_dt)

    def white(density, resolution):
        q2 = resolution**2 / 12.0
        if density / np.sqrt(dense_dt) >= resolution / 2.0:  # dithered: averages down
            q2 *= dense_dt / imu_dt
        return float(np.sqrt(density**2 / imu_dt + q2))

    def drift(k, gm):
        sigma, tau = gm
        return float(k**2 + 2.0 * sigma**2 / tau)

    def init(turn_on, gm):
        return float(np.hypot(turn_on, 0.0 if imu.bias_gm_from_zero else gm[0]))

    kw = {}
    if imu is not None:
        gm_g, gm_a = imu.gauss_markov("gyro"), imu.gauss_markov("accel")
        kw.update(
            gyro_sigma=white(imu.white_density("gyro"), imu.gyro_resolution),
            accel_sigma=white(imu.white_density("accel"), imu.accel_resolution),
            gyro_bias_psd=drift(imu.random_walk_density("gyro"), gm_g),
            accel_bias_psd=drift(imu.random_walk_density("accel"), gm_a),
            gyro_bias_init=init(imu.gyro_bias_sigma, gm_g),
            accel_bias_init=init(imu.accel_bias_sigma, gm_a),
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
        q, sd = baro.quantization_m, baro.noise_sigma_m
        coarse = q > 2.0 * sd  # not dithered: a sawtooth of the altitude, see the module
        kw.update(baro_sigma=float(np.sqrt(sd**2 + (q**2 / 4 if coarse else q**2 / 12))),
                  baro_bias_init=float(np.sqrt(baro.bias_m**2 + baro.bias_sigma_m**2
                                               + baro.drift_sigma_m**2
                                               + (q**2 / 12 if coarse else 0.0))),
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
    kw["aiding"] = {n: REGISTRY[n].assume(p) for n, p in (others or {}).items()
                    if n in REGISTRY and REGISTRY[n].assume is not None}
    return AssumedModel(**kw)


def noise_sigmas(assumed):
    """The white noise sigmas every filter's R takes from the assumed model, floored so R
    stays invertible: ``gps_h``, ``gps_v`` (m, position), ``gps_vel`` (m/s), ``baro`` (m),
    ``mag`` (rad, one heading)."""
    return {"gps_h": max(assumed.gps_pos_white_h, 1e-3), "gps_v": max(assumed.gps_pos_white_v,
                                                                      1e-3),
            "gps_vel": max(assumed.gps_vel_sigma, 1e-3), "baro": max(assumed.baro_sigma, 1e-3),
            "mag": max(assumed.mag_heading_sigma, 1e-4)}


#: the window (s) over which :func:`sampling_variance` averages the sample differences
SAMPLING_WINDOW_S = 1.0


def sampling_variance(t, acc, gyr, interval_mean, sigma_acc=0.0, sigma_gyr=0.0):
    """Per IMU step, the variance (rad^2, (m/s)^2 per navigation axis) of integrating
    instantaneous IMU samples, derived from the samples themselves.

    A logged IMU that keeps one filtered sample every 10-40 ms (ArduPilot's IMU message,
    a sub-sampled PX4 log) holds the rate and specific force at the stamps, not their means
    over the interval: vibration and maneuvers between samples alias into them.  The
    strapdown takes the interval's mean as the average of its two end samples; when the
    signal varies faster than the samples, each sample is off the interval mean by the
    fast part of the signal, of variance ``E[d^2] / 2`` per axis (``d`` the difference of
    successive samples).  Summed over many steps the trapezoid weighs every sample once, so
    the integrated attitude (velocity) walks by ``dt^2 E[d^2] / 2`` per axis and step; summed
    over the body axes and spread over the three navigation axes, ``dt^2 E|d|^2 / 6``.
    ``E|d|^2`` is the mean of ``|d|^2`` over :data:`SAMPLING_WINDOW_S` around the step
    (quiet and dynamic phases get their own).  The sensor's own white noise (``sigma_acc``,
    ``sigma_gyr`` per sample) is in ``d`` too (``E|d|^2 = 6 sigma^2`` for a quiet stream) and
    already in the filter's process noise: it is taken out, ``dt^2 max(0, E|d|^2 / 6 -
    sigma^2)``.  A stream of interval means (a generation decimated by
    integration, ``sensors.select.select_imu``) carries the mean exactly: zeros.

    Parameters
    ----------
    t : (n,) s.  acc, gyr : (n, 3) m/s^2, rad/s.  interval_mean : bool.
    sigma_acc, sigma_gyr : the white noise a sample (m/s^2, rad/s) the filter assumes.

    Returns
    -------
    (n, 2) : column 0 the attitude's variance per axis (rad^2), column 1 the velocity's
    ((m/s)^2), for the step that ends at each sample (row 0 is zero).
    """
    t = np.asarray(t, float)
    n = len(t)
    out = np.zeros((n, 2))
    if interval_mean or n < 3:
        return out
    dt = np.diff(t)
    k = max(1, int(round(SAMPLING_WINDOW_S / float(np.median(dt)))))
    kernel = np.ones(k) / k
    for j, (x, sigma) in enumerate(((gyr, sigma_gyr), (acc, sigma_acc))):
        d2 = np.sum(np.diff(np.asarray(x, float), axis=0) ** 2, axis=1)
        pad = np.concatenate([np.full(k // 2, d2[0]), d2, np.full(k - 1 - k // 2, d2[-1])])
        m = np.convolve(pad, kernel, mode="valid") / 6.0
        out[1:, j] = dt**2 * np.maximum(m - sigma**2, 0.0)
    return out


def maneuver_psd(t, vel):
    """The white-acceleration PSD (m^2/s^3 per axis) that covers a flight's maneuvers, from
    its GPS velocity ``vel`` (n, 3) at times ``t`` (n,): each step's ``|dv|^2 / (3 dt)``, its
    99th percentile (a transition or a turn is a few per cent of a flight; the median is the
    cruise's).  0 with fewer than 10 steps."""
    t, vel = np.asarray(t, float), np.asarray(vel, float)
    dt = np.diff(t)
    ok = (dt > 0) & (dt < 1.0)
    if ok.sum() < 10:
        return 0.0
    q = np.sum(np.diff(vel, axis=0) ** 2, axis=1)[ok] / (3.0 * dt[ok])
    return float(np.percentile(q, 99))
