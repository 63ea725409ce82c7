"""Evaluation of an experiment with polars over the store (lazy scans of the estimates).

Scoring grid.  The KF and PF write a row at each aiding epoch (GPS, baro), the EKF and UKF at
every IMU step; comparing their errors row by row would compare different instants.  Every
filter is scored at the times ``k / score_rate_hz`` (``[evaluation]``, default 10 Hz): the
row nearest each grid time, if within 1 ms (:data:`GRID_TOLERANCE_S`), is *scored*.  A filter
with no row at the grid times is scored at its own steps, and the summary says so.  On an
imported log the grid is used only when every filter has rows at >= 90 % of the grid times
in its span; otherwise every filter is scored at its own steps (the log's timestamps).  NIS
statistics use every update (they exist at update epochs only); resets count every step.

Per run (filter x seed), over the scored samples after ``skip_s``: RMSE of position (N, E, D,
horizontal, vertical, 3D), velocity (3D) and attitude (roll, pitch, yaw), mean NEES and NIS
(NaN, the value between updates, is left out of every NEES and NIS mean; a NaN error, a
diverged run, is not), integrity against the alert limits, and GPS resets when the
estimates carry ``gps_reset``.  Across runs: ``rmse_*`` in the summary is the mean over runs
of each run's RMSE; ``rmse_*_pooled`` is ``sqrt(mean over runs of the run's MSE)``.  Paired
t-tests between every pair of filters on their common seeds (Welch's test when no seed is
common), with Holm-Bonferroni adjusted p-values (``p_holm``) over all the t-tests of the
evaluation, and the integrity summary (MI and HMI as counts and as rates per scored epoch).

Consistency (Bar-Shalom, Li & Kirubarajan, *Estimation with Applications to Tracking and
Navigation*, 5.4), for the NEES (``nees_dof`` from the run) and each sensor's NIS:

- **per epoch**: at every epoch (scored grid time for the NEES, update time for a NIS) the
  average over the ``n`` runs that have a value there (runs aligned on the time rounded to
  1 ms; epochs with fewer than half the runs are left out) is tested against its two-sided
  95 % band ``chi2(n dof) / n``.  ``*_epoch_fraction`` is the fraction of tested epochs
  inside (0.95 expected for a consistent filter), ``*_epochs_above`` / ``*_epochs_below``
  the fractions above and below it.
- **over runs**: a 95 % t-interval ``*_mean_ci95`` on the mean of the N per-run time-averaged
  values (the runs are independent; the epochs of one run are not, so the per-run average
  is one sample).  None for a single run.

Verdict (``nees_verdict``, ``nis_<sensor>_verdict``): *overconfident* when the t-interval
lies above ``dof`` (errors larger than the covariance says), *underconfident* when below;
otherwise *consistent* when the fraction of epochs inside their band reaches what a
consistent filter reaches with 99 % probability: 95 % expected, less a binomial margin over
the *effective* number of epochs (neighbouring epochs share their errors: ``n`` over the
in-band indicator's integrated autocorrelation time; a short flight with slow errors has
few), at most :data:`EPOCH_FRACTION_MIN` (90 %); else the side that holds at least
:data:`ONE_SIDED` (3/4) of the epochs out of the band names it (*overconfident* above,
*underconfident* below; with a single run, the side with more), and epochs out on both
sides are *inconsistent over time*.  ``nees_consistent`` / ``nis_<sensor>_consistent`` is
the verdict being *consistent*.  ``anees``, ``nees_low``, ``nees_high`` (the mean over every
run and epoch, and the band ``chi2(N dof) / N``) are kept for continuity; they are not the
verdict.

Integrity: protection levels from each step's covariance for the integrity risk ``IR``:
``HPL = sqrt(-2 ln IR) sigma_major`` (the radial tail of a 2-D Gaussian is at most
``exp(-k^2 / 2)``; ``sigma_major`` the major semi-axis of the N-E covariance, from
``pos_n_std``, ``pos_e_std``, ``pos_ne_cov``) and ``VPL = z(IR / 2) sigma_down``, both made by
:func:`protection_levels` for the counts and the Stanford figure alike.  A step is
*available* when the PL is within the alert limit AL; *misleading information* (MI) when
error > PL <= AL >= error, and *hazardously misleading* (HMI) when error > AL >= PL (the
regions of a Stanford diagram).  ``over_hpl`` / ``over_vpl`` count the epochs whose error
exceeds the level whatever the alert limit (to compare with IR), and every count has its rate
per scored epoch with a 95 % Clopper-Pearson interval (``*_rate_ci95``; the epochs of a run
are correlated, so the interval is narrower than the runs warrant).  Against faults
(:func:`fault_levels`, simulated GPS only): ``hpl_fd``/``vpl_fd`` add to the levels the GPS
bias each filter's gate misses with probability ``P_MD`` (infinite for a filter without a
gate), with the same counts suffixed ``_fd``.  ``detection`` (:func:`detection_summary`):
the gate as a fault detector, its false alarms and each injected fault's time to detect,
and the runs' events in ``events.parquet``.

``summary.json`` (and ``uavfusion evaluate --json``, strict JSON: NaN is written as null)
holds ``experiment``, ``trajectory``, ``versus`` ("vs truth", "vs simulator truth" for a SITL
log, "vs onboard estimator"), ``seeds``, ``seed_root``, ``filters`` (per filter the means over
runs of every ``rmse_*``, ``mean_*`` and ``availability_*`` metric, ``rmse_*_pooled``, the
``mi_*``/``hmi_*`` counts and ``*_rate`` rates, ``samples``, and ``resets`` when the
estimates have them), ``consistency`` (above), ``ttests`` (``a``, ``b``, ``metric``, ``test``,
``n``, ``mean_diff``, ``ci95_low``, ``ci95_high``, ``t``, ``p_value``, ``p_holm``),
``evaluation`` (the settings and the ``score_grid``), ``metrics_parquet``, ``onboard`` (a SITL
log's onboard estimate against the same truth: its ``rmse_*``, or null), ``figures`` and
``report``.
"""

import itertools

import numpy as np
import polars as pl
from scipy import stats

from uavfusion.datasets.store import (
    fixed_point_exprs,
    fixed_point_steps,
    parquet_metadata,
    read_metadata,
    write_atomic,
)
from uavfusion.filters.base import AIDING_DOF
from uavfusion.frames import UavfusionError
from uavfusion.frames.attitude import wrap_pi
from uavfusion.pipeline.detection import clopper_pearson
from uavfusion.pipeline.scoring import (
    detectable_noncentrality,
    fault_protection_levels,
    grid_phrase,
    protection_levels,
    rms,
    rmse_metrics,
)

DOFS = AIDING_DOF


def _key(col="t"):
    return (pl.col(col) * 1e6).round().cast(pl.Int64).alias("tk")


def _truth_frame(store, traj_id):
    path = store.scoring_path(traj_id)
    if path is None:
        raise UavfusionError(f"{traj_id} has no truth and no reference to score against "
                             f"in {store.root}")
    cols = ["t", "pos_n", "pos_e", "pos_d", "vel_n", "vel_e", "vel_d", "roll", "pitch", "yaw"]
    have = pl.read_parquet_schema(path)
    # read once and joined from memory by every run (a scan per run decoded it 100 times)
    return (pl.read_parquet(path, columns=[c for c in cols if c in have])
            .with_columns(_key()).rename({c: f"true_{c}" for c in cols[1:] if c in have})
            .drop("t").lazy())


