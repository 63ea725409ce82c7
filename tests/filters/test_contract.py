"""The contract every registered filter passes (add a filter, it gets tested).

The linear benchmark: a straight, level, constant-velocity flight with white GPS noise and a
constant baro bias, where every filter's model is exact.  Checked: the estimates table's
columns and shapes, P symmetric positive semi-definite at every step, the same seed giving
identical output, and the NEES over the runs inside its 95 % chi-square bounds.
"""

import numpy as np
import pytest
import textbook_filter  # noqa: F401  (registers `textbook`: built with only predict/update)
from scipy.stats import chi2

from uavfusion.datasets.store import Store
from uavfusion.frames import UavfusionError
from uavfusion.pipeline.fusion import filter_registry, make_filter, run_fusion
from uavfusion.pipeline.generate import generate_seeds
from uavfusion.pipeline.truth.simulate import simulate_to_store
from uavfusion.pipeline.truth.spec import spec_from_toml
from uavfusion.sensors.config import sensors_from_dict

BENCH = """
name = "linear_benchmark"
rate_hz = 100
earth = "flat"
[start]
lat_deg = 40.4
lon_deg = -3.6
alt_m = 300.0
speed_mps = 30.0
heading_deg = 30.0
[[segment]]
type = "straight"
duration_s = 60
"""
SENSORS = {"imu": {"preset": "consumer"},
           "gps": {"pos_sigma_h_m": 0.0, "pos_sigma_v_m": 0.0, "pos_white_h_m": 1.5,
                   "pos_white_v_m": 3.0},
           "baro": {"drift_sigma_m": 0.0}}
RUNS = 8
SKIP_S = 10.0
FILTERS = sorted(filter_registry())
#: the truth does not accelerate: the kinematic filters (every filter with a white
#: acceleration PSD) are told so
BENCH_CONFIG = {k: {"accel_psd": 1e-3} for k, (c, _) in filter_registry().items()
                if "accel_psd" in c.__dataclass_fields__}
BENCH_CONFIG["pf"] = {**BENCH_CONFIG["pf"], "particles": 2000}


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    store = Store(tmp_path_factory.mktemp("contract") / "store")
    traj_id, _ = simulate_to_store(spec_from_toml(BENCH), store)
    generate_seeds(store, traj_id, list(range(RUNS)), sensors_from_dict(SENSORS, "bench"))
    return store, traj_id


@pytest.fixture(scope="module")
def runs(bench):
    store, traj_id = bench
    cache = {}

    def get(kind):
        if kind not in cache:
            table = {"type": kind, **BENCH_CONFIG.get(kind, {})}
            cache[kind] = [run_fusion(store, traj_id, s, table, write=False)
                           for s in range(RUNS)]
        return cache[kind]
    return get


def test_every_filter_is_registered_with_a_config():
    # and the filter of tests/filters/textbook_filter.py, written with only predict and update
    assert {"ekf", "ukf", "pf", "kf", "textbook"} <= set(FILTERS)


@pytest.mark.parametrize("kind", FILTERS)
def test_output_columns_and_shapes(kind, runs):
    res = runs(kind)[0]
    c = res.columns
    n = len(c["t"])
    assert n > 100 and np.all(np.diff(c["t"]) > 0)
    for name in ("pos_n", "pos_e", "pos_d", "vel_n", "vel_e", "vel_d", "lat", "lon", "alt",
                 "q_x", "q_y", "q_z", "q_w", "roll", "pitch", "yaw", "pos_n_std", "vel_d_std",
                 "baro_bias", "baro_bias_std", "gps_nis", "baro_nis", "nees"):
        assert name in c, name
        assert len(c[name]) == n
    for name in ("pos_n", "vel_e", "pos_d_std", "baro_bias"):
        assert np.all(np.isfinite(c[name])), name
    # position is what every filter estimates: it is close to the truth
    assert res.metrics["rmse_pos_h"] < 3.0
    if res.nees_dof == 9:
        for name in ("gyr_bias_x", "acc_bias_z", "roll_std", "yaw_std"):
            assert np.all(np.isfinite(c[name])), name
    # an update happened at every GPS fix (5 Hz) and baro sample (10 Hz)
    assert np.sum(np.isfinite(c["gps_nis"])) == pytest.approx(5 * 60, abs=2)
    assert np.sum(np.isfinite(c["baro_nis"])) == pytest.approx(10 * 60, abs=2)


