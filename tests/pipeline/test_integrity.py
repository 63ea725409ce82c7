"""Integrity over Monte Carlo runs: fault-free, the fraction of epochs whose error exceeds
the protection level is not above the integrity risk; under a GPS ramp the fault-free level
fails and the report says so, and the fault-aware level of a gated filter holds."""

import numpy as np
import pytest
from conftest import EXAMPLES

from uavfusion.datasets.store import Store
from uavfusion.pipeline.evaluate import evaluate, format_table
from uavfusion.pipeline.experiment import load_experiment
from uavfusion.pipeline.montecarlo import run_experiment
from uavfusion.pipeline.scoring import detectable_noncentrality

EXP = """
name = "{name}"
trajectory = "{traj}"
seeds = {{ count = 12, root = 0 }}
[sensors]
imu = {{ preset = "consumer", rate_hz = 100 }}
baro = {{ rate_hz = 10 }}
[sensors.gps]
rate_hz = 5
{fault}
[[filter]]
name = "ekf"
type = "ekf"
[[filter]]
name = "ekf_nogate"
type = "ekf"
gate_prob = 1.0
[evaluation]
skip_s = 10
alert_limit_h_m = 15
alert_limit_v_m = 25
integrity_risk = 0.01
"""
RAMP = """[[sensors.gps.fault]]
kind = "ramp"
start_s = [25, 30]
rate_mps = 0.8
azimuth_deg = 90
"""


def _run(tmp_path, name, fault, figures=True):
    f = tmp_path / f"{name}.toml"
    f.write_text(EXP.format(name=name, traj=EXAMPLES / "turn.toml", fault=fault))
    exp = load_experiment(f)
    store = Store(tmp_path / f"store_{name}")  # one generation per seed
    rep = run_experiment(exp, store, workers=1, progress=False, evaluate=False)
    summary, _ = evaluate(exp, store, rep.traj_id, figures=figures)
    return exp, store, summary, {x["filter"]: x for x in summary["filters"]}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("integrity")
    return _run(d, "clean", "", figures=False), _run(d, "ramp", RAMP)


def test_fault_free_error_above_the_level_is_within_the_integrity_risk(runs):
    """12 seeds of the turn, IR 1e-2 (HPL 3.03 sigma_major, VPL 2.58 sigma_down): the
    Clopper-Pearson interval of the fraction of scored epochs above the level reaches down
    to IR or below.  Measured: no epoch of 7,140 above either level (interval [0, 5.2e-4]):
    the EKF's position covariance is conservative here."""
    (_, _, summary, f), _ = runs
    print(format_table(summary))
    ir = summary["evaluation"]["integrity_risk"]
    for name in ("ekf", "ekf_nogate"):
        for m in ("over_hpl", "over_vpl"):
            lo, hi = f[name][f"{m}_rate_ci95"]
            assert lo <= ir, (name, m, f[name][f"{m}_rate"], lo, hi)
        assert f[name]["samples"] > 7000
        assert f[name]["hmi_h"] == 0
    # the fault-aware level is larger, so it holds too; without a gate it is infinite
    assert f["ekf"]["over_hpl_fd"] <= f["ekf"]["over_hpl"]
    assert f["ekf"]["mean_hpl_fd"] > f["ekf"]["mean_hpl"]
    assert f["ekf_nogate"]["availability_h_fd"] == 0.0
    assert f["ekf_nogate"]["hmi_h_fd"] == 0
    assert np.isinf(detectable_noncentrality(1.0, 6))


def test_under_a_gps_ramp_the_fault_free_level_fails_and_the_report_shows_it(runs):
    """A 0.8 m/s ramp east from 25-30 s: the EKF follows it (its innovations stay small),
    so the error passes the covariance level at a rate far above IR, and the alert limit
    (HMI); the printed table and the report say so.  Measured: error > HPL 0.48 of the
    7,140 epochs [0.468, 0.492], HMI 59 for both filters (with 20 seeds: 196 and 200 of
    11,900, the gate catching the ramp in 4 of 20 runs, after 19.6 s on average)."""
    _, (exp, store, summary, f) = runs
    ir = summary["evaluation"]["integrity_risk"]
    text = format_table(summary)
    print(text)
    for name in ("ekf", "ekf_nogate"):
        assert f[name]["over_hpl_rate_ci95"][0] > 10 * ir
    assert f["ekf"]["hmi_h"] > 0 and f["ekf_nogate"]["hmi_h"] > 0
    assert "integrity, horizontal" in text and "fault-aware" in text
    line = next(x for x in text.splitlines() if x.strip().startswith("ekf_nogate") and
                "error > HPL" in x)
    assert f"HMI {f['ekf_nogate']['hmi_h']} (" in line
    html = (store.root / "experiments" / exp.exp_id / "index.html").read_text()
    assert "Faults, detection, integrity" in html and "gps ramp" in html
    det = {d["filter"]: d for d in summary["detection"]}
    assert det["ekf_nogate"]["faults"]["gps ramp"]["detected"] == 0
    assert (store.root / "experiments" / exp.exp_id / "events.parquet").is_file()


def test_fault_aware_level_uses_each_filters_assumed_fix_accuracy(tmp_path):
    # a filter told its fixes are 4x noisier (R x 16) misses a bigger bias: its level is
    # wider by the white part of the fix sigma it assumes
    import polars as pl

    from uavfusion.pipeline.evaluate import fault_levels
    from uavfusion.pipeline.fusion import table_run_id

    text = EXP.format(name="scaled", traj=EXAMPLES / "turn.toml", fault="").replace(
        "gate_prob = 1.0", "measurement_noise_scale = 16.0")
    f = tmp_path / "scaled.toml"
    f.write_text(text)
    exp = load_experiment(f)
    ids = [table_run_id(t, exp.source, exp.selection) for t in exp.filters]
    levels = fault_levels(exp, ids)
    lf = pl.LazyFrame({"filter_id": [ids[0][1], ids[1][1]], "hpl": [1.0, 1.0],
                       "vpl": [1.0, 1.0], "pos_n_std": [0.5, 0.5], "pos_e_std": [0.5, 0.5],
                       "pos_d_std": [1.0, 1.0]})
    out = levels(lf).collect()
    gps = exp.sensors["gps"].params
    lam = detectable_noncentrality(0.9999, 6)
    for row, k in zip(out.iter_rows(named=True), (1.0, 4.0), strict=True):
        r_h2 = gps.pos_sigma_h_m**2 + (k * gps.pos_white_h_m) ** 2
        assert row["hpl_fd"] == pytest.approx(1.0 + np.sqrt(lam * (0.25 + r_h2)), rel=1e-12)
