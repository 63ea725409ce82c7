"""Runs at scale: estimates stored at an output rate, the compact generation encoding, the
streaming evaluation, each against the per-run path it replaces."""

import numpy as np
import polars as pl
import pytest
from conftest import EXAMPLES

from uavfusion.datasets.store import Store, file_size, read_columns, read_metadata
from uavfusion.frames import UavfusionError
from uavfusion.pipeline.evaluate import evaluate
from uavfusion.pipeline.experiment import load_experiment
from uavfusion.pipeline.fusion import make_filter, output_rate, run_fusion
from uavfusion.pipeline.montecarlo import run_experiment

EXPERIMENT = f"""
name = "rates"
trajectory = "{EXAMPLES / 'turn.toml'}"
seeds = {{ count = 3, root = 3 }}
[sensors]
imu = {{ preset = "consumer", rate_hz = 100 }}
gps = {{ rate_hz = 5 }}
baro = {{ rate_hz = 10 }}
[[filter]]
name = "every_step"
type = "ekf"
[[filter]]
name = "at_10hz"
type = "ekf"
output_rate_hz = 10
[[filter]]
name = "kf_10hz"
type = "kf"
output_rate_hz = 10
[evaluation]
skip_s = 5
"""


@pytest.fixture(scope="module")
def rates(tmp_path_factory):
    d = tmp_path_factory.mktemp("rates")
    f = d / "rates.toml"
    f.write_text(EXPERIMENT)
    exp = load_experiment(f)
    store = Store(d / "store")
    report = run_experiment(exp, store, workers=1, progress=False)
    assert len(report.done) == 9 and not report.failed
    summary, runs = evaluate(exp, store, report.traj_id, figures=False)
    return exp, store, report.traj_id, summary, runs


def _files(store, traj_id, name):
    return sorted((store.root / "estimates" / f"trajectory={traj_id}").glob(
        f"seed=*/filter={name}-*/estimates.parquet"))


def test_stored_rows_are_those_of_every_step(rates):
    """The 10 Hz table is the every-step table's rows at the grid times and at the updates,
    bit for bit, a fraction of its size."""
    exp, store, traj_id, _, _ = rates
    full, ten = _files(store, traj_id, "every_step"), _files(store, traj_id, "at_10hz")
    assert len(full) == len(ten) == 3
    for a, b in zip(full, ten, strict=True):
        ca, cb = read_columns(a), read_columns(b)
        assert read_metadata(b)["output_rate_hz"] == 10.0
        assert read_metadata(a)["output_rate_hz"] is None
        j = np.searchsorted(ca["t"], cb["t"])
        np.testing.assert_array_equal(ca["t"][j], cb["t"])
        assert set(ca) == set(cb)
        for c in ca:
            np.testing.assert_array_equal(ca[c][j], cb[c], err_msg=c)
        # every update of the full table is kept, and every 10 Hz grid time
        upd = np.isfinite(ca["gps_nis"]) | np.isfinite(ca["baro_nis"])
        assert np.isin(ca["t"][upd], cb["t"]).all()
        grid = np.arange(np.ceil(ca["t"][0] * 10), np.floor(ca["t"][-1] * 10) + 1) / 10
        assert np.abs(cb["t"][np.searchsorted(cb["t"], grid).clip(0, len(cb["t"]) - 1)]
                      - grid).max() < 1e-3
        # a fraction of its size (fixed point: the steps at 100 Hz delta-encode better
        # than those at 10 Hz, 3.6x on this flight where float32 gave 4x and more)
        assert 3 * file_size(b) < file_size(a)


@pytest.mark.parametrize("gps", [
    # an outage, rejections and GPS resets (R x 0.02)
    {"rate_hz": 5.0, "outages": ((20.0, 35.0),), "r": 0.02},
    # fixes off the 10 Hz grid, and no fix in the first 0.6 s: the first step stored is
    # the segment's, which no grid time and no update keeps
    {"rate_hz": 4.0, "outages": ((0.0, 0.6),), "r": 1.0}])