#: the stored errors (pipeline.fusion.ERROR_COLUMNS) under the evaluation's short names
_STORED = {"err_pos_n": "e_n", "err_pos_e": "e_e", "err_pos_d": "e_d", "err_vel_n": "ev_n",
           "err_vel_e": "ev_e", "err_vel_d": "ev_d", "err_roll": "e_roll",
           "err_pitch": "e_pitch", "err_yaw": "e_yaw"}


def scan_runs(store, traj_id, filter_ids, seeds, skip_s):
    """Lazy frames of every run's estimates with their errors: one frame per run file (a
    file is scanned in its row order, so per-run sums do not depend on the parallelism).

    The fusion stores each step's errors against the truth (or an imported log's
    reference) beside the estimate, so no join is needed; estimates written before that
    are joined to the truth here."""
    simulated = not store.is_log(traj_id)  # its truth samples the steps
    truth = None
    parts = []
    for name, fid in filter_ids:
        for s in seeds:
            f = store.estimates_path(traj_id, s, fid)
            if not f.is_file():
                continue
            steps = fixed_point_steps(parquet_metadata(f).metadata)
            lf = (pl.scan_parquet(str(f))
                  .with_columns(*fixed_point_exprs(steps))  # format 3: counts of a step
                  .with_columns(pl.lit(name).alias("filter_name"), pl.lit(fid).alias("filter_id"),
                                pl.lit(s, dtype=pl.Int64).alias("seed"))
                  .filter(pl.col("t") >= skip_s)
                  # float32 on disk (pipeline.fusion._float32), sums in float64
                  .with_columns(pl.col(pl.Float32).cast(pl.Float64)))
            if "err_pos_n" in lf.collect_schema().names():
                lf = lf.rename(_STORED)
                if not simulated:  # steps too far from the log's reference have no error
                    lf = lf.filter(pl.col("e_n").is_not_nan())
                lf = lf.with_columns((pl.col("e_n") ** 2 + pl.col("e_e") ** 2).sqrt()
                                     .alias("e_h"))
            else:
                truth = _truth_frame(store, traj_id) if truth is None else truth
                lf = _join_truth(lf, truth, simulated)
            parts.append(lf)
    if not parts:
        raise UavfusionError(f"no estimates for {traj_id} yet: run the experiment first")
    return parts


def _join_truth(lf, truth, simulated):
    """Errors of estimates without stored errors, by a join to the truth."""
    lf = lf.with_columns(_key())
    if simulated:  # the steps are truth samples
        lf = lf.join(truth, on="tk", how="left")
    else:  # an imported log: its truth or onboard estimate nearest in time (within 0.25 s)
        ref = truth.with_columns((pl.col("tk") / 1e6).alias("t_ref")).drop("tk")
        lf = (lf.join_asof(ref.sort("t_ref"), left_on="t", right_on="t_ref",
                           strategy="nearest", tolerance=0.25)
              .drop_nulls("true_pos_n"))
    return _errors(lf)


def _errors(lf):
    return lf.with_columns(
        (pl.col("pos_n") - pl.col("true_pos_n")).alias("e_n"),
        (pl.col("pos_e") - pl.col("true_pos_e")).alias("e_e"),
        (pl.col("pos_d") - pl.col("true_pos_d")).alias("e_d"),
        (pl.col("vel_n") - pl.col("true_vel_n")).alias("ev_n"),
        (pl.col("vel_e") - pl.col("true_vel_e")).alias("ev_e"),
        (pl.col("vel_d") - pl.col("true_vel_d")).alias("ev_d"),
        wrap_pi(pl.col("roll") - pl.col("true_roll")).alias("e_roll"),
        wrap_pi(pl.col("pitch") - pl.col("true_pitch")).alias("e_pitch"),
        wrap_pi(pl.col("yaw") - pl.col("true_yaw")).alias("e_yaw"),
    ).with_columns((pl.col("e_n") ** 2 + pl.col("e_e") ** 2).sqrt().alias("e_h"))


def combined(parts):
    """All runs in one lazy frame (for statistics across runs and figures)."""
    return pl.concat(parts, how="diagonal_relaxed")


#: a step within this of a grid time is scored at it (s)
GRID_TOLERANCE_S = 1e-3
#: an imported log is scored on the grid only if every filter has rows at this fraction of
#: the grid times in its span
LOG_GRID_COVERAGE = 0.9
#: the fraction of epochs inside their 95 % band for a *consistent* verdict (module doc)
EPOCH_FRACTION_MIN = 0.90


def score_grid(parts, rate_hz, *, is_log=False):
    """Mark the scored rows of every run: ``scored`` (bool) and ``tk_ms``, the epoch key
    (the grid time, or a step's own time, in whole ms) that aligns runs.

    Parameters
    ----------
    parts : list of polars.LazyFrame
        One per run (:func:`scan_runs`).
    rate_hz : float
        The grid: times ``k / rate_hz`` (Hz).
    is_log : bool
        An imported log (the grid must cover every filter, else no grid).

    Returns
    -------
    parts : list of polars.LazyFrame
        The runs with ``scored`` and ``tk_ms``; every row is kept (the NIS and the resets
        count every step).
    grid : dict
        ``rate_hz``, ``tolerance_s`` and per filter ``scored_at`` ("grid" or "own steps"),
        ``coverage`` (the smallest fraction over runs of the grid times in the run's span that
        have a row) and ``note`` when a filter is off the grid or covers part of it; ``note``
        at the top when an imported log is not scored on the grid.
    """
    info = pl.collect_all([lf.select(pl.col("filter_name").first(), *_grid_info(rate_hz))
                           for lf in parts])
    use, grid = _grid_decision([i.row(0, named=True) for i in info], rate_hz, is_log)
    out = []
    for lf, i in zip(parts, info, strict=True):
        out.append(lf.with_columns(*_scored(use.get(i["filter_name"][0], False), rate_hz)))
    return out, grid


def _grid_info(rate_hz):
    """What :func:`_grid_decision` needs of a run: aggregations over its rows."""
    k = (pl.col("t") * rate_hz).round().cast(pl.Int64)
    on = (pl.col("t") - k / rate_hz).abs() <= GRID_TOLERANCE_S
    return [on.sum().alias("on"), k.filter(on).n_unique().alias("epochs"),
            pl.col("t").min().alias("t0"), pl.col("t").max().alias("t1")]


def _grid_decision(info, rate_hz, is_log):
    """``(use, grid)`` of :func:`score_grid` from each run's :func:`_grid_info` row (with
    ``filter_name``): whether each filter is scored on the grid, and the ``grid`` dict."""
    tol = GRID_TOLERANCE_S
    per_filter = {}
    for row in info:
        name = row["filter_name"]
        if name is None:  # a run without rows after skip_s: evaluate() reports it
            continue
        span = (int(np.floor((row["t1"] + tol) * rate_hz))
                - int(np.ceil((row["t0"] - tol) * rate_hz)) + 1)
        f = per_filter.setdefault(name, {"on": True, "coverage": 1.0})
        f["on"] = f["on"] and row["on"] > 0
        f["coverage"] = min(f["coverage"], row["epochs"] / max(span, 1))
    log_ok = all(f["coverage"] >= LOG_GRID_COVERAGE for f in per_filter.values())
    grid = {"rate_hz": float(rate_hz), "tolerance_s": tol, "filters": {}}
    use = {}
    for name, f in per_filter.items():
        use[name] = f["on"] and (log_ok or not is_log)
        g = {"scored_at": "grid" if use[name] else "own steps", "coverage": f["coverage"]}
        if not f["on"]:
            g["note"] = (f"no row within {tol * 1e3:g} ms of the {rate_hz:g} Hz grid: scored "
                         "at its own steps")
        elif use[name] and f["coverage"] < 0.99:
            g["note"] = (f"rows at {f['coverage']:.0%} of the grid times only: scored at "
                         "those")
        grid["filters"][name] = g
    if is_log and not log_ok:
        grid["note"] = (f"an imported log whose filters do not all have rows at "
                        f"{LOG_GRID_COVERAGE:.0%} of the {rate_hz:g} Hz grid times: every "
                        "filter scored at its own steps")
    return use, grid


