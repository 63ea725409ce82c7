"""Evaluation of an experiment with polars over the store (lazy scans of the estimates).

Per run (filter x seed), over the samples after ``skip_s``: RMSE of position (N, E, D,
horizontal, vertical, 3D), velocity (3D) and attitude (roll, pitch, yaw), mean NEES and NIS,
and integrity against the alert limits.  Across runs: the ensemble RMSE against time, the
average NEES and NIS with their 95 % chi-square bounds (``chi2(N dof) / N`` for N runs),
paired t-tests between every pair of filters on their common seeds (Welch's test when no
seed is common), and the integrity summary.

Integrity: protection levels from each step's covariance for the integrity risk ``IR``:
``HPL = sqrt(-2 ln IR) sigma_major`` (the radial tail of a 2-D Gaussian is at most
``exp(-k^2 / 2)``) and ``VPL = z(IR / 2) sigma_down``.  A step is *available* when the PL is
within the alert limit AL; *misleading information* (MI) when error > PL <= AL >= error, and
*hazardously misleading* (HMI) when error > AL >= PL (the regions of a Stanford diagram).

``summary.json`` (and ``uavfusion evaluate --json``) holds ``experiment``, ``trajectory``,
``versus`` ("vs truth", "vs simulator truth" for a SITL log, "vs onboard estimator"),
``seeds``, ``seed_root``, ``filters`` (per filter the means over runs of every ``rmse_*``,
``mean_*`` and ``availability_*`` metric, and the ``mi_*``/``hmi_*`` counts),
``consistency`` (ANEES and ANIS with their bounds), ``ttests`` (``a``, ``b``, ``metric``,
``test``, ``n``, ``mean_diff``, ``ci95_low``, ``ci95_high``, ``t``, ``p_value``),
``evaluation`` (the settings), ``metrics_parquet``, ``onboard`` (a SITL log's onboard
estimate against the same truth: its ``rmse_*``, or null), ``figures`` and ``report``.
"""

import itertools
import json

import numpy as np
import polars as pl
from scipy import stats

from uavfusion.datasets.store import read_metadata, write_atomic
from uavfusion.frames import UavfusionError

DOFS = {"gps": 6, "baro": 1, "mag": 1}


def _key(col="t"):
    return (pl.col(col) * 1e6).round().cast(pl.Int64).alias("tk")


