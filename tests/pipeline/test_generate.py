"""Measurement generations: reproducibility, parallel workers, store, CLI, bad input."""

import json

import numpy as np
import pytest
from conftest import EXAMPLES, simulated

from uavfusion.datasets.store import read_columns, read_metadata
from uavfusion.pipeline.cli import main
from uavfusion.pipeline.generate import generate_seed, generate_seeds
from uavfusion.pipeline.truth.simulate import simulate_to_store
from uavfusion.sensors.config import default_config, load_sensor_file, sensors_from_dict
from uavfusion.sensors.gps import geodetic as gps_geodetic


@pytest.fixture
def turn(store):
    spec = simulated("turn")[0]
    traj_id, _ = simulate_to_store(spec, store)
    return store, traj_id


def _same(a, b):
    assert a.keys() == b.keys()
    return all(np.array_equal(a[k], b[k]) for k in a)


def test_same_key_same_data_every_seed_differs(turn):
    store, traj_id = turn
    truth = read_columns(store.truth_path(traj_id))
    cfg = default_config()
    a = generate_seed(truth, traj_id, 3, cfg)
    b = generate_seed(truth, traj_id, 3, cfg)
    assert all(_same(a[s], b[s]) for s in a)
    c = generate_seed(truth, traj_id, 4, cfg)
    for s in a:
        assert not np.array_equal(a[s][list(a[s])[1]], c[s][list(c[s])[1]])
    # another trajectory id with the same truth gets other noise
    d = generate_seed(truth, "other-000000", 3, cfg)
    assert not np.array_equal(a["imu"]["gyr_x"], d["imu"]["gyr_x"])


def test_adding_or_changing_one_sensor_leaves_the_others_alone(turn):
    store, traj_id = turn
    truth = read_columns(store.truth_path(traj_id))
    only_imu = sensors_from_dict({"imu": {}}, "a")
    all4 = default_config()
    changed_gps = sensors_from_dict({"imu": {}, "gps": {"pos_sigma_h_m": 9.0}, "baro": {}}, "c")
    ref = generate_seed(truth, traj_id, 1, only_imu)["imu"]
    assert _same(ref, generate_seed(truth, traj_id, 1, all4)["imu"])
    assert _same(ref, generate_seed(truth, traj_id, 1, changed_gps)["imu"])
    base_baro = generate_seed(truth, traj_id, 1, all4)["baro"]
    assert _same(base_baro, generate_seed(truth, traj_id, 1, changed_gps)["baro"])


def test_one_and_two_workers_write_identical_files(turn, tmp_path):
    store, traj_id = turn
    from uavfusion.datasets.store import Store

    other = Store(tmp_path / "other")
    simulate_to_store(simulated("turn")[0], other)
    cfg = default_config()
    generate_seeds(store, traj_id, [0, 1, 2, 3], cfg, workers=1)
    generate_seeds(other, traj_id, [3, 2, 1, 0], cfg, workers=2)
    for seed in range(4):
        for sensor in cfg.names():
            a = read_columns(store.measurement_path(traj_id, seed, sensor))
            b = read_columns(other.measurement_path(traj_id, seed, sensor))
            assert _same(a, b), (seed, sensor)


def test_store_round_trip_metadata_and_skip(turn):
    store, traj_id = turn
    cfg = default_config()
    truth = read_columns(store.truth_path(traj_id))
    assert generate_seeds(store, traj_id, [5], cfg) == {"generated": [5], "skipped": []}
    mem = generate_seed(truth, traj_id, 5, cfg)
    back = read_columns(store.measurement_path(traj_id, 5, "imu"))
    # the consumer IMU's output is a multiple of its LSB: its counts on disk, lossless
    np.testing.assert_array_equal(back["gyr_x"], mem["imu"]["gyr_x"])
    np.testing.assert_array_equal(back["t"], mem["imu"]["t"])
    # fixed point elsewhere: within half a step (1e-4 m, 1e-6 m/s); the GPS's geodetic
    # fix is derived from its position and the truth (0.1 mm is 1e-9 deg)
    gps = read_columns(store.measurement_path(traj_id, 5, "gps"))
    assert "lat" not in gps and "err_n" not in gps
    np.testing.assert_allclose(gps["pos_n"], mem["gps"]["pos_n"], rtol=0, atol=0.5e-4)
    np.testing.assert_allclose(gps["vel_d"], mem["gps"]["vel_d"], rtol=0, atol=0.5e-6)
    llh = gps_geodetic(gps["t"], truth, cfg["gps"].params.latency_s,
                       np.column_stack([gps["pos_n"], gps["pos_e"], gps["pos_d"]]))
    for c, atol in (("lat", 1e-9), ("lon", 1e-9), ("alt", 0.5e-4)):
        np.testing.assert_allclose(llh[c], mem["gps"][c], rtol=0, atol=atol, err_msg=c)
        assert np.max(np.abs(llh[c] - mem["gps"][c])) > 0  # derived, not stored
    meta = read_metadata(store.measurement_path(traj_id, 5, "imu"))
    assert meta["seed"] == 5 and meta["sensor"] == "imu" and meta["preset"] == "consumer"
    assert meta["config_hash"] == cfg["imu"].config_hash and "gyro_noise_density" in meta[
        "config"]
    assert meta["version"]
    mtime = store.measurement_path(traj_id, 5, "imu").stat().st_mtime_ns
    assert generate_seeds(store, traj_id, [5, 6], cfg)["skipped"] == [5]
    assert store.measurement_path(traj_id, 5, "imu").stat().st_mtime_ns == mtime


