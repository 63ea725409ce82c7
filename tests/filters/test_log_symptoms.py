"""What real logs do to the INS filters, reproduced on simulated flights.

* a gap in every stream (a real ArduCopter 3.6 log misses 21 s): no step integrates across
  it; the filter starts a new segment after it;
* no GPS at all: attitude and height still come from the IMU, baro and magnetometer;
* measurements valid between IMU steps: fused at their time of validity;
* an IMU logged as instantaneous samples at 25 Hz (ArduPilot's default IMU message).
"""

import numpy as np
import pytest
from conftest import simulated

from uavfusion.filters.base import Streams
from uavfusion.filters.model import assumed_from_params
from uavfusion.pipeline.fusion import make_filter, run_fusion
from uavfusion.pipeline.generate import generate_seeds
from uavfusion.pipeline.truth.simulate import simulate_to_store
from uavfusion.sensors.config import Selection, default_config
from uavfusion.sensors.imu import PRESETS, ImuParams

INS = ["ekf", "ukf"]


@pytest.fixture(scope="module")
def turn(tmp_path_factory):
    from uavfusion.datasets.store import Store

    store = Store(tmp_path_factory.mktemp("symptoms") / "store")
    traj_id, _ = simulate_to_store(simulated("turn")[0], store)
    generate_seeds(store, traj_id, [0, 1], default_config())
    return store, traj_id


def _h(c, k=slice(None)):
    return np.hypot(c["err_pos_n"][k], c["err_pos_e"][k])


@pytest.mark.parametrize("kind", INS)
def test_a_gap_in_every_stream_starts_a_new_segment(turn, kind):
    # 21 s without any sample into the turn: integrating across it in one step landed
    # the old EKF hundreds of metres off (a 21 s step of the strapdown)
    store, traj_id = turn
    gap = ((5.0, 26.0),)  # from the straight into the 30 deg bank turn
    sel = {s: Selection(rate_hz=r, outages=gap) for s, r in
           (("imu", 100.0), ("gps", 5.0), ("baro", 10.0), ("mag", 10.0))}
    res = run_fusion(store, traj_id, 0, {"type": kind}, selection=sel, write=False)
    c = res.columns
    t = c["t"]
    assert not np.any((t > gap[0][0] + 0.05) & (t < gap[0][1] - 0.05))  # no step in the gap
    assert set(np.unique(c["segment"])) == {0, 1} and res.metrics["segments"] == 2
    # every step after the gap, its first included (one strapdown step across the gap put
    # the old EKF's first step after it hundreds of metres off; its GPS reset then pulled
    # it back): re-initialized in the 30 deg bank with the GPS acceleration taken out
    assert np.max(_h(c, t > gap[0][1])) < 8.0, np.max(_h(c, t > gap[0][1]))
    assert res.metrics["rmse_pos_h"] < 3.0
    # the sensor errors carry over: the gyro bias's sigma after the gap is the one before
    # it (grown by the gap's drift), not the turn-on sigma again
    k0, k1 = np.flatnonzero(t < gap[0][0])[-1], np.flatnonzero(t > gap[0][1])[0]
    assert c["gyr_bias_x_std"][k1] < 1.5 * c["gyr_bias_x_std"][k0]


@pytest.mark.parametrize("kind", INS)
def test_without_gps_attitude_and_height_come_from_imu_baro_and_magnetometer(kind, tmp_path):
    from uavfusion.datasets.store import Store

    store = Store(tmp_path / "store")
    traj_id, _ = simulate_to_store(simulated("straight_accel")[0], store)
    generate_seeds(store, traj_id, [0], default_config())
    res = run_fusion(store, traj_id, 0, {"type": kind, "sensors": ["imu", "baro", "mag"]},
                     write=False)
    m = res.metrics
    assert "mean_nis_gps" not in m and not res.diverged
    assert m["rmse_roll_deg"] < 1.5 and m["rmse_pitch_deg"] < 1.5, m
    assert m["rmse_yaw_deg"] < 3.0 and m["rmse_pos_d"] < 6.0, m
    assert any("unobservable" in n for n in res.notes)
    # the horizontal position is not claimed: its sigma grows past its error
    c = res.columns
    assert c["pos_n_std"][-1] > 10.0 and np.nanmean(c["nees_att"]) < 3 * 3


