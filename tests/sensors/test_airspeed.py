"""Pitot airspeed: the body-x air-relative speed, ISA density, noise, bias and scale."""

import dataclasses
import sys
from pathlib import Path

import numpy as np

from uavfusion.sensors.airspeed import RHO0, AirspeedParams, isa_density, simulate
from uavfusion.sensors.config import default_config, sensors_from_dict

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "pipeline"))
from test_wind import crosswind  # noqa: E402

EXACT = AirspeedParams(noise_sigma_pa=0.0, bias_sigma_pa=0.0, scale_sigma=0.0)


def test_isa_density_at_sea_level_and_1000_m():
    np.testing.assert_allclose(isa_density(0.0), RHO0, rtol=1e-4)
    np.testing.assert_allclose(isa_density(1000.0), 1.1117, rtol=1e-3)


def test_reads_the_airspeed_not_the_ground_speed_in_crosswind():
    _, truth, _, _ = crosswind()
    leg = truth["t"] < 60
    out = simulate(truth, dataclasses.replace(EXACT, true_airspeed=True),
                   np.random.default_rng(0))
    np.testing.assert_allclose(out["airspeed"][leg], 50.0, rtol=1e-9)
    ground = np.hypot(truth["vel_n"], truth["vel_e"])[leg]
    assert np.all(ground < 49.0)  # 50 cos(asin(0.2)) = 49.0
    ias = simulate(truth, EXACT, np.random.default_rng(0))["airspeed"][leg]
    rho = isa_density(truth["alt"][leg])  # the flat tangent plane rises 0.2 m over 3 km
    np.testing.assert_allclose(ias, 50.0 * np.sqrt(rho / RHO0), rtol=1e-9)


def test_noise_bias_and_scale_follow_their_parameters():
    _, truth, _, _ = crosswind()
    p = AirspeedParams(noise_sigma_pa=2.0, bias_pa=5.0, bias_sigma_pa=0.0, scale=0.1,
                       scale_sigma=0.0)
    out = simulate(truth, p, np.random.default_rng(3))
    q = 0.5 * isa_density(truth["alt"]) * out["airspeed_true"] ** 2
    err = out["diff_pressure"] - 1.1 * q - 5.0
    assert abs(err.std() - 2.0) < 0.05 and abs(err.mean()) < 0.05
    biases = [simulate(truth, AirspeedParams(), np.random.default_rng(s))["bias"][0]
              for s in range(200)]
    assert 1.7 < np.std(biases) < 2.3  # bias_sigma_pa = 2


def test_airspeed_is_opt_in():
    assert "airspeed" not in default_config().names()
    cfg = sensors_from_dict({"airspeed": {"noise_sigma_pa": 0.5, "rate_hz": 10}}, "s.toml")
    assert cfg["airspeed"].params.noise_sigma_pa == 0.5
