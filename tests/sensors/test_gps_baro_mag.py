import numpy as np
import pytest
from helpers import autocorr, rng, static_truth
from scipy.spatial.transform import Rotation

from uavfusion.sensors import baro, gps, mag
from uavfusion.sensors.baro import isa_pressure


def test_gps_gauss_markov_error_sigma_and_autocorrelation():
    truth = static_truth(6000, 5)
    p = gps.GpsParams(pos_sigma_h_m=2.0, pos_sigma_v_m=4.0, pos_tau_s=30.0, pos_white_h_m=0.0,
                      pos_white_v_m=0.0, vel_sigma_mps=0.1)
    m = gps.simulate(truth, p, rng(10))
    e = np.column_stack([m[c] - truth[c] for c in ("pos_n", "pos_e", "pos_d")])
    np.testing.assert_allclose(e, np.column_stack([m["err_n"], m["err_e"], m["err_d"]]),
                               atol=1e-9)
    assert np.std(e[:, :2]) == pytest.approx(2.0, rel=0.10)
    assert np.std(e[:, 2]) == pytest.approx(4.0, rel=0.15)
    rho = np.mean([autocorr(e[:, i], 150) for i in range(3)])  # lag = tau
    assert rho == pytest.approx(np.exp(-1), abs=0.06)
    v = np.column_stack([m[c] - truth[c] for c in ("vel_n", "vel_e", "vel_d")])
    assert np.std(v) == pytest.approx(0.1, rel=0.05)
    assert abs(autocorr(v[:, 0], 1)) < 0.03


def test_gps_white_error_is_uncorrelated_and_geodetic_matches_ned():
    truth = static_truth(2000, 5)
    p = gps.GpsParams(pos_sigma_h_m=0.0, pos_sigma_v_m=0.0, pos_white_h_m=1.5,
                      pos_white_v_m=3.0)
    m = gps.simulate(truth, p, rng(11))
    e = m["pos_n"] - truth["pos_n"]
    assert np.std(e) == pytest.approx(1.5, rel=0.05)
    assert abs(autocorr(e, 1)) < 0.05
    # lat/alt carry the same error as pos_n/pos_d
    dn = np.radians(m["lat"] - truth["lat"]) * 6.36e6
    np.testing.assert_allclose(dn, e, rtol=0.01, atol=1e-3)
    np.testing.assert_allclose(truth["alt"] - m["alt"], m["pos_d"] - truth["pos_d"], atol=1e-9)
    assert m["eph"][0] == pytest.approx(1.5) and m["epv"][0] == pytest.approx(3.0)


def test_baro_quantization_comes_last_and_lies_on_the_grid():
    truth = static_truth(200, 50)
    truth["alt"] = 600.0 + 2.0 * truth["t"]  # climbing 400 m
    p = baro.BaroParams(noise_sigma_m=0.01, bias_m=30.0, bias_sigma_m=0.0, drift_sigma_m=0.0,
                        quantization_m=50.0)
    m = baro.simulate(truth, p, rng(12))
    np.testing.assert_array_equal(m["alt"] / 50.0, np.round(m["alt"] / 50.0))
    ideal = np.round((truth["alt"] + 30.0) / 50.0) * 50.0
    near_edge = np.abs(((truth["alt"] + 30.0) / 50.0) % 1.0 - 0.5) < 0.01
    assert np.array_equal(m["alt"][~near_edge], ideal[~near_edge])
    assert len(np.unique(m["alt"])) == 9
    np.testing.assert_allclose(m["bias"], 30.0)


def test_baro_noise_bias_drift_and_pressure():
    truth = static_truth(3000, 10)
    # tau 10 s over 3000 s: ~150 independent stretches, the mean is known to ~0.08 m
    p = baro.BaroParams(noise_sigma_m=0.2, bias_m=5.0, bias_sigma_m=0.0, drift_sigma_m=1.0,
                        drift_tau_s=10.0)
    m = baro.simulate(truth, p, rng(13))
    e = m["alt"] - truth["alt"] - m["bias"]
    assert np.std(e) == pytest.approx(0.2, rel=0.05)
    assert np.std(m["bias"]) == pytest.approx(1.0, rel=0.15)
    assert np.mean(m["bias"]) == pytest.approx(5.0, abs=0.3)
    # ISA: dp/dh = -rho g = -12.01 Pa/m at sea level (1 hPa is 8.33 m); p0 = 101325 Pa
    assert isa_pressure(0.0) == pytest.approx(101325.0)
    assert (isa_pressure(0.0) - isa_pressure(8.33)) == pytest.approx(100.0, rel=0.005)


def test_mag_rotates_the_earth_field_into_the_body():
    truth = static_truth(10, 10)
    p = mag.MagParams(noise_sigma_ut=0.0, hard_iron_sigma_ut=0.0, soft_iron_sigma=0.0,
                      declination_deg=0.0, inclination_deg=60.0, intensity_ut=50.0)
    m = mag.simulate(truth, p, rng(14))
    np.testing.assert_allclose([m["mag_x"][0], m["mag_y"][0], m["mag_z"][0]],
                               [25e-6, 0.0, 50e-6 * np.sin(np.radians(60))], atol=1e-12)
    # yawed 90 deg right: north is now on the body's left (-y)
    q = Rotation.from_euler("z", 90, degrees=True).as_quat()
    for i, c in enumerate(("q_x", "q_y", "q_z", "q_w")):
        truth[c] = np.full_like(truth["t"], q[i])
    m = mag.simulate(truth, p, rng(14))
    np.testing.assert_allclose(m["mag_y"][0], -25e-6, atol=1e-12)


def test_mag_hard_iron_and_noise():
    truth = static_truth(100, 10)
    p = mag.MagParams(noise_sigma_ut=0.5, hard_iron_ut=(10.0, 0.0, -5.0), hard_iron_sigma_ut=0.0,
                      soft_iron_sigma=0.0)
    m = mag.simulate(truth, p, rng(15))
    ideal = mag.simulate(truth, mag.MagParams(noise_sigma_ut=0, hard_iron_sigma_ut=0,
                                              soft_iron_sigma=0), rng(15))
    d = np.column_stack([m[f"mag_{a}"] - ideal[f"mag_{a}"] for a in "xyz"])
    np.testing.assert_allclose(d.mean(0), [10e-6, 0, -5e-6], atol=0.1e-6)
    assert np.std(d - d.mean(0)) == pytest.approx(0.5e-6, rel=0.05)
    np.testing.assert_allclose(m["mag_bias_x"], 10e-6)
