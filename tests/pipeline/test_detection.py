"""The innovation gate as a fault detector: its false-alarm rate against the stated
probability over 100 fault-free seeds, and every fault kind detected with its time."""

import numpy as np
import pytest
from conftest import EXAMPLES
from scipy import stats

from uavfusion.pipeline.detection import (
    clopper_pearson,
    detector_events,
    false_alarms,
    injected_faults,
    time_to_detect,
)
from uavfusion.pipeline.fusion import run_fusion
from uavfusion.pipeline.generate import generate_seeds
from uavfusion.pipeline.truth.simulate import simulate_to_store
from uavfusion.pipeline.truth.spec import load_spec
from uavfusion.sensors.config import sensors_from_dict

BASE = {"imu": {"rate_hz": 100}, "gps": {"rate_hz": 5}, "baro": {"rate_hz": 10},
        "mag": {"rate_hz": 10}}


@pytest.fixture(scope="module")
def turn(tmp_path_factory):
    from uavfusion.datasets.store import Store

    store = Store(tmp_path_factory.mktemp("det") / "store")
    traj_id, _ = simulate_to_store(load_spec(EXAMPLES / "turn.toml"), store)  # 69 s
    return store, traj_id


def test_false_alarm_rate_is_the_stated_probability_over_100_seeds(turn):
    """EKF, gate_prob 0.99: each GPS (6 dof) and baro (1 dof) update is a false alarm with
    probability 0.01; over 100 seeds of the 69 s turn (34,700 GPS updates) the count lies
    in the two-sided 99 % binomial interval (measured: GPS 334, baro 697 of 69,500)."""
    store, traj_id = turn
    seeds = range(100)
    generate_seeds(store, traj_id, seeds, sensors_from_dict(
        {k: v for k, v in BASE.items() if k != "mag"}, "fa"))
    tot = {"gps": [0, 0], "baro": [0, 0]}
    per_run = []
    for s in seeds:
        c = run_fusion(store, traj_id, s, {"type": "ekf", "gate_prob": 0.99},
                       write=False).columns
        fa = false_alarms(c, [], 0.99)
        for k in tot:
            tot[k][0] += fa[k]["updates"]
            tot[k][1] += fa[k]["rejected"]
        per_run.append(fa["gps"]["rejected"])
    for k, (n, rej) in tot.items():
        lo, hi = stats.binom.ppf([0.005, 0.995], n, 0.01)
        assert lo <= rej <= hi, (k, n, rej, lo, hi)
        ci = clopper_pearson(rej, n)
        assert ci[0] < 0.01 < ci[1]
    # the runs' counts are about Poisson: the rejections are close to independent
    assert 0.5 < np.var(per_run) / np.mean(per_run) < 2.0
    # the detector off: nothing is ever rejected
    c = run_fusion(store, traj_id, 0, {"type": "ekf", "gate_prob": 1.0}, write=False).columns
    assert not c["gps_rejected"].any() and not c["baro_rejected"].any()


CASES = {
    "gps step": ("gps", {"kind": "step", "offset_m": 30.0, "start_s": 30}, 0.5),
    "gps ramp": ("gps", {"kind": "ramp", "rate_mps": 2.0, "start_s": 30}, 20.0),
    "gps freeze": ("gps", {"kind": "freeze", "start_s": 30, "duration_s": 10}, 1.0),
    "gps degrade": ("gps", {"kind": "degrade", "sigma_h_m": 15.0, "honest": False,
                            "start_s": 30}, 2.0),
    "gps multipath": ("gps", {"kind": "multipath", "burst_rate_hz": 0.2, "burst_s": 3,
                              "scale_m": 10, "start_s": 30}, 20.0),
    "gps outage": ("gps", {"kind": "outage", "start_s": 30, "duration_s": 10}, 0.5),
    "baro step": ("baro", {"kind": "step", "offset_m": 10.0, "start_s": 30}, 0.5),
    "baro drift": ("baro", {"kind": "drift", "rate_mps": 1.0, "start_s": 30}, 5.0),
    "mag offset": ("mag", {"kind": "offset", "offset_ut": [0, 15, 0], "start_s": 30}, 0.5),
    "imu bias step": ("imu", {"kind": "bias_step", "sensor": "accel", "offset": [0, 0, 2.0],
                              "start_s": 30}, 2.0),
    "imu stuck": ("imu", {"kind": "stuck", "sensor": "gyro", "axis": "z", "start_s": 12}, 10.0),
    "imu vibration": ("imu", {"kind": "vibration", "accel_psd_g2hz": 1.0, "band_hz": [10, 45],
                              "clip_g": 4.0, "start_s": 30}, 2.0),
}


