"""IMU error model statistics, with fixed seeds on static truths."""

import numpy as np
import pytest
from helpers import errors, rng, static_truth

from uavfusion.sensors import imu
from uavfusion.sensors.allan import allan_deviation


def test_allan_deviation_of_white_noise_matches_density_at_1s():
    truth = static_truth(2000, 100)
    p = imu.ImuParams(gyro_noise_density=8.7e-5, accel_noise_density=2.4e-3)
    m = imu.simulate(truth, p, rng(1))
    for prefix, density in (("gyr", 8.7e-5), ("acc", 2.4e-3)):
        e = errors(m, truth, prefix)
        for axis in range(3):
            taus, adev = allan_deviation(e[:, axis], 0.01, [1.0])
            assert taus[0] == pytest.approx(1.0)
            assert adev[0] == pytest.approx(density, rel=0.10)
        # and the white-noise slope of -1/2 between 0.1 s and 10 s
        taus, adev = allan_deviation(e[:, 0], 0.01, [0.1, 10.0])
        slope = np.diff(np.log(adev)) / np.diff(np.log(taus))
        assert slope[0] == pytest.approx(-0.5, abs=0.05)


def test_rate_random_walk_is_a_random_walk_not_white_noise():
    truth = static_truth(4000, 20)
    K = 3.9e-5
    p = imu.ImuParams(gyro_noise_density=3.4e-4, gyro_random_walk=K)
    m = imu.simulate(truth, p, rng(2))
    b = np.column_stack([m[f"gyr_bias_{a}"] for a in "xyz"])
    # increments of the true bias over T seconds have variance K^2 T (grows with T)
    for T in (1.0, 10.0):
        lag = int(T * 20)
        var = np.var(b[lag:] - b[:-lag], axis=0).mean()
        assert var == pytest.approx(K**2 * T, rel=0.10)
    # the Allan deviation turns up with slope +1/2 at long tau
    e = errors(m, truth, "gyr")
    slopes = []
    for axis in range(3):
        taus, adev = allan_deviation(e[:, axis], 0.05, [100.0, 400.0])
        slopes.append(np.diff(np.log(adev)) / np.diff(np.log(taus)))
    assert 0.3 < np.mean(slopes) < 0.7


@pytest.mark.parametrize("rate", [100, 400])
def test_gauss_markov_bias_sigma_and_tau_independent_of_rate(rate):
    truth = static_truth(3000, rate)
    sigma, tau = 2.2e-5, 10.0
    p = imu.ImuParams(gyro_bias_instability=sigma, gyro_bias_tau_s=tau,
                      accel_bias_instability=3.5e-4, accel_bias_tau_s=tau)
    m = imu.simulate(truth, p, rng(3))
    b = np.column_stack([m[f"gyr_bias_{a}"] for a in "xyz"])
    a = np.column_stack([m[f"acc_bias_{c}"] for c in "xyz"])
    assert np.sqrt(np.mean(b**2)) == pytest.approx(sigma, rel=0.10)
    assert np.sqrt(np.mean(a**2)) == pytest.approx(3.5e-4, rel=0.10)
    lag = int(tau * rate)
    rho = np.mean([np.mean(x[:-lag] * x[lag:]) / np.mean(x**2) for x in (*b.T, *a.T)])
    tau_hat = -tau / np.log(rho)
    assert tau_hat == pytest.approx(tau, rel=0.10)


def test_turn_on_bias_differs_across_seeds_with_configured_sigma():
    from uavfusion.pipeline.generate import generate_seed
    from uavfusion.sensors.config import sensors_from_dict

    truth = static_truth(1, 10)
    sigma = np.radians(0.5)
    cfg = sensors_from_dict({"imu": {"preset": "consumer", "gyro_bias_sigma": sigma}}, "t")
    first = np.array([[generate_seed(truth, "traj-x", s, cfg)["imu"][f"gyr_bias_{a}"][0]
                       for a in "xyz"] for s in range(300)])
    assert len(np.unique(first[:, 0])) == 300  # not the same in every run
    # the consumer preset's Gauss-Markov term adds 2.2e-5 rad/s, negligible against 8.7e-3
    # (the 0.5 deg/s asked for here overrides the preset's 0.1 deg/s)
    assert np.std(first) == pytest.approx(sigma, rel=0.10)
    assert abs(np.mean(first)) < 3 * sigma / np.sqrt(first.size)


def test_bias_is_applied_and_reported():
    truth = static_truth(100, 100, gyr=(0.1, -0.2, 0.05))
    p = imu.ImuParams(gyro_bias_sigma=0.01, gyro_noise_density=1e-4, accel_bias_sigma=0.1)
    m = imu.simulate(truth, p, rng(4))
    for prefix in ("gyr", "acc"):
        resid = errors(m, truth, prefix) - np.column_stack(
            [m[f"{prefix}_bias_{a}"] for a in "xyz"])
        assert np.abs(resid.mean(axis=0)).max() < 3e-4
        assert np.abs(np.column_stack([m[f"{prefix}_bias_{a}"] for a in "xyz"])).min() > 0


def test_scale_factor_misalignment_quantization_and_saturation():
    truth = static_truth(10, 100, gyr=(0.3, -0.3, 0.2))
    p = imu.ImuParams(gyro_scale_factor_sigma=0.05, gyro_range=0.25, gyro_resolution=1e-3)
    m = imu.simulate(truth, p, rng(5))
    g = np.column_stack([m[f"gyr_{a}"] for a in "xyz"])
    assert np.abs(g).max() == pytest.approx(0.25)  # clipped at the range
    np.testing.assert_allclose(g / 1e-3, np.round(g / 1e-3), atol=1e-9)  # on the LSB grid
    p = imu.ImuParams(gyro_scale_factor_sigma=0.05)
    g = np.column_stack([imu.simulate(truth, p, rng(6))[f"gyr_{a}"] for a in "xyz"])
    assert np.abs(g[0] / [0.3, -0.3, 0.2] - 1).max() > 1e-3  # the scale factor acts


def test_latency_delays_the_signal():
    truth = static_truth(10, 100)
    truth["gyr_z"] = np.where(truth["t"] >= 5.0, 1.0, 0.0)
    m = imu.simulate(truth, imu.ImuParams(latency_s=0.1), rng(7))
    step = m["t"][np.argmax(m["gyr_z"] > 0.5)]
    assert step == pytest.approx(5.1, abs=0.011)


def test_presets_are_not_mutated_by_overrides():
    from uavfusion.sensors.config import sensors_from_dict

    before = dict(imu.PRESETS["consumer"])
    a = sensors_from_dict({"imu": {"preset": "consumer", "gyro_noise_density": 1.0}}, "a")
    b = sensors_from_dict({"imu": {"preset": "consumer"}}, "b")
    assert a["imu"].params.gyro_noise_density == 1.0
    assert b["imu"].params.gyro_noise_density == before["gyro_noise_density"]
    assert imu.PRESETS["consumer"] == before
