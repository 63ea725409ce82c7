"""The fault library: each fault's stored truth error against its specification, over
seeds; fault-free generations unchanged bit for bit; validation naming the key."""

import hashlib

import numpy as np
import pytest
from conftest import EXAMPLES, simulated
from helpers import static_truth
from scipy import stats

from uavfusion.frames import UavfusionError
from uavfusion.pipeline.generate import generate_seed
from uavfusion.sensors.config import load_sensor_file, sensors_from_dict

TRUTH = static_truth(200.0, 100.0)
DT = 0.01
SEEDS = range(6)


def _gen(sensor, faults, seed, truth=TRUTH, extra=None):
    realized = {}
    cfg = sensors_from_dict({sensor: {**(extra or {}), "fault": faults}}, "t.toml")
    tab = generate_seed(truth, "faults-000000", seed, cfg, realized=realized)[sensor]
    clean = generate_seed(truth, "faults-000000", seed,
                          sensors_from_dict({sensor: extra or {}}, "t.toml"))[sensor]
    return tab, clean, realized[sensor]


def _digest(tables):
    h = hashlib.sha256()
    for s in sorted(tables):
        for c in sorted(tables[s]):
            h.update(f"{s}.{c}".encode())
            h.update(np.ascontiguousarray(tables[s][c]).tobytes())
    return h.hexdigest()


def test_fault_free_generation_is_bit_identical_to_before_the_library():
    truth = simulated("turn")[1]
    cfg = load_sensor_file(EXAMPLES / "sensors.toml")
    empty = sensors_from_dict({s.name: {"fault": []} for s in cfg.sensors}, "e")
    # computed at 160ffb5, before the fault library existed
    pinned = {0: "96217fc23dfed1a0f72e6e73d7970b09a35e7deffc8b5c2c4b075422f16caeff",
              7: "7faf0523b22da5ef07a7a701f9a54d607c05faf8710cb84686ed77a817fa5d82"}
    for seed, want in pinned.items():
        a = generate_seed(truth, "coordinated_turn-000000", seed, cfg)
        assert _digest(a) == want
    # an empty fault list is the same model (same hash, same data)
    plain = sensors_from_dict({s.name: {} for s in cfg.sensors}, "p")
    for s in cfg.sensors:
        assert empty[s.name].config_hash == plain[s.name].config_hash
    assert _digest(generate_seed(truth, "x-1", 3, empty)) == _digest(
        generate_seed(truth, "x-1", 3, plain))


def test_a_fault_changes_only_its_sensor_and_adding_one_keeps_the_earlier_draws():
    step = {"kind": "ramp", "rate_mps": 0.3, "start_s": [20, 80], "duration_s": 30}
    a, clean, ra = _gen("gps", [step], 1)
    b, _, rb = _gen("gps", [step, {"kind": "degrade", "sigma_h_m": 2.0, "start_s": 150}], 1)
    assert ra[0]["start_s"] == rb[0]["start_s"]
    outside = TRUTH["t"] < ra[0]["start_s"]
    assert np.array_equal(a["pos_n"][outside], clean["pos_n"][outside])
    # the other sensors do not see the GPS faults
    cfg_f = sensors_from_dict({"imu": {}, "gps": {"fault": [step]}}, "f")
    cfg_0 = sensors_from_dict({"imu": {}, "gps": {}}, "f")
    assert _digest({"imu": generate_seed(TRUTH, "x-2", 0, cfg_f)["imu"]}) == _digest(
        {"imu": generate_seed(TRUTH, "x-2", 0, cfg_0)["imu"]})


