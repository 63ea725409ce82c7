"""IMU error model statistics, with fixed seeds on static truths."""

import numpy as np
import pytest
from helpers import autocorr, errors, rng, static_truth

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
    # the keys are the Allan floor and its averaging time; the process is sigma, tau
    B, tau_B = imu.GM_ADEV_PEAK, imu.GM_TAU_PEAK * tau
    p = imu.ImuParams(gyro_bias_instability=B * sigma, gyro_bias_instability_tau_s=tau_B,
                      accel_bias_instability=B * 3.5e-4, accel_bias_instability_tau_s=tau_B)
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
    # the consumer preset's Gauss-Markov term adds 3.6e-5 rad/s, negligible against 8.7e-3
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


def test_gauss_markov_allan_peak_constants():
    # AVAR of a first-order Gauss-Markov process, sigma = 1, at x = tau / T
    x = np.linspace(0.5, 5.0, 450001)
    adev = np.sqrt((2 * x - 3 + 4 * np.exp(-x) - np.exp(-2 * x)) / x**2)
    assert adev.max() == pytest.approx(imu.GM_ADEV_PEAK, abs=1e-5)
    assert x[np.argmax(adev)] == pytest.approx(imu.GM_TAU_PEAK, abs=1e-3)


def test_allan_floor_of_the_in_run_bias_is_the_preset_bias_instability():
    # only the consumer preset's in-run bias, sampled at 1 Hz for 250000 s (~1000 T): the
    # flat of its Allan curve is the quoted instability at the quoted averaging time
    pre = imu.PRESETS["consumer"]
    keys = [f"{k}_bias_instability{s}" for k in ("gyro", "accel") for s in ("", "_tau_s")]
    p = imu.ImuParams(**{k: pre[k] for k in keys})
    truth = static_truth(250000, 1)
    m = imu.simulate(truth, p, rng(21))
    taus = np.geomspace(50, 5000, 40)
    for prefix, kind in (("gyr", "gyro"), ("acc", "accel")):
        e = errors(m, truth, prefix)
        curve = np.mean([allan_deviation(e[:, i], 1.0, taus)[1] for i in range(3)], axis=0)
        used = allan_deviation(e[:, 0], 1.0, taus)[0]
        assert curve.max() == pytest.approx(pre[f"{kind}_bias_instability"], rel=0.10)
        tau_floor = used[np.argmax(curve)]
        assert 0.6 < tau_floor / pre[f"{kind}_bias_instability_tau_s"] < 1.6
    # the filters assume the process behind that floor
    from uavfusion.filters.model import assumed_from_params

    full = imu.ImuParams(**pre)
    a = assumed_from_params(full, None, None, None, 0.01)
    sigma, tau = full.gauss_markov("gyro")
    assert sigma == pytest.approx(pre["gyro_bias_instability"] / 0.61736)
    assert tau == pytest.approx(500.0 / 1.8926)
    assert a.gyro_bias_init == pytest.approx(np.hypot(pre["gyro_bias_sigma"], sigma))
    assert a.gyro_bias_psd == pytest.approx(2 * sigma**2 / tau)


def test_industrial_preset_is_the_gazebo_imu_plugin_gauss_markov_bias():
    # gazebo_imu_plugin.h (PX4-SITL_gazebo): bias driven by 3.8785e-5 rad/s^2/sqrt(Hz) with
    # correlation time 1000 s (accel 6e-3 m/s^3/sqrt(Hz), 300 s), starting at zero, on top of
    # a turn-on bias of 0.5 deg/s (accel 20e-3 * 9.8 m/s^2)
    pre = dict(imu.PRESETS["industrial"])
    p = imu.ImuParams(**pre)
    for kind, K, T, ton in (("gyro", 3.8785e-5, 1000.0, np.radians(0.5)),
                            ("accel", 6e-3, 300.0, 0.196)):
        sigma, tau = p.gauss_markov(kind)
        assert tau == pytest.approx(T, rel=1e-4)
        assert sigma * np.sqrt(2.0 / tau) == pytest.approx(K, rel=1e-4)
        assert getattr(p, f"{kind}_bias_sigma") == pytest.approx(ton, rel=1e-3)
        assert getattr(p, f"{kind}_random_walk") == 0.0
    only = {k: pre[k] for k in pre if "instability" in k} | {"bias_gm_from_zero": True}
    truth = static_truth(300000, 1)
    m = imu.simulate(truth, imu.ImuParams(**only), rng(22))
    for prefix, kind in (("gyr", "gyro"), ("acc", "accel")):
        b = np.column_stack([m[f"{prefix}_bias_{a}"] for a in "xyz"])
        sigma, tau = p.gauss_markov(kind)
        assert np.all(b[0] == 0.0)  # Gazebo starts the bias at zero
        assert np.std(b[int(5 * tau):], axis=0).mean() == pytest.approx(sigma, rel=0.10)
        lag = int(tau)
        rho = np.mean([autocorr(x[int(5 * tau):], lag) for x in b.T])
        assert rho == pytest.approx(np.exp(-1.0), abs=0.07)
    # the filters start from the turn-on bias alone and walk with the plugin's density
    from uavfusion.filters.model import assumed_from_params

    a = assumed_from_params(p, None, None, None, 0.004)
    assert a.gyro_bias_init == pytest.approx(np.radians(0.5), rel=1e-3)
    assert a.gyro_bias_psd == pytest.approx(3.8785e-5**2, rel=1e-3)


def test_one_sided_density_convention_gives_sqrt2_less_noise():
    # the same 1-s Allan deviation from N (Allan) and from sqrt(2) N (one-sided)
    truth = static_truth(2000, 100)
    N = 8.7e-5
    p = imu.ImuParams(gyro_noise_density=np.sqrt(2) * N, noise_density_convention="one_sided")
    e = errors(imu.simulate(truth, p, rng(1)), truth, "gyr")
    adev = np.mean([allan_deviation(e[:, i], 0.01, [1.0])[1][0] for i in range(3)])
    assert adev == pytest.approx(N, rel=0.05)
    assert np.std(e) == pytest.approx(N / np.sqrt(0.01), rel=0.02)
    from uavfusion.frames import UavfusionError
    from uavfusion.sensors.config import sensors_from_dict

    with pytest.raises(UavfusionError, match="noise_density_convention"):
        sensors_from_dict({"imu": {"noise_density_convention": "two_sided"}}, "s.toml")


def test_the_renamed_correlation_time_key_names_its_successor():
    from uavfusion.frames import UavfusionError
    from uavfusion.sensors.config import sensors_from_dict

    with pytest.raises(UavfusionError, match="give `accel_bias_instability_tau_s`"):
        sensors_from_dict({"imu": {"accel_bias_tau_s": 300.0}}, "s.toml")