def test_selection_keys_do_not_change_the_generation():
    a = sensors_from_dict({"gps": {"rate_hz": 5, "outages": [[10, 20]]}}, "a")["gps"]
    b = sensors_from_dict({"gps": {}}, "b")["gps"]
    assert a.config_hash == b.config_hash
    assert a.selection.rate_hz == 5 and a.selection.outages == ([10, 20],)


def test_cli_generate_list_show_verify_rm(turn, tmp_path, capsys):
    store, traj_id = turn
    st = str(store.root)
    sensors = tmp_path / "sensors.toml"
    sensors.write_text('[imu]\npreset = "tactical"\n[gps]\npos_sigma_h_m = 2.5\n'
                       '[baro]\nquantization_m = 50\nbias_m = 30\n')
    main(["--store", st, "generate", "coordinated", "--seeds", "0-2", "--sensors",
          str(sensors), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert out["generated"] == [0, 1, 2]
    main(["datasets", "show", traj_id, "--json", "--store", st])
    info = json.loads(capsys.readouterr().out)
    assert [g["seed"] for g in info["generations"]] == [0, 1, 2]
    assert set(info["generations"][0]["sensors"]) == {"imu", "gps", "baro"}
    assert info["generations"][0]["sensors"]["imu"]["rows"] == len(simulated("turn")[1]["t"])
    baro = read_columns(store.measurement_path(traj_id, 1, "baro"))
    np.testing.assert_array_equal(baro["alt"] % 50, 0)
    main(["datasets", "verify", "--store", st])
    assert "0 problems" in capsys.readouterr().out
    # a damaged file is found by verify
    store.measurement_path(traj_id, 2, "gps").write_bytes(b"not parquet")
    with pytest.raises(SystemExit) as exc:
        main(["datasets", "verify", "--store", st])
    assert exc.value.code == 1
    assert "gps.parquet: unreadable" in capsys.readouterr().out
    main(["datasets", "rm", traj_id, "--seed", "2", "--store", st])
    assert store.seeds(traj_id) == [0, 1]
    main(["datasets", "verify", "--store", st])
    assert "0 problems" in capsys.readouterr().out


@pytest.mark.parametrize("content, expect", [
    ('[imus]\npreset = "consumer"\n', ["unknown sensor `imus`", "did you mean `imu`"]),
    ('[imu]\ngyro_noise = 1e-4\n', ["unknown key `gyro_noise` in [imu]",
                                     "did you mean `gyro_noise_density`"]),
    ('[imu]\ngyro_bias_sigma = -1e-3\n', ["`gyro_bias_sigma` in [imu]", "zero or positive"]),
    ('[imu]\npreset = "military"\n', ["unknown preset `military`"]),
    ('[gps]\nrate_hz = 500\n', ["`rate_hz` 500", "above the truth rate"]),
    ('[gps]\noutages = [[30, 10]]\n', ["`outages` in [gps]"]),
])
def test_bad_sensor_files_fail_with_one_line_and_write_nothing(turn, tmp_path, capsys, content,
                                                               expect):
    store, traj_id = turn
    f = tmp_path / "bad_sensors.toml"
    f.write_text(content)
    with pytest.raises(SystemExit) as exc:
        main(["--store", str(store.root), "generate", traj_id, "--seeds", "0-3", "--sensors",
              str(f)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err
    for e in expect:
        assert e in err, err
    assert store.seeds(traj_id) == []


def test_bad_seeds_and_conflicting_generation(turn, capsys):
    store, traj_id = turn
    for bad in ("a-b", "5-1", "-3"):
        with pytest.raises(SystemExit):
            main(["--store", str(store.root), "generate", traj_id, "--seeds", bad])
        assert "--seeds" in capsys.readouterr().err
    generate_seeds(store, traj_id, [0], default_config())
    other = sensors_from_dict({"imu": {"preset": "navigation"}}, "x")
    from uavfusion.frames import UavfusionError

    with pytest.raises(UavfusionError, match="another sensor config"):
        generate_seeds(store, traj_id, [0], other)
    generate_seeds(store, traj_id, [0], other, force=True)
    assert read_metadata(store.measurement_path(traj_id, 0, "imu"))["preset"] == "navigation"


def test_example_sensors_file_loads():
    cfg = load_sensor_file(EXAMPLES / "sensors.toml")
    assert cfg.names() == ["imu", "gps", "baro", "mag"]
