"""Experiments: statistics against scipy/numpy, reproducibility over executors, resume after
a kill, figures and report, bad experiment files."""

import json
import signal
import subprocess
import sys
import time

import numpy as np
import polars as pl
import pytest
from conftest import EXAMPLES
from polars.testing import assert_frame_equal
from scipy import stats

from uavfusion.datasets.store import Store, read_columns, read_metadata
from uavfusion.pipeline.cli import main
from uavfusion.pipeline.evaluate import evaluate
from uavfusion.pipeline.experiment import load_experiment
from uavfusion.pipeline.montecarlo import run_experiment

SMALL = f"""
name = "small"
trajectory = "{EXAMPLES / 'turn.toml'}"
seeds = {{ count = 4, root = 7 }}
[sensors]
imu = {{ preset = "consumer", rate_hz = 100 }}
gps = {{ rate_hz = 5 }}
baro = {{ rate_hz = 10 }}
[[filter]]
name = "ekf"
type = "ekf"
[[filter]]
name = "kf"
type = "kf"
[evaluation]
skip_s = 5
alert_limit_h_m = 10
alert_limit_v_m = 15
"""


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    d = tmp_path_factory.mktemp("exp")
    f = d / "small.toml"
    f.write_text(SMALL)
    exp = load_experiment(f)
    store = Store(d / "store")
    report = run_experiment(exp, store, workers=2, progress=False)
    summary, runs = evaluate(exp, store, report.traj_id)
    return exp, store, report, summary, runs, f


def test_jobs_and_metrics_file(small):
    exp, store, report, summary, runs, _ = small
    assert len(report.done) == 8 and not report.failed
    table = pl.read_parquet(store.root / "experiments" / exp.exp_id / "metrics.parquet")
    assert table.height == 8
    assert set(table["filter_name"]) == {"ekf", "kf"} and set(table["seed"]) == {7, 8, 9, 10}


def _scored(t, exp):
    """The steps scored: after skip_s, within 1 ms of a time of the 10 Hz grid."""
    rate = exp.evaluation.score_rate_hz
    return (t >= exp.evaluation.skip_s) & (np.abs(t - np.round(t * rate) / rate) <= 1e-3)


def test_rmse_equals_numpy_on_estimates_and_truth(small):
    exp, store, report, summary, runs, _ = small
    truth = read_columns(store.truth_path(report.traj_id))
    row = runs.filter((pl.col("filter_name") == "ekf") & (pl.col("seed") == 8)).row(0,
                                                                                  named=True)
    est = read_columns(store.estimates_path(report.traj_id, 8, row["filter_id"]))
    k = _scored(est["t"], exp)  # the 100 Hz EKF scored at 10 Hz
    assert k.sum() == row["samples"] and k.sum() < 0.11 * len(k)
    j = np.searchsorted(truth["t"], est["t"][k] - 1e-9)
    # the stored errors are the stored estimate less the truth, each to its resolution
    # (fixed point: position 1e-4 m, its error 1e-5 m)
    for a in "ned":
        e = est[f"pos_{a}"][k] - truth[f"pos_{a}"][j]
        assert np.abs(est[f"err_pos_{a}"][k] - e).max() <= 0.5 * (1e-4 + 1e-5) * (1 + 1e-6)
    # the evaluation reads those errors (fixed point, 1e-5 m): numpy on them gives its RMSE
    eh = np.hypot(est["err_pos_n"][k], est["err_pos_e"][k])
    ed = est["err_pos_d"][k]
    assert row["rmse_pos_h"] == pytest.approx(np.sqrt(np.mean(eh**2)), rel=1e-7)
    assert row["rmse_pos_3d"] == pytest.approx(np.sqrt(np.mean(eh**2 + ed**2)), rel=1e-7)
    assert row["mean_nees"] == pytest.approx(np.mean(est["nees"][k]), rel=1e-6)
    m = est["t"] >= exp.evaluation.skip_s  # the NIS: every update, on the grid or not
    assert row["mean_nis_gps"] == pytest.approx(np.nanmean(est["gps_nis"][m]), rel=1e-6)