def test_gps_step_and_ramp_truth_error_match_their_specification_over_seeds():
    starts = []
    for seed in SEEDS:
        tab, clean, (r,) = _gen("gps", [{"kind": "step", "offset_m": 12.0, "azimuth_deg": 90,
                                         "start_s": [30, 60], "duration_s": 40}], seed)
        w = (TRUTH["t"] >= r["start_s"]) & (TRUTH["t"] < r["end_s"])
        assert 30 <= r["start_s"] <= 60 and r["end_s"] - r["start_s"] == pytest.approx(40)
        assert w.sum() == pytest.approx(40 / DT, abs=1)
        assert np.allclose(tab["fault_e"][w], 12.0) and np.allclose(tab["fault_n"][w], 0)
        assert np.all(tab["fault_e"][~w] == 0)
        assert np.allclose(tab["err_e"] - clean["err_e"], tab["fault_e"])
        assert np.allclose(tab["pos_e"] - clean["pos_e"], tab["fault_e"])
        # lat/lon moved by the same metres
        assert np.allclose((tab["lon"] - clean["lon"])[w] * np.pi / 180 * 6.39e6 * np.cos(
            np.radians(40.4)), 12.0, rtol=2e-3)
        starts.append(r["start_s"])
        tab, _, (r,) = _gen("gps", [{"kind": "ramp", "rate_mps": [0.5, -0.2, 0.1],
                                     "start_s": [30, 60], "duration_s": [50, 70]}], seed)
        w = (TRUTH["t"] >= r["start_s"]) & (TRUTH["t"] < r["end_s"])
        assert 50 <= r["end_s"] - r["start_s"] <= 70
        for a, rate in zip("ned", (0.5, -0.2, 0.1), strict=True):
            slope, icpt = np.polyfit(TRUTH["t"][w] - r["start_s"], tab[f"fault_{a}"][w], 1)
            assert slope == pytest.approx(rate, rel=1e-9) and abs(icpt) < 0.01
        assert np.all(tab["fault_n"][~w] == 0)
    assert len(set(starts)) == len(starts)  # drawn per seed


def test_gps_freeze_holds_the_fix_and_its_error_grows_with_the_motion():
    moving = {**TRUTH, "pos_n": 20.0 * TRUTH["t"], "vel_n": np.full(len(TRUTH["t"]), 20.0)}
    tab, clean, (r,) = _gen("gps", [{"kind": "freeze", "start_s": 50, "duration_s": 10}], 0,
                            truth=moving)
    w = (moving["t"] >= 50) & (moving["t"] < 60)
    i0 = np.flatnonzero(w)[0] - 1
    assert np.all(tab["pos_n"][w] == clean["pos_n"][i0])
    assert np.all(tab["vel_n"][w] == clean["vel_n"][i0])
    # the held fix's true error: it stays while the vehicle flies 20 m/s on
    e = tab["err_n"][w]
    assert np.polyfit(moving["t"][w], e, 1)[0] == pytest.approx(-20.0, rel=0.02)
    assert np.allclose(tab["fault_vel_n"][w], clean["vel_n"][i0] - clean["vel_n"][w])


def test_gps_degraded_accuracy_honest_and_dishonest():
    for honest in (True, False):
        sd = []
        for seed in SEEDS:
            tab, clean, _ = _gen("gps", [{"kind": "degrade", "sigma_h_m": 4.0,
                                          "sigma_v_m": 6.0, "honest": honest,
                                          "start_s": 100}], seed)
            w = TRUTH["t"] >= 100
            sd.append([tab["fault_n"][w].std(), tab["fault_d"][w].std()])
            eph0 = clean["eph"][0]
            assert np.allclose(tab["eph"][w], np.hypot(eph0, 4.0) if honest else eph0)
            assert np.all(tab["eph"][~w] == eph0)
        assert np.mean(sd, axis=0) == pytest.approx([4.0, 6.0], rel=0.03)


def test_gps_multipath_burst_statistics():
    counts, lengths, errs = [], [], []
    rate, mean_s, scale, dof = 0.05, 4.0, 2.0, 3.0
    for seed in range(20):
        tab, _, (r,) = _gen("gps", [{"kind": "multipath", "burst_rate_hz": rate,
                                     "burst_s": mean_s, "scale_m": scale, "dof": dof,
                                     "start_s": 0}], seed)
        inside = np.zeros(len(TRUTH["t"]), bool)
        for b0, b1 in r["bursts"]:
            inside |= (TRUTH["t"] >= b0) & (TRUTH["t"] < b1)
            if b1 < TRUTH["t"][-1]:
                lengths.append(b1 - b0)
        counts.append(len(r["bursts"]))
        assert np.all(tab["fault_n"][~inside] == 0)
        assert np.all(tab["fault_n"][inside] != 0)
        errs.append(tab["fault_n"][inside] / scale)
    # bursts start at rate `rate` over the time outside bursts: 200 s / (1/rate + mean_s)
    expect = 200.0 / (1 / rate + mean_s)
    lo, hi = stats.poisson.ppf([0.001, 0.999], 20 * expect)
    assert lo <= sum(counts) <= hi
    m = np.mean(lengths)
    assert abs(m - mean_s) < 4 * mean_s / np.sqrt(len(lengths))
    e = np.concatenate(errs)
    assert stats.kstest(e, stats.t(dof).cdf).pvalue > 1e-3
    assert stats.kurtosis(e[:5000]) > 1.0  # heavy-tailed, a Gaussian has 0


