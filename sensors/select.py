"""What a filter sees: rate selection and measurement loss on a dense table.

GPS, baro and magnetometer streams keep single dense samples (a fix or a reading is an
instantaneous sample).  The IMU is decimated by integration (:func:`select_imu`): each
sample a filter reads is the mean of the dense samples over its interval, as an autopilot's
delta-angle / delta-velocity divided by the interval feeds its EKF.
"""

import numpy as np

from uavfusion.frames import UavfusionError

#: the column of an IMU selection holding each sample's averaging interval (s): the sample is
#: the mean rate / specific force over ``(t - interval_s, t]`` (the marker that a stream is
#: made of interval means, and the length the filter's per-sample noise follows from)
INTERVAL = "interval_s"


def _rate_indices(t, selection, name):
    """Indices of the dense samples nearest each ``phase_s + k / rate_hz`` (all without a
    rate), before any loss."""
    idx = np.arange(len(t))
    if selection.rate_hz is None or len(t) == 0:
        return idx
    dense = 1.0 / float(np.median(np.diff(t))) if len(t) > 1 else np.inf
    if selection.rate_hz > dense * (1 + 1e-9):
        raise UavfusionError(f"`rate_hz` {selection.rate_hz} of [{name}] is above the dense "
                             f"rate {dense:g} Hz of the data; choose at most {dense:g}")
    if len(t) == 1:
        return idx
    targets = selection.phase_s + t[0] + np.arange(
        0, (t[-1] - t[0] - selection.phase_s) * selection.rate_hz + 1e-9) / selection.rate_hz
    j = np.clip(np.searchsorted(t, targets), 1, len(t) - 1)
    j -= (targets - t[j - 1]) < (t[j] - targets)
    return j[np.r_[True, j[1:] != j[:-1]]]  # j is sorted: its distinct values, as np.unique


def _loss(t, idx, selection, rng):
    """Mask over ``idx``: outside every outage ``[t0, t1)`` and not lost to ``dropout``."""
    keep = np.ones(len(idx), bool)
    for t0, t1 in selection.outages:
        keep &= ~((t[idx] >= t0) & (t[idx] < t1))
    if selection.dropout:
        keep &= rng.random(len(idx)) >= selection.dropout
    return keep


def select_indices(t, selection, rng, *, name="sensor"):
    """Row indices of a dense stream at times ``t`` (n,) that a filter receives.

    Rate selection takes the dense sample nearest to each ``phase_s + k / rate_hz``; then
    outage windows ``[t0, t1)`` are removed and each remaining sample is lost with
    probability ``dropout`` (draws from ``rng``).
    """
    t = np.asarray(t, float)
    if len(t) == 0:
        return np.arange(0)
    idx = _rate_indices(t, selection, name)
    return idx[_loss(t, idx, selection, rng)]


def select_imu(table, selection, rng, *, name="imu"):
    """The IMU samples a filter receives, decimated by integration.

    The stamps are those of :func:`select_indices` (the dense sample nearest each
    ``phase_s + k / rate_hz``).  Every other column of the selected sample ``k`` is the box
    mean of the dense samples in ``(t_{k-1}, t_k]``, stamped at the interval's end ``t_k``:
    the dense samples are taken as the means over their own dense intervals, so this is the
    exact mean over ``(t_{k-1}, t_k]`` (means of tiling intervals compose; a trapezoid rule
    would not, and would correlate neighbouring samples through their shared end points).
    White noise of density ``N`` then has the per-sample sigma ``N / sqrt(t_k - t_{k-1})``
    whatever the dense rate.  The first sample averages the dense samples in the nominal
    interval before it that the data has (only itself when it is the first dense sample).
    The true-bias columns are averaged alike: the bias the sample carries.  Outages and
    dropout act on the decimated samples, by their stamps, as for the other sensors.

    Parameters
    ----------
    table : dict of ndarray (n,)
        A dense IMU table (``t`` and any columns, e.g. ``acc_x..z``, ``gyr_x..z``).
    selection : uavfusion.sensors.config.Selection
    rng : numpy.random.Generator
        For ``dropout``.

    Returns
    -------
    dict of ndarray (k,)
        The same columns, plus :data:`INTERVAL` (s), the length of each sample's interval.
    """
    t = np.asarray(table["t"], float)
    if len(t) == 0:
        return {**{k: np.asarray(v)[:0] for k, v in table.items()}, INTERVAL: t[:0]}
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    idx = _rate_indices(t, selection, name)
    # interval k covers the dense rows (idx[k-1], idx[k]]; the first one the nominal length
    first = idx[0] - (idx[1] - idx[0] if len(idx) > 1 else 1) + 1
    starts = np.concatenate([[max(first, 0)], idx[:-1] + 1])
    counts = idx - starts + 1
    out = {}
    for k, v in table.items():
        if k == "t":
            continue
        out[k] = _box_means(np.asarray(v, float), starts, counts, idx)
    out["t"] = t[idx]
    # each dense sample stands for its own interval (the first: the median step)
    out[INTERVAL] = t[idx] - np.concatenate([[t[starts[0]] - dt], t[starts[1:] - 1]])
    keep = _loss(t, idx, selection, rng)
    names = ("t", *[c for c in table if c != "t"], INTERVAL)
    if keep.all():
        return {k: out[k] for k in names}
    return {k: out[k][keep] for k in names}


def _box_means(v, starts, counts, idx):
    """The means of ``v`` over the rows ``starts[k] .. idx[k]`` (``counts[k]`` of them):
    ``np.add.reduceat``'s sums, by slices where every interval but the first holds one or
    two samples (the dense rate, or twice the selected one: the sums are the same
    additions, bit for bit; reduceat costs 4x as much)."""
    if np.all(counts == 1):  # each mean is the sample itself
        return v[idx]
    if len(counts) > 1 and counts[0] <= 2 and np.all(counts[1:] == 2):
        s = np.empty(len(counts))
        s[1:] = v[starts[1]:idx[-1] + 1:2] + v[starts[1] + 1:idx[-1] + 1:2]
        s[0] = v[starts[0]] if counts[0] == 1 else v[starts[0]] + v[starts[0] + 1]
        return s / counts
    return np.add.reduceat(v[starts[0]:idx[-1] + 1], starts - starts[0]) / counts


def select(table, selection, rng, *, name="sensor"):
    """The rows of ``table`` (dict of columns) a filter receives: the IMU (``name`` "imu")
    decimated by integration (:func:`select_imu`, with the :data:`INTERVAL` column), any
    other sensor by sample selection (:func:`select_indices`)."""
    if name == "imu":
        return select_imu(table, selection, rng, name=name)
    idx = select_indices(table["t"], selection, rng, name=name)
    return {k: np.asarray(v)[idx] for k, v in table.items()}
