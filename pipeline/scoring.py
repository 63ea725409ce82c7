"""What the evaluation and its figures and report share: the protection levels of each
step, and the phrase saying how the filters were scored (used by
:mod:`~uavfusion.pipeline.evaluate` and :mod:`~uavfusion.pipeline.figures`, so that
neither imports the other back)."""

import numpy as np
import polars as pl


def rms(expr):
    """Root mean square of a polars expression."""
    return (expr**2).mean().sqrt()


def rmse_metrics(c, e_h):
    """The RMSE metrics of a run, the one definition the evaluation (per run, over its
    scored rows) and ``uavfusion fuse`` (one run, every step) share: ``c(name)`` gives the
    error columns ``e_n, e_e, e_d`` (m), ``ev_n, ev_e, ev_d`` (m/s), ``e_roll, e_pitch,
    e_yaw`` (rad) as polars expressions, ``e_h`` the horizontal error.  Position N, E, D,
    horizontal, vertical, 3D (m), velocity 3D (m/s), roll, pitch, yaw (deg)."""
    return [
        rms(c("e_n")).alias("rmse_pos_n"), rms(c("e_e")).alias("rmse_pos_e"),
        rms(c("e_d")).alias("rmse_pos_d"), rms(e_h).alias("rmse_pos_h"),
        rms(c("e_d")).alias("rmse_pos_v"),
        (e_h**2 + c("e_d") ** 2).mean().sqrt().alias("rmse_pos_3d"),
        (c("ev_n") ** 2 + c("ev_e") ** 2 + c("ev_d") ** 2).mean().sqrt().alias("rmse_vel_3d"),
        (rms(c("e_roll")) * 180 / np.pi).alias("rmse_roll_deg"),
        (rms(c("e_pitch")) * 180 / np.pi).alias("rmse_pitch_deg"),
        (rms(c("e_yaw")) * 180 / np.pi).alias("rmse_yaw_deg"),
    ]


def protection_levels(lf, ev):
    """``lf`` with ``hpl`` and ``vpl`` (m) for the integrity risk of ``ev``:
    ``HPL = sqrt(-2 ln IR) sigma_major`` with ``sigma_major`` the major semi-axis of the
    N-E position covariance (``pos_n_std``, ``pos_e_std`` (m), ``pos_ne_cov`` (m^2), zero
    when absent), ``VPL = z(IR / 2) pos_d_std``.  The one HPL of the counts and the
    Stanford figure."""
    from scipy import stats  # not at import: a fusion worker's run metrics need no scipy.stats

    kh = float(np.sqrt(-2.0 * np.log(ev.integrity_risk)))
    kv = float(stats.norm.isf(ev.integrity_risk / 2))
    names = lf.collect_schema().names()
    a, b = pl.col("pos_n_std") ** 2, pl.col("pos_e_std") ** 2
    c = pl.col("pos_ne_cov") if "pos_ne_cov" in names else pl.lit(0.0)
    major = ((a + b) / 2 + (((a - b) / 2) ** 2 + c**2).sqrt()).sqrt()
    return lf.with_columns((kh * major).alias("hpl"), (kv * pl.col("pos_d_std")).alias("vpl"))


#: the missed-detection probability the fault-aware protection levels are built for
P_MD = 1e-3


def detectable_noncentrality(gate_prob, dof, p_md=P_MD):
    """The non-centrality ``lambda`` of the NIS at which a chi-square gate of ``gate_prob``
    (``dof`` degrees of freedom) misses a bias with probability ``p_md``:
    ``ncx2.cdf(chi2.ppf(gate_prob, dof), dof, lambda) = p_md``; inf for a gate that is off
    (``gate_prob >= 1``: no fault is ever detected)."""
    from scipy import stats
    from scipy.optimize import brentq

    if gate_prob >= 1.0:
        return float("inf")
    thr = stats.chi2.ppf(gate_prob, dof)
    return float(brentq(lambda lam: stats.ncx2.cdf(thr, dof, lam) - p_md, 1e-9, 1e4))


def fault_protection_levels(lf, lam, r_h, r_v):
    """``lf`` (after :func:`protection_levels`) with ``hpl_fd`` and ``vpl_fd`` (m): the
    fault-free levels plus the largest GPS position bias the gate misses with probability
    :data:`P_MD`, ``sqrt(lambda S)``, taken in full (an undetected bias that stays is
    followed by the filter until the estimate carries all of it: slope 1).

    ``S`` is the innovation variance of a fix along the worst axis: the estimate's
    (``sigma_major^2``, ``pos_d_std^2``) plus the fix's own (``r_h^2``, ``r_v^2``, the
    GPS's accuracy per axis, m^2).  The position block of the 6-dof test is used alone,
    which is conservative: a position bias's NIS non-centrality with the full innovation
    covariance is at least its value with the position block.  ``lam``, ``r_h``, ``r_v``:
    floats or polars expressions per row (:func:`detectable_noncentrality` and the fix
    accuracy of the run's filter).
    A slow ramp the filter follows keeps its innovations small: these levels do not bound
    it (the evaluation's MI/HMI against them show where)."""
    lam = lam if isinstance(lam, pl.Expr) else pl.lit(float(lam))
    names = lf.collect_schema().names()
    a, b = pl.col("pos_n_std") ** 2, pl.col("pos_e_std") ** 2
    c = pl.col("pos_ne_cov") if "pos_ne_cov" in names else pl.lit(0.0)
    major2 = (a + b) / 2 + (((a - b) / 2) ** 2 + c**2).sqrt()
    return lf.with_columns(
        (pl.col("hpl") + (lam * (major2 + r_h**2)).sqrt()).alias("hpl_fd"),
        (pl.col("vpl") + (lam * (pl.col("pos_d_std") ** 2 + r_v**2)).sqrt()).alias("vpl_fd"))


def stanford_regions(e, pl_, al):
    """Counts of the Stanford diagram's regions for errors ``e`` and protection levels
    ``pl_`` (arrays, m) against the alert limit ``al``: ``nominal`` (e <= PL <= AL),
    ``MI`` (PL < e <= AL, PL <= AL), ``HMI`` (PL <= AL < e), ``unavailable`` (PL > AL,
    e <= PL) and ``unavailable, MI`` (PL > AL, e > PL)."""
    e, p = np.asarray(e, float), np.asarray(pl_, float)
    ok = np.isfinite(e) & ~np.isnan(p)
    e, p = e[ok], p[ok]
    avail = p <= al
    return {"nominal": int(np.sum(avail & (e <= p))),
            "MI": int(np.sum(avail & (e > p) & (e <= al))),
            "HMI": int(np.sum(avail & (e > al))),
            "unavailable": int(np.sum(~avail & (e <= p))),
            "unavailable, MI": int(np.sum(~avail & (e > p)))}


def grid_phrase(grid):
    """How the filters were scored, for a table header: "scored on a 10 Hz grid", "scored at
    each filter's steps" or "scored on a 10 Hz grid, some filters at their steps"."""
    on = [x["scored_at"] == "grid" for x in grid["filters"].values()]
    if on and all(on):
        return f"scored on a {grid['rate_hz']:g} Hz grid"
    if not any(on):
        return "scored at each filter's steps"
    return f"scored on a {grid['rate_hz']:g} Hz grid, some filters at their steps"