def test_the_ekf_told_its_output_rate_stores_the_rows_of_every_step(rates, gps):
    """The EKF given the output rate writes only the rows stored (the kernel skips the
    others): the stored table is that of every step's run at exactly the rows the output
    rate keeps of it, bit for bit, none missing."""
    from uavfusion.pipeline.fusion import output_rows
    from uavfusion.sensors.config import Selection

    exp, store, traj_id, _, _ = rates
    sel = {**exp.selection, "gps": Selection(rate_hz=gps["rate_hz"], outages=gps["outages"])}
    table = {"type": "ekf", "measurement_noise_scale": gps["r"]}
    seed = exp.seeds[0]
    full = run_fusion(store, traj_id, seed, table, selection=sel, write=False)
    ten = run_fusion(store, traj_id, seed, {**table, "output_rate_hz": 10}, selection=sel,
                     write=False)
    ca, cb = full.columns, ten.columns
    if gps["r"] < 1.0:
        assert full.output.extras["gps_reset"].any() and full.output.rejected["gps"].any()
    assert len(ten.output.t) == len(cb["t"]) < len(ca["t"]) / 3  # only those rows made
    j = output_rows(full.output, 10.0)
    np.testing.assert_array_equal(ca["t"][j], cb["t"])
    assert set(ca) == set(cb)
    for c in ca:
        np.testing.assert_array_equal(ca[c][j], cb[c], err_msg=c)


def test_the_evaluation_of_10hz_estimates_equals_that_of_every_step(rates):
    """At the score rate the evaluation scores the same rows: every per-run metric equal."""
    _, _, _, summary, runs = rates
    a = runs.filter(pl.col("filter_name") == "every_step").sort("seed")
    b = runs.filter(pl.col("filter_name") == "at_10hz").sort("seed")
    assert a.height == b.height == 3
    for c in a.columns:
        if c in ("filter_name", "filter_id"):
            continue
        x, y = a[c].to_numpy(), b[c].to_numpy()
        if x.dtype.kind == "f":
            np.testing.assert_allclose(x, y, rtol=1e-12, atol=0, err_msg=c)
        else:
            np.testing.assert_array_equal(x, y, err_msg=c)
    cons = {c["filter"]: c for c in summary["consistency"]}
    for k, v in cons["every_step"].items():
        if k != "filter" and not isinstance(v, str | bool) and v is not None:
            # numbers (and the intervals' lists of them) to 1e-12: the sums run in polars'
            # thread order
            assert cons["at_10hz"][k] == pytest.approx(v, rel=1e-12, nan_ok=True), k
        else:
            assert cons["at_10hz"][k] == v or k == "filter", k


def test_output_rate_is_validated_and_part_of_the_run_id(rates, tmp_path):
    exp, store, traj_id, _, _ = rates
    for bad in (-1, 0, "fast", True):
        with pytest.raises(UavfusionError, match="`output_rate_hz` in .* must be a positive"):
            make_filter({"type": "ekf", "output_rate_hz": bad}, "x.toml")
    assert output_rate({"type": "ekf"}) is None
    a = run_fusion(store, traj_id, 3, {"type": "ekf", "output_rate_hz": 10}, write=False)
    b = run_fusion(store, traj_id, 3, {"type": "ekf", "output_rate_hz": 20}, write=False)
    c = run_fusion(store, traj_id, 3, {"type": "ekf"}, write=False)
    assert len({a.filter_id, b.filter_id, c.filter_id}) == 3
    assert len(a.columns["t"]) < len(b.columns["t"]) < len(c.columns["t"])


def _generation_store(root, src, traj_id, seeds, config, how):
    """A copy of ``src``'s trajectory with ``seeds`` generated ``how``: "fixed" (format 2),
    "float32" (format 1) or "float64" (the model's output as it is)."""
    import shutil

    from uavfusion.datasets.store import table_from_columns, write_table
    from uavfusion.pipeline.generate import generate_seed, write_seed
    from uavfusion.pipeline.truth.simulate import load_truth

    store = Store(root)
    for sub in ("trajectories", "truth", "forces"):
        shutil.copytree(src.root / sub, store.root / sub)
    truth = load_truth(store, traj_id)
    for seed in seeds:
        if how == "float64":
            for name, cols in generate_seed(truth, traj_id, seed, config).items():
                meta = {"kind": "measurements", "trajectory": traj_id, "seed": seed,
                        "sensor": name, "config_hash": config[name].config_hash,
                        "config": config[name].model_toml()}
                write_table(store.measurement_path(traj_id, seed, name),
                            table_from_columns(cols, meta))
        else:
            write_seed(store, traj_id, seed, config, truth, None, fixed=how == "fixed")
    return store