def test_gps_outage_drops_the_rows():
    tab, clean, (r,) = _gen("gps", [{"kind": "outage", "start_s": [40, 60],
                                     "duration_s": 20}], 2)
    t = tab["t"]
    assert not np.any((t >= r["start_s"]) & (t < r["end_s"]))
    assert len(t) == len(clean["t"]) - r["samples"] and r["samples"] == pytest.approx(2000, abs=1)
    keep = ~((clean["t"] >= r["start_s"]) & (clean["t"] < r["end_s"]))
    assert np.array_equal(tab["pos_n"], clean["pos_n"][keep])


def test_baro_step_and_drift_and_mag_offset():
    tab, clean, (r1, r2) = _gen("baro", [
        {"kind": "step", "offset_m": -8.0, "start_s": 20, "duration_s": 30},
        {"kind": "drift", "rate_mps": 0.05, "start_s": [80, 100]}], 4)
    t = TRUTH["t"]
    w1 = (t >= 20) & (t < 50)
    w2 = t >= r2["start_s"]
    assert np.allclose(tab["fault"][w1], -8.0) and np.allclose(tab["alt"] - clean["alt"],
                                                              tab["fault"])
    assert np.polyfit(t[w2], tab["fault"][w2], 1)[0] == pytest.approx(0.05, rel=1e-9)
    assert np.all(tab["fault"][~(w1 | w2)] == 0)
    # a nav-frame offset seen from a yawing body keeps its length and turns against the yaw
    yaw = 0.2 * t
    spin = {**TRUTH, "q_z": np.sin(yaw / 2), "q_w": np.cos(yaw / 2), "yaw": yaw}
    tab, _, _ = _gen("mag", [{"kind": "offset", "offset_ut": [10, 0, 0], "start_s": 10}], 0,
                     truth=spin)
    w = t >= 10
    f = np.column_stack([tab[f"fault_mag_{a}"] for a in "xyz"])[w] * 1e6
    assert np.allclose(np.linalg.norm(f, axis=1), 10.0, rtol=1e-5)
    assert np.allclose(f[:, 0], 10 * np.cos(yaw[w]), atol=1e-4)
    assert np.allclose(f[:, 1], -10 * np.sin(yaw[w]), atol=1e-4)


def test_imu_bias_step_stuck_axis_and_clipping_vibration():
    tab, clean, _ = _gen("imu", [{"kind": "bias_step", "sensor": "gyro",
                                  "offset": [0.0, 0.002, 0.0], "start_s": 30, "duration_s": 10},
                                 {"kind": "stuck", "sensor": "accel", "axis": "x",
                                  "start_s": 60, "duration_s": 5}], 0)
    t = TRUTH["t"]
    w = (t >= 30) & (t < 40)
    assert np.allclose(tab["fault_gyr_y"][w], 0.002) and np.all(tab["fault_gyr_y"][~w] == 0)
    ws = (t >= 60) & (t < 65)
    i0 = np.flatnonzero(ws)[0] - 1
    assert np.all(tab["acc_x"][ws] == clean["acc_x"][i0])
    assert np.allclose(tab["fault_acc_x"][ws], clean["acc_x"][i0] - clean["acc_x"][ws])
    # a vibration of PSD 0.01 g^2/Hz on 10-40 Hz: 0.55 g rms per axis, nothing out of band
    psd, band = 0.01, [10.0, 40.0]
    rms = []
    for seed in SEEDS:
        tab, _, _ = _gen("imu", [{"kind": "vibration", "accel_psd_g2hz": psd,
                                  "band_hz": band, "start_s": 0}], seed)
        v = tab["fault_acc_y"] / 9.80665
        rms.append(v.std())
        f, p = __import__("scipy.signal", fromlist=["welch"]).welch(v, fs=100.0, nperseg=1024)
        assert p[(f > 12) & (f < 38)].mean() == pytest.approx(2 * psd / 2, rel=0.25)
        assert p[(f < 7) | (f > 44)].max() < 0.01 * psd
    assert np.mean(rms) == pytest.approx(np.sqrt(psd * 30), rel=0.02)
    # loose on its mount: 7 g rms on z (which holds -1 g) clips at the 16 g range, and the
    # clipping rectifies: the mean of z moves up (towards +), a bias the filter never sees
    tab, clean, _ = _gen("imu", [{"kind": "vibration", "accel_psd_g2hz": 2.0,
                                  "band_hz": band, "start_s": 0}], 0,
                         extra={"accel_range": 8 * 9.80665})
    assert np.abs(tab["acc_z"]).max() <= 8 * 9.80665 + 1e-9
    assert tab["fault_acc_z"].mean() > 0.1


