"""The EKF's compiled kernel is the shared fusion loop with the EKF's steps inlined: the same
EKF run on the Python loop (:mod:`uavfusion.filters.ekf_loop`) gives the same estimates,
covariances, NIS, rejections and resets, with the magnetometer, through a GPS outage in a
turn, locked out by its own gate (resets), without GPS (levelling) and with two samples of
one sensor due at one step."""

import numpy as np
import pytest
from test_recovery import MISTUNED, TURN

from uavfusion.datasets.store import Store
from uavfusion.filters.ekf_loop import EkfOnLoop
from uavfusion.pipeline.fusion import FUSION_TRUTH, load_streams, load_trajectory, make_filter
from uavfusion.pipeline.generate import generate_seeds
from uavfusion.pipeline.truth.simulate import simulate_to_store
from uavfusion.pipeline.truth.spec import spec_from_toml
from uavfusion.sensors.config import Selection, default_config

CASES = {
    "mag": ({"sensors": ["imu", "gps", "baro", "mag"]}, None),
    "outage": ({}, {"gps": Selection(rate_hz=5.0, outages=((20.0, 40.0),))}),
    "lockout": (MISTUNED, None),
    "no_gps": ({"sensors": ["imu", "baro", "mag"]}, None),
    # two baro samples due at each IMU step (a step's rejected flag: any of its samples)
    "two_per_step": ({"measurement_noise_scale": 0.05},
                     {"imu": Selection(rate_hz=50.0), "baro": Selection(rate_hz=100.0)}),
}


@pytest.fixture(scope="module")
def turn(tmp_path_factory):
    store = Store(tmp_path_factory.mktemp("ekf_loop") / "store")
    traj_id, _ = simulate_to_store(spec_from_toml(TURN), store)
    generate_seeds(store, traj_id, [3], default_config())
    return store, load_trajectory(store, traj_id, columns=FUSION_TRUTH)


def _close(a, b, what, rtol=1e-10):
    assert np.array_equal(np.isnan(a), np.isnan(b)), what
    m = np.isfinite(a)
    scale = np.maximum(np.abs(a[m]), 1.0)
    assert np.max(np.abs(a[m] - b[m]) / scale, initial=0.0) < rtol, what


@pytest.mark.parametrize("case", CASES)
def test_kernel_equals_the_shared_loop(case, turn):
    store, traj = turn
    extra, sel = CASES[case]
    cfg, cls = make_filter({"type": "ekf", **extra}, "<test>")
    streams, assumed, _ = load_streams(store, traj, 3, cfg.sensors, sel)
    a = cls(cfg, assumed).run(streams)
    b = EkfOnLoop(cfg, assumed).run(streams)
    for name in ("t", "pos_n", "vel_n", "q_nb", "P"):
        _close(getattr(a, name), getattr(b, name), name)
    for name, (v, s) in a.biases.items():
        _close(v, b.biases[name][0], name)
        _close(s, b.biases[name][1], name)
    assert a.nis.keys() == b.nis.keys()
    for s in a.nis:
        _close(a.nis[s], b.nis[s], f"{s} nis")
        assert np.array_equal(a.rejected[s], b.rejected[s]), s
    for s in a.innovations:
        _close(a.innovations[s], b.innovations[s], s)
    assert np.array_equal(a.extras["gps_reset"], b.extras["gps_reset"])
    if case == "lockout":  # the case exercises the lock-out reset
        assert np.sum(a.extras["gps_reset"]) >= 1
    if case == "two_per_step":  # and rejections
        assert np.sum(a.rejected["baro"]) >= 1


def test_covariance_steps_option_stays_near_every_step(turn):
    """The option (off by default) propagating P once every few IMU steps: the estimate of
    the turn stays within millimetres and its sigmas within a few percent of the
    every-step filter's; off (1), it is the default filter bit for bit; it is validated,
    and the smoother refuses it."""
    from uavfusion.frames import UavfusionError

    store, traj = turn
    cfg, cls = make_filter({"type": "ekf"}, "<test>")
    streams, assumed, _ = load_streams(store, traj, 3, cfg.sensors, None)
    ref = cls(cfg, assumed).run(streams)
    one = cls(*make_filter({"type": "ekf", "covariance_steps": 1}, "<test>")[:1],
              assumed).run(streams)
    assert np.array_equal(ref.pos_n, one.pos_n) and np.array_equal(ref.P, one.P)
    cfg4, _ = make_filter({"type": "ekf", "covariance_steps": 4}, "<test>")
    four = cls(cfg4, assumed).run(streams)
    assert not four.diverged
    d = np.linalg.norm(four.pos_n - ref.pos_n, axis=1)
    assert 0 < np.max(d) < 0.01, np.max(d)  # m (3 mm measured)
    s_ref, s4 = (np.sqrt(np.diagonal(o.P, axis1=1, axis2=2)) for o in (ref, four))
    assert np.max(np.abs(s4[100:] / s_ref[100:] - 1)) < 0.05  # 4.0 % measured
    for bad in (0, 1.5, True):
        with pytest.raises(UavfusionError, match="covariance_steps"):
            make_filter({"type": "ekf", "covariance_steps": bad}, "<test>")
    flt = cls(cfg4, assumed)
    flt.record_smoother = True
    with pytest.raises(UavfusionError, match="covariance_steps"):
        flt.run(streams)
