"""Downward rangefinder: the range is the height above the ground over the beam's tilt."""

import numpy as np
from scipy.spatial.transform import Rotation

from uavfusion.sensors.rangefinder import RangefinderParams, simulate

EXACT = RangefinderParams(noise_sigma_m=0.0, quantization_m=0.0, ground_alt_m=100.0)


def _truth(alt, roll, pitch):
    n = len(alt)
    q = Rotation.from_euler("ZYX", np.column_stack([np.full(n, 0.7), pitch, roll])).as_quat()
    return {"t": np.arange(n) * 0.01, "alt": np.asarray(alt, float),
            **{f"q_{a}": q[:, i] for i, a in enumerate("xyzw")}}


def test_level_range_is_the_height_and_banked_range_is_height_over_cos():
    n = 200
    roll = np.where(np.arange(n) < 100, 0.0, np.radians(30.0))
    out = simulate(_truth(np.full(n, 120.0), roll, np.full(n, np.radians(5.0))), EXACT,
                   np.random.default_rng(0))
    c = np.cos(roll) * np.cos(np.radians(5.0))
    np.testing.assert_allclose(out["range"], 20.0 / c, rtol=1e-12)
    np.testing.assert_allclose(out["agl"], 20.0)
    assert out["range"][150] > out["range"][50] * 1.15  # 1 / cos(30 deg) = 1.155


def test_no_return_beyond_range_or_tilt():
    alt = np.linspace(100.05, 160.0, 300)  # 0.05 m to 60 m above the ground
    out = simulate(_truth(alt, np.zeros(300), np.zeros(300)), EXACT, np.random.default_rng(0))
    r = out["range"]
    agl = alt - 100.0
    assert np.all(np.isnan(r[agl < 0.1])) and np.all(np.isnan(r[agl > 40.0]))
    assert np.all(np.isfinite(r[(agl >= 0.1) & (agl <= 40.0)]))
    steep = simulate(_truth(np.full(10, 110.0), np.full(10, np.radians(50.0)), np.zeros(10)),
                     EXACT, np.random.default_rng(0))
    assert np.all(np.isnan(steep["range"]))  # 50 deg of bank, beyond max_tilt_deg = 45


def test_noise_and_quantization_follow_their_parameters():
    p = RangefinderParams(noise_sigma_m=0.05, quantization_m=0.01, ground_alt_m=100.0)
    n = 20000
    out = simulate(_truth(np.full(n, 115.0), np.zeros(n), np.zeros(n)), p,
                   np.random.default_rng(7))
    e = out["range"] - 15.0
    assert abs(np.std(e) - np.hypot(0.05, 0.01 / np.sqrt(12))) < 6 * 0.05 / np.sqrt(2 * n)
    assert abs(np.mean(e)) < 4 * 0.05 / np.sqrt(n)
    np.testing.assert_allclose(out["range"] / 0.01, np.round(out["range"] / 0.01), atol=1e-6)