def test_a_fix_between_imu_steps_is_fused_at_its_time_of_validity(tmp_path):
    # precise fixes 10 ms before the next 50 Hz IMU step at 30-45 m/s: fused against the
    # state at the step, as the old EKF did, the estimate lagged along track by v * 10 ms
    # (measured -0.36 and -0.41 m against +0.02 and +0.00 m with the fixes on the steps);
    # moved back to their time of validity, +0.015 and -0.028 m
    from uavfusion.datasets.store import Store
    from uavfusion.sensors.config import sensors_from_dict

    store = Store(tmp_path / "store")
    traj_id, _ = simulate_to_store(simulated("straight_accel")[0], store)
    sensors = sensors_from_dict({"imu": {"preset": "consumer"}, "baro": {},
                                 "gps": {"pos_sigma_h_m": 0.0, "pos_sigma_v_m": 0.0,
                                         "pos_white_h_m": 0.2, "pos_white_v_m": 0.3}}, "t")
    generate_seeds(store, traj_id, [0, 1], sensors)
    for seed in (0, 1):
        sel = {"imu": Selection(rate_hz=50.0), "gps": Selection(rate_hz=5.0, phase_s=0.01)}
        c = run_fusion(store, traj_id, seed, {"type": "ekf"}, selection=sel,
                       write=False).columns
        assert np.all(np.isfinite(c["gps_innov_pos_n"][np.isfinite(c["gps_nis"])]))
        v = np.column_stack([c["vel_n"], c["vel_e"]])
        u = v / np.linalg.norm(v, axis=1)[:, None]
        along = np.sum(u * np.column_stack([c["err_pos_n"], c["err_pos_e"]]), axis=1)
        assert abs(np.mean(along[c["t"] > 10.0])) < 0.1, np.mean(along[c["t"] > 10.0])


def _point_sampled_streams(rate_hz, seed):
    """The turn's truth at 100 Hz, read as instantaneous IMU samples at ``rate_hz`` (what
    ArduPilot logs) plus consumer-grade noise, with body-rate vibration of 0.2 rad/s at 23 Hz
    and 2 m/s^2 at 31 Hz that the samples alias; GPS 5 Hz, baro 10 Hz from the truth."""
    _, truth, _, _ = simulated("turn")
    rng = np.random.default_rng(seed)
    t = truth["t"]
    k = np.arange(0, len(t), int(round(100 / rate_hz)))
    ts = t[k]
    gyr = np.column_stack([truth[f"gyr_{a}"][k] for a in "xyz"])
    acc = np.column_stack([truth[f"acc_{a}"][k] for a in "xyz"])
    gyr = gyr + 0.2 * np.sin(2 * np.pi * 23.0 * ts[:, None] + np.array([0.0, 1.0, 2.0]))
    acc = acc + 2.0 * np.sin(2 * np.pi * 31.0 * ts[:, None] + np.array([0.5, 1.5, 2.5]))
    gyr += rng.normal(0, 0.005, gyr.shape)
    acc += rng.normal(0, 0.05, acc.shape)
    g = np.arange(0, len(t), 20)
    pos = np.column_stack([truth[f"pos_{a}"][g] for a in "ned"]) + rng.normal(0, 0.5, (len(g), 3))
    vel = np.column_stack([truth[f"vel_{a}"][g] for a in "ned"]) + rng.normal(0, 0.1, (len(g), 3))
    b = np.arange(0, len(t), 10)
    streams = Streams(
        imu=dict(t=ts, acc=acc, gyr=gyr, interval_mean=False),
        aiding=dict(gps=dict(t=t[g], pos=pos, llh=pos, vel=vel),
                    baro=dict(t=t[b], alt=500.0 - truth["pos_d"][b] + rng.normal(0, 0.5, len(b)))),
        origin=(np.radians(40.4), np.radians(-3.6), 500.0), flat=True)
    return streams, truth


