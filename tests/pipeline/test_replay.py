"""A real flight replayed as truth (``uavfusion simulate --from-log``): the replay follows
the log's positions within its smoothing residual, its specific force and body rate match
the log's IMU within the sensor's noise and bias, it is self-consistent as a simulated
truth is, sensors generate on it, and an experiment compares a filter on the log's sensors
with the same filter on synthetic sensors with the noise measured in the log.

Logs: ``tests/data/real_quad_mission_esc_status.ulg`` (a real PX4 flight, replayed from
its onboard estimate: 95 reference rows at ~5 Hz with gaps to 1.8 s, IMU 9.6 Hz with
3-8 m/s^2 of vibration) and, where ``../shared/realdata`` is present,
``px4/sitl_quad_position.ulg`` (PX4 SITL, replayed from the simulator's truth).
"""

import json
import os
from pathlib import Path

import numpy as np
import pytest
from conftest import REALDATA, ROOT
from scipy.spatial.transform import Rotation

from uavfusion.datasets.store import Store, read_columns
from uavfusion.pipeline.cli import main
from uavfusion.pipeline.importer import import_log
from uavfusion.pipeline.truth.replay import ReplayConfig, measured_sensors, replay_to_store

MISSION = ROOT / "tests" / "data" / "real_quad_mission_esc_status.ulg"
SITL = Path(os.environ.get("UAVFUSION_REALDATA", REALDATA)) / "px4" / "sitl_quad_position.ulg"


@pytest.fixture(scope="module")
def mission(tmp_path_factory):
    store = Store(tmp_path_factory.mktemp("replay") / "store")
    log_id, _ = import_log(MISSION, store)
    traj_id, written, info = replay_to_store(store, log_id)
    assert written
    return store, log_id, traj_id, info


@pytest.fixture(scope="module")
def sitl(tmp_path_factory):
    if not SITL.is_file():
        pytest.skip(f"{SITL} absent (../shared/realdata, or set UAVFUSION_REALDATA)")
    store = Store(tmp_path_factory.mktemp("replay_sitl") / "store")
    log_id, _ = import_log(SITL, store)
    traj_id, _, info = replay_to_store(store, log_id)
    return store, log_id, traj_id, info


def _imu_residual(store, log_id, traj_id, t0, q):
    """The log's IMU ``q`` ("acc" or "gyr") less the replay's truth at its samples (n, 3),
    the 1 s means of that, and the samples' white sigma from successive differences."""
    tr = read_columns(store.truth_path(traj_id))
    imu = read_columns(store.measurement_path(log_id, 0, "imu"))
    ti = imu["t"] - t0
    m = (ti >= tr["t"][0]) & (ti <= tr["t"][-1])
    d = np.column_stack([imu[f"{q}_{a}"][m] - np.interp(ti[m], tr["t"], tr[f"{q}_{a}"])
                         for a in "xyz"])
    k = max(1, int(round(1.0 / np.median(np.diff(imu["t"])))))
    n = len(d) // k * k
    means = d[:n].reshape(-1, k, 3).mean(axis=1)
    dd = np.diff(np.column_stack([imu[f"{q}_{a}"] for a in "xyz"]), axis=0)
    white = 1.4826 * np.median(np.abs(dd - np.median(dd, axis=0)), axis=0) / np.sqrt(2)
    return d, means, white, k


def _follows_the_log(store, log_id, traj_id, info, table):
    """RMS per axis of the replay's positions and velocities against the log's ``table``
    at its own times."""
    src = read_columns(table)
    tr = read_columns(store.truth_path(traj_id))
    ts = src["t"] - info["t0_log_s"]
    m = (ts >= 0) & (ts <= tr["t"][-1]) & np.isfinite(src["pos_n"])
    dp = np.column_stack([np.interp(ts[m], tr["t"], tr[c]) - src[c][m]
                          for c in ("pos_n", "pos_e", "pos_d")])
    dv = np.column_stack([np.interp(ts[m], tr["t"], tr[c]) - src[c][m]
                          for c in ("vel_n", "vel_e", "vel_d")])
    return np.sqrt(np.mean(dp**2, axis=0)), np.sqrt(np.mean(dv**2, axis=0))


