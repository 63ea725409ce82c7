"""Wind: a steady wind with shear, Dryden turbulence and discrete gusts, in NED.

* steady: ``speed_mps`` from ``from_deg`` at ``ref_height_m`` above ground, times
  ``(h_eff / ref_height_m) ** shear_exponent`` (power law, ``h_eff = sqrt(h_agl^2 + 1 m^2)``
  smooth through the ground);
* Dryden turbulence, MIL-F-8785C low-altitude model (h in ft, W20 the wind at 20 ft: 15, 30,
  45 kt for light, moderate, severe): ``L_w = h``, ``L_u = L_v = h / (0.177 + 0.000823 h)
  ** 1.2``, ``sigma_w = 0.1 W20``, ``sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)
  ** 0.4``, with ``h`` clamped to [10, 1000] ft.  Frozen turbulence passed at the speed
  ``V`` turns the spatial spectra into the time filters (tau = L / V)
  ``H_u = sigma_u sqrt(2 tau) / (1 + tau s)`` and
  ``H_v = sigma_v sqrt(tau) (1 + sqrt(3) tau s) / (1 + tau s)^2`` (``H_w`` likewise), whose
  outputs for unit white noise have the variances ``sigma^2`` and the autocorrelations
  ``exp(-|dt| / tau)`` and ``(1 - |dt| / (2 tau)) exp(-|dt| / tau)``.  One filter per
  flight: ``V`` the median air-relative speed (at least 1 m/s), ``h`` the median height
  above ground; ``u`` along the heading, ``v`` to the right, ``w`` down;
* gusts: ``A (1 - cos(2 pi (t - t_s) / duration_s)) / 2`` during ``[t_s, t_s + duration]``.

The turbulence realization is part of the trajectory (the truth is stored per trajectory):
it is drawn from ``numpy.random.default_rng([wind.seed, DRYDEN_STREAM, axis])``.
"""

import numpy as np
from scipy import signal

FT, KNOT = 0.3048, 0.514444
W20_KT = {"light": 15.0, "moderate": 30.0, "severe": 45.0}
H0 = 1.0  # m, the shear law's smoothing height at the ground
DRYDEN_STREAM = 0x44525944  # "DRYD": keeps the turbulence stream apart from other uses


def ground_alt(spec):
    w = spec.wind
    return spec.start.alt_m if w.ground_alt_m is None else w.ground_alt_m


def steady(wind, h_agl):
    """Steady wind ``(n, 3)`` NED (m/s) at the heights ``h_agl`` (m) above ground, and its
    first and second derivatives with respect to height ``(n, 3)`` (1/s, 1/(m s)).

    The power law runs on ``h_eff = sqrt(h_agl^2 + H0^2)`` (H0 = 1 m): smooth through the
    ground, where the plain law's slope is infinite (a multirotor taking off with rotor drag
    would see a step in its attitude rate).
    """
    h = np.asarray(h_agl, float)
    he2 = h * h + H0 * H0
    he = np.sqrt(he2)
    p = wind.shear_exponent
    k = (he / wind.ref_height_m) ** p
    g = h / he2  # d(ln h_eff)/dh
    dk = p * k * g
    d2k = p * (dk * g + k * (1.0 / he2 - 2.0 * h * h / (he2 * he2)))
    to = np.radians(wind.from_deg) + np.pi
    d = wind.speed_mps * np.array([np.cos(to), np.sin(to), 0.0])
    return k[:, None] * d, dk[:, None] * d, d2k[:, None] * d


def dryden_parameters(level, h_agl):
    """Sigma ``(3,)`` (m/s) and length scales ``(3,)`` (m) of u, v, w for the turbulence
    ``level`` at the height ``h_agl`` (m), MIL-F-8785C low altitude (below 1000 ft; above,
    the 1000 ft values are kept: the medium/high-altitude exceedance model is not
    implemented)."""
    h = float(np.clip(h_agl / FT, 10.0, 1000.0))
    s_w = 0.1 * W20_KT[level] * KNOT
    k = 0.177 + 0.000823 * h
    s_u = s_w / k**0.4
    L_u = h / k**1.2 * FT
    return np.array([s_u, s_u, s_w]), np.array([L_u, L_u, h * FT])


