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

from uavfusion.datasets.store import Store, read_columns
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


def test_rmse_equals_numpy_on_estimates_and_truth(small):
    exp, store, report, summary, runs, _ = small
    truth = read_columns(store.truth_path(report.traj_id))
    row = runs.filter((pl.col("filter_name") == "ekf") & (pl.col("seed") == 8)).row(0,
                                                                                  named=True)
    est = read_columns(store.estimates_path(report.traj_id, 8, row["filter_id"]))
    k = est["t"] >= exp.evaluation.skip_s
    j = np.searchsorted(truth["t"], est["t"][k] - 1e-9)
    eh = np.hypot(est["pos_n"][k] - truth["pos_n"][j], est["pos_e"][k] - truth["pos_e"][j])
    ed = est["pos_d"][k] - truth["pos_d"][j]
    assert row["rmse_pos_h"] == pytest.approx(np.sqrt(np.mean(eh**2)), rel=1e-9)
    assert row["rmse_pos_3d"] == pytest.approx(np.sqrt(np.mean(eh**2 + ed**2)), rel=1e-9)
    assert row["mean_nees"] == pytest.approx(np.mean(est["nees"][k]), rel=1e-6)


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


def test_integrity_counts_follow_their_definitions(small):
    exp, store, report, summary, runs, _ = small
    row = runs.filter(pl.col("filter_name") == "ekf").row(0, named=True)
    est = read_columns(store.estimates_path(report.traj_id, row["seed"], row["filter_id"]))
    truth = read_columns(store.truth_path(report.traj_id))
    k = est["t"] >= exp.evaluation.skip_s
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


def test_runs_made_by_other_code_are_stale(small, tmp_path):
    # a run's metadata carries the hash of the code that made it; a resumed experiment
    # re-runs what other code made rather than mixing two versions' numbers
    import shutil

    import pyarrow.parquet as pq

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
    assert t.schema.metadata[b"uavfusion.code"].decode() == code_key()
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
    out = json.loads(capsys.readouterr().out)
    assert out["experiment"] == exp.exp_id
    for key in ("filters", "consistency", "ttests", "figures", "report", "metrics_parquet",
                "evaluation", "versus"):
        assert key in out
    assert out["versus"] == "vs truth"


def test_stored_errors_give_the_metrics_of_a_join_to_the_truth(small, tmp_path):
    """Estimates written before the errors were stored are joined to the truth: the same
    per-run metrics either way."""
    import shutil

    import pyarrow.parquet as pq

    exp, store, report, _, runs, _ = small
    old = Store(tmp_path / "old")
    shutil.copytree(store.root, old.root)
    files = list((old.root / "estimates").rglob("estimates.parquet"))
    assert len(files) >= 8  # the experiment's 8 runs (and what other tests added)
    for f in files:
        t = pq.read_table(f)
        assert "err_pos_n" in t.column_names
        pq.write_table(t.drop([c for c in t.column_names if c.startswith("err_")]), f)
    _, joined = evaluate(exp, old, report.traj_id, figures=False)
    assert joined.height == runs.height == 8
    # tolerances: the stored errors are float32 (2^-24 relative); the join takes velocity
    # and Euler angles from their float32 columns (2^-24 of 70 m/s and of pi rad)
    for c, rtol, atol in (("rmse_pos_h", 1e-7, 0), ("rmse_pos_3d", 1e-7, 0),
                          ("rmse_vel_3d", 1e-7, 70 * 2**-24),
                          ("rmse_yaw_deg", 1e-7, np.degrees(np.pi * 2**-24)),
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
[[filter]]
name = "ekf_mag"
type = "ekf"
sensors = ["imu", "gps", "baro", "mag"]
[[filter]]
name = "kf"
type = "kf"
"""


def test_experiment_on_an_imported_log(tmp_path, capsys):
    # a log's measurements are its own: no [sensors] needed, seed 0 only; filters with and
    # without the magnetometer side by side (the one without has no mag NIS)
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
