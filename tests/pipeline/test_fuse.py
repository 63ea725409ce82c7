"""``uavfusion fuse`` end to end, the estimates table on disk, divergence, bad configs."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import simulated

from uavfusion.datasets.store import read_columns, read_metadata, table_from_columns, write_table
from uavfusion.pipeline.cli import main
from uavfusion.pipeline.fusion import run_fusion
from uavfusion.pipeline.generate import generate_seeds
from uavfusion.pipeline.truth.simulate import simulate_to_store
from uavfusion.sensors.config import default_config


@pytest.fixture
def turn(store):
    traj_id, _ = simulate_to_store(simulated("turn")[0], store)
    generate_seeds(store, traj_id, [0, 1], default_config())
    return store, traj_id


def test_cli_fuse_writes_estimates_and_prints_a_summary(turn, capsys):
    store, traj_id = turn
    main(["--store", str(store.root), "fuse", traj_id, "--seed", "1", "--filter", "ekf"])
    out = capsys.readouterr().out
    assert "position RMSE" in out and "raw GPS RMSE" in out and "mean NIS" in out
    assert "mean NEES" in out and "attitude RMSE" in out
    main(["--store", str(store.root), "fuse", traj_id, "--seed", "1", "--filter", "ekf",
          "--json"])
    info = json.loads(capsys.readouterr().out)
    path = info["estimates"]
    cols = read_columns(path)
    meta = read_metadata(path)
    assert meta["kind"] == "estimates" and meta["seed"] == 1 and meta["filter_type"] == "ekf"
    assert meta["filter"] == info["filter"] and 'type = "ekf"' in meta["config"]
    assert meta["diverged"] == ""
    # one row per IMU step at 100 Hz over the 68 s flight
    assert len(cols["t"]) == pytest.approx(100 * simulated("turn")[1]["t"][-1], abs=2)
    # the stored RMSE is what a numpy computation on the file gives
    truth = simulated("turn")[1]
    j = np.searchsorted(truth["t"], cols["t"] - 1e-9)
    e = np.hypot(cols["err_pos_n"], cols["err_pos_e"])
    assert np.sqrt(np.mean(e**2)) == pytest.approx(info["rmse_pos_h"], rel=1e-6)
    # and the stored position against the truth gives it to the position's resolution
    # (1e-4 m, each value within half of it: the RMSE within sqrt(2) / 2 of it)
    e = np.hypot(cols["pos_n"] - truth["pos_n"][j], cols["pos_e"] - truth["pos_e"][j])
    assert abs(np.sqrt(np.mean(e**2)) - info["rmse_pos_h"]) <= 0.71e-4
    assert info["rmse_pos_h"] < info["rmse_gps_h"]
    assert "estimates/trajectory=" in path and "/seed=1/filter=" in path


@pytest.mark.parametrize("kind", ["ekf", "ukf"])
def test_magnetometer_heading_error_model_covers_the_iron(turn, kind):
    # The heading from a magnetometer with 1 uT of hard iron (default sensors) is off by up
    # to 3 deg, varying with the heading, on a 26 uT horizontal field.  With a constant
    # heading bias the gate rejected ~330 of the 695 headings, yaw was 9.9 deg and the NEES
    # 1075 (dof 9); the iron in R as white noise: 1.7-2.2 deg, NEES 21-33 (attitude 15-22,
    # dof 3).  The bias walking with the heading turned: 0.57-1.36 deg, NEES 4.8-6.6,
    # attitude 1.4-2.5
    store, traj_id = turn
    for seed in (0, 1):
        res = run_fusion(store, traj_id, seed, {"type": kind,
                                                "sensors": ["imu", "gps", "baro", "mag"]},
                         write=False)
        m = res.metrics
        assert m["rejected_mag"] <= 5 and m["rmse_yaw_deg"] < 3.0, m
        assert m["mean_nees"] < 2 * m["nees_dof"], m
        assert np.nanmean(res.columns["nees_att"]) < 6.0, m


def test_filter_config_file_and_selection(turn, tmp_path, capsys):
    store, traj_id = turn
    cfg = tmp_path / "kf.toml"
    cfg.write_text('[filter]\ntype = "kf"\nname = "kf_slow"\naccel_psd = 5.0\n'
                   '[sensors.gps]\nrate_hz = 1\n')
    main(["--store", str(store.root), "fuse", traj_id, "--config", str(cfg), "--json"])
    info = json.loads(capsys.readouterr().out)
    assert info["filter"].startswith("kf_slow-")
    cols = read_columns(info["estimates"])
    assert np.sum(np.isfinite(cols["gps_nis"])) == pytest.approx(68, abs=2)  # 1 Hz


@pytest.mark.parametrize("args, expect", [
    (["--filter", "ekx"], "unknown filter type `ekx`"),
    (["--seed", "7"], "has no seed 7"),
    (["--filter", "ekf", "--seed", "7"], "has no seed 7"),
])
def test_bad_fuse_arguments_one_line(turn, capsys, args, expect):
    store, traj_id = turn
    with pytest.raises(SystemExit) as exc:
        main(["--store", str(store.root), "fuse", traj_id, *args])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert expect in err and "\n" not in err


def test_divergence_is_reported_and_the_estimates_kept(turn, capsys):
    store, traj_id = turn
    path = store.measurement_path(traj_id, 0, "imu")
    cols = read_columns(path)
    k = np.searchsorted(cols["t"], 30.0)
    cols["gyr_x"][k:k + 4] = np.nan  # a broken sensor
    write_table(path, table_from_columns(cols, read_metadata(path)))
    res = run_fusion(store, traj_id, 0, {"type": "ekf"})
    assert "diverged at t = 30.0" in res.diverged and "non-finite" in res.diverged
    assert res.columns["t"][-1] < 30.0 and len(res.columns["t"]) > 2900
    meta = read_metadata(res.path)
    assert meta["diverged"] == res.diverged
    assert pq.read_metadata(res.path).num_rows == len(res.columns["t"])
    # at an output rate (the EKF writing only those rows): the same rows of the same run,
    # the last step before the divergence included
    ten = run_fusion(store, traj_id, 0, {"type": "ekf", "output_rate_hz": 10}, write=False)
    assert ten.diverged == res.diverged and ten.columns["t"][-1] == res.columns["t"][-1]
    j = np.searchsorted(res.columns["t"], ten.columns["t"])
    for c in res.columns:
        np.testing.assert_array_equal(res.columns[c][j], ten.columns[c], err_msg=c)
    with pytest.raises(SystemExit) as exc:
        main(["--store", str(store.root), "fuse", traj_id, "--seed", "0", "--filter", "ekf"])
    assert exc.value.code == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "ekf-" in err[0] and "t = 30.0" in err[0]


def test_gps_latency_is_fused_at_the_time_of_validity(tmp_path):
    # GPS fixes stamped 0.3 s after the instant they measure, on a turn at 30 m/s: fused
    # at their stamps they would lie ~9 m behind; the pipeline re-stamps them (and the
    # same for every sensor) to stamp - latency, as a delayed-horizon filter fuses them
    from uavfusion.datasets.store import Store
    from uavfusion.pipeline import fusion as F
    from uavfusion.pipeline.estimation_errors import errors_vs_truth
    from uavfusion.sensors.config import sensors_from_dict

    runs = {}
    for lag in (0.0, 0.3):
        store = Store(tmp_path / f"lag{lag}")
        traj_id, _ = simulate_to_store(simulated("turn")[0], store)
        generate_seeds(store, traj_id, [0], sensors_from_dict(
            {"imu": {}, "gps": {"latency_s": lag}, "baro": {}, "mag": {}}, "test"))
        cfg, cls = F.make_filter({"type": "ekf"})
        traj = F.load_trajectory(store, traj_id)
        streams, assumed, _ = F.load_streams(store, traj, 0, cfg.sensors)
        stored = read_columns(store.measurement_path(traj_id, 0, "gps"))
        # every fix the filter sees is a stored fix (the same position), moved back by
        # the latency
        seen = streams.gps["t"] + lag
        j = np.clip(np.searchsorted(stored["t"], seen - 1e-9), 0, len(stored["t"]) - 1)
        np.testing.assert_allclose(stored["t"][j], seen, atol=1e-9)
        np.testing.assert_array_equal(stored["pos_n"][j], streams.gps["pos"][:, 0])
        assert assumed.gps_latency == lag
        runs[lag] = run_fusion(store, traj_id, 0, {"type": "ekf"}, write=False)
        if lag:
            streams.gps["t"] = streams.gps["t"] + lag  # what fusing at the stamps would do
            out = cls(cfg, assumed).run(streams)
            err, _ = errors_vs_truth(out, traj.truth)
            k = out.t > 10.0
            stamped = float(np.sqrt(np.mean(np.sum(err[k, :2] ** 2, axis=1))))
    aligned, ideal = runs[0.3].metrics["rmse_pos_h"], runs[0.0].metrics["rmse_pos_h"]
    assert aligned == pytest.approx(ideal, rel=0.1), (aligned, ideal)
    assert stamped > 2 * ideal, (stamped, ideal)


@pytest.mark.parametrize("kind", ["ekf", "ukf"])
def test_a_filter_locked_out_by_its_gate_resets_to_gps(turn, kind):
    # R / 20 and Q / 100: the gate rejects nearly every fix from the start; without the
    # reset the INS drifts away unaided (measured: 146 m RMSE), with it every 5 s without
    # an accepted fix puts position and velocity back on the fix (measured: 9.0 m EKF and
    # UKF)
    store, traj_id = turn
    rmse = {}
    for reset in (0.0, 5.0):
        table = {"type": kind, "gps_reset_s": reset, "measurement_noise_scale": 0.05,
                 "process_noise_scale": 0.01}
        c = run_fusion(store, traj_id, 0, table, write=False).columns
        k = c["t"] > 10.0
        assert np.mean(c["gps_rejected"][np.isfinite(c["gps_nis"]) & k]) > 0.9
        rmse[reset] = float(np.sqrt(np.mean(c["err_pos_n"][k] ** 2 + c["err_pos_e"][k] ** 2)))
    assert rmse[0.0] > 50.0 and rmse[5.0] < 10.0, rmse


def test_fuse_without_a_filter_runs_the_default_and_says_why_on_a_slow_imu(turn, capsys):
    # the EKF by default; a log whose IMU is below 20 Hz (PX4's default log profile keeps
    # sensor_combined at 9.6 Hz here: EKF 3.4 m, roll 10 deg) gets the KF, with one line why
    from conftest import ROOT

    from uavfusion.pipeline.importer import import_log

    store, traj_id = turn
    main(["--store", str(store.root), "fuse", traj_id, "--json"])
    info = json.loads(capsys.readouterr().out)
    assert info["filter"].startswith("ekf-") and info["filter_choice"] == ""
    log_id, _ = import_log(ROOT / "tests" / "data" / "real_quad_mission_esc_status.ulg", store)
    main(["--store", str(store.root), "fuse", log_id, "--json"])
    cap = capsys.readouterr()
    info = json.loads(cap.out)
    assert info["filter"].startswith("kf-") and "9.6 Hz" in info["filter_choice"]
    assert cap.err.count("\n") == 1 and "below the 20 Hz" in cap.err
    assert info["rmse_pos_h"] <= info["rmse_gps_h"] + 0.1
    # its baro reads 203 m below the GPS height: a zero bias with the 30 m prior rejected
    # all 110 samples (NIS 44.5); the bias is now set from the first sample the prior
    # contradicts
    assert info["rejected_baro"] == 0 and info["mean_nis_baro"] < 3.0, info


def test_a_log_without_reference_or_gps_still_fuses(store, capsys):
    # ArduCopter 3.2 logs have no POS (no reference); a GPS-denied flight has no GPS: the
    # fusion used to fail on the missing truth.parquet and on 'has no gps measurements'
    from conftest import ROOT

    from uavfusion.pipeline.importer import import_log

    traj_id, _ = import_log(ROOT / "tests" / "data" / "real_vtol_ground_sample_small.ulg",
                            store)
    store.reference_path(traj_id).unlink()
    main(["--store", str(store.root), "fuse", traj_id, "--filter", "ekf"])
    out = capsys.readouterr().out
    assert "nothing to score against" in out and "position RMSE" not in out
    store.measurement_path(traj_id, 0, "gps").unlink()
    main(["--store", str(store.root), "fuse", traj_id, "--json"])
    info = json.loads(capsys.readouterr().out)
    assert info["scored"] is False and any("unobservable" in n for n in info["notes"])
    from uavfusion.pipeline.fusion import read_estimates

    cols = read_estimates(info["estimates"])  # roll: from the stored quaternion
    assert np.all(np.isfinite(cols["roll"])) and np.all(np.isnan(cols["err_pos_n"]))
