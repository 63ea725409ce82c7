import numpy as np
import pytest
from helpers import rng

from uavfusion.frames import UavfusionError
from uavfusion.sensors.config import Selection
from uavfusion.sensors.select import select, select_indices


def test_rate_selection_gives_the_asked_rate():
    t = np.arange(0, 60 * 200 + 1) / 200.0
    for rate in (5, 10, 100, 7):
        idx = select_indices(t, Selection(rate_hz=rate), rng())
        target = np.arange(len(idx)) / rate
        # each fix is the dense sample nearest its slot, so the mean rate is exact
        assert np.abs(t[idx] - target).max() <= 0.5 / 200 + 1e-12
        assert len(idx) == pytest.approx(60 * rate + 1, abs=1)
        if 200 % rate == 0:
            np.testing.assert_allclose(np.diff(t[idx]), 1 / rate, atol=1e-12)
    idx = select_indices(t, Selection(rate_hz=5, phase_s=0.1), rng())
    assert t[idx[0]] == pytest.approx(0.1)


def test_outages_have_no_samples_and_dropout_loses_the_asked_fraction():
    t = np.arange(0, 600 * 10 + 1) / 10.0
    table = {"t": t, "x": t * 2}
    out = select(table, Selection(outages=((100, 130), (300, 301))), rng())
    assert not np.any((out["t"] >= 100) & (out["t"] < 130))
    assert not np.any((out["t"] >= 300) & (out["t"] < 301))
    assert np.any(out["t"] == 130.0) and len(out["t"]) == len(t) - 300 - 10
    np.testing.assert_array_equal(out["x"], out["t"] * 2)
    kept = select(table, Selection(dropout=0.2), rng(1))
    assert len(kept["t"]) / len(t) == pytest.approx(0.8, abs=0.02)
    again = select(table, Selection(dropout=0.2), rng(1))
    np.testing.assert_array_equal(kept["t"], again["t"])


def test_rate_above_the_dense_rate_is_refused():
    t = np.arange(100) / 10.0
    with pytest.raises(UavfusionError, match="above the dense rate"):
        select_indices(t, Selection(rate_hz=20), rng(), name="gps")


def test_box_means_by_slices_equal_reduceat_bit_for_bit():
    """Intervals of one or two samples (the dense rate, half of it) take slices, not
    reduceat: the same sums; other counts take reduceat."""
    from uavfusion.sensors.select import _box_means

    rng = np.random.default_rng(2)
    for first, rest in ((1, 1), (1, 2), (2, 2), (1, 3), (2, 5)):
        counts = np.full(500, rest)
        counts[0] = first
        starts = 3 + np.concatenate([[0], np.cumsum(counts)[:-1]])
        idx = starts + counts - 1
        v = rng.normal(size=idx[-1] + 4) * 10.0 ** rng.uniform(-3, 3, idx[-1] + 4)
        want = np.add.reduceat(v[starts[0]:idx[-1] + 1], starts - starts[0]) / counts
        np.testing.assert_array_equal(_box_means(v, starts, counts, idx), want)