def test_fixed_point_generation_gives_the_metrics_of_the_float64_one(rates, tmp_path):
    """A run on the fixed-point generation against one on the model's float64 output: every
    metric within 2e-5 (relative), as close as the float32 generation of format 1 is
    (measured on the racetrack: 6e-6 and 7e-6); the format-1 store still reads."""
    exp, store, traj_id, _, _ = rates
    seeds = [3, 4]
    runs = {how: _generation_store(tmp_path / how, store, traj_id, seeds, exp.sensors, how)
            for how in ("fixed", "float32", "float64")}
    size = {how: file_size(s.seed_dir(traj_id, 3)) for how, s in runs.items()}
    assert size["fixed"] < 0.45 * size["float32"]
    worst = {"fixed": 0.0, "float32": 0.0}
    for seed in seeds:
        m = {how: run_fusion(s, traj_id, seed, {"type": "ekf"}, selection=exp.selection,
                             write=False).metrics for how, s in runs.items()}
        for k, v in m["float64"].items():
            if isinstance(v, float) and np.isfinite(v):
                for how in worst:
                    worst[how] = max(worst[how], abs(m[how][k] - v) / abs(v))
    assert 0 < worst["fixed"] < 2e-5 and worst["float32"] < 2e-5, worst


def test_a_newer_store_format_fails_in_one_line(rates, tmp_path):
    import pyarrow.parquet as pq

    exp, store, traj_id, _, _ = rates
    s = _generation_store(tmp_path / "s", store, traj_id, [3], exp.sensors, "fixed")
    p = s.measurement_path(traj_id, 3, "imu")
    t = pq.read_table(p)
    pq.write_table(t.replace_schema_metadata({**t.schema.metadata,
                                              b"uavfusion.store_format": b"3"}), p)
    with pytest.raises(UavfusionError, match=r"imu.parquet: generation format 3 is newer "
                                             r"than this uavfusion reads \(2\): upgrade it"):
        run_fusion(s, traj_id, 3, {"type": "ekf"}, selection=exp.selection, write=False)