def test_p_values_equal_scipy_on_the_stored_metrics(small):
    exp, store, report, summary, _, _ = small
    table = pl.read_parquet(store.root / "experiments" / exp.exp_id / "metrics.parquet")
    a = table.filter(pl.col("filter_name") == "ekf").sort("seed")["rmse_pos_h"].to_numpy()
    b = table.filter(pl.col("filter_name") == "kf").sort("seed")["rmse_pos_h"].to_numpy()
    ref = stats.ttest_rel(a, b)
    t = next(x for x in summary["ttests"] if x["metric"] == "rmse_pos_h")
    assert (t["a"], t["b"], t["test"]) == ("ekf", "kf", "paired")
    assert t["p_value"] == pytest.approx(ref.pvalue, rel=1e-12)
    assert t["mean_diff"] == pytest.approx(np.mean(a - b), rel=1e-12)
    lo, hi = stats.t.interval(0.95, len(a) - 1, loc=np.mean(a - b), scale=stats.sem(a - b))
    assert (t["ci95_low"], t["ci95_high"]) == pytest.approx((lo, hi), rel=1e-12)


def test_nees_bounds_are_chi_square_quantiles(small):
    _, _, _, summary, _, _ = small
    for c in summary["consistency"]:
        dof = 9 if c["filter"] == "ekf" else 6
        assert c["nees_dof"] == dof and c["runs"] == 4
        lo, hi = stats.chi2.ppf([0.025, 0.975], 4 * dof) / 4
        assert (c["nees_low"], c["nees_high"]) == pytest.approx((lo, hi))


def _strict_json(text):
    def refuse(constant):
        raise ValueError(f"not JSON: {constant}")

    return json.loads(text, parse_constant=refuse)


def test_anis_is_finite_and_the_mean_of_the_updates(small):
    # NIS is NaN between updates: ANIS is the mean over runs of each run's mean over its
    # updates, not NaN
    exp, store, report, summary, runs, _ = small
    cons = {c["filter"]: c for c in summary["consistency"]}
    for name in ("ekf", "kf"):
        r = runs.filter(pl.col("filter_name") == name)
        means = {}
        for s in ("gps", "baro"):
            per_run = []
            for seed, fid in zip(r["seed"], r["filter_id"], strict=True):
                est = read_columns(store.estimates_path(report.traj_id, seed, fid))
                nis = est[f"{s}_nis"][est["t"] >= exp.evaluation.skip_s]
                if name == "ekf":  # the case of the fault (the KF writes baro epochs only)
                    assert np.isnan(nis).any()
                per_run.append(np.mean(nis[~np.isnan(nis)]))
            means[s] = np.mean(per_run)
            assert np.isfinite(cons[name][f"anis_{s}"])
            assert cons[name][f"anis_{s}"] == pytest.approx(means[s], rel=1e-6)
        f = next(f for f in summary["filters"] if f["filter"] == name)
        assert f["mean_nis_gps"] == pytest.approx(means["gps"], rel=1e-6)


def test_summary_json_is_strict_json(small):
    exp, store, _, _, _, _ = small
    out = _strict_json((store.root / "experiments" / exp.exp_id / "summary.json").read_text())
    kf = next(f for f in out["filters"] if f["filter"] == "kf")
    assert kf["rmse_yaw_deg"] is None  # the KF estimates no attitude: null, not NaN
    assert out["evaluation"]["score_rate_hz"] == 10


def test_consistency_per_epoch_and_over_runs(small):
    _, _, _, summary, runs, _ = small
    for c in summary["consistency"]:
        x = runs.filter(pl.col("filter_name") == c["filter"])["mean_nees"].to_numpy()
        assert c["nees_epochs"] >= 600  # the 10 Hz grid over 64 s after skip_s, all 4 runs
        assert c["nees_epoch_fraction"] + c["nees_epochs_above"] + c["nees_epochs_below"] == (
            pytest.approx(1.0))
        lo, hi = stats.t.interval(0.95, 3, loc=x.mean(), scale=stats.sem(x))
        assert c["nees_mean_ci95"] == pytest.approx([lo, hi])
        assert c["nees_consistent"] == (c["nees_verdict"] == "consistent")
        for s in ("gps", "baro"):
            assert c[f"nis_{s}_epochs"] > 0 and f"nis_{s}_verdict" in c
    # GPS updates at 5 Hz: as many GPS NIS epochs as fixes after skip_s, baro twice as many
    ekf = next(c for c in summary["consistency"] if c["filter"] == "ekf")
    assert ekf["nis_baro_epochs"] == pytest.approx(2 * ekf["nis_gps_epochs"], abs=2)


def test_t_tests_carry_holm_adjusted_p_values(small):
    _, _, _, summary, _, _ = small
    tt = sorted(summary["ttests"], key=lambda t: t["p_value"])
    assert len(tt) == 2
    m = len(tt)
    assert tt[0]["p_holm"] == pytest.approx(min(1.0, m * tt[0]["p_value"]))
    assert all(t["p_holm"] >= t["p_value"] for t in tt)
    assert all(a["p_holm"] <= b["p_holm"] for a, b in zip(tt, tt[1:], strict=False))


