"""The evaluation's statistics on synthetic tables: Holm-Bonferroni, the per-epoch NEES band
and t-interval verdict, the scoring grid, the one HPL, strict JSON."""

import json

import numpy as np
import polars as pl
import pytest
from scipy import stats

from uavfusion.pipeline.evaluate import (
    epoch_band,
    holm,
    score_grid,
    t_interval,
    verdict,
)
from uavfusion.pipeline.experiment import Evaluation
from uavfusion.pipeline.jsonout import dumps
from uavfusion.pipeline.scoring import protection_levels


def _strict(text):
    def refuse(c):
        raise ValueError(f"not JSON: {c}")

    return json.loads(text, parse_constant=refuse)


def test_holm_adjusted_p_values():
    # by hand: sorted 0.01, 0.03, 0.04 (m = 3) -> 0.03, max(0.03, 0.06), max(0.06, 0.04)
    np.testing.assert_allclose(holm([0.01, 0.04, 0.03, np.nan]), [0.03, 0.06, 0.06, np.nan])
    p = np.random.default_rng(3).uniform(0, 0.2, 12)
    adj = holm(p)
    order = np.argsort(p)
    assert np.all(adj >= p) and np.all(adj <= 1)
    assert np.all(np.diff(adj[order]) >= 0)  # same order as the raw p-values
    assert adj[order[0]] == pytest.approx(12 * p[order[0]])


def _nees_runs(rng, scale, runs=20, epochs=400, dof=9):
    """NEES of `runs` independent runs at `epochs` common epochs (10 Hz), chi2(dof) times
    `scale`: 1 for a consistent filter, 2 for one whose covariance is half the true one."""
    nees = scale * rng.chisquare(dof, (runs, epochs))
    return pl.DataFrame({"seed": np.repeat(np.arange(runs), epochs),
                         "tk_ms": np.tile(np.arange(epochs) * 100, runs),
                         "nees": nees.ravel()}).lazy(), nees


@pytest.mark.parametrize("scale, inside, expect", [(1.0, (0.92, 0.98), "consistent"),
                                                   (2.0, (0.0, 0.05), "overconfident"),
                                                   (0.6, (0.0, 0.05), "underconfident")])
def test_epoch_band_and_verdict(scale, inside, expect):
    rng = np.random.default_rng(11)
    lf, nees = _nees_runs(rng, scale)
    band = epoch_band(lf, "nees", 9, 20)
    assert band["epochs"] == 400
    assert inside[0] <= band["inside"] <= inside[1]
    # the band is chi2(N dof) / N of the 20-run average
    lo, hi = stats.chi2.ppf([0.025, 0.975], 180) / 20
    avg = nees.mean(axis=0)
    assert band["inside"] == pytest.approx(np.mean((avg >= lo) & (avg <= hi)))
    assert band["above"] == pytest.approx(np.mean(avg > hi))
    ci = t_interval(nees.mean(axis=1))
    lo_t, hi_t = stats.t.interval(0.95, 19, loc=nees.mean(), scale=stats.sem(nees.mean(axis=1)))
    assert ci == pytest.approx((lo_t, hi_t))
    assert verdict(band, ci, 9) == expect


def test_epoch_band_skips_missing_values_and_thin_epochs():
    # NIS-like: NaN between updates; an epoch with fewer than half the runs is not tested
    rng = np.random.default_rng(5)
    lf, nees = _nees_runs(rng, 1.0, runs=10, epochs=50, dof=6)
    df = lf.collect().with_columns(
        pl.when(pl.col("tk_ms") % 200 == 0).then(pl.col("nees")).otherwise(np.nan)
        .alias("nees"))
    df = df.filter(~((pl.col("tk_ms") == 400) & (pl.col("seed") < 6)))  # 4 of 10 runs there
    band = epoch_band(df.lazy(), "nees", 6, 10)
    assert band["epochs"] == 24  # 25 update epochs, one with 4 runs left out


def _run(name, seed, t):
    n = len(t)
    return pl.DataFrame({"t": t, "filter_name": [name] * n, "seed": [seed] * n,
                         "e_n": np.ones(n)}).lazy()


def test_every_filter_scored_at_the_same_instants():
    t_imu = np.arange(500, 3001) * 0.01  # 100 Hz steps from 5 s, with float round-off
    t_aid = np.arange(25, 151) * 0.2  # 5 Hz GPS epochs
    t_aid = np.sort(np.concatenate([t_aid, np.arange(50, 300, 2) * 0.1 + 0.1]))  # + baro
    parts = [_run("ekf", s, t_imu) for s in (1, 2)] + [_run("kf", s, t_aid) for s in (1, 2)]
    out, grid = score_grid(parts, 10.0)
    times = {}
    for lf in out:
        d = lf.filter(pl.col("scored")).collect()
        times.setdefault(d["filter_name"][0], []).append(d["tk_ms"].to_numpy())
    np.testing.assert_array_equal(times["ekf"][0], times["kf"][0])
    np.testing.assert_array_equal(np.diff(times["ekf"][0]), 100)
    assert grid["filters"]["ekf"]["scored_at"] == "grid" and grid["rate_hz"] == 10.0
    assert grid["filters"]["kf"]["coverage"] == pytest.approx(1.0)


