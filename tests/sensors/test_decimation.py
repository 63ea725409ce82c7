"""IMU decimation by integration: a sensor grade means the same noise at any truth rate."""

import numpy as np
import pytest
from helpers import G, rng, static_truth

from uavfusion.filters.model import assumed_from_params
from uavfusion.sensors import imu
from uavfusion.sensors.allan import allan_deviation
from uavfusion.sensors.config import Selection
from uavfusion.sensors.select import INTERVAL, select

WHITE = ("gyro_noise_density", "accel_noise_density", "gyro_resolution", "accel_resolution")


@pytest.mark.parametrize("dense_hz", [200, 1000])
def test_imu_read_at_100_hz_has_the_preset_allan_deviation_whatever_the_truth_rate(dense_hz):
    # the consumer preset's white noise and quantization, truth at 200 or 1000 Hz, read at
    # 100 Hz: ADEV(1 s) is the density (was sqrt(dense / 100) x it: 1.41x, 3.16x)
    p = imu.ImuParams(**{k: imu.PRESETS["consumer"][k] for k in WHITE})
    truth = static_truth(300, dense_hz)
    sel = select(imu.simulate(truth, p, rng(11)), Selection(rate_hz=100), rng(12), name="imu")
    np.testing.assert_allclose(np.diff(sel["t"]), 0.01, atol=1e-9)
    assumed = assumed_from_params(p, None, None, None, 1.0 / dense_hz,
                                  float(np.median(sel[INTERVAL])))
    for prefix, kind, ideal in (("gyr", "gyro", (0, 0, 0)), ("acc", "accel", (0, 0, -G))):
        e = np.column_stack([sel[f"{prefix}_{a}"] - x for a, x in zip("xyz", ideal, strict=True)])
        adev = [allan_deviation(e[:, i], 0.01, [1.0])[1][0] for i in range(3)]
        assert np.mean(adev) == pytest.approx(p.white_density(kind), rel=0.10)
        # and the per-sample sigma the filter assumes is the stream's
        sigma = getattr(assumed, f"{kind}_sigma")
        assert np.std(e[1:], axis=0).mean() == pytest.approx(sigma, rel=0.05)


def test_decimated_samples_are_interval_means_that_keep_the_delta_angle():
    # a noise-free gyro and accelerometer on a varying signal: the delta-angle / delta-
    # velocity over the flight is the dense stream's, each sample the mean of its interval
    truth = static_truth(20, 1000)
    truth["gyr_z"] = np.sin(2 * np.pi * 0.7 * truth["t"]) + 0.3 * truth["t"]
    truth["acc_x"] = np.cos(2 * np.pi * 1.3 * truth["t"])
    m = imu.simulate(truth, imu.ImuParams(), rng(0))
    sel = select(m, Selection(rate_hz=50), rng(1), name="imu")
    k = sel["t"] > 0
    assert sel["t"][1] == pytest.approx(0.02)  # the mean of dense rows 1..20, (0, 0.02]
    assert sel["gyr_z"][1] == pytest.approx(np.mean(m["gyr_z"][1:21]), abs=1e-12)
    np.testing.assert_allclose(sel[INTERVAL][k], 0.02, atol=1e-9)
    for col in ("gyr_z", "acc_x"):
        total = np.sum(sel[col] * sel[INTERVAL])
        assert total == pytest.approx(np.sum(m[col][: len(m["t"])] * 0.001), abs=1e-9)
    # the first sample (t = 0) has no history: it is the first dense sample
    assert sel["t"][0] == 0.0 and sel[INTERVAL][0] == pytest.approx(0.001)
    # with a phase the first sample averages the nominal interval before it
    ph = select(m, Selection(rate_hz=50, phase_s=0.1), rng(1), name="imu")
    assert ph["t"][0] == pytest.approx(0.1) and ph[INTERVAL][0] == pytest.approx(0.02)
    assert ph["gyr_z"][0] == pytest.approx(np.mean(m["gyr_z"][81:101]), abs=1e-12)
    # outages and dropout still remove decimated samples, the others keep their interval
    cut = select(m, Selection(rate_hz=50, outages=((5, 6),)), rng(1), name="imu")
    assert not np.any((cut["t"] >= 5) & (cut["t"] < 6))
    after = np.searchsorted(cut["t"], 6.0)
    assert cut["gyr_z"][after] == pytest.approx(sel["gyr_z"][sel["t"] == 6.0][0])


def test_assumed_imu_sigma_follows_the_stream_read_not_the_dense_rate():
    p = imu.ImuParams(**imu.PRESETS["consumer"])
    s = [assumed_from_params(p, None, None, None, 1.0 / f, 0.01) for f in (200, 1000)]
    N = p.white_density("gyro")
    for a in s:
        assert a.gyro_sigma == pytest.approx(N / np.sqrt(0.01), rel=0.05)
        assert a.accel_sigma == pytest.approx(p.white_density("accel") / 0.1, rel=0.01)
    # an undithered LSB (noise below half of it) does not average out
    coarse = imu.ImuParams(gyro_noise_density=1e-5, gyro_resolution=1e-2)
    a = assumed_from_params(coarse, None, None, None, 0.001, 0.01)
    assert a.gyro_sigma == pytest.approx(np.sqrt(1e-10 / 0.01 + 1e-4 / 12), rel=1e-9)