def test_pooled_rmse_beside_the_mean_of_run_rmses(small):
    _, _, _, summary, runs, _ = small
    for f in summary["filters"]:
        r = runs.filter(pl.col("filter_name") == f["filter"])
        for m in ("rmse_pos_h", "rmse_pos_3d", "rmse_vel_3d"):
            assert f[m] == pytest.approx(r[m].mean())
            assert f[f"{m}_pooled"] == pytest.approx(np.sqrt(np.mean(r[m].to_numpy() ** 2)))
            assert f[f"{m}_pooled"] >= f[m]


def test_kf_and_ekf_scored_at_the_same_instants(small):
    # the KF writes rows at its aiding epochs (10 Hz), the EKF at every IMU step (100 Hz):
    # both are scored on the 10 Hz grid
    from uavfusion.pipeline.evaluate import scan_runs, score_grid

    exp, store, report, summary, runs, _ = small
    ekf, kf = (runs.filter(pl.col("filter_name") == n).sort("seed") for n in ("ekf", "kf"))
    assert ekf["samples"].to_list() == kf["samples"].to_list()
    ids = [(n, r["filter_id"][0]) for n, r in (("ekf", ekf), ("kf", kf))]
    parts, grid = score_grid(scan_runs(store, report.traj_id, ids, [7], exp.evaluation.skip_s),
                             exp.evaluation.score_rate_hz)
    t = [lf.filter(pl.col("scored")).collect()["t"].to_numpy() for lf in parts]
    assert len(t[0]) == len(t[1]) > 600
    np.testing.assert_allclose(t[0], t[1], atol=1e-6)
    g = summary["evaluation"]["score_grid"]
    assert g["rate_hz"] == 10 and {f["scored_at"] for f in g["filters"].values()} == {"grid"}


def test_gps_resets_are_counted_when_the_estimates_have_them(small, tmp_path):
    import shutil

    import pyarrow as pa
    import pyarrow.parquet as pq

    from uavfusion.pipeline.evaluate import format_table

    exp, store, report, _, runs, _ = small
    other = Store(tmp_path / "resets")
    shutil.copytree(store.root, other.root)
    for fid in runs.filter(pl.col("filter_name") == "ekf")["filter_id"].unique():
        for seed in exp.seeds:
            f = other.estimates_path(report.traj_id, seed, fid)
            t = pq.read_table(f)
            tt = read_columns(f, ["t"])["t"]  # s (stored as counts of 1 ns)
            # two resets after skip_s (one off the 10 Hz grid), one before it
            reset = np.isin(np.round(tt * 100), [300, 1203, 2500])
            if "gps_reset" in t.column_names:  # the filters store their own (none here)
                assert not np.any(t.column("gps_reset").to_numpy())
                t = t.drop_columns(["gps_reset"])
            pq.write_table(t.append_column("gps_reset", pa.array(reset)), f)
    summary, r = evaluate(exp, other, report.traj_id, figures=False)
    f = {x["filter"]: x for x in summary["filters"]}
    assert f["ekf"]["resets"] == 2 * len(exp.seeds) and f["kf"]["resets"] == 0  # none here
    assert r.filter(pl.col("filter_name") == "ekf")["resets"].to_list() == [2] * 4
    assert "resets" in format_table(summary)
    # every filter counts its resets now: none in the unmodified runs
    plain = evaluate(exp, store, report.traj_id, figures=False)[0]
    assert [x["resets"] for x in plain["filters"]] == [0, 0]


def test_integrity_counts_follow_their_definitions(small):
    exp, store, report, summary, runs, _ = small
    row = runs.filter(pl.col("filter_name") == "ekf").row(0, named=True)
    est = read_columns(store.estimates_path(report.traj_id, row["seed"], row["filter_id"]))
    truth = read_columns(store.truth_path(report.traj_id))
    k = _scored(est["t"], exp)
    j = np.searchsorted(truth["t"], est["t"][k] - 1e-9)
    eh = np.hypot(est["pos_n"][k] - truth["pos_n"][j], est["pos_e"][k] - truth["pos_e"][j])
    a, b, c = est["pos_n_std"][k] ** 2, est["pos_e_std"][k] ** 2, est["pos_ne_cov"][k]
    major = np.sqrt((a + b) / 2 + np.sqrt(((a - b) / 2) ** 2 + c**2))
    hpl = np.sqrt(-2 * np.log(exp.evaluation.integrity_risk)) * major
    al = exp.evaluation.alert_limit_h_m
    assert row["availability_h"] == pytest.approx(np.mean(hpl <= al))
    assert row["mi_h"] == np.sum((eh > hpl) & (hpl <= al) & (eh <= al))
    assert row["hmi_h"] == np.sum((eh > al) & (hpl <= al))
    assert row["mean_hpl"] == pytest.approx(hpl.mean(), rel=1e-6)
    assert row["mi_h_rate"] == pytest.approx(row["mi_h"] / k.sum())
    f = next(f for f in summary["filters"] if f["filter"] == "ekf")
    r = runs.filter(pl.col("filter_name") == "ekf")
    assert f["samples"] == r["samples"].sum()
    assert f["hmi_h_rate"] == pytest.approx(r["hmi_h"].sum() / r["samples"].sum())