@pytest.mark.parametrize("kind", FILTERS)
def test_covariance_symmetric_positive_semidefinite_at_every_step(kind, runs):
    for res in runs(kind)[:3]:
        P = res.output.P
        d = 9 if res.nees_dof == 9 else 6
        B = P[:, :d, :d]
        assert np.all(np.isfinite(B))
        scale = np.abs(B).max(axis=(1, 2))[:, None, None]
        assert np.abs(B - np.transpose(B, (0, 2, 1))).max() <= 1e-9 * scale.max()
        eig = np.linalg.eigvalsh(0.5 * (B + np.transpose(B, (0, 2, 1))))
        assert np.all(eig >= -1e-10 * scale[:, :, 0])


@pytest.mark.parametrize("kind", FILTERS)
def test_same_seed_identical_output_other_seed_differs(kind, bench, runs):
    store, traj_id = bench
    first = runs(kind)[1]
    again = run_fusion(store, traj_id, 1, {"type": kind, **BENCH_CONFIG.get(kind, {})},
                       write=False)
    for name, v in first.columns.items():
        np.testing.assert_array_equal(v, again.columns[name], err_msg=name)
    other = runs(kind)[2]
    assert not np.array_equal(first.columns["pos_n"], other.columns["pos_n"])


@pytest.mark.parametrize("kind", FILTERS)
def test_nees_inside_chi_square_bounds(kind, runs):
    res = runs(kind)
    dof = res[0].nees_dof
    k = res[0].columns["t"] >= SKIP_S
    anees = np.mean([r.columns["nees"][k] for r in res], axis=0)  # average over runs
    lo, hi = chi2.ppf([0.025, 0.975], RUNS * dof) / RUNS
    assert lo < np.mean(anees) < hi, (np.mean(anees), lo, hi)
    # and most time steps are inside the per-step bounds.  The kinematic filters' white
    # acceleration (accel_psd > 0) on a truth that does not accelerate makes them
    # under-confident in velocity, by 1 / (2 - K) in steady state (velocity NEES 1.4 of 3
    # on 32 runs), so their NEES sits near the lower bound: 76 % of the steps inside once
    # the first fix is fused once (82-83 % when it was fused twice)
    inside = np.mean((anees > lo) & (anees < hi))
    assert inside > (0.8 if dof == 9 else 0.7), inside


@pytest.mark.parametrize("kind", FILTERS)
def test_bad_config_names_the_key(kind):
    with pytest.raises(UavfusionError, match="unknown key `proces_noise_scale`.*did you mean"):
        make_filter({"type": kind, "proces_noise_scale": 2.0})
    with pytest.raises(UavfusionError, match="`gate_prob`"):
        make_filter({"type": kind, "gate_prob": 2.0})
    # a sensor the filter cannot fuse is refused, not silently left out
    cls = filter_registry()[kind][0]
    other = [s for s in ("imu", "mag", "rangefinder") if s not in cls.fusable]
    for s in other:
        with pytest.raises(UavfusionError, match=f"`sensors`.*does not fuse `{s}`"):
            make_filter({"type": kind, "sensors": [*cls.fusable, s]})


def test_pf_bootstrap_proposal_is_consistent_on_the_linear_benchmark(bench):
    # the other proposal of the PF: drawn from the prediction, weighted with the linear
    # states marginalized (on the racetrack it degenerates: filters/pf.py)
    store, traj_id = bench
    table = {"type": "pf", **BENCH_CONFIG["pf"], "proposal": "bootstrap"}
    res = [run_fusion(store, traj_id, s, table, write=False) for s in range(RUNS)]
    k = res[0].columns["t"] >= SKIP_S
    anees = np.mean([r.columns["nees"][k] for r in res])
    lo, hi = chi2.ppf([0.025, 0.975], RUNS * 6) / RUNS
    assert lo < anees < hi, (anees, lo, hi)
    assert np.mean([r.metrics["rmse_pos_h"] for r in res]) < 0.5