@pytest.mark.parametrize("sensor, fault, match", [
    ("gps", {"kind": "jump"}, r"unknown fault kind `jump` in \[\[gps.fault\]\] 0 of t.toml"),
    ("gps", {"kind": "step"}, "missing required key `offset_m`"),
    ("gps", {"kind": "ramp", "rate_mps": 1, "offset_ut": [1, 2, 3]},
     "`offset_ut` in .* does not apply to a gps ramp fault"),
    ("baro", {"kind": "step", "offset_m": 1, "start_s": [5]}, "`start_s` in .*range"),
    ("imu", {"kind": "stuck", "sensor": "gyro", "axis": "w"}, "`axis` in .*x, y or z"),
    ("mag", {"kind": "offset", "offset_ut": [1, 2]}, "`offset_ut`"),
    ("gps", {"kind": "ramp", "rate_mps": 1, "strat_s": 3}, "did you mean `start_s`"),
    ("imu", {"kind": "vibration"}, "a vibration needs"),
])
def test_bad_faults_name_the_key(sensor, fault, match):
    with pytest.raises(UavfusionError, match=match):
        sensors_from_dict({sensor: {"fault": [fault]}}, "t.toml")


def test_vibration_above_the_truths_nyquist_is_refused():
    with pytest.raises(UavfusionError, match="`band_hz` .*Nyquist frequency 50 Hz"):
        _gen("imu", [{"kind": "vibration", "vehicle": "multirotor"}], 0)


def test_faults_round_trip_through_toml_and_hash():
    import tomllib

    cfg = sensors_from_dict({"gps": {"rate_hz": 5, "fault": [
        {"kind": "ramp", "rate_mps": 0.5, "start_s": [100, 200], "duration_s": 60}]}}, "r")
    back = sensors_from_dict(tomllib.loads(cfg.to_toml()), "r2")
    assert back["gps"].faults == cfg["gps"].faults
    assert back["gps"].config_hash == cfg["gps"].config_hash != sensors_from_dict(
        {"gps": {}}, "x")["gps"].config_hash


def test_a_damaged_faulty_generation_is_regenerated_bit_for_bit(tmp_path):
    from uavfusion.datasets.store import Store, read_columns
    from uavfusion.pipeline.generate import generate_seeds
    from uavfusion.pipeline.repair import regenerate
    from uavfusion.pipeline.truth.simulate import simulate_to_store

    store = Store(tmp_path / "store")
    traj_id, _ = simulate_to_store(simulated("turn")[0], store)
    cfg = sensors_from_dict({"gps": {"fault": [
        {"kind": "multipath", "burst_rate_hz": 0.1, "burst_s": 2, "scale_m": 3,
         "start_s": [5, 20]}, {"kind": "outage", "start_s": 40, "duration_s": 5}]}}, "d")
    generate_seeds(store, traj_id, [0, 1], cfg)
    path = store.measurement_path(traj_id, 1, "gps")
    before = read_columns(path)
    path.write_bytes(path.read_bytes()[:100])  # truncated
    regenerate(store, traj_id, 1, "gps")
    after = read_columns(path)
    assert before.keys() == after.keys()
    assert all(np.array_equal(before[k], after[k]) for k in before)
