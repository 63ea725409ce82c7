"""Overlapping Allan deviation, for checking noise models against their parameters."""

import numpy as np


def allan_deviation(x, dt, taus):
    """Overlapping Allan deviation of a rate signal ``x`` (n,) sampled every ``dt``.

    Parameters
    ----------
    x : ndarray (n,)
        Rate samples (e.g. gyro error in rad/s).
    dt : float
        Sample interval (s).
    taus : array_like
        Averaging times (s); each is rounded to a whole number of samples.

    Returns
    -------
    taus, adev : ndarray
        The averaging times used and the Allan deviation at each (unit of ``x``).
    """
    theta = np.concatenate([[0.0], np.cumsum(x) * dt])
    n = len(x)
    ms = np.unique(np.maximum(1, np.round(np.asarray(taus) / dt).astype(int)))
    ms = ms[ms < n // 2]
    out = []
    for m in ms:
        d = theta[2 * m:] - 2 * theta[m:-m] + theta[:-2 * m]
        out.append(np.sqrt(np.mean(d**2) / (2 * (m * dt) ** 2)))
    return ms * dt, np.array(out)