def _scored(on_grid, rate_hz, run=()):
    """The ``scored`` and ``tk_ms`` columns of a run (rows of several runs: ``run``, the
    columns naming the run)."""
    if not on_grid:
        return [pl.lit(True).alias("scored"),
                (pl.col("t") * 1e3).round().cast(pl.Int64).alias("tk_ms")]
    k = (pl.col("t") * rate_hz).round().cast(pl.Int64)
    dist = (pl.col("t") - k / rate_hz).abs()
    on = dist <= GRID_TOLERANCE_S
    return [(on & (dist == dist.min().over(*run, k))).alias("scored"),
            (k * (1e3 / rate_hz)).round().cast(pl.Int64).alias("tk_ms")]




def _mean(expr):
    """Mean with NaN (a NIS between updates, a NEES of a singular block) left out."""
    return expr.fill_nan(None).mean()


def per_run(parts, ev):
    """One row per (filter, seed) with its metrics, aggregated run file by run file (the
    error metrics over the ``scored`` rows of :func:`score_grid`, every row when absent)."""
    rows = []
    for lf in parts:
        names = lf.collect_schema().names()
        if "scored" not in names:
            lf = lf.with_columns(pl.lit(True).alias("scored"))
        lf = protection_levels(lf, ev)
        rows.append(lf.select([pl.col("filter_name").first(), pl.col("filter_id").first(),
                               pl.col("seed").first(), *_aggs(ev, names)]))
    runs = pl.concat(pl.collect_all(rows), how="diagonal_relaxed")
    n = runs["samples"].cast(pl.Float64)
    runs = runs.with_columns(*[(pl.col(m) / n).alias(f"{m}_rate")
                               for m in INTEGRITY_COUNTS if m in runs.columns])
    return runs.sort(["filter_name", "seed"])


#: the columns of a run the streaming evaluation reads (those its files have)
_READ = ("t", *_STORED, "pos_n_std", "pos_e_std", "pos_d_std", "pos_ne_cov", "nees",
         *(f"{s}_nis" for s in DOFS), "gps_reset")


def stream_runs(files, ev, *, is_log=False, batch_runs=64, batch_rows=1_000_000, levels=None):
    """:func:`score_grid`, :func:`per_run` and the per-epoch means of :func:`epoch_band` of
    the run files, ``batch_runs`` files (at most ``batch_rows`` rows) at a time, each file
    read twice (its ``t``, then the
    columns the metrics need): memory holds one batch's rows, the per-run rows and each
    filter's per-epoch sums, whatever the number of runs.

    Parameters
    ----------
    files : list of (filter name, filter id, seed, path)
        Estimates files with stored errors (format 1 on).
    ev : EvaluationConfig
    is_log : bool
        An imported log: rows without an error (far from its reference) are left out.
    levels : callable or None
        Adds the fault-aware protection levels to a batch (:func:`fault_levels`).

    Returns
    -------
    None where a file has no stored errors (:func:`scan_runs` joins them to the truth), else
    runs : polars.DataFrame
        As :func:`per_run` (sorted by filter and seed), a row of
        nulls for a run without rows after ``skip_s``.
    epochs : dict
        ``(filter name, column)`` -> DataFrame of ``tk_ms`` (NEES, scored rows) or ``tk_nis``
        (a NIS, every update) with ``avg`` and ``n`` (:func:`band_of_epochs`).
    grid : dict
        As :func:`score_grid`.
    """
    ids = pl.DataFrame({"run": np.arange(len(files), dtype=np.int64),
                        "path": [str(f[3]) for f in files],
                        "filter_name": [f[0] for f in files],
                        "filter_id": [f[1] for f in files],
                        "seed": np.array([f[2] for f in files], dtype=np.int64)})
    # consecutive files of one schema and fixed-point steps (one multi-file scan),
    # batch_runs at most
    batches = []
    for i, f in enumerate(files):
        meta = parquet_metadata(f[3])  # local or remote
        schema = meta.schema.to_arrow_schema().remove_metadata()
        if "err_pos_n" not in schema.names:  # estimates without stored errors
            return None
        steps = fixed_point_steps(meta.metadata)
        if (batches and batches[-1][0].equals(schema) and batches[-1][3] == steps
                and len(batches[-1][1]) < batch_runs
                and batches[-1][2] + meta.num_rows <= batch_rows):
            batches[-1][1].append(i)
            batches[-1][2] += meta.num_rows
        else:
            batches.append([schema, [i], meta.num_rows, steps])

    def scan(rows, names, steps, with_id=False):
        paths = ids["path"].gather(rows).to_list()
        fid = [pl.col("path").replace_strict(paths, ids["filter_id"].gather(rows).to_list(),
                                             return_dtype=pl.String).alias("filter_id")]
        # the rows after skip_s chosen on the stored column (the reader then decodes only
        # those), each column then decoded (fixed point: count x step)
        t = pl.col("t") if "t" not in steps else pl.col("t").cast(pl.Float64) * steps["t"]
        lf = (pl.scan_parquet(paths, include_file_paths="path", hive_partitioning=False)
              .select(pl.col("path").replace_strict(paths, rows, return_dtype=pl.Int64)
                      .alias("run"), *(fid if with_id else []), *names)
              .filter(t >= ev.skip_s)
              .with_columns(*fixed_point_exprs({c: steps[c] for c in names if c in steps})))
        return lf.filter(pl.col("err_pos_n").is_not_nan()) if is_log else lf

    info = pl.concat(pl.collect_all(
        [scan(rows, ["t"] + (["err_pos_n"] if is_log else []), steps)
         .group_by("run").agg(*_grid_info(ev.score_rate_hz)) for _, rows, _, steps in batches]))
    info = info.join(ids.select("run", "filter_name"), on="run").sort("run")
    use, grid = _grid_decision(info.rows(named=True), ev.score_rate_hz, is_log)
    names_of = ids["filter_name"].to_list()
    codes = {name: c for c, name in enumerate(dict.fromkeys(names_of))}
    fcode = [codes[n] for n in names_of]
    grid_cols = _scored(True, ev.score_rate_hz, run=("run",))
    own_cols = _scored(False, ev.score_rate_hz)
    rows_out, sums = [], {}
    for schema, rows, _, steps in batches:
        names = [c for c in _READ if c in schema.names]
        # the filter id only where the fault-aware levels look a filter's gate up by it
        lf = (scan(rows, names, steps, levels is not None)
              .with_columns(pl.col(pl.Float32).cast(pl.Float64))
              .rename(_STORED)
              .with_columns((pl.col("e_n") ** 2 + pl.col("e_e") ** 2).sqrt().alias("e_h")))
        on = [i for i in rows if use.get(names_of[i], False)]
        if len(on) == len(rows):  # the batch's filters are all scored on the grid, or none
            lf = lf.with_columns(*grid_cols)
        elif not on:
            lf = lf.with_columns(*own_cols)
        else:
            on_grid = pl.col("run").is_in(on)
            lf = lf.with_columns(*[pl.when(on_grid).then(g).otherwise(o).alias(
                g.meta.output_name()) for g, o in zip(grid_cols, own_cols, strict=True)])
        lf = protection_levels(lf, ev)
        df = (lf if levels is None else levels(lf)).collect()
        cols = df.columns
        scored = df.filter(pl.col("scored"))
        every, sc = pl.collect_all([
            df.lazy().group_by("run").agg(pl.len().alias("_rows"), *_aggs(ev, cols, "every")),
            scored.lazy().group_by("run").agg(*_aggs(ev, cols, "scored"))])
        per = every.join(sc, on="run", how="left").with_columns(
            pl.col(c).fill_null(0) for c in dict.fromkeys((*_COUNTS, *INTEGRITY_COUNTS))
            if c in sc.columns)
        rows_out.append(per.select("run", *[a.meta.output_name()  # per_run's order
                                            for a in _aggs(ev, cols)]))
        keys = [("nees", "tk_ms", scored)] if "nees" in cols else []
        keys += [(f"{s}_nis", "tk_nis", df) for s in DOFS if f"{s}_nis" in cols]
        for column, key, of in keys:
            k = pl.col("tk_ms") if key == "tk_ms" else (pl.col("t") * 1e3).round().cast(
                pl.Int64)
            g = (of.select("run", k.alias(key), pl.col(column).fill_nan(None))
                 .drop_nulls(column))
            # a run's rows are in time order: two with one epoch key are neighbours
            if ((g["run"].diff() == 0) & (g[key].diff() == 0)).any():
                g = g.group_by(["run", key]).agg(pl.col(column).mean())
            g = (g.with_columns(pl.col("run").replace_strict(rows, [fcode[i] for i in rows],
                                                             return_dtype=pl.Int64)
                                .alias("fcode"))
                 .group_by(["fcode", key])
                 .agg(pl.col(column).sum().alias("sum"), pl.len().alias("n")))
            sums.setdefault((column, key), []).append(g)
        del df, scored
    per = pl.concat(rows_out, how="diagonal_relaxed")
    runs = ids.select("run").join(per, on="run", how="left").join(
        ids.select("run", "filter_name", "filter_id", "seed"), on="run")
    # a run without rows after skip_s: a row of nulls, as per_run gives
    runs = runs.with_columns(pl.when(pl.col("samples").is_null()).then(None)
                             .otherwise(pl.col(c)).alias(c)
                             for c in ("filter_name", "filter_id", "seed"))
    runs = runs.select("filter_name", "filter_id", "seed",
                       *[c for c in per.columns if c != "run"])
    n = runs["samples"].cast(pl.Float64)
    runs = runs.with_columns(*[(pl.col(m) / n).alias(f"{m}_rate")
                               for m in INTEGRITY_COUNTS if m in runs.columns])
    epochs = {}
    name_of_code = {c: name for name, c in codes.items()}
    for (column, key), gs in sums.items():
        g = (pl.concat(gs).group_by(["fcode", key]).agg(pl.col("sum").sum(), pl.col("n").sum())
             .with_columns((pl.col("sum") / pl.col("n")).alias("avg")))
        for (c,), part in g.partition_by("fcode", as_dict=True).items():
            epochs[(name_of_code[c], column)] = part.select(key, "avg", "n")
    return runs.sort(["filter_name", "seed"]), epochs, grid