@pytest.mark.parametrize("kind", INS)
def test_a_25hz_instantaneous_imu_keeps_the_filter_consistent(kind):
    from uavfusion.pipeline.estimation_errors import errors_vs_truth, nees
    from uavfusion.sensors import baro, gps

    imu = ImuParams(**PRESETS["consumer"])
    assumed = assumed_from_params(imu, gps.GpsParams(pos_sigma_h_m=0.0, pos_sigma_v_m=0.0,
                                                     pos_white_h_m=0.5, pos_white_v_m=0.5,
                                                     vel_sigma_mps=0.1),
                                  baro.BaroParams(noise_sigma_m=0.5, drift_sigma_m=0.0),
                                  None, 0.01, 0.04)
    cfg, cls = make_filter({"type": kind, "sensors": ["imu", "gps", "baro"]})
    out_nees, h = [], []
    for seed in range(2):
        streams, truth = _point_sampled_streams(25.0, seed)
        out = cls(cfg, assumed).run(streams)
        err, _ = errors_vs_truth(out, truth)
        k = out.t > 10.0
        out_nees.append(np.nanmean(nees(err, out.P, list(range(9)))[k]))
        h.append(np.sqrt(np.mean(err[k, 0] ** 2 + err[k, 1] ** 2)))
    # without the sampling noise: NEES 40-60 and fixes rejected; with it 5.8-6.0 (dof 9):
    # conservative, not inflated out of the test (a tenfold noise would put it near 1)
    assert 9 / 3 < np.mean(out_nees) < 2 * 9, out_nees
    assert np.mean(h) < 0.8, h
    assert not any("not meaningful" in n for n in out.notes)


def test_an_ins_run_on_an_imu_too_slow_for_it_says_so():
    # a telemetry log's IMU at 1-4 Hz (the ArduCopter hover's tlog: 1 Hz, an EKF forced on
    # it drifted 58 m): the run's summary says its estimates are not meaningful
    streams, _ = _point_sampled_streams(5.0, 0)
    cfg, cls = make_filter({"type": "ekf", "sensors": ["imu", "gps", "baro"]})
    out = cls(cfg, assumed_from_params(None, None, None, None, 0.01)).run(streams)
    assert any("5.0 Hz, below the 20 Hz an INS needs" in n for n in out.notes), out.notes


@pytest.mark.parametrize("kind", INS)
def test_the_fix_that_initializes_is_not_fused_again_and_the_state_starts_at_it(turn, kind):
    # the first fix set the position at the IMU's first step even when it came later, and was
    # then fused again as an update (its noise counted twice)
    store, traj_id = turn
    sel = {"gps": Selection(rate_hz=5.0, phase_s=0.13)}  # the first fix at 0.13 s
    res = run_fusion(store, traj_id, 0, {"type": kind}, selection=sel, write=False)
    c = res.columns
    assert c["t"][0] >= 0.13 - 1e-9  # the state starts at the first step at or after the fix
    fused = c["t"][np.isfinite(c["gps_nis"])]
    assert fused[0] > 0.13 + 0.1  # the next fix (0.33 s) is the first update


@pytest.mark.parametrize("kind", INS)
def test_a_segment_without_a_fix_in_a_gps_flight_is_left_out(turn, kind):
    # review: IMU gaps inside a GPS outage started the middle segment at the origin with
    # zero velocity, claiming 100 m (643 m and 40 m/s off, 1099 m by 30 s); dead reckoning
    # across the gap instead diverged too (950 m by 30 s): no estimate until a fix comes
    store, traj_id = turn
    sel = {"imu": Selection(rate_hz=100.0, outages=((15.0, 16.0), (30.0, 31.0))),
           "gps": Selection(rate_hz=5.0, outages=((5.0, 40.0),))}
    c = run_fusion(store, traj_id, 0, {"type": kind}, selection=sel, write=False).columns
    assert set(np.unique(c["segment"])) == {0, 2}
    assert not np.any((c["t"] > 15.5) & (c["t"] < 40.0))
    assert c["t"][c["segment"] == 2][0] >= 40.0  # the last segment starts at its first fix
    assert np.max(_h(c)) < 15.0, np.max(_h(c))