def test_figures_exist_and_the_report_links_them(small):
    exp, store, _, summary, _, _ = small
    d = store.root / "experiments" / exp.exp_id
    html = (d / "index.html").read_text()
    assert len(summary["figures"]) >= 7
    import matplotlib.image as mpimg

    for name, rel in summary["figures"].items():
        p = d / rel
        assert p.stat().st_size > 10_000, name
        img = mpimg.imread(p)
        assert img.shape[0] > 300 and img.std() > 0.05, name  # not a blank canvas
        assert rel in html


def test_same_metrics_with_one_worker_and_with_dask(small, tmp_path):
    exp, _, _, _, runs, f = small
    cols = ["filter_name", "seed", "rmse_pos_h", "rmse_pos_3d", "mean_nees", "mi_h"]
    for kind, workers in (("local", 1), ("dask", 2)):
        store = Store(tmp_path / kind)
        rep = run_experiment(exp, store, workers=workers, executor_kind=kind, progress=False)
        assert not rep.failed, rep.failed
        _, other = evaluate(exp, store, rep.traj_id, figures=False)
        assert_frame_equal(other.select(cols), runs.select(cols), check_exact=True)


def test_kept_workers_serve_the_next_run_with_the_same_metrics(small, tmp_path):
    from uavfusion.pipeline import montecarlo

    exp, _, _, _, runs, _ = small
    cols = ["filter_name", "seed", "rmse_pos_h", "rmse_pos_3d", "mean_nees", "mi_h"]
    pools = []
    try:
        for i in range(2):
            store = Store(tmp_path / f"kept{i}")
            rep = run_experiment(exp, store, workers=2, progress=False, keep_workers=True)
            assert not rep.failed and len(rep.done) == 8, rep.failed
            pools.append(montecarlo._POOLS[2])
            _, other = evaluate(exp, store, rep.traj_id, figures=False)
            assert_frame_equal(other.select(cols), runs.select(cols), check_exact=True)
        assert pools[0] is pools[1]  # the second run started no worker
        # without keep_workers the pool is dropped after the run
        run_experiment(exp, Store(tmp_path / "kept2"), workers=2, progress=False)
        assert 2 not in montecarlo._POOLS
    finally:
        montecarlo.shutdown_workers()
    assert not montecarlo._POOLS


def test_resume_after_a_kill_gives_the_same_metrics(small, tmp_path):
    exp, _, _, _, runs, f = small
    big = tmp_path / "big.toml"
    big.write_text(SMALL.replace("count = 4, root = 7", "count = 4, root = 7"))
    st = tmp_path / "killed"
    cmd = [sys.executable, "-m", "uavfusion.pipeline.cli", "--store", str(st), "run", str(big),
           "--workers", "1", "--json"]
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                         start_new_session=True)
    t0 = time.monotonic()
    while time.monotonic() - t0 < 120:  # kill once some, not all, jobs are done
        if len(list((st / "estimates").rglob("estimates.parquet"))) >= 2:
            break
        time.sleep(0.05)
    import os

    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    done = len(list((st / "estimates").rglob("estimates.parquet")))
    assert 1 <= done < 8
    main(["--store", str(st), "run", str(big), "--workers", "1", "--json"])
    store = Store(st)
    rep = run_experiment(exp, store, workers=1, progress=False)
    assert len(rep.skipped) == 8 and not rep.done
    _, other = evaluate(exp, store, rep.traj_id, figures=False)
    cols = ["filter_name", "seed", "rmse_pos_h", "rmse_pos_3d", "mean_nees"]
    assert_frame_equal(other.select(cols), runs.select(cols), check_exact=True)
    assert not list(st.rglob("*.tmp")), "a partial file was left in the store"


