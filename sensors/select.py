"""What a filter sees: rate selection and measurement loss on a dense table."""

import numpy as np

from uavfusion.frames import UavfusionError


def select_indices(t, selection, rng, *, name="sensor"):
    """Row indices of a dense stream at times ``t`` (n,) that a filter receives.

    Rate selection takes the dense sample nearest to each ``phase_s + k / rate_hz``; then
    outage windows ``[t0, t1)`` are removed and each remaining sample is lost with
    probability ``dropout`` (draws from ``rng``).
    """
    t = np.asarray(t, float)
    if len(t) == 0:
        return np.arange(0)
    idx = np.arange(len(t))
    if selection.rate_hz is not None:
        dense = 1.0 / float(np.median(np.diff(t))) if len(t) > 1 else np.inf
        if selection.rate_hz > dense * (1 + 1e-9):
            raise UavfusionError(f"`rate_hz` {selection.rate_hz} of [{name}] is above the dense "
                                 f"rate {dense:g} Hz of the data; choose at most {dense:g}")
        targets = selection.phase_s + t[0] + np.arange(
            0, (t[-1] - t[0] - selection.phase_s) * selection.rate_hz + 1e-9) / selection.rate_hz
        j = np.clip(np.searchsorted(t, targets), 1, len(t) - 1)
        j -= (targets - t[j - 1]) < (t[j] - targets)
        idx = np.unique(j)
    keep = np.ones(len(idx), bool)
    for t0, t1 in selection.outages:
        keep &= ~((t[idx] >= t0) & (t[idx] < t1))
    if selection.dropout:
        keep &= rng.random(len(idx)) >= selection.dropout
    return idx[keep]


def select(table, selection, rng, *, name="sensor"):
    """The rows of ``table`` (dict of columns) a filter receives (see :func:`select_indices`)."""
    idx = select_indices(table["t"], selection, rng, name=name)
    return {k: np.asarray(v)[idx] for k, v in table.items()}