#: the per-run counts that are 0, not null, for a run without a scored row
_COUNTS = ("mi_h", "hmi_h", "mi_v", "hmi_v", "samples")


def _aggs(ev, names, part="all"):
    """The per-run aggregations of :func:`per_run`: ``part`` "all" over every row of a run
    (the error metrics of its ``scored`` rows), "scored" the error metrics over rows that
    are all scored, "every" the rest (NIS, resets: every row)."""
    ah, av = ev.alert_limit_h_m, ev.alert_limit_v_m
    s = pl.col("scored") if part == "all" else pl.lit(True)

    def c(name):
        return pl.col(name).filter(s) if part == "all" else pl.col(name)

    e_h, hpl, vpl = c("e_h"), c("hpl"), c("vpl")
    ed = c("e_d").abs()
    rmse = rmse_metrics(c, e_h)
    # the integrity counts leave NaN errors out, as the Stanford diagram does (a NaN
    # compares greater than any number in polars)
    e_h, ed = e_h.fill_nan(None), ed.fill_nan(None)
    aggs = [
        *rmse,
        _mean(c("nees")).alias("mean_nees"),
        (hpl <= ah).mean().alias("availability_h"),
        (vpl <= av).mean().alias("availability_v"),
        ((e_h > hpl) & (hpl <= ah) & (e_h <= ah)).sum().alias("mi_h"),
        ((e_h > ah) & (hpl <= ah)).sum().alias("hmi_h"),
        ((ed > vpl) & (vpl <= av) & (ed <= av)).sum().alias("mi_v"),
        ((ed > av) & (vpl <= av)).sum().alias("hmi_v"),
        hpl.mean().alias("mean_hpl"), vpl.mean().alias("mean_vpl"),
        (s.sum() if part == "all" else pl.len().cast(pl.UInt32)).alias("samples"),
    ]
    aggs += [(e_h > hpl).sum().alias("over_hpl"), (ed > vpl).sum().alias("over_vpl")]
    if "hpl_fd" in names:  # the fault-aware levels (fault_levels)
        hf, vf = c("hpl_fd"), c("vpl_fd")
        aggs += [(hf <= ah).mean().alias("availability_h_fd"),
                 (vf <= av).mean().alias("availability_v_fd"),
                 ((e_h > hf) & (hf <= ah) & (e_h <= ah)).sum().alias("mi_h_fd"),
                 ((e_h > ah) & (hf <= ah)).sum().alias("hmi_h_fd"),
                 ((ed > vf) & (vf <= av) & (ed <= av)).sum().alias("mi_v_fd"),
                 ((ed > av) & (vf <= av)).sum().alias("hmi_v_fd"),
                 (e_h > hf).sum().alias("over_hpl_fd"), (ed > vf).sum().alias("over_vpl_fd"),
                 hf.filter(hf.is_finite()).mean().alias("mean_hpl_fd")]
    if part == "every":
        aggs = []
    elif part == "scored":
        return aggs
    for sensor in DOFS:  # every update, on the grid or not
        if f"{sensor}_nis" in names:
            aggs.append(_mean(pl.col(f"{sensor}_nis")).alias(f"mean_nis_{sensor}"))
    if "gps_reset" in names:
        aggs.append(pl.col("gps_reset").cast(pl.Int64).sum().alias("resets"))
    return aggs


def ensemble_over_time(lf, every_s=1.0):
    """Ensemble RMSE (horizontal, 3D) and ANEES against time, per filter (1 s bins)."""
    return (lf.with_columns((pl.col("t") / every_s).floor().alias("tb"))
            .group_by(["filter_name", "tb"])
            .agg(pl.col("t").min().alias("t"), rms(pl.col("e_h")).alias("rmse_h"),
                 pl.col("e_h").quantile(0.05).alias("e_h_p05"),
                 pl.col("e_h").quantile(0.95).alias("e_h_p95"),
                 _mean(pl.col("nees")).alias("anees"), pl.col("seed").n_unique().alias("runs"))
            .sort(["filter_name", "tb"]).collect())


def holm(p):
    """Holm-Bonferroni adjusted p-values of a family of tests (same order as ``p``).

    The i-th smallest of m p-values becomes ``max_{j <= i} min(1, (m - j + 1) p_(j))``;
    NaN p-values (an undefined test) stay NaN and are not counted in m."""
    p = np.asarray(p, dtype=float)
    out = np.full(p.shape, np.nan)
    idx = np.flatnonzero(np.isfinite(p))
    m = len(idx)
    if m:
        order = idx[np.argsort(p[idx], kind="stable")]
        out[order] = np.minimum(1.0, np.maximum.accumulate((m - np.arange(m)) * p[order]))
    return out