def _same(a, b, path=""):
    """Summaries equal: numbers to 1e-12 (the streaming sums run in another order), the
    rest exactly."""
    if isinstance(a, dict):
        assert set(a) == set(b), path
        for k in a:
            _same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _same(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and not isinstance(b, bool):
        assert b == pytest.approx(a, rel=1e-12, abs=1e-300, nan_ok=True), path
    else:
        assert a == b, path


def test_the_streaming_evaluation_equals_the_evaluation_of_every_run_at_once(rates):
    """Two runs a batch (three filters: EKF every step and at 10 Hz, KF: other columns)
    against every run at once: the same metrics table and summary."""
    exp, store, traj_id, _, _ = rates
    whole, runs_whole = evaluate(exp, store, traj_id, figures=False, batch_runs=None)
    streamed, runs_streamed = evaluate(exp, store, traj_id, figures=False, batch_runs=2)
    assert runs_whole.columns == runs_streamed.columns and runs_whole.height == 9
    for c in runs_whole.columns:
        x, y = runs_whole[c].to_numpy(), runs_streamed[c].to_numpy()
        if x.dtype.kind == "f":
            np.testing.assert_allclose(y, x, rtol=1e-12, atol=0, err_msg=c)
        else:
            np.testing.assert_array_equal(y, x, err_msg=c)
    assert {c["filter"] for c in whole["consistency"]} == {"every_step", "at_10hz", "kf_10hz"}
    _same(whole, streamed)


def test_streaming_with_one_filter_on_the_grid_and_one_off_in_one_batch(tmp_path):
    """Files of one schema, a filter stepping off the 10 Hz grid beside one on it, with NaN
    NIS between updates and a repeated epoch key: stream_runs against per_run and
    consistency over every row."""
    from uavfusion.datasets.store import table_from_columns, write_table
    from uavfusion.pipeline.evaluate import (
        consistency,
        per_run,
        scan_runs,
        score_grid,
        stream_runs,
    )
    from uavfusion.pipeline.experiment import Evaluation

    rng = np.random.default_rng(5)
    store = Store(tmp_path / "s")
    traj = "synthetic-000000"
    files = []
    for fid, t0, dt in (("on-1", 0.0, 0.01), ("off-1", 0.05, 0.1)):
        for seed in (0, 1, 2):
            t = t0 + np.arange(int(30 / dt)) * dt
            if fid == "on-1":
                t = np.insert(t, 500, t[500])  # a repeated step: one epoch key twice
            n = len(t)
            cols = {"t": t, **{c: rng.normal(0, 1, n) for c in (
                "err_pos_n", "err_pos_e", "err_pos_d", "err_vel_n", "err_vel_e", "err_vel_d",
                "err_roll", "err_pitch", "err_yaw")},
                "pos_n_std": np.full(n, 1.0), "pos_e_std": np.full(n, 1.5),
                "pos_d_std": np.full(n, 2.0), "pos_ne_cov": np.full(n, 0.1),
                "nees": rng.chisquare(9, n), "gps_nis": np.where(np.arange(n) % 7 == 0,
                                                                 rng.chisquare(6, n), np.nan),
                "gps_reset": np.zeros(n, bool)}
            p = store.estimates_path(traj, seed, fid)
            write_table(p, table_from_columns(cols, {"kind": "estimates", "nees_dof": 9},
                                              float32={c for c in cols if c != "t"}))
            files.append((fid.split("-")[0], fid, seed, p))
    ev = Evaluation(skip_s=1.0)
    ids = [("on", "on-1"), ("off", "off-1")]
    parts, grid = score_grid(scan_runs(store, traj, ids, [0, 1, 2], ev.skip_s),
                             ev.score_rate_hz)
    whole = per_run(parts, ev)
    runs, epochs, grid2 = stream_runs(files, ev, batch_runs=4)
    assert grid2 == grid and grid["filters"]["off"]["scored_at"] == "own steps"
    assert grid["filters"]["on"]["scored_at"] == "grid"
    for c in whole.columns:
        x, y = whole[c].to_numpy(), runs[c].to_numpy()
        if x.dtype.kind == "f":
            np.testing.assert_allclose(y, x, rtol=1e-12, err_msg=c)
        else:
            np.testing.assert_array_equal(y, x, err_msg=c)
    a = consistency(whole, store, traj, ids, [0, 1, 2], lf=pl.concat(parts, how="diagonal"))
    b = consistency(runs, store, traj, ids, [0, 1, 2], epochs=epochs)
    _same(a, b)
    assert a[0]["nees_epochs"] > 250 and a[1]["nis_gps_epochs"] > 30


def test_fixed_point_estimates_read_back_to_their_resolution(rates):
    """Format 3: every column of :data:`ESTIMATES_STEPS` comes back as the in-memory value
    within half its step (NaN where it was NaN), polars' decoding equals ``read_columns``'s,
    and the columns not stored (Euler angles, geodetic position) are derived by
    ``read_estimates`` to the quaternion's and the position's resolution."""
    import pyarrow.parquet as pq

    from uavfusion.datasets.store import fixed_point_exprs, fixed_point_steps
    from uavfusion.pipeline import fusion as F

    exp, store, traj_id, _, _ = rates
    for table in ({"type": "ekf"}, {"type": "kf"}):
        res = run_fusion(store, traj_id, 3, table, selection=exp.selection)
        meta = read_metadata(res.path)
        assert meta["store_format"] == 3
        steps = meta["fixed_point"]
        back = F.read_estimates(res.path)
        assert set(back) == set(res.columns)
        assert {"t", "pos_n", "err_pos_n", "nees", "gps_nis"} <= set(steps)
        assert not set(F.NOT_STORED) & set(pq.read_schema(res.path).names)
        for c, x in res.columns.items():
            x, y = np.asarray(x), back[c]
            if x.dtype.kind != "f":
                np.testing.assert_array_equal(y, x, err_msg=c)
                continue
            np.testing.assert_array_equal(np.isnan(y), np.isnan(x), err_msg=c)
            ok = np.isfinite(x)
            if c in steps:  # rounded to the step
                assert np.all(np.abs(y[ok] - x[ok]) <= 0.5 * steps[c] * (1 + 1e-9)
                              + 1e-15 * np.abs(x[ok])), c
            elif c in ("roll", "pitch", "yaw"):  # from the quaternion of step 1e-7
                d = np.angle(np.exp(1j * (y[ok] - x[ok])))
                assert np.abs(d).max(initial=0) < 1e-6, c
            elif c in ("lat", "lon"):  # deg, from a position of step 1e-4 m
                assert np.abs(y[ok] - x[ok]).max(initial=0) < 1e-8, c
            elif c == "alt":
                assert np.abs(y[ok] - x[ok]).max(initial=0) < 1e-4, c
            else:  # no declared step: float32
                np.testing.assert_allclose(y[ok], x[ok], rtol=2**-23, err_msg=c)
        # the evaluation's polars decoding, nulls as NaN
        df = pl.read_parquet(res.path).with_columns(
            *fixed_point_exprs(fixed_point_steps(pq.read_metadata(res.path).metadata)))
        for c in steps:
            np.testing.assert_array_equal(df[c].to_numpy(), back[c], err_msg=c)


def test_fixed_point_estimates_leave_the_metrics_of_float32_ones(rates, tmp_path,
                                                                 monkeypatch):
    """The same runs stored as format 3 (fixed point) and as format 2 (float32, the Euler
    angles stored): every per-run metric (RMSE, mean NEES and NIS, protection levels)
    within 1e-6 relative, the integrity and reset counts and the summary's consistency
    verdicts equal; a format-2 store still evaluates."""
    import shutil

    from uavfusion.pipeline import fusion as F

    exp, store, traj_id, _, _ = rates
    stores = {}
    for fmt in (2, 3):
        s = Store(tmp_path / f"f{fmt}")
        for sub in ("trajectories", "truth", "forces", "measurements"):
            shutil.copytree(store.root / sub, s.root / sub)
        stores[fmt] = s
    with monkeypatch.context() as m:  # format 2's writer
        m.setattr(F, "ESTIMATES_STEPS", ())
        m.setattr(F, "ESTIMATES_FORMAT", 2)
        m.setattr(F, "NOT_STORED", ("lat", "lon", "alt"))
        F._step_of.cache_clear()
        for seed in exp.seeds:
            for table in exp.filters:
                F.run_fusion(stores[2], traj_id, seed, table, source=exp.source,
                             selection=exp.selection)
    F._step_of.cache_clear()
    for seed in exp.seeds:
        for table in exp.filters:
            F.run_fusion(stores[3], traj_id, seed, table, source=exp.source,
                         selection=exp.selection)
    old_file = next((stores[2].root / "estimates").rglob("estimates.parquet"))
    assert "roll" in read_columns(old_file) and read_metadata(old_file)["store_format"] == 2
    out = {fmt: evaluate(exp, s, traj_id, figures=False) for fmt, s in stores.items()}
    a, b = out[2][1], out[3][1]
    assert a.height == b.height == 9
    from uavfusion.pipeline.evaluate import INTEGRITY_COUNTS

    worst = 0.0
    for c in a.columns:
        x, y = a[c].to_numpy(), b[c].to_numpy()
        if c in INTEGRITY_COUNTS or x.dtype.kind != "f":
            np.testing.assert_array_equal(y, x, err_msg=c)
            continue
        ok = np.isfinite(x)
        np.testing.assert_array_equal(np.isfinite(y), ok, err_msg=c)
        rel = np.abs(y[ok] - x[ok]) / np.maximum(np.abs(x[ok]), 1e-300)
        worst = max(worst, rel.max(initial=0.0))
        assert rel.max(initial=0.0) <= 1e-6, (c, rel.max())
    assert worst > 0  # the formats do differ
    for ca, cb in zip(out[2][0]["consistency"], out[3][0]["consistency"], strict=True):
        for k, v in ca.items():
            if isinstance(v, str | bool):
                assert cb[k] == v, k
    assert F.read_estimates(old_file)["roll"].dtype == np.float64


def test_derived_euler_angles_are_nan_only_where_the_quaternion_is(tmp_path):
    """A quaternion column with one missing row (a gap) keeps the Euler angles of the others."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from uavfusion.pipeline.fusion import read_estimates

    half = np.sqrt(0.5)
    q = np.array([[0, 0, 0, 1.0], [np.nan] * 4, [0, 0, half, half]])
    path = tmp_path / "estimates.parquet"
    pq.write_table(pa.table({"t": [0.0, 0.1, 0.2], **{f"q_{a}": q[:, i]
                                                      for i, a in enumerate("xyzw")}}), path)
    cols = read_estimates(path, ["t", "roll", "yaw"])
    np.testing.assert_allclose(cols["yaw"][[0, 2]], [0.0, np.pi / 2], atol=1e-12)
    assert np.isnan(cols["yaw"][1]) and np.isnan(cols["roll"][1])