def test_replay_of_a_real_flight_follows_its_onboard_estimate(mission):
    """Positions within the smoothing residual the replay states (measured 3.4/4.6/4.5 cm
    rms: a 5 Hz estimate with 1.8 s gaps, knots every 0.42 s); velocities 5-8 cm/s."""
    store, log_id, traj_id, info = mission
    assert info["followed"] == "reference" and info["samples"] == 95
    assert max(info["residual_rms_m"]) < 0.06, info
    dp, dv = _follows_the_log(store, log_id, traj_id, info, store.reference_path(log_id))
    # at the log's own times the replay's 200 Hz samples, interpolated, are the spline
    np.testing.assert_allclose(dp, info["residual_rms_m"], rtol=0.05, atol=2e-3)
    assert np.all(dv < 0.1), dv
    tr = read_columns(store.truth_path(traj_id))
    assert list(tr) == list(read_columns(store.truth_path(traj_id)))
    from uavfusion.datasets.schema import TRUTH

    assert list(tr) == TRUTH
    assert tr["t"][0] == 0.0 and np.allclose(np.diff(tr["t"]), 1 / 200, atol=1e-9)


def test_replayed_specific_force_matches_the_real_accelerometer(mission):
    """Against the log's 9.6 Hz accelerometer (vibration 3.4/4.4/8.0 m/s^2 white from its
    differences): 1 s means of the residual scatter 1.35/1.77/2.96 m/s^2 about their mean,
    where the white noise alone gives 1.07/1.40/2.53 (1.17-1.27 times that: the rest is
    what a 5 Hz estimate cannot resolve); offsets -0.16/0.18/-0.66 m/s^2 (z: the thrust
    axis).  The gyro: 0.19/0.12/0.06 rad/s against white 0.10/0.04/0.05, offsets under
    0.021 rad/s."""
    store, log_id, traj_id, info = mission
    d, means, white, k = _imu_residual(store, log_id, traj_id, info["t0_log_s"], "acc")
    scatter = means.std(axis=0)
    print("acc offset", d.mean(0).round(3), "1 s scatter", scatter.round(3), "white/sqrt(k)",
          (white / np.sqrt(k)).round(3))
    assert np.all(scatter < 1.5 * white / np.sqrt(k)), (scatter, white / np.sqrt(k))
    assert np.all(np.abs(d.mean(axis=0)) < 1.0)
    d, means, white, k = _imu_residual(store, log_id, traj_id, info["t0_log_s"], "gyr")
    print("gyr offset", d.mean(0).round(4), "1 s scatter", means.std(0).round(4),
          "white/sqrt(k)", (white / np.sqrt(k)).round(4))
    assert np.all(means.std(axis=0) < 0.25)
    assert np.all(np.abs(d.mean(axis=0)) < 0.05)


def _self_consistency(tr, g):
    """Max errors of dp/dt = v (trapezoid), dv/dt = C f + g (central differences at the
    samples) and of the attitude integrated from the gyro (midpoint rate, exp map)."""
    t = tr["t"]
    dt = np.diff(t)
    P = np.column_stack([tr[c] for c in ("pos_n", "pos_e", "pos_d")])
    V = np.column_stack([tr[c] for c in ("vel_n", "vel_e", "vel_d")])
    f = np.column_stack([tr[f"acc_{a}"] for a in "xyz"])
    w = np.column_stack([tr[f"gyr_{a}"] for a in "xyz"])
    R = Rotation.from_quat(np.column_stack([tr[c] for c in ("q_x", "q_y", "q_z", "q_w")]))
    e_p = np.abs(np.diff(P, axis=0) - 0.5 * (V[1:] + V[:-1]) * dt[:, None]).max()
    a = (V[2:] - V[:-2]) / (t[2:] - t[:-2])[:, None]
    model = R[1:-1].apply(f[1:-1]) + np.array([0.0, 0.0, g])
    e_v = np.abs(a - model).max()
    rot = R[0]
    err = 0.0
    for i in range(len(t) - 1):
        rot = rot * Rotation.from_rotvec(0.5 * (w[i] + w[i + 1]) * dt[i])
        if i % 20 == 19:
            err = max(err, (rot.inv() * R[i + 1]).magnitude())
    return e_p, e_v, err


@pytest.mark.parametrize("which", ["mission", "sitl"])
def test_replayed_truth_is_self_consistent(which, request):
    """The equations hold to the integration rules' errors at 200 Hz, the spline being
    exact: dp/dt = v by the trapezoid to 1e-5 m a step (its error dt^3/12 x jerk, 1e-6 m
    for 100 m/s^3; measured 2e-7 mission / 1.0e-6 SITL), dv/dt = C f + g by central
    differences to 0.02 m/s^2 (error dt^2/6 x snap; measured 6e-4 / 9e-3: the SITL touch
    -downs), the gyro integrated over the whole flight (midpoint rate, exp map) onto the
    attitude within 0.05 deg (measured 0.001 deg over 40 s / 0.014 deg over 61 s)."""
    store, log_id, traj_id, info = request.getfixturevalue(which)
    tr = read_columns(store.truth_path(traj_id))
    e_p, e_v, e_q = _self_consistency(tr, info["g_mps2"])
    print(which, "dp", e_p, "dv", e_v, "attitude deg", np.degrees(e_q))
    assert e_p < 1e-5 and e_v < 0.02 and np.degrees(e_q) < 0.05