def _truth_frame(store, traj_id):
    path = store.truth_path(traj_id)
    if not path.is_file():
        path = store.reference_path(traj_id)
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
            lf = (pl.scan_parquet(str(f))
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
    def wrap(e):
        return (e + np.pi) % (2 * np.pi) - np.pi

    return lf.with_columns(
        (pl.col("pos_n") - pl.col("true_pos_n")).alias("e_n"),
        (pl.col("pos_e") - pl.col("true_pos_e")).alias("e_e"),
        (pl.col("pos_d") - pl.col("true_pos_d")).alias("e_d"),
        (pl.col("vel_n") - pl.col("true_vel_n")).alias("ev_n"),
        (pl.col("vel_e") - pl.col("true_vel_e")).alias("ev_e"),
        (pl.col("vel_d") - pl.col("true_vel_d")).alias("ev_d"),
        wrap(pl.col("roll") - pl.col("true_roll")).alias("e_roll"),
        wrap(pl.col("pitch") - pl.col("true_pitch")).alias("e_pitch"),
        wrap(pl.col("yaw") - pl.col("true_yaw")).alias("e_yaw"),
    ).with_columns((pl.col("e_n") ** 2 + pl.col("e_e") ** 2).sqrt().alias("e_h"))


def combined(parts):
    """All runs in one lazy frame (for statistics across runs and figures)."""
    return pl.concat(parts, how="diagonal_relaxed")


def _rms(expr):
    return (expr**2).mean().sqrt()


def per_run(parts, ev):
    """One row per (filter, seed) with its metrics, aggregated run file by run file."""
    kh = float(np.sqrt(-2.0 * np.log(ev.integrity_risk)))
    kv = float(stats.norm.isf(ev.integrity_risk / 2))
    rows = []
    for lf in parts:
        names = lf.collect_schema().names()
        a, b = pl.col("pos_n_std") ** 2, pl.col("pos_e_std") ** 2
        c = pl.col("pos_ne_cov") if "pos_ne_cov" in names else pl.lit(0.0)
        major = ((a + b) / 2 + (((a - b) / 2) ** 2 + c**2).sqrt()).sqrt()
        lf = lf.with_columns((kh * major).alias("hpl"), (kv * pl.col("pos_d_std")).alias("vpl"))
        rows.append(lf.select([pl.col("filter_name").first(), pl.col("filter_id").first(),
                               pl.col("seed").first(), *_aggs(ev, names)]))
    return pl.concat(pl.collect_all(rows), how="diagonal_relaxed").sort(["filter_name",
                                                                          "seed"])


def _aggs(ev, names):
    ah, av = ev.alert_limit_h_m, ev.alert_limit_v_m
    ed = pl.col("e_d").abs()
    aggs = [
        _rms(pl.col("e_n")).alias("rmse_pos_n"), _rms(pl.col("e_e")).alias("rmse_pos_e"),
        _rms(pl.col("e_d")).alias("rmse_pos_d"), _rms(pl.col("e_h")).alias("rmse_pos_h"),
        _rms(pl.col("e_d")).alias("rmse_pos_v"),
        (pl.col("e_h") ** 2 + pl.col("e_d") ** 2).mean().sqrt().alias("rmse_pos_3d"),
        (pl.col("ev_n") ** 2 + pl.col("ev_e") ** 2 + pl.col("ev_d") ** 2).mean().sqrt()
        .alias("rmse_vel_3d"),
        (_rms(pl.col("e_roll")) * 180 / np.pi).alias("rmse_roll_deg"),
        (_rms(pl.col("e_pitch")) * 180 / np.pi).alias("rmse_pitch_deg"),
        (_rms(pl.col("e_yaw")) * 180 / np.pi).alias("rmse_yaw_deg"),
        pl.col("nees").mean().alias("mean_nees"),
        (pl.col("hpl") <= ah).mean().alias("availability_h"),
        (pl.col("vpl") <= av).mean().alias("availability_v"),
        ((pl.col("e_h") > pl.col("hpl")) & (pl.col("hpl") <= ah) & (pl.col("e_h") <= ah))
        .sum().alias("mi_h"),
        ((pl.col("e_h") > ah) & (pl.col("hpl") <= ah)).sum().alias("hmi_h"),
        ((ed > pl.col("vpl")) & (pl.col("vpl") <= av) & (ed <= av)).sum().alias("mi_v"),
        ((ed > av) & (pl.col("vpl") <= av)).sum().alias("hmi_v"),
        pl.col("hpl").mean().alias("mean_hpl"), pl.col("vpl").mean().alias("mean_vpl"),
        pl.len().alias("samples"),
    ]
    for s in DOFS:
        if f"{s}_nis" in names:
            aggs.append(pl.col(f"{s}_nis").mean().alias(f"mean_nis_{s}"))
    return aggs


def ensemble_over_time(lf, every_s=1.0):
    """Ensemble RMSE (horizontal, 3D) and ANEES against time, per filter (1 s bins)."""
    return (lf.with_columns((pl.col("t") / every_s).floor().alias("tb"))
            .group_by(["filter_name", "tb"])
            .agg(pl.col("t").min().alias("t"), _rms(pl.col("e_h")).alias("rmse_h"),
                 pl.col("e_h").quantile(0.05).alias("e_h_p05"),
                 pl.col("e_h").quantile(0.95).alias("e_h_p95"),
                 pl.col("nees").mean().alias("anees"), pl.col("seed").n_unique().alias("runs"))
            .sort(["filter_name", "tb"]).collect())


def ttests(runs, metrics=("rmse_pos_h", "rmse_pos_3d")):
    """Paired t-tests (common seeds) between every pair of filters; Welch's otherwise."""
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
    return out


def consistency(runs, store, traj_id, filter_ids, seeds):
    """Average NEES and NIS over runs with their 95 % chi-square bounds."""
    out = []
    for name, fid in filter_ids:
        r = runs.filter(pl.col("filter_name") == name)
        n = r.height
        if not n:
            continue
        meta = read_metadata(store.estimates_path(traj_id, r["seed"][0], fid))
        dof = int(meta.get("nees_dof", 9))
        lo, hi = stats.chi2.ppf([0.025, 0.975], n * dof) / n
        row = {"filter": name, "runs": n, "nees_dof": dof, "anees": float(r["mean_nees"].mean()),
               "nees_low": float(lo), "nees_high": float(hi)}
        row["nees_consistent"] = bool(lo <= row["anees"] <= hi)
        for s, d in DOFS.items():
            # a filter that does not fuse the sensor has no NIS of it (null beside others')
            if f"mean_nis_{s}" in r.columns and r[f"mean_nis_{s}"].null_count() < n:
                lo, hi = stats.chi2.ppf([0.025, 0.975], n * d) / n
                row[f"anis_{s}"] = float(r[f"mean_nis_{s}"].mean())
                row[f"nis_{s}_bounds"] = [float(lo), float(hi)]
        out.append(row)
    return out


def evaluate(exp, store, traj_id, *, figures=True):
    """Evaluate an experiment; writes metrics.parquet, summary.json, figures, index.html."""
    from uavfusion.pipeline.fusion import log_sensors, make_filter, run_id

    filter_ids = []
    have = log_sensors(store, traj_id)
    for table in exp.filters:
        cfg, _ = make_filter(table, exp.source, have=have)
        filter_ids.append((cfg.name or cfg.type, run_id(cfg, exp.selection)))
    parts = scan_runs(store, traj_id, filter_ids, exp.seeds, exp.evaluation.skip_s)
    runs = per_run(parts, exp.evaluation)
    empty = runs["filter_name"].null_count()
    if empty:  # a run with no step after skip_s aggregates to a row of nulls
        raise UavfusionError(f"{empty} of {runs.height} runs of {exp.exp_id} have no estimate "
                             f"after `skip_s` = {exp.evaluation.skip_s:g} s ([evaluation] of "
                             f"{exp.source}): the flight is shorter; lower it")
    lf = combined(parts)
    exp_dir = store.root / "experiments" / exp.exp_id
    exp_dir.mkdir(parents=True, exist_ok=True)
    meta_ref = read_metadata(store.truth_path(traj_id) if store.truth_path(traj_id).is_file()
                             else store.reference_path(traj_id))
    versus = {"reference": "vs onboard estimator"}.get(meta_ref.get("kind"), "vs truth")
    if meta_ref.get("truth") == "simulator":
        versus = "vs simulator truth"
    table = runs.with_columns(pl.lit(exp.exp_id).alias("experiment"),
                              pl.lit(traj_id).alias("trajectory"), pl.lit(versus).alias("versus"))
    write_atomic(exp_dir / "metrics.parquet", lambda tmp: table.write_parquet(tmp))
    summary = {
        "experiment": exp.exp_id, "trajectory": traj_id, "versus": versus,
        "seeds": list(exp.seeds), "seed_root": exp.seed_root,
        "filters": [
            {"filter": name, "filter_id": fid, "runs": int(r.height),
             **{m: _f(r[m].mean()) for m in r.columns if m.startswith(("rmse_", "mean_",
                                                                      "availability"))},
             **{m: int(r[m].sum()) for m in ("mi_h", "hmi_h", "mi_v", "hmi_v")}}
            for name, fid in filter_ids
            for r in [runs.filter(pl.col("filter_name") == name)] if r.height],
        "consistency": consistency(runs, store, traj_id, filter_ids, exp.seeds),
        "ttests": ttests(runs),
        "evaluation": {"alert_limit_h_m": exp.evaluation.alert_limit_h_m,
                       "alert_limit_v_m": exp.evaluation.alert_limit_v_m,
                       "integrity_risk": exp.evaluation.integrity_risk,
                       "skip_s": exp.evaluation.skip_s},
        "metrics_parquet": str(exp_dir / "metrics.parquet"),
        "onboard": None,
    }
    if meta_ref.get("truth") == "simulator":  # the autopilot's estimate, scored the same way
        from uavfusion.pipeline.fusion import load_trajectory, onboard_metrics

        summary["onboard"] = onboard_metrics(store, load_trajectory(store, traj_id),
                                             exp.evaluation.skip_s)
    if figures:
        from uavfusion.pipeline.figures import make_figures, write_report

        ens = ensemble_over_time(lf)
        summary["figures"] = make_figures(exp, store, traj_id, filter_ids, lf, ens, exp_dir)
        summary["report"] = str(write_report(exp_dir, summary, runs))
    write_atomic(exp_dir / "summary.json",
                 lambda tmp: open(tmp, "w").write(json.dumps(summary, indent=2)))
    return summary, runs


def _f(v):
    """A float for JSON, NaN for a metric a filter does not have (polars gives None)."""
    return float("nan") if v is None else float(v)


def format_table(summary):
    """The readable comparison table ``uavfusion evaluate`` prints."""
    lines = [f"{summary['experiment']} on {summary['trajectory']} ({len(summary['seeds'])} "
             f"seeds, errors {summary['versus']})",
             f"{'filter':14} {'runs':>4} {'pos_h':>7} {'pos_3d':>7} {'vel':>7} {'yaw_deg':>8} "
             f"{'ANEES':>8} {'bounds':>13} {'avail_h':>8} {'HMI':>4}"]
    cons = {c["filter"]: c for c in summary["consistency"]}
    for f in summary["filters"]:
        c = cons.get(f["filter"], {})
        b = f"[{c.get('nees_low', np.nan):.1f}, {c.get('nees_high', np.nan):.1f}]"
        lines.append(f"{f['filter']:14} {f['runs']:4d} {f['rmse_pos_h']:7.2f} "
                     f"{f['rmse_pos_3d']:7.2f} {f['rmse_vel_3d']:7.3f} "
                     f"{f.get('rmse_yaw_deg', float('nan')):8.2f} {c.get('anees', np.nan):8.2f} "
                     f"{b:>13} {f['availability_h']:8.3f} {f['hmi_h'] + f['hmi_v']:4d}")
    o = summary.get("onboard")
    if o:
        lines.append(f"{'onboard':14} {'':>4} {o['rmse_pos_h']:7.2f} {o['rmse_pos_3d']:7.2f} "
                     f"{o['rmse_vel_3d']:7.3f} {o.get('rmse_yaw_deg', float('nan')):8.2f}"
                     "   (the autopilot's own estimate, same truth)")
    lines.append("paired t-tests on horizontal RMSE (a - b, 95 % CI, p):")
    for t in summary["ttests"]:
        if t["metric"] == "rmse_pos_h":
            lines.append(f"  {t['a']} - {t['b']}: {t['mean_diff']:+.3f} m "
                         f"[{t['ci95_low']:+.3f}, {t['ci95_high']:+.3f}]  p = {t['p_value']:.2g}"
                         f" ({t['test']}, n = {t['n']})")
    return "\n".join(lines)
