"""IMU gaps: where an INS filter must stop integrating and start a new segment.

A log can miss seconds of every stream (a 21 s hole in a real ArduCopter log); one
strapdown step across it would integrate a guess.  The INS filters cut the IMU stream at
every gap into segments, initialize each from the measurements after its start (the sensor
error states carry over, their covariance grown by the gap) and never step across one.
"""

import dataclasses

import numpy as np

#: a gap is an IMU interval longer than this many median intervals ...
GAP_INTERVALS = 5.0
#: ... and longer than this (s): a dropped sample or two is only a longer step
GAP_MIN_S = 0.1


def gap_threshold(t):
    """The interval (s) above which two IMU samples at times ``t`` (n,) are a gap."""
    if len(t) < 2:
        return np.inf
    return max(GAP_INTERVALS * float(np.median(np.diff(t))), GAP_MIN_S)


def imu_segments(t):
    """``[(a, b), ...]``: index ranges ``t[a:b]`` of the IMU times ``t`` (n,) with no gap
    inside (:func:`gap_threshold`)."""
    t = np.asarray(t, float)
    if len(t) == 0:
        return []
    cut = np.flatnonzero(np.diff(t) > gap_threshold(t)) + 1
    edges = [0, *cut.tolist(), len(t)]
    return list(zip(edges[:-1], edges[1:], strict=True))


def window(streams, t_lo, t_hi):
    """The :class:`~uavfusion.filters.base.Streams` restricted to ``t_lo <= t <= t_hi``."""
    def cut(s):
        if s is None:
            return None
        m = (s["t"] >= t_lo) & (s["t"] <= t_hi)
        return {k: (v[m] if isinstance(v, np.ndarray) and v.shape[:1] == m.shape else v)
                for k, v in s.items()}

    return dataclasses.replace(streams, imu=cut(streams.imu), gps=cut(streams.gps),
                               baro=cut(streams.baro), mag=cut(streams.mag))