def test_grid_fallbacks():
    # a filter without a row at the grid times is scored at its own steps, and says so
    off = _run("pf", 1, np.arange(100) * 0.1 + 0.05)
    on = _run("ekf", 1, np.arange(1000) * 0.01)
    out, grid = score_grid([off, on], 10.0)
    assert grid["filters"]["pf"]["scored_at"] == "own steps" and "note" in grid["filters"]["pf"]
    assert out[0].collect()["scored"].all()
    assert out[1].collect()["scored"].sum() == 100
    # an imported log with jittered timestamps: not on the grid, every filter at its steps
    rng = np.random.default_rng(2)
    jitter = np.arange(1000) * 0.01 + rng.uniform(-4e-3, 4e-3, 1000)
    out, grid = score_grid([_run("ekf", 0, np.sort(jitter)), _run("kf", 0, np.arange(50) * 0.2)],
                           10.0, is_log=True)
    assert {g["scored_at"] for g in grid["filters"].values()} == {"own steps"}
    assert "imported log" in grid["note"] and not any("note" in g for g in grid["filters"].values())
    assert all(lf.collect()["scored"].all() for lf in out)


def test_one_hpl_from_the_major_semi_axis():
    # a covariance elongated along the N-E diagonal: the major semi-axis is well above
    # max(sigma_N, sigma_E), which a per-axis HPL would use
    ev = Evaluation(integrity_risk=1e-7)
    sn, se, c = np.array([2.0, 1.0]), np.array([2.0, 3.0]), np.array([3.6, 0.0])
    lf = pl.DataFrame({"pos_n_std": sn, "pos_e_std": se, "pos_ne_cov": c,
                       "pos_d_std": [1.0, 1.0]}).lazy()
    got = protection_levels(lf, ev).collect()
    P = np.array([[[sn[i] ** 2, c[i]], [c[i], se[i] ** 2]] for i in range(2)])
    major = np.sqrt(np.linalg.eigvalsh(P)[:, -1])
    k = np.sqrt(-2 * np.log(1e-7))
    np.testing.assert_allclose(got["hpl"].to_numpy(), k * major, rtol=1e-12)
    assert got["hpl"][0] > 1.35 * k * 2.0  # not k max(sigma_N, sigma_E)
    np.testing.assert_allclose(got["vpl"].to_numpy(), stats.norm.isf(0.5e-7), rtol=1e-12)


def test_json_writer_is_strict():
    obj = {"a": float("nan"), "b": [np.float32(1.5), np.inf, -np.inf], "c": np.int64(3),
           "d": (np.array([1.0, np.nan]), True), "e": None}
    assert _strict(dumps(obj)) == {"a": None, "b": [1.5, None, None], "c": 3,
                                   "d": [[1.0, None], True], "e": None}


def test_score_rate_is_validated():
    from uavfusion.frames.config import FieldError

    for bad in (0.0, -1.0, float("nan"), 1000.0):
        with pytest.raises(FieldError):
            Evaluation(score_rate_hz=bad)


def test_slowly_correlated_consistent_errors_are_not_called_inconsistent():
    # review: 20 runs of a 60 s flight (10 Hz) whose NEES components are AR(1) with a 30 s
    # correlation time (the GPS error's scale): the fixed 90 %-of-epochs rule called such a
    # consistent filter "inconsistent over time" in 20 % of trials; with the margin over
    # the effective number of epochs it must be rare
    import polars as pl

    from uavfusion.pipeline.evaluate import epoch_band, t_interval, verdict

    rng = np.random.default_rng(11)
    runs, epochs, dof = 20, 600, 9
    a = np.exp(-0.1 / 30.0)
    bad = 0
    trials = 40
    for _ in range(trials):
        e = np.empty((runs, epochs, dof))
        e[:, 0] = rng.normal(size=(runs, dof))
        w = rng.normal(size=(runs, epochs, dof)) * np.sqrt(1 - a * a)
        for k in range(1, epochs):
            e[:, k] = a * e[:, k - 1] + w[:, k]
        nees = np.sum(e**2, axis=2)
        lf = pl.DataFrame({"seed": np.repeat(np.arange(runs), epochs),
                           "tk_ms": np.tile(np.arange(epochs) * 100, runs),
                           "nees": nees.ravel()}).lazy()
        band = epoch_band(lf, "nees", dof, runs)
        v = verdict(band, t_interval(nees.mean(axis=1)), dof)
        bad += v != "consistent"
    assert bad / trials <= 0.12, bad / trials


def test_the_verdict_names_the_side_the_epochs_out_of_band_lie_on():
    from uavfusion.pipeline.evaluate import verdict

    def band(inside, above, below):
        return {"inside": inside, "above": above, "below": below, "threshold": 0.9}

    # the t-interval reaches dof (few, spread runs); the epochs say which way
    assert verdict(band(0.29, 0.71, 0.0), (8.6, 39.2), 9) == "overconfident"
    assert verdict(band(0.85, 0.01, 0.14), (7.0, 9.5), 9) == "underconfident"
    assert verdict(band(0.5, 0.25, 0.25), (8.0, 10.0), 9) == "inconsistent over time"
    assert verdict(band(0.95, 0.03, 0.02), (8.0, 10.0), 9) == "consistent"
    assert verdict(band(0.5, 0.5, 0.0), (9.5, 12.0), 9) == "overconfident"  # the t-test
    assert verdict(band(0.5, 0.0, 0.5), (9.5, 12.0), 9) == "overconfident"  # comes first
