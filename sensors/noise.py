"""Composable error pieces.  All take the sample interval ``dt`` (s) and a Generator.

Shapes: ``n`` samples of ``m`` axes give ``(n, m)`` arrays.

Densities follow the Allan (IEEE Std 952) convention: a white noise of density ``N``
(unit/sqrt(Hz)) is the continuous white noise whose two-sided PSD is ``N^2``, so its mean
over ``dt`` has the standard deviation ``N / sqrt(dt)`` and its Allan deviation is
``N / sqrt(tau)`` (``N`` at tau = 1 s).  A one-sided PSD of the same noise is ``2 N^2``:
a datasheet's one-sided density ``N1`` is ``N = N1 / sqrt(2)`` here (the IMU's
``noise_density_convention = "one_sided"`` converts it).  The same holds for the
random-walk density ``K``: the walk gains ``K^2 dt`` of variance in ``dt``.
"""

import numpy as np


def white(rng, n, m, density, dt):
    """White noise of density ``density`` (unit/sqrt(Hz), Allan convention: the root of the
    two-sided PSD) sampled as means over ``dt``: sigma = density / sqrt(dt)."""
    if density == 0:
        return np.zeros((n, m))
    return rng.standard_normal((n, m)) * (density / np.sqrt(dt))


def white_sigma(rng, n, m, sigma):
    """White noise with per-sample standard deviation ``sigma``."""
    if sigma == 0:
        return np.zeros((n, m))
    return rng.standard_normal((n, m)) * sigma


def gauss_markov(rng, n, m, sigma, tau, dt, *, stationary=True):
    """First-order Gauss-Markov process of stationary std ``sigma`` and correlation ``tau``.

    Discretized exactly, so its statistics do not depend on the sample rate:
    ``x[k+1] = a x[k] + sigma sqrt(1 - a^2) w[k]``, ``a = exp(-dt / tau)``,
    ``x[0] ~ N(0, sigma^2)`` (stationary) or ``x[0] = 0`` (``stationary=False``: the
    process then grows towards ``sigma`` over a few ``tau``, as Gazebo's IMU bias does).
    Runs through :func:`scipy.signal.lfilter` (no Python loop).
    """
    if sigma == 0:
        return np.zeros((n, m))
    from scipy.signal import lfilter  # here: importing scipy.signal takes 0.65 s, and the
    # fusion workers, which import the sensor configs but generate nothing, do not need it

    a = np.exp(-dt / tau)
    w = rng.standard_normal((n, m)) * (sigma * np.sqrt(1.0 - a * a))
    w[0] = rng.standard_normal(m) * sigma  # stationary start (drawn either way: same draws)
    if not stationary:
        w[0] = 0.0
    return lfilter([1.0], [1.0, -a], w, axis=0)


def random_walk(rng, n, m, density, dt):
    """Random walk driven by white noise of density ``density`` (unit/s/sqrt(Hz)), from 0."""
    if density == 0:
        return np.zeros((n, m))
    steps = rng.standard_normal((n, m)) * (density * np.sqrt(dt))
    steps[0] = 0.0
    return np.cumsum(steps, axis=0)


def turn_on(rng, m, sigma):
    """A constant drawn once per run (per seed): turn-on bias, hard iron, ..."""
    return rng.standard_normal(m) * sigma if sigma else np.zeros(m)


def scale_misalignment(rng, scale_sigma, misalignment_sigma):
    """``I + S + M``: random scale factors on the diagonal, small-angle misalignment off it."""
    M = np.eye(3)
    if scale_sigma:
        M += np.diag(rng.standard_normal(3) * scale_sigma)
    if misalignment_sigma:
        off = rng.standard_normal(6) * misalignment_sigma
        M[[0, 0, 1, 1, 2, 2], [1, 2, 0, 2, 0, 1]] += off
    return M


def quantize(x, step):
    """Round to the nearest multiple of ``step`` (no-op for step 0)."""
    return np.round(x / step) * step if step else x


def saturate(x, limit):
    """Clip to ``[-limit, limit]`` (no-op for an infinite or zero limit)."""
    return np.clip(x, -limit, limit) if limit and np.isfinite(limit) else x


def delayed(t, values, latency):
    """``values`` (n, ...) seen ``latency`` seconds late: the value at ``t - latency``.

    Linear interpolation between samples; the first value is held before the start.
    """
    if not latency:
        return values
    values = np.asarray(values, float)
    flat = values.reshape(len(t), -1)
    out = np.column_stack([np.interp(t - latency, t, flat[:, j]) for j in range(flat.shape[1])])
    return out.reshape(values.shape)