def test_replay_of_a_simulator_truth(sitl):
    """PX4 SITL: the simulator's truth followed to 2.8/3.1/1.4 mm rms (its positions are ~6
    Hz samples interpolated onto the attitude's times), its velocity to 4-7 mm/s; the
    replay's specific force against the simulated IMU, 1 s means: offsets -0.21/0.18/-0.08
    m/s^2 (the Gazebo accelerometer's turn-on and Gauss-Markov bias: the preset's sigma is
    0.196) and scatter 0.026/0.019/0.052 m/s^2 about them (take-off and touch-down jolts
    and the bias's drift); the gyro offsets 1.3e-3/5.9e-3/0 rad/s (sigma 8.7e-3), scatter
    under 4e-3 rad/s."""
    store, log_id, traj_id, info = sitl
    assert info["followed"] == "truth"
    dp, dv = _follows_the_log(store, log_id, traj_id, info, store.truth_path(log_id))
    print("sitl position rms", dp, "velocity rms", dv)
    assert np.all(dp < 0.005) and np.all(dv < 0.01)
    d, means, _, _ = _imu_residual(store, log_id, traj_id, info["t0_log_s"], "acc")
    print("acc offset", d.mean(0), "1 s scatter", means.std(0))
    assert np.all(np.abs(d.mean(axis=0)) < 2 * 0.196) and np.all(means.std(axis=0) < 0.1)
    d, means, _, _ = _imu_residual(store, log_id, traj_id, info["t0_log_s"], "gyr")
    print("gyr offset", d.mean(0), "1 s scatter", means.std(0))
    assert np.all(np.abs(d.mean(axis=0)) < 2 * 8.7e-3) and np.all(means.std(axis=0) < 0.01)


def test_cli_simulate_from_log_then_generate(mission, tmp_path, capsys):
    store, log_id, traj_id, _ = mission
    sensors = tmp_path / "measured.toml"
    main(["--store", str(store.root), "simulate", "--from-log", log_id[:12], "--json",
          "--sensors-out", str(sensors)])
    out = json.loads(capsys.readouterr().out)
    assert out["trajectory"] == traj_id and not out["written"] and sensors.is_file()
    assert out["measured"]["imu"]["accel_sigma_mps2"][2] > 1.0  # the vibration, measured
    main(["--store", str(store.root), "generate", traj_id, "--seeds", "0-1", "--sensors",
          str(sensors)])
    assert store.seeds(traj_id) == [0, 1]
    imu = read_columns(store.measurement_path(traj_id, 0, "imu"))
    assert len(imu["t"]) == len(read_columns(store.truth_path(traj_id))["t"])
    assert not store.is_log(traj_id)


def _exp(path, name, traj, seeds, sensors_toml, kind):
    path.write_text(f"""name = "{name}"
trajectory = "{traj}"
seeds = {seeds}
{sensors_toml}
[[filter]]
name = "{kind}"
type = "{kind}"
sensors = {'["gps", "baro"]' if kind == "kf" else '["imu", "gps", "baro", "mag"]'}
[evaluation]
skip_s = 5
[record]
rrd = "none"
""")
    return path


def _real_vs_synthetic(store, log_id, traj_id, info, tmp_path, kind, seeds):
    from uavfusion.pipeline.evaluate import evaluate
    from uavfusion.pipeline.experiment import load_experiment
    from uavfusion.pipeline.montecarlo import run_experiment

    truth = read_columns(store.truth_path(traj_id))
    text, measured = measured_sensors(store, log_id, truth, info["t0_log_s"])
    sens = "[sensors]\n" + "\n".join(
        f"[sensors.{s}]\n{body}" for s, body in _tables(text).items())
    rows = {}
    for label, traj, sd, st in (("real", log_id, "[0]", ""),
                                ("synthetic", traj_id, str(list(seeds)), sens)):
        exp = load_experiment(_exp(tmp_path / f"{label}.toml", f"{label}_{kind}", traj, sd,
                                   st, kind))
        rep = run_experiment(exp, store, workers=1, progress=False, evaluate=False)
        assert not rep.failed, rep.failed
        summary, _ = evaluate(exp, store, rep.traj_id, figures=False)
        rows[label] = summary["filters"][0]
    return rows, measured