def test_every_fault_kind_is_detected_and_its_time_to_detect_reported(turn, capsys):
    """EKF at its default gate (0.9999) on the turn; each fault once.  Measured (s): gps
    step 0, ramp 2 m/s 12.6, freeze 0.2, degrade 0, multipath 0.6, outage 0.39 (timeout),
    baro step 0, drift 1.0, mag offset 0, accel bias 0.2, stuck gyro 5.0, clipping 0."""
    store, traj_id = turn
    lines = []
    for i, (name, (sensor, fault, most)) in enumerate(CASES.items()):
        seed = 1000 + i
        cfg = {k: dict(v) for k, v in BASE.items()}
        cfg[sensor]["fault"] = [fault]
        generate_seeds(store, traj_id, [seed], sensors_from_dict(cfg, name))
        sens = ["imu", "gps", "baro", "mag"] if sensor == "mag" else ["imu", "gps", "baro"]
        c = run_fusion(store, traj_id, seed, {"type": "ekf", "sensors": sens},
                       write=False).columns
        (d,) = time_to_detect(c, injected_faults(store, traj_id, seed))
        assert d["detected"] and 0 <= d["ttd_s"] <= most, (name, d)
        assert d["by"].startswith(sensor if sensor != "imu" else "")
        lines.append(f"{name}: detected by {d['by']} after {d['ttd_s']:.2f} s")
        if sensor == "gps" and fault["kind"] == "step":
            ev = detector_events(c, 0.9999)
            kinds = [e["event"] for e in ev if e["t"] >= 30]
            assert kinds[0] == "detection" and "exclusion" in kinds
            assert "reset" in kinds or "recovery" in kinds
            first = next(e for e in ev if e["event"] == "detection" and e["t"] >= 30)
            assert first["nis"] > first["threshold"] and "false-alarm probability" in \
                first["text"]
    print("\n".join(lines))


def test_clopper_pearson_covers_and_is_exact_at_the_edges():
    assert clopper_pearson(0, 10)[0] == 0.0 and clopper_pearson(10, 10)[1] == 1.0
    lo, hi = clopper_pearson(5, 100)
    assert stats.binom.sf(4, 100, lo) == pytest.approx(0.025, rel=1e-6)
    assert stats.binom.cdf(5, 100, hi) == pytest.approx(0.025, rel=1e-6)


def test_the_recording_logs_faults_detections_exclusions_and_recovery(turn, tmp_path):
    from rerun.chunk import RrdReader

    from uavfusion.pipeline.recording import make_recorder

    store, traj_id = turn
    cfg = {k: dict(v) for k, v in BASE.items() if k != "mag"}
    cfg["gps"]["fault"] = [{"kind": "step", "offset_m": 30.0, "start_s": 30, "duration_s": 3}]
    generate_seeds(store, traj_id, [2000], sensors_from_dict(cfg, "rec"))
    path = tmp_path / "ekf.rrd"
    run_fusion(store, traj_id, 2000, {"type": "ekf"}, write=False,
               recorder=make_recorder(store, path=path))
    texts, levels = [], []
    for ch in RrdReader(str(path)).stream():
        if ch.entity_path == "/events" and not ch.is_static:
            b = ch.to_record_batch()
            texts += [x[0] for x in b.column("TextLog:text").to_pylist()]
            levels += [x[0] for x in b.column("TextLog:level").to_pylist()]
    i = texts.index("injected fault: gps step starts")
    assert texts[i + 1].startswith("gps fault detected: NIS")
    assert texts[i + 2].startswith("gps update excluded") and levels[i + 2] == "DEBUG"
    assert "injected fault: gps step ends" in texts
    assert any(x.startswith("gps recovered: update accepted") for x in texts[i:])


