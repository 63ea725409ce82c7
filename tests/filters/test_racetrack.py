"""Accuracy and consistency on racetrack_landing: consumer IMU 100 Hz, GPS 5 Hz, baro 10 Hz.

Twenty fixed seeds for the EKF, the mistuned EKF and the KF; four for the UKF and the PF,
whose runs take 4-8 s each (bench/fusion.py runs them over the whole set).
"""

import numpy as np
import pytest
from conftest import simulated
from scipy.stats import chi2

from uavfusion.datasets.store import Store
from uavfusion.pipeline.fusion import run_fusion
from uavfusion.pipeline.generate import generate_seeds
from uavfusion.pipeline.truth.simulate import simulate_to_store
from uavfusion.sensors.config import Selection, default_config

SEEDS = list(range(20))
FEW = SEEDS[:4]
SKIP_S = 10.0


@pytest.fixture(scope="module")
def race(tmp_path_factory):
    store = Store(tmp_path_factory.mktemp("race") / "store")
    traj_id, _ = simulate_to_store(simulated("racetrack_landing")[0], store)
    generate_seeds(store, traj_id, SEEDS, default_config(), workers=2)
    cache = {}

    def run(kind, seeds=SEEDS, **extra):
        key = (kind, tuple(seeds), repr(sorted(extra.items())))
        if key not in cache:
            sel = extra.pop("selection", None)
            cache[key] = [run_fusion(store, traj_id, s, {"type": kind, **extra}, write=False,
                                     selection=sel) for s in seeds]
        return cache[key]
    return run


def _anees(results):
    k = results[0].columns["t"] >= SKIP_S
    return float(np.mean([r.columns["nees"][k] for r in results]))


def _bounds(n, dof):
    return chi2.ppf([0.025, 0.975], n * dof) / n


def test_ekf_beats_raw_gps_horizontally(race):
    res = race("ekf")
    ekf = np.array([r.metrics["rmse_pos_h"] for r in res])
    gps = np.array([r.metrics["rmse_gps_h"] for r in res])
    assert np.all(ekf < gps), (ekf, gps)
    assert ekf.mean() < 0.7 * gps.mean()


def test_ekf_gyro_bias_converges_within_3_sigma_after_120s(race):
    for r in race("ekf"):
        c = r.columns
        k = c["t"] > 120.0
        for a in "xyz":
            z = np.abs(c[f"gyr_bias_{a}"][k] - c[f"true_gyr_bias_{a}"][k]) / c[
                f"gyr_bias_{a}_std"][k]
            assert np.mean(z < 3.0) > 0.95, (r.seed, a, np.mean(z < 3.0))
        # and the estimate is really informative: sigma far below the turn-on sigma
        assert np.median(c["gyr_bias_z_std"][k]) < 0.1 * np.radians(0.1)


def test_ekf_is_consistent_nees_inside_95_percent_bounds(race):
    res = race("ekf")
    lo, hi = _bounds(len(res), 9)
    assert lo < _anees(res) < hi, (_anees(res), lo, hi)


def test_mistuned_ekf_is_flagged_inconsistent(race):
    res = race("ekf", process_noise_scale=0.01)
    lo, hi = _bounds(len(res), 9)
    assert _anees(res) > hi, (_anees(res), hi)


def test_ukf_within_10_percent_of_ekf(race):
    ukf = np.mean([r.metrics["rmse_pos_3d"] for r in race("ukf", FEW)])
    ekf = np.mean([r.metrics["rmse_pos_3d"] for r in race("ekf")[:len(FEW)]])
    assert abs(ukf - ekf) <= 0.10 * ekf, (ukf, ekf)


def test_pf_within_2x_of_ekf(race):
    pf = np.mean([r.metrics["rmse_pos_h"] for r in race("pf", FEW)])
    ekf = np.mean([r.metrics["rmse_pos_h"] for r in race("ekf")[:len(FEW)]])
    assert pf <= 2.0 * ekf, (pf, ekf)


