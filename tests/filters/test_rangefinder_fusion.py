"""A fifth aiding sensor end to end: the rangefinder on a short approach, fused by the EKF
(on the Python loop: the compiled kernel has no code for it) and the UKF."""

import numpy as np
import pytest
from conftest import EXAMPLES
from scipy.stats import chi2

from uavfusion.datasets.store import Store
from uavfusion.frames import UavfusionError
from uavfusion.pipeline.fusion import load_streams, load_trajectory, run_fusion
from uavfusion.pipeline.generate import generate_seeds
from uavfusion.pipeline.truth.simulate import simulate_to_store
from uavfusion.pipeline.truth.spec import load_spec
from uavfusion.sensors.config import sensors_from_dict

SEEDS = [0, 1]
WITH = ["imu", "gps", "baro", "rangefinder"]


@pytest.fixture(scope="module")
def approach(tmp_path_factory):
    store = Store(tmp_path_factory.mktemp("rf") / "store")
    traj, _ = simulate_to_store(load_spec(EXAMPLES / "short_approach.toml"), store)
    sensors = sensors_from_dict({"imu": {}, "gps": {}, "baro": {"bias_sigma_m": 3.0},
                                 "rangefinder": {"ground_alt_m": 420.0}}, "test")
    generate_seeds(store, traj, SEEDS, sensors)
    return store, traj


@pytest.mark.parametrize("kind", ["ekf", "ukf"])
def test_the_rangefinder_holds_the_height_above_the_runway(approach, kind):
    store, traj = approach
    nis, err_with, err_without = [], [], []
    for seed in SEEDS:
        c = run_fusion(store, traj, seed, {"type": kind, "sensors": WITH}, write=False).columns
        c0 = run_fusion(store, traj, seed, {"type": kind, "sensors": WITH[:3]},
                        write=False).columns
        k = np.isfinite(c["rangefinder_nis"])
        assert k.sum() > 300  # the last ~19 s, below 40 m, at 20 Hz
        late = c["t"] > c["t"][k][0] + 3.0  # after the first seconds of convergence
        err_with.append(c["err_pos_d"][late])
        err_without.append(c0["err_pos_d"][late])
        nis.append(c["rangefinder_nis"][k])
        assert "rangefinder_innov" in c and "rangefinder_nis" not in c0
    rmse = np.sqrt(np.mean(np.concatenate(err_with) ** 2))
    rmse0 = np.sqrt(np.mean(np.concatenate(err_without) ** 2))
    assert rmse < 0.05 and rmse < rmse0 / 5, (rmse, rmse0)  # 2.5 cm noise vs GPS + baro
    nis = np.concatenate(nis)
    lo, hi = chi2.ppf([0.005, 0.995], len(nis)) / len(nis)
    assert lo < nis.mean() < hi, nis.mean()  # consistent: its noise is the assumed one


def test_the_filters_see_the_rangefinder_through_its_registration(approach):
    store, traj = approach
    tr = load_trajectory(store, traj)
    streams, assumed, _ = load_streams(store, tr, 0, WITH)
    rf = streams.of("rangefinder")
    assert np.all(np.isfinite(rf["range"])) and len(rf["t"]) > 300  # no-return rows dropped
    assert assumed.aiding["rangefinder"]["ground"] == 420.0
    assert assumed.aiding["rangefinder"]["sigma"] == pytest.approx(np.hypot(0.025, 0.01 / 12**0.5))


def test_the_smoother_refuses_a_sensor_the_kernel_does_not_fuse(approach):
    store, traj = approach
    with pytest.raises(UavfusionError, match="does not fuse rangefinder"):
        run_fusion(store, traj, 0, {"type": "ekf", "sensors": WITH}, write=False, smooth=True)


def test_recordings_show_the_rangefinder(approach, tmp_path):
    import collections

    from rerun.chunk import RrdReader

    from uavfusion.pipeline.recording import make_recorder, record_dataset

    store, traj = approach

    def rows(path):
        n = collections.Counter()
        for ch in RrdReader(str(path)).stream():
            if not ch.is_static:
                n[ch.entity_path] += ch.num_rows
        return n

    record_dataset(store, traj, 0, path=tmp_path / "d.rrd")
    truth_rows = len(load_trajectory(store, traj).truth["t"])
    assert rows(tmp_path / "d.rrd")["/rangefinder/range"] == truth_rows  # dense, NaN gaps
    res = run_fusion(store, traj, 0, {"type": "ekf", "sensors": WITH}, write=False,
                     recorder=make_recorder(store, path=tmp_path / "f.rrd"))
    assert rows(tmp_path / "f.rrd")["/nis/rangefinder"] == np.sum(
        np.isfinite(res.columns["rangefinder_nis"])) > 300


def test_a_scale_error_the_filter_does_not_estimate_is_said(approach):
    store, traj = approach
    sensors = sensors_from_dict({"imu": {}, "gps": {}, "baro": {"bias_sigma_m": 3.0},
                                 "rangefinder": {"ground_alt_m": 420.0, "scale_sigma": 0.01}},
                                "test")
    generate_seeds(store, traj, [5], sensors)
    res = run_fusion(store, traj, 5, {"type": "ekf", "sensors": WITH}, write=False)
    assert any("scale error (1 sigma 0.01) is not estimated" in n for n in res.notes)
    res = run_fusion(store, traj, 0, {"type": "ekf", "sensors": WITH}, write=False)
    assert not any("scale error" in n for n in res.notes)