def _tables(text):
    import tomllib

    from uavfusion.frames.config import dump_toml

    return {s: dump_toml(v) for s, v in tomllib.loads(text).items()}


def test_kf_on_the_real_sensors_and_on_synthetic_ones(mission, tmp_path):
    """The real flight: the KF (GPS + baro: the log's IMU is too slow for an INS) on the
    log's own GPS and baro, scored against the onboard estimate, and on synthetic GPS and
    baro with the log's measured noise on its replay, 3 seeds: horizontal RMSE (real) 0.19
    m against (synthetic) 0.18 m, vertical 2.07 m against 0.50 m, velocity 0.29 against
    0.25 m/s: the real GPS height sits 2.0 m off the onboard estimate (which follows the
    baro) for the whole flight, an offset the synthetic GPS's zero-mean errors do not
    have (DESIGN.md, Smoothing and replayed truth)."""
    store, log_id, traj_id, info = mission
    rows, measured = _real_vs_synthetic(store, log_id, traj_id, info, tmp_path, "kf",
                                        (0, 1, 2))
    print(json.dumps({k: {m: v[m] for m in ("rmse_pos_h", "rmse_pos_d", "rmse_vel_3d")}
                      for k, v in rows.items()}, indent=1), json.dumps(measured))
    for r in rows.values():
        assert np.isfinite(r["rmse_pos_h"]) and r["rmse_pos_h"] < 1.0


def test_ekf_on_the_real_sensors_and_on_synthetic_ones(sitl, tmp_path):
    """PX4 SITL: the EKF on the log's simulated sensors against the simulator's truth, and
    on synthetic sensors with the noise measured in the log on the replay, 3 seeds (numbers
    in DESIGN.md, Smoothing and replayed truth)."""
    store, log_id, traj_id, info = sitl
    rows, measured = _real_vs_synthetic(store, log_id, traj_id, info, tmp_path, "ekf",
                                        (0, 1, 2))
    keys = ("rmse_pos_h", "rmse_pos_d", "rmse_vel_3d", "rmse_roll_deg", "rmse_pitch_deg",
            "rmse_yaw_deg", "mean_nees")
    print(json.dumps({k: {m: v.get(m) for m in keys} for k, v in rows.items()}, indent=1))
    for r in rows.values():
        assert np.isfinite(r["rmse_pos_h"]) and r["rmse_pos_h"] < 1.0


def test_a_smoothed_run_as_the_pseudo_truth(sitl):
    """On a log, the RTS-smoothed EKF (``fuse --smooth``) can be the replay's source
    (``estimates:<id>-rts``).  PX4 SITL against the simulator's truth: the smoothed EKF's
    replay is off by 0.078 m horizontally, 0.046 m/s, 0.66 deg of tilt, where the replay of
    the onboard estimate (EKF2, 5 Hz rows) is off by 0.105 m, 0.096 m/s, 1.59 deg."""
    store, log_id, _, _ = sitl
    from uavfusion.pipeline.fusion import run_fusion

    res = run_fusion(store, log_id, 0, {"type": "ekf"}, smooth=True)
    fid = res.smoothed.filter_id
    truth = read_columns(store.truth_path(log_id))
    errs = {}
    for source in (f"estimates:{fid}", "reference"):
        traj_id, _, info = replay_to_store(store, log_id, ReplayConfig(source=source))
        assert info["followed"] == source
        tr = read_columns(store.truth_path(traj_id))
        ts = truth["t"] - info["t0_log_s"]
        m = (ts >= 0) & (ts <= tr["t"][-1])
        e = {c: np.interp(ts[m], tr["t"], tr[c]) - truth[c][m] for c in (
            "pos_n", "pos_e", "vel_n", "vel_e", "vel_d", "roll", "pitch")}
        errs[source] = (float(np.sqrt(np.mean(e["pos_n"] ** 2 + e["pos_e"] ** 2))),
                        float(np.sqrt(np.mean(e["vel_n"] ** 2 + e["vel_e"] ** 2
                                              + e["vel_d"] ** 2))),
                        float(np.degrees(np.sqrt(np.mean(e["roll"] ** 2 + e["pitch"] ** 2)))))
    print(errs)
    smoothed, onboard = errs[f"estimates:{fid}"], errs["reference"]
    assert smoothed[0] < 0.15 and all(a < b for a, b in zip(smoothed, onboard, strict=True))
