"""Resampling with an explicit Generator.

filterpy's ``monte_carlo`` resamplers draw from numpy's global RNG, which this project never
uses.  These are the same algorithms, line for line, with the uniform draws taken from the
run's own Generator; tests/filters/test_resample.py checks them against filterpy's with the
same draws.
"""

import numpy as np


def systematic(weights, rng):
    n = len(weights)
    positions = (rng.random() + np.arange(n)) / n
    return _search(weights, positions)


def stratified(weights, rng):
    n = len(weights)
    positions = (rng.random(n) + np.arange(n)) / n
    return _search(weights, positions)


def multinomial(weights, rng):
    cs = np.cumsum(weights)
    cs[-1] = 1.0
    return np.searchsorted(cs, rng.random(len(weights)))


def residual(weights, rng):
    n = len(weights)
    counts = np.floor(n * np.asarray(weights)).astype(int)
    idx = np.repeat(np.arange(n), counts)
    rest = n * np.asarray(weights) - counts
    k = n - len(idx)
    if k:
        rest /= rest.sum()
        cs = np.cumsum(rest)
        cs[-1] = 1.0
        idx = np.concatenate([idx, np.searchsorted(cs, rng.random(k))])
    return idx


def _search(weights, positions):
    cs = np.cumsum(weights)
    cs[-1] = 1.0
    return np.minimum(np.searchsorted(cs, positions, side="right"), len(weights) - 1)


METHODS = {"systematic": systematic, "stratified": stratified, "multinomial": multinomial,
           "residual": residual}
