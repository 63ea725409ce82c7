"""What the evaluation and its figures and report share: the protection levels of each
step, and the phrase saying how the filters were scored (used by
:mod:`~uavfusion.pipeline.evaluate` and :mod:`~uavfusion.pipeline.figures`, so that
neither imports the other back)."""

import numpy as np
import polars as pl
from scipy import stats


def protection_levels(lf, ev):
    """``lf`` with ``hpl`` and ``vpl`` (m) for the integrity risk of ``ev``:
    ``HPL = sqrt(-2 ln IR) sigma_major`` with ``sigma_major`` the major semi-axis of the
    N-E position covariance (``pos_n_std``, ``pos_e_std`` (m), ``pos_ne_cov`` (m^2), zero
    when absent), ``VPL = z(IR / 2) pos_d_std``.  The one HPL of the counts and the
    Stanford figure."""
    kh = float(np.sqrt(-2.0 * np.log(ev.integrity_risk)))
    kv = float(stats.norm.isf(ev.integrity_risk / 2))
    names = lf.collect_schema().names()
    a, b = pl.col("pos_n_std") ** 2, pl.col("pos_e_std") ** 2
    c = pl.col("pos_ne_cov") if "pos_ne_cov" in names else pl.lit(0.0)
    major = ((a + b) / 2 + (((a - b) / 2) ** 2 + c**2).sqrt()).sqrt()
    return lf.with_columns((kh * major).alias("hpl"), (kv * pl.col("pos_d_std")).alias("vpl"))




def grid_phrase(grid):
    """How the filters were scored, for a table header: "scored on a 10 Hz grid", "scored at
    each filter's steps" or "scored on a 10 Hz grid, some filters at their steps"."""
    on = [x["scored_at"] == "grid" for x in grid["filters"].values()]
    if on and all(on):
        return f"scored on a {grid['rate_hz']:g} Hz grid"
    if not any(on):
        return "scored at each filter's steps"
    return f"scored on a {grid['rate_hz']:g} Hz grid, some filters at their steps"
