"""The filters' assumed baro quantization against the generated error, and the examples."""

import tomllib
from pathlib import Path

import numpy as np
import pytest
from helpers import autocorr, rng, static_truth

from uavfusion.filters.model import assumed_from_params
from uavfusion.sensors import baro

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def _error(q, alt_rate, seed):
    truth = static_truth(2000, 10)
    truth["alt"] = 613.0 + alt_rate * truth["t"]
    p = baro.BaroParams(noise_sigma_m=0.2, bias_sigma_m=0.0, drift_sigma_m=0.0,
                        quantization_m=q)
    m = baro.simulate(truth, p, rng(seed))
    return m["alt"] - truth["alt"] - m["bias"], p


@pytest.mark.parametrize("q", [0.1, 0.4])
def test_quantization_up_to_twice_the_noise_is_white_q2_over_12(q):
    e, p = _error(q, 0.37, 30)
    sigma = assumed_from_params(None, None, p, None, 0.01).baro_sigma
    assert sigma == pytest.approx(np.sqrt(0.2**2 + q**2 / 12))
    assert np.std(e) == pytest.approx(sigma, rel=0.05)
    assert abs(autocorr(e, 1)) < 0.05 and abs(autocorr(e, 10)) < 0.05


def test_coarse_quantization_is_an_altitude_error_not_white_and_the_model_says_so():
    # 50 m steps over 0.2 m noise (the paper's example): level, the error is one constant
    e, p = _error(50.0, 0.0, 31)
    assert e.mean() == pytest.approx(-13.0, abs=0.1) and np.ptp(e) < 2.0  # a bias of 13 m,
    # not white noise of q / sqrt(12) = 14 m that 10 Hz fixes would average away
    # climbing 1 m/s: a sawtooth of period q / v = 50 s, correlated over seconds
    e, _ = _error(50.0, 1.0, 32)
    assert autocorr(e, 10) > 0.8 and np.abs(e).max() <= 25.0 + 1.0  # 1 s apart: 0.88
    a = assumed_from_params(None, None, p, None, 0.01)
    assert a.baro_sigma == pytest.approx(np.sqrt(0.2**2 + 50.0**2 / 4))  # its bound as 1 sigma
    assert a.baro_bias_init == pytest.approx(np.sqrt(p.bias_m**2 + 0.0 + 0.0 + 50.0**2 / 12))


def test_examples_quantize_the_baro_below_its_noise():
    found = 0
    for path in sorted(EXAMPLES.glob("*.toml")):
        data = tomllib.loads(path.read_text())
        for table in (data.get("baro"), data.get("sensors", {}).get("baro")):
            if isinstance(table, dict):
                found += 1
                sd = table.get("noise_sigma_m", baro.BaroParams().noise_sigma_m)
                assert table.get("quantization_m", 0.0) <= 2 * sd, path.name
    assert found >= 2