def dryden(n, dt, sigma, length, speed, rng):
    """Dryden turbulence ``(n, 3)`` (m/s), axes u, v, w, at steps of ``dt`` (s), for the
    air-relative ``speed`` (m/s); the filters start in their stationary state (a warm-up of
    ten correlation times is run and dropped).  ``rng``: a Generator, or one per axis (3,)
    (then an axis's series does not depend on ``n`` beyond its own samples: a longer flight
    extends the same turbulence)."""
    rngs = rng if isinstance(rng, list | tuple) else [rng] * 3
    out = np.empty((n, 3))
    for j in range(3):
        rng = rngs[j]
        tau = length[j] / speed
        if j == 0:
            num, den = [sigma[j] * np.sqrt(2 * tau)], [tau, 1.0]
        else:
            num = sigma[j] * np.sqrt(tau) * np.array([np.sqrt(3.0) * tau, 1.0])
            den = [tau * tau, 2 * tau, 1.0]
        b, a, _ = signal.cont2discrete((num, den), dt, method="zoh")
        warm = int(np.ceil(10 * tau / dt))
        x = rng.standard_normal(n + warm) / np.sqrt(dt)
        out[:, j] = signal.lfilter(np.ravel(b), a, x)[warm:]
    return out


def gusts(wind, t):
    """The sum of the discrete gusts ``(n, 3)`` NED (m/s) at the times ``t``."""
    out = np.zeros((len(t), 3))
    for g in wind.gust:
        x = (t - g.t_s) / g.duration_s
        on = (x >= 0) & (x <= 1)
        shape = 0.5 * (1.0 - np.cos(2 * np.pi * x[on]))
        out[on] += shape[:, None] * np.array([g.north_mps, g.east_mps, g.down_mps])
    return out


def wind_field(spec, t, h, yaw, v_n):
    """The wind ``(n, 3)`` NED (m/s) along the flight: steady at the height, turbulence and
    gusts.  Zeros without a ``[wind]`` table.

    The turbulence's u axis is the direction of the mean air-relative horizontal velocity
    (MIL-HDBK-1797: along the relative mean wind), so the field does not turn with the
    vehicle (a copter yawing in place); with no mean relative motion, the steady wind's
    direction; the yaw (rad, (n,)) only where both vanish."""
    n = len(t)
    if spec.wind is None:
        return np.zeros((n, 3))
    w = spec.wind
    h_agl = np.asarray(h, float) - ground_alt(spec)
    out = steady(w, h_agl)[0] + gusts(w, t)
    if w.turbulence != "none" and n > 1:
        speed = max(float(np.median(np.linalg.norm(v_n - out, axis=1))), 1.0)
        sigma, length = dryden_parameters(w.turbulence, float(np.median(h_agl)))
        rng = [np.random.default_rng([w.seed, DRYDEN_STREAM, j]) for j in range(3)]
        uvw = dryden(n, float(t[1] - t[0]), sigma, length, speed, rng)
        rel = np.median(np.asarray(v_n, float)[:, :2] - out[:, :2], axis=0)
        mean_w = np.median(out[:, :2], axis=0)
        if np.hypot(*rel) > 0.1:
            axis = np.arctan2(rel[1], rel[0])
        elif np.hypot(*mean_w) > 0.1:
            axis = np.arctan2(mean_w[1], mean_w[0])
        else:
            axis = float(np.median(yaw))
        c, s = np.cos(axis), np.sin(axis)
        out[:, 0] += c * uvw[:, 0] - s * uvw[:, 1]
        out[:, 1] += s * uvw[:, 0] + c * uvw[:, 1]
        out[:, 2] += uvw[:, 2]
    return out