def _cols(t, rejected_at=(), every=0.2, gaps=()):
    """Synthetic estimates columns: a GPS update every ``every`` s (none inside ``gaps``),
    rejected at the times in ``rejected_at``."""
    t = np.round(np.arange(0, t, 0.01), 6)
    upd = np.isclose(np.mod(t + 1e-9, every), 0, atol=1e-6)
    for a, b in gaps:
        upd &= ~((t >= a) & (t < b))
    nis = np.where(upd, 3.0, np.nan)
    rej = np.zeros(len(t), bool)
    for x in rejected_at:
        i = int(np.argmin(np.abs(t - x)))
        rej[i], nis[i] = True, 99.0
    return {"t": t, "gps_nis": nis, "gps_rejected": rej}


def test_false_alarms_leave_out_the_rejections_a_fault_began():
    # rejections 50-80 s begin inside a fault's window [40, 45 + 30) and are the fault's to
    # their end past the window; the one at 10 s is a false alarm, and so is the one at
    # 90 s (a new run of rejections after an accepted update)
    rej = [10.0, *np.arange(50.0, 80.01, 0.2), 90.0]
    c = _cols(100.0, rej)
    fault = [{"sensor": "gps", "kind": "step", "start_s": 40.0, "end_s": 45.0}]
    fa = false_alarms(c, fault, 0.99)["gps"]
    assert fa["rejected"] == 2
    n_all = int(np.isfinite(c["gps_nis"]).sum())
    upd = np.isfinite(c["gps_nis"])
    owned = int((upd & (c["t"] >= 40) & (c["t"] < 75)).sum()) + int(
        (c["gps_rejected"] & (c["t"] >= 75) & (c["t"] < 80.1)).sum())
    assert fa["updates"] == n_all - owned
    (d,) = time_to_detect(c, [{"sensor": "gps", "kind": "step", "start_s": 49.95,
                               "end_s": 60.0}])
    assert d["detected"] and d["ttd_s"] == pytest.approx(0.05, abs=1e-6)
    (m,) = time_to_detect(c, [{"sensor": "gps", "kind": "ramp", "start_s": 20.0,
                               "end_s": 30.0}])
    assert not m["detected"] and np.isnan(m["ttd_s"])
    # the window's gated updates, against which a chance detection is read
    # (1 - gate_prob^updates: what a gate blind to the fault flags)
    assert m["updates"] == int((np.isfinite(c["gps_nis"]) & (c["t"] >= 20.0)
                                & (c["t"] < 30.0)).sum()) > 0
    ev = detector_events(c, 0.99)
    assert [e["event"] for e in ev[:3]] == ["detection", "exclusion", "recovery"]
    assert ev[0]["threshold"] == pytest.approx(stats.chi2.ppf(0.99, 6))


def test_an_outage_is_detected_by_its_timeout():
    c = _cols(60.0, gaps=[(30.0, 40.0)])
    (d,) = time_to_detect(c, [{"sensor": "gps", "kind": "outage", "start_s": 30.0,
                               "end_s": 40.0}])
    # the last fix at 29.8 s, 2 intervals of 0.2 s: declared at 30.2 s
    assert d["detected"] and d["by"] == "gps timeout"
    assert d["ttd_s"] == pytest.approx(0.2, abs=0.011)