def test_adding_a_filter_runs_only_the_new_jobs(small, tmp_path):
    exp, store, _, _, _, _ = small
    f = tmp_path / "more.toml"
    f.write_text(SMALL.replace('name = "small"', 'name = "small_more"')
                 + '\n[[filter]]\nname = "ekf_mistuned"\ntype = "ekf"\n'
                 "process_noise_scale = 0.01\n")
    rep = run_experiment(load_experiment(f), store, workers=1, progress=False)
    assert len(rep.done) == 4 and len(rep.skipped) == 8


def test_an_overconfident_filter_fails_the_per_epoch_band(small, tmp_path):
    # a process noise 100 times too small: NEES far above its dof at most epochs; the EKF
    # as configured stays inside its per-epoch band at >= 90 % of them
    import shutil

    _, store, _, _, _, _ = small
    other = Store(tmp_path / "over")
    shutil.copytree(store.root, other.root)  # the other filters' runs are done there
    f = tmp_path / "over.toml"
    f.write_text(SMALL.replace('name = "small"', 'name = "small_over"')
                 + '\n[[filter]]\nname = "ekf_mistuned"\ntype = "ekf"\n'
                 "process_noise_scale = 0.01\n")
    exp = load_experiment(f)
    rep = run_experiment(exp, other, workers=1, progress=False)
    summary, _ = evaluate(exp, other, rep.traj_id, figures=False)
    c = {x["filter"]: x for x in summary["consistency"]}
    assert c["ekf"]["nees_epoch_fraction"] >= 0.9 and c["ekf"]["nees_consistent"]
    bad = c["ekf_mistuned"]
    assert bad["nees_epoch_fraction"] < 0.5 and bad["nees_epochs_above"] > 0.4
    # over the 4 runs the t-interval may still reach 9 (measured [8.6, 39.2]: the runs'
    # means spread 17-30); the epochs out of the band lie above it, all of them
    assert bad["nees_verdict"] == "overconfident" and bad["anees"] > bad["nees_high"]


def test_runs_made_by_other_code_are_stale(small, tmp_path):
    # a run's metadata carries the hash of the code that made it; a resumed experiment
    # re-runs what other code made rather than mixing two versions' numbers
    import shutil

    import pyarrow.parquet as pq

    from uavfusion.datasets.store import read_metadata
    from uavfusion.pipeline.fusion import code_key
    from uavfusion.pipeline.montecarlo import plan

    exp, store, report, _, _, _ = small
    other = Store(tmp_path / "copy")
    shutil.copytree(store.root, other.root)
    jobs, todo = plan(exp, other, report.traj_id)
    assert len(jobs) == 8 and not todo
    job = jobs[0]
    f = other.estimates_path(report.traj_id, job.seed, job.filter_id)
    t = pq.read_table(f)
    assert read_metadata(f)["code"] == code_key()
    meta = {**t.schema.metadata, b"uavfusion.code": b"0123456789ab"}
    pq.write_table(t.replace_schema_metadata(meta), f)
    _, todo = plan(exp, other, report.traj_id)
    assert [(j.seed, j.filter_id) for j in todo] == [(job.seed, job.filter_id)]


