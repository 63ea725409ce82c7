"""RTS smoothing through the pipeline: ``uavfusion fuse --smooth``, ``smooth = true`` in an
experiment (scored as filters ``<name>-rts``, resumed with their filter's job), and the
KF's smoother equal to filterpy's ``rts_smoother`` on the same records."""

import json

import numpy as np
import pytest
from conftest import EXAMPLES

from uavfusion.datasets.store import Store, read_metadata
from uavfusion.filters.smoother import rts
from uavfusion.frames import UavfusionError
from uavfusion.pipeline.cli import main
from uavfusion.pipeline.evaluate import evaluate
from uavfusion.pipeline.experiment import load_experiment
from uavfusion.pipeline.fusion import load_streams, load_trajectory, make_filter, run_fusion
from uavfusion.pipeline.montecarlo import plan, run_experiment

EXP = f"""
name = "smoothed"
trajectory = "{EXAMPLES / 'turn.toml'}"
seeds = [3, 4]
smooth = true
[sensors]
imu = {{ preset = "consumer", rate_hz = 100 }}
gps = {{ rate_hz = 5, outages = [[20, 40]] }}
baro = {{ rate_hz = 10 }}
[[filter]]
name = "ekf"
type = "ekf"
[[filter]]
name = "kf"
type = "kf"
[evaluation]
skip_s = 5
[record]
rrd = "none"
"""


@pytest.fixture(scope="module")
def smoothed(tmp_path_factory):
    d = tmp_path_factory.mktemp("smooth_exp")
    f = d / "smoothed.toml"
    f.write_text(EXP)
    exp = load_experiment(f)
    store = Store(d / "store")
    report = run_experiment(exp, store, workers=1, progress=False, evaluate=False)
    return exp, store, report, f


def test_experiment_scores_the_smoothed_runs_as_filters(smoothed):
    exp, store, report, _ = smoothed
    assert not report.failed and len(report.done) == 4  # 2 filters x 2 seeds, one job each
    summary, runs = evaluate(exp, store, report.traj_id, figures=False)
    by = {r["filter"]: r for r in summary["filters"]}
    assert set(by) == {"ekf", "ekf-rts", "kf", "kf-rts"}
    for name in ("ekf", "kf"):  # the outage in the turn: the smoother bridges it
        assert by[f"{name}-rts"]["rmse_pos_h"] < by[name]["rmse_pos_h"], by
        assert by[f"{name}-rts"]["runs"] == 2
    tt = {(t["a"], t["b"]) for t in summary["ttests"]}
    assert ("ekf", "ekf-rts") in tt or ("ekf-rts", "ekf") in tt
    for seed in exp.seeds:
        fid = [j for j in plan(exp, store, report.traj_id)[0] if j.name == "ekf"][0].filter_id
        meta = read_metadata(store.estimates_path(report.traj_id, seed, fid + "-rts"))
        assert meta["smoothed"] == fid and meta["filter_name"] == "ekf-rts"


def test_a_resumed_smoothed_experiment_runs_nothing_again(smoothed):
    exp, store, report, _ = smoothed
    jobs, todo = plan(exp, store, report.traj_id)
    assert len(jobs) == 4 and todo == []
    # a smoothed file missing: its filter's job runs again
    j = jobs[0]
    store.estimates_path(report.traj_id, j.seed, j.filter_id + "-rts").unlink()
    _, todo = plan(exp, store, report.traj_id)
    assert [t.key for t in todo] == [j.key]


def test_smooth_key_is_in_the_experiment_id_only_when_set(smoothed, tmp_path):
    exp, _, _, f = smoothed
    other = tmp_path / "plain.toml"
    other.write_text(EXP.replace("smooth = true\n", ""))
    plain = load_experiment(other)
    assert plain.exp_id != exp.exp_id and not plain.smooth and exp.smooth
    assert "smooth = true" not in plain.text and "smooth = true" in exp.text
    bad = tmp_path / "bad.toml"
    bad.write_text(EXP.replace("smooth = true", 'smooth = "yes"'))
    with pytest.raises(UavfusionError, match="`smooth` at the top level"):
        load_experiment(bad)


def test_cli_fuse_smooth(smoothed, capsys):
    _, store, report, _ = smoothed
    main(["--store", str(store.root), "fuse", report.traj_id, "--seed", "3", "--filter",
          "ekf", "--smooth", "--json"])
    info = json.loads(capsys.readouterr().out)
    sm = info["smoothed"]
    # no outage here: one run's position RMSE may go either way (test_smoother), the
    # velocity's is far better (0.05 -> 0.02 m/s)
    assert sm["filter"] == info["filter"] + "-rts" and sm["rmse_vel_3d"] < info["rmse_vel_3d"]
    main(["--store", str(store.root), "fuse", report.traj_id, "--seed", "3", "--filter",
          "kf", "--smooth"])
    out = capsys.readouterr().out
    assert out.count("position RMSE") == 2 and "-rts on" in out
    with pytest.raises(SystemExit):
        main(["--store", str(store.root), "fuse", report.traj_id, "--seed", "3", "--filter",
              "pf", "--smooth"])
    assert "has no smoother" in capsys.readouterr().err


def test_kf_smoother_is_filterpys_rts(smoothed):
    from filterpy.kalman import KalmanFilter

    _, store, report, _ = smoothed
    traj = load_trajectory(store, report.traj_id)
    cfg, cls = make_filter({"type": "kf"})
    streams, assumed, _ = load_streams(store, traj, 3, cfg.sensors)
    flt = cls(cfg, assumed)
    flt.record_smoother = True
    r = flt.run(streams).extras["smoother"]
    Xs, Ps = rts(r["X"], r["P"], r["F"], r["Q"])
    Xf, Pf, _, _ = KalmanFilter(dim_x=10, dim_z=1).rts_smoother(r["X"], r["P"], r["F"],
                                                                 r["Q"])
    np.testing.assert_allclose(Xs, Xf, atol=1e-9)
    np.testing.assert_allclose(Ps, Pf, atol=1e-9)
    res = run_fusion(store, report.traj_id, 3, {"type": "kf"}, write=False, smooth=True)
    np.testing.assert_allclose(res.smoothed.output.pos_n, Xs[:, :3], atol=1e-9)