def test_pf_is_consistent_with_correlated_gps_errors_and_tracks_the_kf(race):
    # the GPS error is Gauss-Markov (60 s): a PF that sampled the position would carry
    # the vertical offset GPS and baro cannot see along each particle's path and lose its
    # spread to resampling (measured: 0.5 m against the KF's 1.3 m, NEES 20); the linear
    # states are Kalman-filtered per particle, so the PF of this linear model is the KF's
    pf, kf = race("pf", FEW), race("kf", FEW)
    lo, hi = _bounds(len(pf), 6)
    assert lo < _anees(pf) < hi, (_anees(pf), lo, hi)
    for p, k in zip(pf, kf, strict=True):
        late = p.columns["t"] > 60.0
        j = np.searchsorted(k.columns["t"], p.columns["t"][late])
        for c in ("pos_d_std", "pos_n_std"):
            ratio = np.median(p.columns[c][late] / k.columns[c][j])
            assert 0.8 < ratio < 1.25, (p.seed, c, ratio)


def test_kf_baseline_no_worse_than_raw_gps(race):
    for r in race("kf"):
        assert r.metrics["rmse_pos_h"] <= r.metrics["rmse_gps_h"]


def test_gps_outage_error_and_covariance_grow_together(race):
    sel = {"gps": Selection(rate_hz=5.0, outages=((300.0, 330.0),))}
    res = race("ekf", selection=sel)
    base = race("ekf")
    truth = simulated("racetrack_landing")[1]
    inside, drift = [], []
    for r, b in zip(res, base, strict=True):
        c = r.columns
        i0, i1 = np.searchsorted(c["t"], [300.0, 329.99])
        sd0 = np.hypot(c["pos_n_std"][i0], c["pos_e_std"][i0])
        sd1 = np.hypot(c["pos_n_std"][i1], c["pos_e_std"][i1])
        assert sd1 > 1.5 * sd0  # the covariance grows through the outage
        assert np.all(np.isnan(c["gps_nis"][i0 + 1:i1]))  # and no fix came in
        j = np.searchsorted(truth["t"], c["t"][i1])
        e = r.output.pos_n[i1, :2] - np.array([truth["pos_n"][j], truth["pos_e"][j]])
        inside += list(np.abs(e) < 3 * np.array([c["pos_n_std"][i1], c["pos_e_std"][i1]]))
        drift.append(np.hypot(*(r.output.pos_n[i1, :2] - b.output.pos_n[i1, :2])))
    assert np.mean(drift) > 0.5  # the unaided run drifted away from the aided one
    assert np.mean(inside) >= 0.95, np.mean(inside)


def test_an_overconfident_ekf_locked_out_by_its_gate_resets_to_gps(race):
    # process noise 1/100 and a 60 s outage: the first fixes after it fall outside the
    # gate; without the reset (gps_reset_s = 0) it rejects fix after fix (measured: 229,
    # RMSE 20 m after the outage).  The reset fires only once fixes have been rejected for
    # gps_reset_s (not on the first rejected fix after an outage): then one reset, 26
    # rejections (5 s at 5 Hz and the one that resets), 4.0 m over the 240 s after
    sel = {"gps": Selection(rate_hz=5.0, outages=((300.0, 360.0),))}
    after = {}
    for reset in (0.0, 5.0):
        c = race("ekf", SEEDS[:1], process_noise_scale=0.01, gps_reset_s=reset,
                 selection=sel)[0].columns
        k = c["t"] > 360.0
        after[reset] = (int(np.sum(c["gps_rejected"][k])),
                        float(np.sqrt(np.mean(c["err_pos_n"][k] ** 2 + c["err_pos_e"][k] ** 2))),
                        int(np.sum(c["gps_reset"])))
    assert after[0.0][0] > 50 and after[0.0][1] > 10.0 and after[0.0][2] == 0, after
    assert after[5.0][2] == 1, after
    assert 5.0 * 5 <= after[5.0][0] <= 5.0 * 5 + 3 and after[5.0][1] < 5.0, after