def ttests(runs, metrics=("rmse_pos_h", "rmse_pos_3d")):
    """Paired t-tests (common seeds) between every pair of filters; Welch's otherwise.
    ``p_holm``: Holm-Bonferroni over all the returned tests."""
    out = []
    names = sorted(runs["filter_name"].unique().to_list())
    for a, b in itertools.combinations(names, 2):
        ra = runs.filter(pl.col("filter_name") == a)
        rb = runs.filter(pl.col("filter_name") == b)
        common = sorted(set(ra["seed"].to_list()) & set(rb["seed"].to_list()))
        for m in metrics:
            if len(common) >= 2:
                xa = ra.filter(pl.col("seed").is_in(common)).sort("seed")[m].to_numpy()
                xb = rb.filter(pl.col("seed").is_in(common)).sort("seed")[m].to_numpy()
                d = xa - xb
                res = stats.ttest_rel(xa, xb)
                ci = stats.t.interval(0.95, len(d) - 1, loc=d.mean(),
                                      scale=stats.sem(d)) if np.std(d) > 0 else (d.mean(),) * 2
                kind, n = "paired", len(d)
            else:
                xa, xb = ra[m].to_numpy(), rb[m].to_numpy()
                res = stats.ttest_ind(xa, xb, equal_var=False)
                d = np.array([xa.mean() - xb.mean()])
                ci = (np.nan, np.nan)
                kind, n = "welch", min(len(xa), len(xb))
            out.append({"a": a, "b": b, "metric": m, "test": kind, "n": int(n),
                        "mean_diff": float(d.mean()), "ci95_low": float(ci[0]),
                        "ci95_high": float(ci[1]), "t": float(res.statistic),
                        "p_value": float(res.pvalue)})
    for row, ph in zip(out, holm([r["p_value"] for r in out]), strict=True):
        row["p_holm"] = float(ph)
    return out


