"""The attitude-consistency measurement the filter tests share: each seed's time-averaged
attitude NEES (dof 3) and the chi-square band of their mean."""

import numpy as np
from scipy.stats import chi2

from uavfusion.pipeline.fusion import run_fusion


def per_seed_attitude_nees(store, traj_id, seeds, skip_s, kind="ekf"):
    """(n,) each seed's mean attitude NEES after the first ``skip_s`` seconds."""
    out = []
    for s in seeds:
        c = run_fusion(store, traj_id, s, {"type": kind}, write=False).columns
        out.append(np.nanmean(c["nees_att"][c["t"] >= c["t"][0] + skip_s]))
    return np.array(out)


def mean_band(n, dof=3, p=0.95):
    """The two-sided ``p`` band of the mean of ``n`` independent chi2(dof) draws (a seed's
    time-averaged NEES counted as one draw): ``chi2(n dof) / n``."""
    return chi2.ppf([(1 - p) / 2, (1 + p) / 2], n * dof) / n