@pytest.mark.parametrize("edit, expect", [
    (("[evaluation]", "[evaluation]\nalert_limit = 3"), "unknown key `alert_limit` in "
                                                        "[evaluation]"),
    (('type = "kf"', 'type = "kff"'), "unknown filter type `kff`"),
    (("count = 4, root = 7", "count = 0, root = 7"), "`seeds`"),
    (("count = 4, root = 7", "count = 2, root = -1"), "`seeds`"),
    (('name = "kf"\ntype = "kf"', 'name = "ekf"\ntype = "kf"'), "used twice"),
    (("gps = { rate_hz = 5 }", "gps = { rate_hz = 5, sigma = 2 }"), "unknown key `sigma`"),
])
def test_bad_experiment_files_fail_before_any_job(tmp_path, capsys, edit, expect):
    bad = tmp_path / "bad.toml"
    assert edit[0] in SMALL
    bad.write_text(SMALL.replace(edit[0], edit[1], 1))
    with pytest.raises(SystemExit) as exc:
        main(["--store", str(tmp_path / "s"), "run", str(bad)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert expect in err and "\n" not in err and "bad.toml" in err
    assert not (tmp_path / "s").exists()


def test_evaluate_by_name_and_json_schema(small, capsys):
    exp, store, _, _, _, _ = small
    main(["--store", str(store.root), "evaluate", "small", "--json"])
    out = _strict_json(capsys.readouterr().out)  # strict: a NaN would raise
    assert out["experiment"] == exp.exp_id
    for key in ("filters", "consistency", "ttests", "figures", "report", "metrics_parquet",
                "evaluation", "versus"):
        assert key in out
    assert out["versus"] == "vs truth"


def test_stored_errors_give_the_metrics_of_a_join_to_the_truth(small, tmp_path):
    """Estimates written before the errors were stored are joined to the truth: the same
    per-run metrics either way."""
    import shutil

    from uavfusion.datasets.store import table_from_columns, write_table
    from uavfusion.pipeline.fusion import read_estimates

    exp, store, report, _, runs, _ = small
    old = Store(tmp_path / "old")
    shutil.copytree(store.root, old.root)
    files = list((old.root / "estimates").rglob("estimates.parquet"))
    assert len(files) >= 8  # the experiment's 8 runs (and what other tests added)
    for f in files:  # as written then: floats, the Euler angles stored, no errors
        meta = read_metadata(f)
        cols = read_estimates(f)
        assert "err_pos_n" in cols
        cols = {c: v for c, v in cols.items() if not c.startswith("err_")
                and c not in ("lat", "lon", "alt")}
        meta = {k: v for k, v in meta.items() if k not in ("fixed_point", "version")}
        write_table(f, table_from_columns(cols, meta, float32={  # what the join reads
            "vel_n", "vel_e", "vel_d", "q_x", "q_y", "q_z", "q_w", "roll", "pitch", "yaw"}))
    _, joined = evaluate(exp, old, report.traj_id, figures=False)
    assert joined.height == runs.height == 8
    # tolerances: the stored errors and the estimates the join takes are each rounded to
    # their resolution (fixed point: position 1e-4 m, its error 1e-5 m; velocity 1e-5 m/s,
    # its error 1e-6 m/s, then float32 here: 2^-24 of 70 m/s; the quaternion 1e-7, the
    # Euler angles from it then float32: 2^-24 of pi rad): an RMSE moves by at most the
    # RMS of the roundings
    for c, rtol, atol in (("rmse_pos_h", 1e-7, 0.5 * 1.1e-4 * 2**0.5),
                          ("rmse_pos_3d", 1e-7, 0.5 * 1.1e-4 * 3**0.5),
                          ("rmse_vel_3d", 1e-7, (0.5 * 1.1e-5 + 70 * 2**-24) * 3**0.5),
                          ("rmse_yaw_deg", 1e-7, np.degrees(1e-6 + np.pi * 2**-24)),
                          ("mean_nees", 1e-12, 0)):
        a, b = runs[c].to_numpy(), joined[c].to_numpy()
        assert np.array_equal(np.isfinite(a), np.isfinite(b)) and np.isfinite(b).sum() >= 4
        np.testing.assert_allclose(a[np.isfinite(b)], b[np.isfinite(b)], rtol=rtol, atol=atol)
    assert runs["samples"].to_list() == joined["samples"].to_list()


LOG_EXPERIMENT = """
name = "on_a_log"
trajectory = "{traj}"
seeds = [0]
[evaluation]
skip_s = 1
[[filter]]
name = "ekf"
type = "ekf"
sensors = ["imu", "gps", "baro"]
[[filter]]
name = "ekf_mag"
type = "ekf"
[[filter]]
name = "kf"
type = "kf"
"""


def test_experiment_on_an_imported_log(tmp_path, capsys):
    # a log's measurements are its own: no [sensors] needed, seed 0 only; filters with and
    # without the magnetometer side by side (the one without has no mag NIS); a filter that
    # names no sensors fuses all the log has that it can (ekf_mag: the magnetometer too)
    from conftest import ROOT

    from uavfusion.frames import UavfusionError
    from uavfusion.pipeline.importer import import_log

    store = Store(tmp_path / "s")
    traj_id, _ = import_log(ROOT / "tests" / "data" / "real_vtol_ground_sample_small.ulg",
                            store)
    f = tmp_path / "log.toml"
    f.write_text(LOG_EXPERIMENT.format(traj=traj_id))
    rep = run_experiment(load_experiment(f), store, workers=1, progress=False)
    assert len(rep.done) == 3 and not rep.failed
    summary, runs = evaluate(load_experiment(f), store, traj_id, figures=False)
    assert summary["versus"] == "vs onboard estimator" and summary["onboard"] is None
    cons = {c["filter"]: c for c in summary["consistency"]}
    assert "anis_mag" in cons["ekf_mag"] and "anis_mag" not in cons["ekf"]
    long_skip = tmp_path / "skip.toml"  # the log holds 6.5 s of flight
    long_skip.write_text(LOG_EXPERIMENT.format(traj=traj_id).replace("skip_s = 1", "skip_s = 10"))
    with pytest.raises(UavfusionError, match="`skip_s` = 10 s"):
        evaluate(load_experiment(long_skip), store, traj_id, figures=False)
    for bad, expect in (("seeds = [0]", "seeds = [1]"), "seed 0 only"), (
            ("[[filter]]\nname = \"ekf\"\n", "[sensors]\nimu = { preset = \"consumer\" }\n"
             "[[filter]]\nname = \"ekf\"\n"), "`preset` models a sensor"):
        g = tmp_path / "bad.toml"
        g.write_text(LOG_EXPERIMENT.format(traj=traj_id).replace(*bad))
        before = sorted((store.root / "experiments").iterdir())
        with pytest.raises(SystemExit):
            main(["--store", str(store.root), "run", str(g)])
        err = capsys.readouterr().err.strip()
        assert expect in err and "bad.toml" in err and "\n" not in err
        assert sorted((store.root / "experiments").iterdir()) == before


# -- a damaged store heals ----------------------------------------------------------------
RUN_COLS = ["filter_name", "seed", "rmse_pos_h", "rmse_pos_3d", "mean_nees", "mi_h"]


def _copy(small, tmp_path, name):
    import shutil

    exp, store, report, _, runs, f = small
    other = Store(tmp_path / name)
    shutil.copytree(store.root, other.root)
    return exp, other, report.traj_id, runs, f


def _truncate(path, keep=0.5):
    data = path.read_bytes()
    path.write_bytes(data[:int(len(data) * keep)])


def _columns(path):
    """A Parquet file's column data (not its bytes): name -> numpy array."""
    import pyarrow.parquet as pq

    t = pq.read_table(path)
    return {c: t.column(c).to_numpy() for c in t.column_names}


def _same_columns(a, b):
    assert list(a) == list(b)
    for c in a:
        assert a[c].dtype == b[c].dtype and a[c].tobytes() == b[c].tobytes(), c


def test_a_truncated_estimates_file_is_re_run_on_resume(small, tmp_path, capsys):
    # today: "Parquet magic bytes not found in footer" from pyarrow, out of plan()
    exp, store, traj_id, runs, _ = _copy(small, tmp_path, "trunc")
    row = runs.filter((pl.col("filter_name") == "ekf") & (pl.col("seed") == 9)).row(
        0, named=True)
    f = store.estimates_path(traj_id, 9, row["filter_id"])
    _truncate(f)
    capsys.readouterr()
    rep = run_experiment(exp, store, workers=1, progress=False)
    assert rep.done == [f"seed=9/filter={row['filter_id']}"] and len(rep.skipped) == 7
    assert not rep.failed
    line = f"re-running {f}: unreadable (Parquet magic bytes not found in footer)"
    assert rep.healed == [line]
    assert capsys.readouterr().err.strip().splitlines() == [line]
    _, other = evaluate(exp, store, rep.traj_id, figures=False)
    assert_frame_equal(other.select(RUN_COLS), runs.select(RUN_COLS), check_exact=True)


def test_an_empty_estimates_file_is_re_run_via_the_cli(small, tmp_path, capsys):
    exp, store, traj_id, runs, f = _copy(small, tmp_path, "empty")
    row = runs.filter((pl.col("filter_name") == "kf") & (pl.col("seed") == 7)).row(
        0, named=True)
    est = store.estimates_path(traj_id, 7, row["filter_id"])
    est.write_bytes(b"")
    capsys.readouterr()
    main(["--store", str(store.root), "run", str(f), "--workers", "1", "--json"])
    out = capsys.readouterr()
    assert json.loads(out.out)["jobs"]["done"] == 1
    assert out.err.strip() == (f"re-running {est}: unreadable (Parquet file size is 0 "
                               "bytes)")


def test_an_unreadable_generation_is_regenerated_bit_identical(small, tmp_path):
    exp, store, traj_id, runs, _ = _copy(small, tmp_path, "gen")
    imu, gps = store.measurement_path(traj_id, 8, "imu"), store.measurement_path(traj_id, 10,
                                                                                 "gps")
    before = {p: (_columns(p), read_metadata(p)) for p in (imu, gps)}
    _truncate(imu, 0.9)
    gps.write_bytes(b"PAR1" + b"\0" * 64)  # a bad footer
    rep = run_experiment(exp, store, workers=1, progress=False)
    assert [h.split(":")[0] for h in rep.healed] == [f"regenerating {imu}",
                                                     f"regenerating {gps}"]
    for p, (cols, meta) in before.items():
        _same_columns(_columns(p), cols)
        assert read_metadata(p) == meta
    # the same generation: its config hash unchanged, every job's estimates still current
    assert not rep.done and len(rep.skipped) == 8
    _, other = evaluate(exp, store, rep.traj_id, figures=False)
    assert_frame_equal(other.select(RUN_COLS), runs.select(RUN_COLS), check_exact=True)


def test_an_unreadable_truth_is_re_simulated(small, tmp_path):
    exp, store, traj_id, runs, _ = _copy(small, tmp_path, "truth")
    truth = store.truth_path(traj_id)
    cols = _columns(truth)
    _truncate(truth, 0.3)
    rep = run_experiment(exp, store, workers=1, progress=False)
    assert rep.healed == [f"re-simulating {truth}: unreadable (Parquet magic bytes not found "
                          "in footer)"]
    _same_columns(_columns(truth), cols)
    assert not rep.done and len(rep.skipped) == 8


def test_datasets_verify_repair_end_to_end(small, tmp_path, capsys):
    exp, store, traj_id, runs, _ = _copy(small, tmp_path, "repair")
    st = str(store.root)
    row = runs.filter((pl.col("filter_name") == "ekf") & (pl.col("seed") == 10)).row(
        0, named=True)
    est = store.estimates_path(traj_id, 10, row["filter_id"])
    baro = store.measurement_path(traj_id, 7, "baro")
    forces = store.forces_path(traj_id)
    originals = {p: _columns(p) for p in (baro, forces)}
    baro_hash = read_metadata(baro)["config_hash"]
    _truncate(est)
    baro.write_bytes(b"")
    _truncate(forces, 0.8)
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:  # without --repair: a report, nothing changed
        main(["--store", st, "datasets", "verify"])
    assert exc.value.code == 1
    out = capsys.readouterr().out
    assert out.count("unreadable") == 3 and "3 problems" in out
    assert est.stat().st_size > 0 and baro.stat().st_size == 0

    main(["--store", st, "datasets", "verify", "--repair"])  # no SystemExit: all repaired
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 4 and lines[-1].endswith("3 repaired, 0 problems left")
    assert sorted(x.split(":")[0] for x in lines[:3]) == sorted([
        f"deleted {est}", f"regenerated {baro} from seed 7 (baro config {baro_hash})",
        f"re-simulated {forces} from {store.spec_path(traj_id)}"])
    assert not est.exists()
    for p, cols in originals.items():
        _same_columns(_columns(p), cols)
    main(["--store", st, "datasets", "verify"])
    assert "0 problems" in capsys.readouterr().out
    assert not list(store.root.rglob("*.tmp"))
    rep = run_experiment(exp, store, workers=1, progress=False)
    assert rep.done == [f"seed=10/filter={row['filter_id']}"] and len(rep.skipped) == 7
    _, other = evaluate(exp, store, rep.traj_id, figures=False)
    assert_frame_equal(other.select(RUN_COLS), runs.select(RUN_COLS), check_exact=True)


@pytest.mark.parametrize("uri", ["foo://b/x", "http://host/store", "zip://a.zip"])
def test_a_store_uri_not_understood_is_refused_in_one_line(small, tmp_path, capsys,
                                                          monkeypatch, uri):
    *_, f = small
    monkeypatch.chdir(tmp_path)
    before = sorted(tmp_path.iterdir())
    with pytest.raises(SystemExit) as exc:
        main(["--store", uri, "run", str(f), "--workers", "1"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and uri in err and f"`{uri.split(':')[0]}://` is not a" in err
    assert sorted(tmp_path.iterdir()) == before  # no folder named `s3:` or any other


def test_a_damaged_sensor_the_experiment_does_not_generate_is_regenerated(small, tmp_path):
    # a magnetometer generated for seed 8 by another experiment: this one's runs depend on
    # it (the generation key reads every sensor of the seed), so it is regenerated too,
    # from the config hash its seed's estimates name
    from uavfusion.pipeline.generate import generate_seeds
    from uavfusion.sensors.config import sensors_from_dict

    exp, store, traj_id, runs, _ = _copy(small, tmp_path, "mag")
    generate_seeds(store, traj_id, [8], sensors_from_dict({"mag": {}}, "mag.toml"))
    assert len(run_experiment(exp, store, workers=1, progress=False).done) == 2
    mag = store.measurement_path(traj_id, 8, "mag")
    cols = _columns(mag)
    _truncate(mag)
    rep = run_experiment(exp, store, workers=1, progress=False)
    assert rep.healed == [f"regenerating {mag}: unreadable (Parquet magic bytes not found in "
                          "footer)"]
    _same_columns(_columns(mag), cols)
    assert not rep.done and len(rep.skipped) == 8
