"""Our resamplers are filterpy.monte_carlo's algorithms with the draws from a Generator."""

import numpy as np
import pytest
from filterpy import monte_carlo
from filterpy.monte_carlo import resampling

from uavfusion.filters import resample


@pytest.mark.parametrize("name", ["systematic", "stratified", "multinomial"])
def test_same_indices_as_filterpy_for_the_same_draws(name, monkeypatch):
    w = np.random.default_rng(1).random(500) ** 4
    w /= w.sum()
    draws = np.random.default_rng(7)
    ours = getattr(resample, name)(w, np.random.default_rng(7))
    # filterpy draws from numpy's global RNG: feed it the same uniform numbers
    monkeypatch.setattr(resampling, "random", lambda size=None: draws.random(size))
    ref = getattr(monte_carlo, f"{name}_resample")(w)
    np.testing.assert_array_equal(ours, ref)


def test_residual_keeps_the_integer_copies():
    # (filterpy's residual_resample subtracts the copy counts from the unscaled weights;
    # ours takes the residual of N w, as the algorithm is defined)
    w = np.array([0.55, 0.3, 0.1, 0.05])
    idx = resample.residual(w, np.random.default_rng(0))
    counts = np.bincount(idx, minlength=4)
    assert len(idx) == 4 and counts[0] >= 2 and counts[1] >= 1


def test_systematic_gives_each_particle_floor_or_ceil_of_n_w_copies():
    w = np.random.default_rng(3).random(1000) ** 3
    w /= w.sum()
    counts = np.bincount(resample.systematic(w, np.random.default_rng(0)), minlength=1000)
    assert counts.sum() == 1000
    assert np.all(counts >= np.floor(1000 * w) - 1e-9)
    assert np.all(counts <= np.ceil(1000 * w) + 1e-9)
