"""The GPS lock-out rule, written once for every filter (the EKF's compiled loop calls it
too).

A filter whose estimate has drifted far outside its own covariance rejects every GPS fix by
its chi-square gate and never comes back.  The rule: a rejected fix resets the filter to the
fix once fixes have been rejected without a break for more than ``reset_s`` (s), counted
from the first rejected fix after the last accepted one.  A break is an accepted fix, or a
gap between rejected fixes longer than ``reset_s`` (an outage): so the first fix after an
outage, however long, is only gated, and a reset needs ``reset_s`` of fixes that all
disagree with the filter.  ``reset_s = 0``: never reset.

The state is a float array (3,) (:func:`new_state`): the time of the first rejection of the
current run (NaN: none), the number of resets, the time of the last rejection.
"""

import numpy as np

from uavfusion.frames.jit import njit

FIRST, RESETS, LAST = 0, 1, 2  #: the fields of the lock-out state


def new_state():
    """A lock-out state with no rejection and no reset."""
    return np.array([np.nan, 0.0, np.nan])


@njit(cache=True)
def accepted(state):
    """Note an accepted fix: the run of rejections ends."""
    state[FIRST] = np.nan


@njit(cache=True)
def rejected(state, t, reset_s):
    """Note a fix rejected at ``t`` (s); True when the filter should reset to it."""
    if np.isnan(state[FIRST]) or not t - state[LAST] <= reset_s:
        state[FIRST] = t  # a new run of rejections (the first, or after an outage)
        state[LAST] = t
        return False
    state[LAST] = t
    if reset_s > 0.0 and t - state[FIRST] > reset_s:
        state[FIRST] = np.nan
        state[RESETS] += 1.0
        return True
    return False

