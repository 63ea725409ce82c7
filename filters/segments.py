"""IMU gaps: where an INS filter must stop integrating and start a new segment.

A log can miss seconds of every stream (a 21 s hole in a real ArduCopter log); one
strapdown step across it would integrate a guess.  An IMU that clips (a crash: a real
ArduPlane log reads 27 g and 50 rad/s at impact) holds no measurement either.  The INS
filters cut the IMU stream at every gap and every clipped sample into segments, initialize
each from the measurements after its start (the sensor error states carry over, their
covariance grown by the gap) and never step across one.
"""

import dataclasses

import numpy as np

#: a gap is an IMU interval longer than this many median intervals ...
GAP_INTERVALS = 5.0
#: ... and longer than this (s): a dropped sample or two is only a longer step
GAP_MIN_S = 0.1


#: a segment shorter than this (s) is left out: too short to align in (a few samples
#: between two gaps, or between clipped samples at an impact)
MIN_SEGMENT_S = 0.5


def gap_threshold(t):
    """The interval (s) above which two IMU samples at times ``t`` (n,) are a gap."""
    if len(t) < 2:
        return np.inf
    return max(GAP_INTERVALS * float(np.median(np.diff(t))), GAP_MIN_S)


#: a specific force (m/s^2) or body rate (rad/s) at or beyond the usual full scale of a UAV's
#: IMU (16 g, 2000 deg/s) on any axis: the sensor clipped, the sample is no measurement
ACC_CLIP = 16 * 9.80665
GYR_CLIP = np.radians(2000.0)


def clipped(acc, gyr):
    """(n,) bool: the IMU samples ``acc``, ``gyr`` (n, 3) with an axis at :data:`ACC_CLIP`
    or :data:`GYR_CLIP` or beyond."""
    def top(x):  # the largest |axis| of each row (NaN if any is), by columns: a row-wise
        x = np.abs(x)  # max over 3 costs numpy 3x as much
        return np.maximum(np.maximum(x[:, 0], x[:, 1]), x[:, 2])

    return (top(acc) >= ACC_CLIP) | (top(gyr) >= GYR_CLIP)


def imu_segments(t, acc=None, gyr=None):
    """``[(a, b), ...]``: index ranges ``t[a:b]`` of the IMU times ``t`` (n,) with no gap
    (:func:`gap_threshold`) and no clipped sample (:func:`clipped`, given ``acc``, ``gyr``)
    inside, each at least :data:`MIN_SEGMENT_S` long; the clipped samples belong to no
    segment."""
    t = np.asarray(t, float)
    if len(t) == 0:
        return []
    good = np.ones(len(t), bool) if acc is None else ~clipped(np.asarray(acc),
                                                               np.asarray(gyr))
    cut = np.r_[True, np.diff(t) > gap_threshold(t), True]  # before each sample, and last
    # a segment starts at a good sample after a cut or a clipped one, and ends (exclusive)
    # at the next cut or clipped sample
    starts = np.flatnonzero(good & (cut[:-1] | ~np.r_[False, good[:-1]]))
    ends = np.flatnonzero(np.r_[False, good] & (cut | ~np.r_[good, False]))
    return [(int(a), int(b)) for a, b in zip(starts, ends, strict=True)
            if b - a >= 2 and t[b - 1] - t[a] >= MIN_SEGMENT_S]


def window(streams, t_lo, t_hi):
    """The :class:`~uavfusion.filters.base.Streams` restricted to ``t_lo <= t <= t_hi``."""
    def cut(s):
        if s is None:
            return None
        m = (s["t"] >= t_lo) & (s["t"] <= t_hi)
        if m.all():  # the whole stream (a run without gaps): no copies
            return dict(s)
        return {k: (v[m] if isinstance(v, np.ndarray) and v.shape[:1] == m.shape else v)
                for k, v in s.items()}

    return dataclasses.replace(streams, imu=cut(streams.imu),
                               aiding={k: cut(v) for k, v in streams.aiding.items()})