def t_interval(x, level=0.95):
    """Student-t interval ``(low, high)`` on the mean of the finite values of ``x``, None
    with fewer than two."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if len(x) < 2:
        return None
    se = stats.sem(x)
    if not se > 0:
        return (float(x.mean()), float(x.mean()))
    lo, hi = stats.t.interval(level, len(x) - 1, loc=x.mean(), scale=se)
    return (float(lo), float(hi))


def epoch_band(lf, column, dof, n_runs, key="tk_ms"):
    """The per-epoch consistency test of ``column`` (NEES or a NIS) over runs.

    Parameters
    ----------
    lf : polars.LazyFrame
        One filter's rows of every run: ``seed``, ``key`` (the epoch, aligned across runs)
        and ``column`` (NaN or null where there is none).
    dof : int
        Degrees of freedom of one value.
    n_runs : int
        N, the runs of the filter; epochs with fewer than ``ceil(N / 2)`` runs are left out.

    Returns
    -------
    dict
        ``epochs`` (tested), ``inside``, ``above``, ``below`` (fractions of them against the
        95 % band ``chi2(n dof) / n`` of the ``n`` runs at each epoch; None without epochs).
    """
    g = (lf.select("seed", key, pl.col(column).fill_nan(None))
         .drop_nulls(column)
         .group_by([key, "seed"]).agg(pl.col(column).mean())
         .group_by(key).agg(pl.col(column).mean().alias("avg"), pl.len().alias("n"))
         .collect())
    return band_of_epochs(g, dof, n_runs, key)


def band_of_epochs(g, dof, n_runs, key="tk_ms"):
    """:func:`epoch_band` from its epochs: ``g`` has ``key``, ``avg`` (the mean over the
    runs with a value at the epoch of each run's mean there) and ``n`` (those runs)."""
    g = g.filter(pl.col("n") >= max(1, int(np.ceil(n_runs / 2))))
    if g.height == 0:
        return {"epochs": 0, "inside": None, "above": None, "below": None,
                "effective_epochs": 0.0, "threshold": None}
    g = g.sort(key)
    n = g["n"].to_numpy().astype(float)
    avg = g["avg"].to_numpy()
    lo = stats.chi2.ppf(0.025, n * dof) / n
    hi = stats.chi2.ppf(0.975, n * dof) / n
    inside = (avg >= lo) & (avg <= hi)
    n_eff = effective_epochs(inside)
    return {"epochs": int(g.height), "inside": float(np.mean(inside)),
            "above": float(np.mean(avg > hi)), "below": float(np.mean(avg < lo)),
            "effective_epochs": n_eff, "threshold": fraction_threshold(n_eff)}


def effective_epochs(inside):
    """The number of independent epochs a run of in-band indicators ``inside`` (bool, in
    time order) is worth: ``n / (1 + 2 sum_k rho_k)``, the autocorrelations ``rho_k`` summed
    until the first one below 0.05 (Sokal's integrated autocorrelation time; neighbouring
    epochs share their errors, over the GPS error's correlation time for the position)."""
    x = np.asarray(inside, float)
    n = len(x)
    if n < 3 or np.all(x == x[0]):
        return float(n)
    d = x - x.mean()
    f = np.fft.rfft(d, 2 * n)
    acf = np.fft.irfft(f * np.conj(f))[:n]
    acf = acf / acf[0]
    below = np.flatnonzero(acf[1:] < 0.05)
    m = int(below[0]) if len(below) else n - 1
    tau = 1.0 + 2.0 * float(np.sum(acf[1:m + 1]))
    return float(n / max(tau, 1.0))


def fraction_threshold(n_eff, p=0.95):
    """The lowest fraction of epochs in band that a consistent filter reaches with 99 %
    probability over ``n_eff`` independent epochs (one-sided normal bound on the binomial
    fraction), at most :data:`EPOCH_FRACTION_MIN`."""
    if not n_eff > 0:
        return EPOCH_FRACTION_MIN
    return float(min(EPOCH_FRACTION_MIN, p - 2.326 * np.sqrt(p * (1 - p) / n_eff)))


#: the share of the epochs out of their band on one side that names the verdict when the
#: t-interval does not (a consistent filter's are half above, half below)
ONE_SIDED = 0.75


def verdict(band, ci, dof):
    """The consistency verdict from :func:`epoch_band` and the t-interval (module doc)."""
    if ci is not None and ci[0] > dof:
        return "overconfident"
    if ci is not None and ci[1] < dof:
        return "underconfident"
    if band["inside"] is None:
        return "untested"
    if band["inside"] >= band.get("threshold", EPOCH_FRACTION_MIN):
        return "consistent"
    above, below = band["above"], band["below"]
    out = above + below
    if ci is None and out > 0:
        return "overconfident" if above > below else "underconfident"
    if out > 0 and above >= ONE_SIDED * out:
        return "overconfident"
    if out > 0 and below >= ONE_SIDED * out:
        return "underconfident"
    return "inconsistent over time"


def _consistency_keys(prefix, band, ci, dof):
    v = verdict(band, ci, dof)
    return {f"{prefix}_epoch_fraction": band["inside"], f"{prefix}_epochs": band["epochs"],
            f"{prefix}_epochs_above": band["above"], f"{prefix}_epochs_below": band["below"],
            f"{prefix}_effective_epochs": band.get("effective_epochs"),
            f"{prefix}_epoch_threshold": band.get("threshold"),
            f"{prefix}_mean_ci95": None if ci is None else list(ci),
            f"{prefix}_verdict": v, f"{prefix}_consistent": v == "consistent"}


def consistency(runs, store, traj_id, filter_ids, seeds, lf=None, epochs=None):
    """NEES and NIS consistency per filter (module doc): the per-epoch band fraction (when
    ``lf``, the rows of every run after :func:`score_grid`, is given, or ``epochs``, their
    per-epoch means from :func:`stream_runs`), the t-interval on the per-run means, the
    verdict, and the mean over runs with ``chi2(N dof) / N``."""
    none = {"epochs": 0, "inside": None, "above": None, "below": None}

    def band(name, column, dof, n, key):
        if epochs is not None:
            g = epochs.get((name, column))
            return none if g is None else band_of_epochs(g, dof, n, key)
        if lf is None:
            return none
        mine = lf.filter(pl.col("filter_name") == name)
        if column == "nees":
            return epoch_band(mine.filter(pl.col("scored")), column, dof, n)
        return epoch_band(mine.with_columns((pl.col("t") * 1e3).round().cast(pl.Int64)
                                            .alias("tk_nis")), column, dof, n, key="tk_nis")

    out = []
    for name, fid in filter_ids:
        r = runs.filter(pl.col("filter_name") == name)
        n = r.height
        if not n:
            continue
        meta = read_metadata(store.estimates_path(traj_id, r["seed"][0], fid))
        dof = int(meta.get("nees_dof", 9))
        lo, hi = stats.chi2.ppf([0.025, 0.975], n * dof) / n
        x = r["mean_nees"].fill_nan(None)
        row = {"filter": name, "runs": n, "nees_dof": dof, "anees": _f(x.mean()),
               "nees_low": float(lo), "nees_high": float(hi)}
        row.update(_consistency_keys("nees", band(name, "nees", dof, n, "tk_ms"),
                                     t_interval(x.to_numpy()), dof))
        for s, d in DOFS.items():
            col = f"mean_nis_{s}"
            # a filter that does not fuse the sensor has no NIS of it (null or NaN)
            if col not in r.columns:
                continue
            x = r[col].fill_nan(None)
            if x.null_count() == n:
                continue
            lo, hi = stats.chi2.ppf([0.025, 0.975], n * d) / n
            row[f"anis_{s}"] = float(x.mean())
            row[f"nis_{s}_bounds"] = [float(lo), float(hi)]
            row.update(_consistency_keys(f"nis_{s}", band(name, f"{s}_nis", d, n, "tk_nis"),
                                         t_interval(x.to_numpy()), d))
        out.append(row)
    return out


#: position and velocity RMSE keys that also get ``*_pooled`` (sqrt of the mean run MSE)
POOLED = ("rmse_pos_n", "rmse_pos_e", "rmse_pos_d", "rmse_pos_h", "rmse_pos_v", "rmse_pos_3d",
          "rmse_vel_3d")


def _filter_summary(name, fid, r):
    row = {"filter": name, "filter_id": fid, "runs": int(r.height),
           **{m: _f(r[m].fill_nan(None).mean() if m.startswith("mean_") else r[m].mean())
              for m in r.columns if m.startswith(("rmse_", "mean_", "availability"))}}
    for m in POOLED:
        row[f"{m}_pooled"] = _f((r[m] ** 2).mean() ** 0.5 if r[m].null_count() < r.height
                                else None)
    samples = int(r["samples"].sum())
    row["samples"] = samples
    for m in INTEGRITY_COUNTS:
        if m not in r.columns:
            continue
        row[m] = int(r[m].sum())
        row[f"{m}_rate"] = row[m] / samples if samples else float("nan")
        row[f"{m}_rate_ci95"] = list(clopper_pearson(row[m], samples))
    if "resets" in r.columns:
        row["resets"] = None if r["resets"].null_count() == r.height else int(r["resets"].sum())
    return row


def evaluate(exp, store, traj_id, *, figures=True, batch_runs=64):
    """Evaluate an experiment; writes metrics.parquet, summary.json, figures, index.html.

    The runs are read ``batch_runs`` at a time (:func:`stream_runs`: memory bounded by a
    batch, not by the experiment); None reads them all at once (:func:`per_run` and
    :func:`consistency` over every row: the same numbers).  The figures read the scored
    rows of every run."""
    from uavfusion.pipeline.fusion import log_sensors, table_run_id
    from uavfusion.pipeline.jsonout import dumps

    have = log_sensors(store, traj_id)
    filter_ids = []
    for table in exp.filters:
        filter_ids.append(table_run_id(table, exp.source, exp.selection, have))
        if exp.smoothed(table):  # the RTS-smoothed run, scored as a filter of its own
            from uavfusion.filters.smoother import SUFFIX

            filter_ids.append((filter_ids[-1][0] + SUFFIX, filter_ids[-1][1] + SUFFIX))
    ev = exp.evaluation
    is_log = store.is_log(traj_id)
    levels = None if is_log else fault_levels(exp, filter_ids)
    files = [(name, fid, s, p) for name, fid in filter_ids for s in exp.seeds
             if (p := store.estimates_path(traj_id, s, fid)).is_file()]
    if not files:
        raise UavfusionError(f"no estimates for {traj_id} yet: run the experiment first")
    epochs = parts = None
    res = None if batch_runs is None else stream_runs(files, ev, is_log=is_log,
                                                      batch_runs=batch_runs, levels=levels)
    if res is not None:
        runs, epochs, grid = res
    else:  # every run at once; estimates without stored errors are joined to the truth
        parts = scan_runs(store, traj_id, filter_ids, exp.seeds, ev.skip_s)
        parts, grid = score_grid(parts, ev.score_rate_hz, is_log=is_log)
        parts = _with_levels(parts, ev, levels)
        runs = per_run(parts, ev)
    empty = runs["filter_name"].null_count()
    if empty:  # a run with no step after skip_s aggregates to a row of nulls
        raise UavfusionError(f"{empty} of {runs.height} runs of {exp.exp_id} have no estimate "
                             f"after `skip_s` = {ev.skip_s:g} s ([evaluation] of "
                             f"{exp.source}): the flight is shorter; lower it")
    if figures and parts is None:  # the figures read every run's rows
        parts, _ = score_grid(scan_runs(store, traj_id, filter_ids, exp.seeds, ev.skip_s),
                              ev.score_rate_hz, is_log=is_log)
        parts = _with_levels(parts, ev, levels)
    lf = None if parts is None else combined(parts)
    exp_dir = store.root / "experiments" / exp.exp_id
    exp_dir.mkdir(parents=True, exist_ok=True)
    meta_ref = read_metadata(store.scoring_path(traj_id))
    versus = {"reference": "vs onboard estimator"}.get(meta_ref.get("kind"), "vs truth")
    if meta_ref.get("truth") == "simulator":
        versus = "vs simulator truth"
    table = runs.with_columns(pl.lit(exp.exp_id).alias("experiment"),
                              pl.lit(traj_id).alias("trajectory"), pl.lit(versus).alias("versus"))
    write_atomic(exp_dir / "metrics.parquet", lambda tmp: table.write_parquet(tmp))
    summary = {
        "experiment": exp.exp_id, "trajectory": traj_id, "versus": versus,
        "seeds": list(exp.seeds), "seed_root": exp.seed_root,
        "filters": [_filter_summary(name, fid, r) for name, fid in filter_ids
                    for r in [runs.filter(pl.col("filter_name") == name)] if r.height],
        "consistency": consistency(runs, store, traj_id, filter_ids, exp.seeds,
                                   lf if epochs is None else None, epochs),
        "ttests": ttests(runs),
        "evaluation": {"alert_limit_h_m": ev.alert_limit_h_m,
                       "alert_limit_v_m": ev.alert_limit_v_m,
                       "integrity_risk": ev.integrity_risk, "skip_s": ev.skip_s,
                       "score_rate_hz": ev.score_rate_hz, "score_grid": grid,
                       "rmse": "rmse_*: mean over runs of each run's RMSE; rmse_*_pooled: "
                               "sqrt of the mean over runs of each run's MSE"},
        "metrics_parquet": str(exp_dir / "metrics.parquet"),
        "onboard": None,
        "detection": detection_summary(exp, store, traj_id, filter_ids, exp_dir),
    }
    if meta_ref.get("truth") == "simulator":  # the autopilot's estimate, scored the same way
        from uavfusion.pipeline.fusion import load_trajectory, onboard_metrics

        summary["onboard"] = onboard_metrics(store, load_trajectory(store, traj_id),
                                             ev.skip_s)
    if figures:
        from uavfusion.pipeline.figures import make_figures, write_report

        scored = lf.filter(pl.col("scored"))
        ens = ensemble_over_time(scored)
        summary["figures"] = make_figures(exp, store, traj_id, filter_ids, scored, ens, exp_dir)
        summary["report"] = str(write_report(exp_dir, summary, runs))
    text = dumps(summary, indent=2)
    write_atomic(exp_dir / "summary.json", lambda tmp: open(tmp, "w").write(text))
    return summary, runs


#: the integrity counts of a run (the ``*_fd`` ones against the fault-aware levels)
INTEGRITY_COUNTS = ("mi_h", "hmi_h", "mi_v", "hmi_v", "over_hpl", "over_vpl", "mi_h_fd",
                    "hmi_h_fd", "mi_v_fd", "hmi_v_fd", "over_hpl_fd", "over_vpl_fd")


def _filter_configs(exp, filter_ids, have=None):
    """Each run id's filter config (``have``: an imported log's sensors, as :func:`evaluate`
    builds its filters); a smoothed run (``-rts``) has its filter's."""
    from uavfusion.filters.smoother import SUFFIX
    from uavfusion.pipeline.fusion import make_filter, output_rate, run_id

    out = {}
    for table in exp.filters:
        cfg, _ = make_filter(table, exp.source, have=have)
        fid = run_id(cfg, exp.selection, output_rate(table, exp.source))
        out[fid] = out[fid + SUFFIX] = cfg
    return {fid: out[fid] for _, fid in filter_ids if fid in out}


def _gate_probs(exp, filter_ids, have=None):
    """Each run id's gate probability."""
    return {fid: c.gate_prob for fid, c in _filter_configs(exp, filter_ids, have).items()}


def fault_levels(exp, filter_ids):
    """A function adding the fault-aware protection levels ``hpl_fd``, ``vpl_fd``
    (:func:`~uavfusion.pipeline.scoring.fault_protection_levels`: each filter's gate
    misses the GPS bias it adds with probability ``P_MD``) to runs with ``hpl``, ``vpl`` and
    ``filter_id``, for an experiment that generates its GPS (the fix accuracy each filter
    assumes: the model's, its white part scaled by the filter's
    ``measurement_noise_scale``); None otherwise."""
    try:
        gps = exp.sensors["gps"].params
    except KeyError:
        return None
    if not hasattr(gps, "pos_sigma_h_m"):
        return None
    # each filter's gate, and the fix accuracy it assumes: the model's Gauss-Markov part and
    # its white part scaled as the filter's R is (measurement_noise_scale)
    lam, r_h, r_v = {}, {}, {}
    for fid, cfg in _filter_configs(exp, filter_ids).items():
        lam[fid] = detectable_noncentrality(cfg.gate_prob, DOFS["gps"])
        k = float(np.sqrt(cfg.measurement_noise_scale))
        r_h[fid] = float(np.hypot(gps.pos_sigma_h_m, k * gps.pos_white_h_m))
        r_v[fid] = float(np.hypot(gps.pos_sigma_v_m, k * gps.pos_white_v_m))

    def per_filter(d):
        return pl.col("filter_id").replace_strict(d, default=float("nan"),
                                                  return_dtype=pl.Float64)
    return lambda lf: fault_protection_levels(lf, per_filter(lam), per_filter(r_h),
                                              per_filter(r_v))


def _with_levels(parts, ev, levels):
    """The runs with their protection levels (and the fault-aware ones of ``levels``)."""
    if levels is None:
        return parts
    return [levels(protection_levels(lf, ev)) for lf in parts]


def detection_summary(exp, store, traj_id, filter_ids, exp_dir=None):
    """The gate as a fault detector over the experiment's runs (:mod:`~uavfusion.pipeline.
    detection`): per filter the stated false-alarm probability, the false alarms per
    sensor outside fault windows with Clopper-Pearson intervals, and per injected fault
    kind the detections and times to detect; the events of every run are written to
    ``events.parquet`` in ``exp_dir`` (``filter``, ``seed``, ``t``, ``sensor``, ``event``,
    ``nis``, ``threshold``, ``text``; injected faults as ``fault start`` / ``fault end``)."""
    from uavfusion.datasets.store import read_columns
    from uavfusion.pipeline import detection as D
    from uavfusion.pipeline.fusion import log_sensors

    gates = _gate_probs(exp, filter_ids, log_sensors(store, traj_id))
    out, rows = [], []
    for name, fid in filter_ids:
        fa, ttd = {}, {}
        for seed in exp.seeds:
            path = store.estimates_path(traj_id, seed, fid)
            if not path.is_file():
                continue
            have = set(parquet_metadata(path).schema.names)  # local or remote
            want = ["t"] + [c for c in have if c.endswith(("_nis", "_rejected"))
                            or c == "gps_reset"]
            cols = read_columns(path, want)
            faults = D.injected_faults(store, traj_id, seed)
            for s, v in D.false_alarms(cols, faults, gates[fid]).items():
                acc = fa.setdefault(s, [0, 0])
                acc[0] += v["updates"]
                acc[1] += v["rejected"]
            for d in D.time_to_detect(cols, faults):
                ttd.setdefault(f"{d['sensor']} {d['kind']}", []).append(d)
            for e in D.detector_events(cols, gates[fid]):
                rows.append({"filter": name, "seed": seed, **e})
            for f in faults:
                for what, t in (("fault start", f["start_s"]), ("fault end", f["end_s"])):
                    rows.append({"filter": name, "seed": seed, "t": t, "sensor": f["sensor"],
                                 "event": what, "nis": float("nan"),
                                 "threshold": float("nan"),
                                 "text": f"{f['sensor']} {f['kind']} fault "
                                         f"{what.split()[1]}s (injected)"})
        p = 1.0 - gates[fid]
        row = {"filter": name, "gate_prob": gates[fid], "false_alarm_stated": p,
               "false_alarms": {}, "faults": {}}
        for s, (n, k) in fa.items():
            lo, hi = D.clopper_pearson(k, n, 0.99)
            # the stated probability inside the observed rate's 99 % interval
            row["false_alarms"][s] = {"updates": n, "rejected": k,
                                      "rate": k / n if n else float("nan"),
                                      "ci95": list(D.clopper_pearson(k, n)),
                                      "ci99": [lo, hi],
                                      "as_stated": bool(n) and lo <= p <= hi}
        for key, ds in ttd.items():
            t = np.array([d["ttd_s"] for d in ds if d["detected"]])
            # a gate blind to the fault still rejects 1 - gate_prob of the window's
            # updates: the fraction "detected" by chance alone, to read the count against
            chance = [1.0 - gates[fid] ** d.get("updates", 0) for d in ds
                      if d["kind"] != "outage"]
            row["faults"][key] = {
                "injected": len(ds), "detected": len(t),
                "detected_ci95": list(D.clopper_pearson(len(t), len(ds))),
                "detected_by_chance": float(np.mean(chance)) if chance else 0.0,
                "ttd_mean_s": float(t.mean()) if len(t) else None,
                "ttd_median_s": float(np.median(t)) if len(t) else None,
                "ttd_max_s": float(t.max()) if len(t) else None}
        out.append(row)
    if exp_dir is not None:
        from uavfusion.datasets.store import write_atomic

        schema = {"filter": pl.String, "seed": pl.Int64, "t": pl.Float64,
                  "sensor": pl.String, "event": pl.String, "nis": pl.Float64,
                  "threshold": pl.Float64, "text": pl.String}
        ev = pl.DataFrame(rows, schema=schema).sort(["filter", "seed", "t"])
        write_atomic(exp_dir / "events.parquet", lambda tmp: ev.write_parquet(tmp))
    return out


def _f(v):
    """A float for JSON, NaN for a metric a filter does not have (polars gives None; the
    JSON writer, :mod:`uavfusion.pipeline.jsonout`, writes it as null)."""
    return float("nan") if v is None else float(v)


def _num(v):
    """A number to format: NaN for None (a summary read back from JSON)."""
    return float("nan") if v is None else v


def format_table(summary):
    """The readable comparison table ``uavfusion evaluate`` prints.

    RMSE columns are the mean over runs of each run's RMSE; ANEES the mean over runs of
    each run's mean NEES with the 95 % t-interval on it, ``in band`` the fraction of epochs
    whose run-average NEES is inside its 95 % chi-square band; HMI a count (its rate per
    scored epoch in the summary)."""
    resets = any(f.get("resets") is not None for f in summary["filters"])
    g = summary.get("evaluation", {}).get("score_grid")
    lines = [f"{summary['experiment']} on {summary['trajectory']} ({len(summary['seeds'])} "
             f"seeds, errors {summary['versus']}" + (f", {grid_phrase(g)}" if g else "") + ")",
             "RMSE: mean over runs of each run's RMSE (m, m/s, deg)",
             f"{'filter':14} {'runs':>4} {'pos_h':>7} {'pos_3d':>7} {'vel':>7} {'yaw_deg':>8} "
             f"{'ANEES':>7} {'t-CI95':>15} {'in band':>7} {'verdict':>22} {'avail_h':>7} "
             f"{'HMI':>4}" + (f" {'resets':>6}" if resets else "")]
    cons = {c["filter"]: c for c in summary["consistency"]}
    notes = ([f"note: {g['note']}"] if g and g.get("note") else []) + [
        f"note: {name}: {x['note']}" for name, x in (g or {}).get("filters", {}).items()
        if x.get("note")]
    for f in summary["filters"]:
        c = cons.get(f["filter"], {})
        ci = c.get("nees_mean_ci95")
        ci = f"[{ci[0]:.1f}, {ci[1]:.1f}]" if ci else "-"
        frac = c.get("nees_epoch_fraction")
        lines.append(f"{f['filter']:14} {f['runs']:4d} {_num(f['rmse_pos_h']):7.2f} "
                     f"{_num(f['rmse_pos_3d']):7.2f} {_num(f['rmse_vel_3d']):7.3f} "
                     f"{_num(f.get('rmse_yaw_deg')):8.2f} {_num(c.get('anees')):7.2f} "
                     f"{ci:>15} {'-' if frac is None else f'{frac:.2f}':>7} "
                     f"{c.get('nees_verdict', '-'):>22} {_num(f['availability_h']):7.3f} "
                     f"{f['hmi_h'] + f['hmi_v']:4d}"
                     + (f" {f.get('resets') if f.get('resets') is not None else '-':>6}"
                        if resets else ""))
    lines.extend(notes)
    o = summary.get("onboard")
    if o:
        lines.append(f"{'onboard':14} {'':>4} {_num(o['rmse_pos_h']):7.2f} "
                     f"{_num(o['rmse_pos_3d']):7.2f} {_num(o['rmse_vel_3d']):7.3f} "
                     f"{_num(o.get('rmse_yaw_deg')):8.2f}"
                     "   (the autopilot's own estimate, same truth)")
    nis = []
    for c in summary["consistency"]:
        for s in DOFS:
            if f"anis_{s}" in c:
                ci = c.get(f"nis_{s}_mean_ci95")
                frac = c.get(f"nis_{s}_epoch_fraction")
                nis.append(f"  {c['filter']:12} {s:11} {_num(c[f'anis_{s}']):6.2f} (dof "
                           f"{DOFS[s]}) " + (f"[{ci[0]:.2f}, {ci[1]:.2f}]" if ci else "-")
                           + f"  in band {'-' if frac is None else f'{frac:.2f}'}  "
                           f"{c.get(f'nis_{s}_verdict', '-')}")
    if nis:
        lines.append("ANIS (mean over runs, 95 % t-interval, fraction of epochs in band):")
        lines.extend(nis)
    lines.append("paired t-tests on horizontal RMSE (a - b, 95 % CI, p Holm-adjusted over "
                 "all t-tests, raw p):")
    for t in summary["ttests"]:
        if t["metric"] == "rmse_pos_h":
            lines.append(f"  {t['a']} - {t['b']}: {_num(t['mean_diff']):+.3f} m "
                         f"[{_num(t['ci95_low']):+.3f}, {_num(t['ci95_high']):+.3f}]  "
                         f"p_holm = {_num(t.get('p_holm')):.2g} (p = {_num(t['p_value']):.2g};"
                         f" {t['test']}, n = {t['n']})")
    lines.extend(format_faults(summary))
    return "\n".join(lines)


def _rate(f, m):
    ci = f.get(f"{m}_rate_ci95")
    return (f"{f[m]} ({_num(f[f'{m}_rate']):.3g}" + (f" [{_num(ci[0]):.3g}, {_num(ci[1]):.3g}]"
                                                      if ci else "") + ")")


def format_faults(summary):
    """The lines on detection and on integrity against faults (:func:`detection_summary`
    and the ``*_fd`` counts)."""
    lines = []
    det = summary.get("detection") or []
    if det:
        lines.append("detection (the gate as fault detector; false alarms outside fault "
                     "windows, 99 % Clopper-Pearson, the interval the stated rate is tested "
                     "against; 'by chance': the fraction a gate blind to the fault would "
                     "flag in the same windows):")
    for d in det:
        fa = "  ".join(f"{s} {v['rejected']}/{v['updates']} = {_num(v['rate']):.2g} "
                       f"[{_num(v['ci99'][0]):.2g}, {_num(v['ci99'][1]):.2g}]"
                       + ("" if v.get("as_stated", True) else " (not as stated)")
                       for s, v in d["false_alarms"].items())
        lines.append(f"  {d['filter']:12} gate {d['gate_prob']:g} (stated "
                     f"{d['false_alarm_stated']:.2g} per update): {fa}")
        for k, v in d["faults"].items():
            ttd = (f", time to detect mean {v['ttd_mean_s']:.2f} s, median "
                   f"{v['ttd_median_s']:.2f}, max {v['ttd_max_s']:.2f}" if v["detected"] else "")
            lines.append(f"  {'':12} {k}: detected {v['detected']}/{v['injected']} (by "
                         f"chance {v['detected_by_chance']:.2f}){ttd}")
    if any("over_hpl" in f for f in summary["filters"]):
        lines.append("integrity, horizontal (count, rate per scored epoch [95 % "
                     "Clopper-Pearson]); fault-aware: the levels plus the GPS bias the gate "
                     "misses:")
    for f in summary["filters"]:
        if "over_hpl" not in f:
            continue
        lines.append(f"  {f['filter']:12} error > HPL {_rate(f, 'over_hpl')}  MI "
                     f"{_rate(f, 'mi_h')}  HMI {_rate(f, 'hmi_h')}")
        if "over_hpl_fd" in f:
            lines.append(f"  {'':12} fault-aware: availability "
                         f"{_num(f.get('availability_h_fd')):.3f}, error > HPL "
                         f"{_rate(f, 'over_hpl_fd')}  MI {_rate(f, 'mi_h_fd')}  HMI "
                         f"{_rate(f, 'hmi_h_fd')}")
    return lines
