"""The reference of an imported log: one named estimator's own position, velocity and
attitude (consistent with each other), the GPS latency each autopilot meant, and the GPS lag
the data show where a simulator's truth is logged.  Real logs are read in place from
../shared/realdata (skipped, saying why, when absent); DataFlash text logs written here test
the choices (cores, origin, fallbacks) on known numbers."""

import json

import numpy as np
import pytest
from conftest import REALDATA

from uavfusion.datasets.logs import ardupilot_gps_lag, estimate_gps_lag
from uavfusion.datasets.store import read_columns, read_metadata
from uavfusion.frames import UavfusionError
from uavfusion.pipeline.cli import main
from uavfusion.pipeline.importer import gps_latency_check, import_log, read_log

AP, PX4 = REALDATA / "ardupilot", REALDATA / "px4"

#: log -> (the estimator the reference must come from, the GPS latency (s) the autopilot
#: assumed, or None for PX4 logs, whose EKF2_GPS_DELAY was already read as it is)
LOGS = {
    AP / "real_copter_3.3_loiter_acro_crash.bin": ("EKF1", 0.200),  # EKF_POS_DELAY
    AP / "real_copter_4.6_truncated_80k.bin": ("EKF3 core 0", 0.120),  # u-blox M8
    AP / "real_plane_4.6_launch_crash_gps_loss.bin": ("EKF3 core 0", 0.200),  # DroneCAN
    AP / "real_plane_ground_ekf2_ekf3.BIN": ("EKF3 core 0", 0.120),  # AHRS_EKF_TYPE 3
    AP / "sitl_copter_4.1_mission_sim_truth.BIN": ("EKF3 core 0", 0.220),  # u-blox, no HW
    AP / "sitl_copter_hover.BIN": ("EKF3 core 0", 0.220),
    AP / "sitl_copter_hover.tlog": ("AHRS output (EKF3)", 0.200),  # receiver not named
    AP / "sitl_quadplane_transition.tlog": ("simulator", 0.200),  # AHRS_EKF_TYPE 10
    PX4 / "real_quad_bench_multi_ekf.ulg": ("PX4 EKF2 instance 0", None),
    PX4 / "real_quad_corrupt_msg_id.ulg": ("PX4 EKF2", None),
    PX4 / "real_quad_mission_esc_status.ulg": ("PX4 EKF2", None),
    PX4 / "real_vtol_ground_sample_small.ulg": ("PX4 EKF2", None),
    PX4 / "sitl_quad_position.ulg": ("PX4 EKF2", None),
}
SITL41 = AP / "sitl_copter_4.1_mission_sim_truth.BIN"


def needs(path):
    return pytest.mark.skipif(not path.is_file(), reason=f"{path} is not here (the shared "
                              "realdata folder is not beside the checkout)")


def integration_misfit(ref, window_s=10.0):
    """|integral of v dt - change of position| (m, 3-D) over consecutive windows."""
    t = ref["t"]
    p = np.column_stack([ref[c] for c in ("pos_n", "pos_e", "pos_d")])
    v = np.column_stack([ref[c] for c in ("vel_n", "vel_e", "vel_d")])
    out, t0 = [], t[0]
    while t0 + window_s <= t[-1]:
        k = (t >= t0) & (t <= t0 + window_s)
        if k.sum() > 5:
            dp = np.sum(0.5 * (v[k][1:] + v[k][:-1]) * np.diff(t[k])[:, None], axis=0)
            out.append(np.linalg.norm(dp - (p[k][-1] - p[k][0])))
        t0 += window_s
    return np.array(out)


@pytest.mark.parametrize("path", list(LOGS), ids=lambda p: p.name)
def test_reference_is_one_named_estimator_consistent_with_itself(path, store, capsys):
    # was: POS/ATT (the AHRS output) with XKF1 core 0's velocity, no name; no reference at
    # all for the 3.3 log (no POS).  The velocity of one estimator integrates to its own
    # position: median misfit over 10 s windows 0.2-1.6 m on these logs (the 3.3 EKF1's
    # height drifts 1-3 m per window; a crash or an EKF reset makes single windows 30-55 m)
    if not path.is_file():
        pytest.skip(f"{path} is not here (the shared realdata folder is not beside the "
                    "checkout)")
    name, _ = LOGS[path]
    main(["--store", str(store.root), "import", str(path), "--json", "--allow-partial"])
    out = json.loads(capsys.readouterr().out)
    assert out["estimator"] == name
    traj_id = out["trajectory"]
    meta = read_metadata(store.reference_path(traj_id))
    assert meta["estimator"] == name
    ref = read_columns(store.reference_path(traj_id))
    if np.isfinite(ref["vel_n"]).all():
        misfit = integration_misfit(ref)
        if len(misfit) >= 3:
            assert np.median(misfit) < 2.5, misfit


@pytest.mark.parametrize("path", [p for p, (_, lag) in LOGS.items() if lag is not None],
                         ids=lambda p: p.name)
def test_ardupilot_gps_latency_is_what_the_autopilot_assumed_not_zero(path, store):
    # GPS_DELAY_MS = 0 means the driver's default lag (AP_GPS::get_lag), not none: every
    # ArduPilot log imported with latency 0 before
    if not path.is_file():
        pytest.skip(f"{path} is not here")
    from uavfusion.pipeline import fusion as F

    traj_id, log = import_log(path, store, allow_partial=True)
    lag = LOGS[path][1]
    assert log.meta["gps_latency"]["latency_s"] == pytest.approx(lag)
    traj = F.load_trajectory(store, traj_id)
    _, assumed, _ = F.load_streams(store, traj, 0, ("imu", "gps", "baro"))
    assert assumed.gps_latency == pytest.approx(lag)  # what the filters are given


@pytest.mark.parametrize("path, at_stamp, at_lag", [
    (AP / "real_copter_3.3_loiter_acro_crash.bin", 0.75, 0.47),
    (SITL41, 0.84, 0.50),
    (AP / "sitl_quadplane_transition.tlog", 2.69, 0.32)], ids=lambda p: getattr(p, "name", p))
def test_raw_gps_moved_back_by_the_latency_meets_the_reference(path, at_stamp, at_lag, store):
    # the raw GPS's horizontal RMS against the onboard estimate, at its stamps and at stamp -
    # latency (measured: 0.75 -> 0.47 m, 0.84 -> 0.50 m, 2.69 -> 0.32 m)
    if not path.is_file():
        pytest.skip(f"{path} is not here")
    _, log = import_log(path, store)
    r = log.meta["gps_latency"]["reference"]
    assert r["rmse_at_stamp_m"] == pytest.approx(at_stamp, abs=0.05)
    assert r["rmse_at_latency_m"] == pytest.approx(at_lag, abs=0.05)


@needs(SITL41)
def test_sitl_gps_lag_from_the_truth_is_what_the_data_show(store, capsys):
    # the simulator's truth (SIM; no SIM2 in 4.1: its positions differenced) against the
    # GPS: the positions fit best 0.205 s back (1.23 m at the stamps, 0.013 m there); the
    # velocities, a separate channel, fit best 0.20 s back.  ArduPilot assumed 0.22 s (a
    # u-blox of unknown generation): within 50 ms, so no warning
    main(["--store", str(store.root), "import", str(SITL41), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert read_metadata(store.truth_path(out["trajectory"]))["truth"] == "simulator"
    lag = out["gps_latency"]
    est = lag["truth"]["lag_estimate_s"]
    log = read_log(SITL41)
    g, tr = log.tables["gps"], log.truth
    shifts = np.arange(0.0, 0.5, 0.005)
    vel_rms = []
    for s in shifts:
        tg = g["t"] - s
        k = (tg > tr["t"][0]) & (tg < tr["t"][-1])
        e = [np.interp(tg[k], tr["t"], tr[c]) - g[c][k] for c in ("vel_n", "vel_e")]
        vel_rms.append(np.sqrt(np.mean(e[0] ** 2 + e[1] ** 2)))
    assert abs(est - shifts[int(np.argmin(vel_rms))]) < 0.05, (est, lag)
    assert lag["truth"]["rmse_at_latency_m"] < 0.2 * lag["truth"]["rmse_at_stamp_m"], lag
    assert not any("the data show a lag" in p for p in out["problems"])


def test_lag_estimate_and_warning_on_a_known_delay():
    # a 12 m/s circle, fixes 0.13 s late with 0.3 m noise (seed 3): the estimate finds the
    # delay; a latency 0.2 s is more than 50 ms off and is reported
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 60.0, 0.01)
    w = 12.0 / 40.0
    truth = {"t": t, "pos_n": 40 * np.sin(w * t), "pos_e": 40 * (1 - np.cos(w * t)),
             "vel_n": 12 * np.cos(w * t), "vel_e": 12 * np.sin(w * t)}
    tg = np.arange(1.0, 60.0, 0.2)
    gps = {"t": tg, "pos_n": 40 * np.sin(w * (tg - 0.13)) + rng.normal(0, 0.3, len(tg)),
           "pos_e": 40 * (1 - np.cos(w * (tg - 0.13))) + rng.normal(0, 0.3, len(tg))}
    est = estimate_gps_lag(gps, truth)
    assert est["lag_s"] == pytest.approx(0.13, abs=0.01)
    assert est["rmse_at_lag_m"] < 0.5 < 1.0 < est["rmse_at_stamp_m"]
    hover = {**truth, "pos_n": 0 * t, "pos_e": 0 * t, "vel_n": 0 * t, "vel_e": 0 * t}
    assert estimate_gps_lag(gps, hover) is None  # unobservable when nothing moves

    class Log:
        tables = {"gps": gps}
        reference = None
        meta = {"latency_s": {"gps": 0.2}, "latency_source": {"gps": "GPS_DELAY_MS = 200"}}
        problems = []
    Log.truth = truth
    assert gps_latency_check(Log)["truth"]["lag_estimate_s"] == pytest.approx(0.13, abs=0.01)
    assert any("lag of 0.13" in p and "assumed 0.200 s" in p for p in Log.problems)


def test_ardupilot_gps_lag_semantics():
    # AP_GPS::get_lag: a set GPS_DELAY_MS wins; 0 is the driver's default by receiver
    hw = ["u-blox 1 HW: 00080000 SW: EXT CORE 3.01 (db0c89)"]
    assert ardupilot_gps_lag({"GPS_TYPE": 2, "GPS_DELAY_MS": 0}, hw)[0] == 0.12
    assert ardupilot_gps_lag({"GPS_TYPE": 2, "GPS_DELAY_MS": 0}, [])[0] == 0.22
    assert ardupilot_gps_lag({"GPS_TYPE": 2, "GPS_DELAY_MS": 0},
                             ["u-blox 1 HW: 00040007 SW: 7.03"])[0] == 0.22  # u-blox 6
    assert ardupilot_gps_lag({"GPS_TYPE": 2, "GPS_DELAY_MS": 80}, hw)[0] == 0.08
    assert ardupilot_gps_lag({"GPS1_TYPE": 9, "GPS1_DELAY_MS": 0}, [])[0] == 0.2  # DroneCAN
    assert ardupilot_gps_lag({"GPS1_TYPE": 10, "GPS1_DELAY_MS": 0}, [])[0] == 0.08  # SBF
    assert ardupilot_gps_lag({"GPS_TYPE": 1, "GPS_DELAY_MS": 0},
                             ["GPS 1: detected as u-blox at 230400 baud"])[0] == 0.22
    assert ardupilot_gps_lag({"GPS_TYPE": 2, "EKF_POS_DELAY": 200}, [])[0] == 0.2  # 3.3
    lag, how = ardupilot_gps_lag({"GPS_TYPE2": 2, "GPS_DELAY_MS2": 150}, [], instance=1)
    assert lag == 0.15 and "GPS_DELAY_MS2" in how


# -- DataFlash text logs written here ------------------------------------------------------
LAT0, LON0, ALT0 = 47.0, 8.0, 500.0
M_PER_DEG = 111318.84502145034  # ArduPilot's LOCATION_SCALING_FACTOR x 1e7


def text_log(path, *, seconds=30.0, cores=(), primary=0, orgn=True, pos_att=False,
             params=()):
    """A DataFlash text log of a 5 m/s flight north: IMU 100 Hz, GPS 5 Hz (u-blox M8),
    baro 10 Hz; ``cores``: XKF1 (with the C column) for those EKF3 cores, core c's position
    offset 0.5 c m east and its roll c deg, XKF4 naming ``primary``; ORGN at (LAT0, LON0,
    ALT0 + 1) when ``orgn``; POS/ATT on the true track when ``pos_att``."""
    L = ["FMT, 128, 89, FMT, BBnNZ, Type,Length,Name,Format,Columns",
         "FMT, 129, 45, IMU, QBffffff, TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ",
         "FMT, 130, 66, GPS, QBBIHBfddffff, "
         "TimeUS,I,Status,GMS,GWk,NSats,HDop,Lat,Lng,Alt,Spd,GCrs,VZ",
         "FMT, 131, 20, BARO, QBff, TimeUS,I,Alt,Press",
         "FMT, 132, 80, PARM, QNf, TimeUS,Name,Value",
         "FMT, 133, 70, MSG, QZ, TimeUS,Message",
         "FMT, 134, 60, XKF1, QBffffffffff, TimeUS,C,Roll,Pitch,Yaw,VN,VE,VD,PN,PE,PD,OH",
         "FMT, 135, 20, XKF4, QBb, TimeUS,C,PI",
         "FMT, 136, 30, ORGN, QBddf, TimeUS,Type,Lat,Lng,Alt",
         "FMT, 137, 30, POS, Qddf, TimeUS,Lat,Lng,Alt",
         "FMT, 138, 30, ATT, Qfff, TimeUS,Roll,Pitch,Yaw",
         "MSG, 1000, ArduCopter V4.4.4 (test)",
         "MSG, 1000, u-blox 1 HW: 00080000 SW: EXT CORE 3.01",
         "PARM, 1000, GPS_TYPE, 2", "PARM, 1000, GPS_DELAY_MS, 0",
         *(f"PARM, 1000, {k}, {v}" for k, v in params)]
    if orgn:
        L.append(f"ORGN, 1000, 0, {LAT0:.9f}, {LON0:.9f}, {ALT0 + 1.0}")
    rows = []
    for k in range(int(seconds * 100)):
        t = 1_000_000 + k * 10_000
        n = 5.0 * k / 100
        rows.append(f"IMU, {t}, 0, 0.001, -0.002, 0.0005, 0.01, -0.02, -9.81")
        if k % 10 == 0:
            rows.append(f"BARO, {t}, 0, 1.0, 101000.0")
            for c in cores:
                rows.append(f"XKF1, {t}, {c}, {float(c)}, 0.0, 0.0, 5.0, 0.0, 0.0, {n:.3f}, "
                            f"{0.5 * c}, -1.0, {ALT0 + 1.0}")
                rows.append(f"XKF4, {t}, {c}, {primary}")
            if pos_att:
                rows.append(f"POS, {t}, {LAT0 + n / M_PER_DEG:.9f}, {LON0:.9f}, {ALT0}")
                rows.append(f"ATT, {t}, 2.0, 0.0, 0.0")
        if k % 20 == 0:
            rows.append(f"GPS, {t + 1}, 0, 3, {t // 1000}, 2300, 10, 0.8, "
                        f"{LAT0 + n / M_PER_DEG:.9f}, {LON0:.9f}, {ALT0}, 5.0, 0.0, 0.0")
    path.write_text("\n".join(L + rows) + "\n")
    return path


def test_ekf_core_origin_and_choice_on_a_written_log(tmp_path, store, capsys):
    # two EKF3 cores, XKF4 says core 1 is primary: the default is core 1, --core 0 the other;
    # positions are metres from ORGN (type 0), not from the first fix; velocity and attitude
    # come from the same core's XKF1
    path = text_log(tmp_path / "two_cores.log", cores=(0, 1), primary=1)
    log = read_log(path)
    assert log.meta["estimator"] == "EKF3 core 1"
    ref = log.reference
    assert np.degrees(np.median(ref["roll"])) == pytest.approx(1.0, abs=1e-6)
    n = (ref["t"] + log.meta["t0_boot_s"] - 1.0) * 5.0
    lat = LAT0 + n / M_PER_DEG
    np.testing.assert_allclose(ref["lat"], lat, atol=2e-8)  # ~2 mm
    lon_m = (ref["lon"] - LON0) * M_PER_DEG * np.cos(np.radians(LAT0))
    np.testing.assert_allclose(lon_m, 0.5, atol=0.01)  # core 1: 0.5 m east of the origin
    np.testing.assert_allclose(ref["alt"], ALT0 + 2.0, atol=1e-6)  # ORGN alt - PD
    np.testing.assert_allclose(ref["vel_n"], 5.0)
    assert read_log(path, core=0).meta["estimator"] == "EKF3 core 0"
    with pytest.raises(UavfusionError, match="--core 3: the log has EKF3 cores 0, 1"):
        read_log(path, core=3)
    # the GPS latency: GPS_DELAY_MS = 0 with a u-blox M8 is 0.12 s
    traj_id, log = import_log(path, store)
    assert log.meta["gps_latency"]["latency_s"] == 0.12
    assert read_metadata(store.reference_path(traj_id))["estimator"] == "EKF3 core 1"
    capsys.readouterr()
    main(["--store", str(store.root), "datasets", "show", traj_id])
    assert "estimator: EKF3 core 1" in capsys.readouterr().out


def test_origin_derived_from_the_gps_where_the_log_has_none(tmp_path):
    # no ORGN: the origin that puts the EKF's positions on the fixes, said in the problems
    log = read_log(text_log(tmp_path / "no_orgn.log", cores=(0,), orgn=False))
    assert any("no EKF origin (ORGN); derived" in p for p in log.problems)
    g, ref = log.tables["gps"], log.reference
    # the fixes (stamped 0.12 s after the EKF at the same place) against the reference
    d = np.interp(g["t"] - 0.12, ref["t"], ref["pos_n"]) - g["pos_n"]
    assert np.sqrt(np.mean(d[5:-5] ** 2)) < 0.7  # 0.6 m: the lag the fixes do not have


def test_fallbacks_without_ekf_messages(tmp_path, store, capsys):
    # POS/ATT only: the AHRS output, 'simulator' when AHRS_EKF_TYPE is 10; nothing at all:
    # the log still imports, without a reference
    log = read_log(text_log(tmp_path / "ahrs.log", pos_att=True))
    assert log.meta["estimator"] == "AHRS (POS/ATT)" and np.isnan(log.reference["vel_n"]).all()
    sim = read_log(text_log(tmp_path / "sim.log", pos_att=True,
                            params=[("AHRS_EKF_TYPE", 10)]))
    assert sim.meta["estimator"] == "simulator"
    both = read_log(text_log(tmp_path / "sim_ekf.log", pos_att=True, cores=(0,),
                             params=[("AHRS_EKF_TYPE", 10)]))
    assert both.meta["estimator"] == "EKF3 core 0"
    assert any("AHRS_EKF_TYPE = 10" in p for p in both.problems)
    bare = text_log(tmp_path / "bare.log")
    main(["--store", str(store.root), "import", str(bare), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert out["estimator"] is None and out["reference"] is None
    assert not store.reference_path(out["trajectory"]).exists()
    assert set(store.sensors(out["trajectory"], 0)) == {"imu", "gps", "baro"}
    assert out["gps_latency"]["latency_s"] == 0.12


def test_bad_dataflash_one_clear_line_nothing_on_stdout(tmp_path, capfd):
    # pymavlink prints ('bad header ...', from its C indexer too) must not reach the user
    junk = tmp_path / "junk.bin"
    junk.write_bytes(np.random.default_rng(0).integers(0, 256, 8000, dtype=np.uint8)
                     .tobytes())
    st = tmp_path / "st"
    with pytest.raises(SystemExit) as exc:
        main(["--store", str(st), "import", str(junk)])
    assert exc.value.code == 2
    out, err = capfd.readouterr()
    assert out == "" and err.count("\n") == 1 and "junk.bin" in err, (out[:300], err[:300])
    assert not st.exists()


def test_imu_rate_message_does_not_contradict_itself(tmp_path, store):
    # 50 Hz (median step 20.0004 ms) was reported as 'logged at 50.0 Hz, below the 50 Hz'
    path = text_log(tmp_path / "imu50.log", cores=(0,))
    text = path.read_text().splitlines()
    keep = [s for s in text if not s.startswith("IMU,") or int(s.split(",")[1]) % 20_000 == 0]
    out = []
    for s in keep:  # stretch the IMU steps by 0.4 us: 49.999 Hz
        if s.startswith("IMU,"):
            f = s.split(", ")
            f[1] = str(int(f[1]) + int(f[1]) // 50_000)
            s = ", ".join(f)
        out.append(s)
    path.write_text("\n".join(out) + "\n")
    _, log = import_log(path, store)
    assert not any(p.startswith("imu: logged at 50.0 Hz") for p in log.problems), log.problems


def test_a_failed_write_leaves_nothing_half_written(tmp_path, store, monkeypatch):
    # the trajectory's TOML, written last, fails (a full disk): the tables already written
    # are taken back (they stayed before)
    from uavfusion.pipeline import importer

    def full_disk(path, text):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(importer, "write_text", full_disk)
    with pytest.raises(OSError, match="No space"):
        import_log(text_log(tmp_path / "disk.log", cores=(0,)), store)
    assert [p for p in store.root.rglob("*") if p.is_file()] == []


def test_px4_multi_ekf_instance_from_the_selector_or_core(tmp_path):
    # estimator_selector_status had instance 0 primary 67 % of this bench log (then 1, 2):
    # the reference is instance 0's own estimator_attitude / estimator_local_position
    # throughout, not vehicle_* (which switch with the selector); --core 2 takes instance 2
    # (its yaw median -126.5 deg against instance 0's -125.1)
    from pathlib import Path

    from pyulog import ULog
    from scipy.spatial.transform import Rotation

    bench = Path(__file__).resolve().parents[1] / "data" / "real_quad_bench_multi_ekf.ulg"
    u = ULog(str(bench), message_name_filter_list=["estimator_attitude"])
    yaw = {}
    for d in u.data_list:
        q = np.column_stack([d.data[f"q[{k}]"] for k in (1, 2, 3, 0)])
        yaw[d.multi_id] = np.median(Rotation.from_quat(q).as_euler("ZYX")[:, 0])
    for core, name in ((None, "PX4 EKF2 instance 0"), (2, "PX4 EKF2 instance 2")):
        log = read_log(bench, core=core)
        assert log.meta["estimator"] == name
        k = 0 if core is None else core
        assert np.median(log.reference["yaw"]) == pytest.approx(yaw[k], abs=np.radians(0.3))
    assert abs(yaw[0] - yaw[2]) > np.radians(1.0)
    assert any("selector switched between EKF2 instances 0, 1, 2" in p
               for p in read_log(bench).problems)
    with pytest.raises(UavfusionError, match=r"--core 7: .* \(the log has instances 0, 1, 2, 3\)"):
        read_log(bench, core=7)


@needs(AP / "sitl_copter_hover.BIN")
def test_bit_rotten_dataflash_imports_what_it_can(tmp_path, store, capfd):
    # 300 random bytes over the second half of the first 1.5 MB (seed 1): a stamp beyond
    # int64 crashed the import (OverflowError); now wild stamps, isolated position spikes
    # (a 447 m one in SIM) and pymavlink's 'bad header' lines (1085 of them, on file
    # descriptor 2) become a few problem lines, and the GPS still meets the truth
    data = np.frombuffer((AP / "sitl_copter_hover.BIN").read_bytes()[:1_500_000],
                         np.uint8).copy()
    rng = np.random.default_rng(1)
    data[rng.integers(600_000, len(data), 300)] = rng.integers(0, 256, 300, dtype=np.uint8)
    rot = tmp_path / "rot.bin"
    rot.write_bytes(data.tobytes())
    main(["--store", str(store.root), "import", str(rot), "--json"])
    out, err = capfd.readouterr()
    res = json.loads(out)
    assert "bad header" not in err.replace("pymavlink: bad header", "")
    assert sum(p.startswith("pymavlink:") for p in res["problems"]) <= 6
    assert res["estimator"] == "EKF3 core 0"
    assert res["gps_latency"]["truth"]["rmse_at_latency_m"] < 0.2, res["gps_latency"]


CRASH = AP / "real_plane_4.6_launch_crash_gps_loss.bin"
HEALTHY = 0x1A33F  # attitude .. vert_pos, pred_*, using_gps, gps_quality_good, initialised


def _boot(log):
    return log.reference["t"] + log.meta["t0_boot_s"]


@needs(CRASH)
def test_reference_leaves_out_the_crash_where_ekf3_said_it_was_not_healthy():
    # after the impact (444.4 s boot) the GPS is lost until 454.2 s: EKF3 keeps using_gps
    # for 4 s after its last GPS position, clears it at 448.4 s, times out position and
    # velocity at 451.4 s, and meanwhile dead-reckons 4-7 m/s east while the wreck is still.
    # None of those rows is a reference; the flight before the impact and the rows after
    # the fix returns are kept (XKF1 at 25 Hz)
    log = read_log(CRASH)
    tb = _boot(log)
    assert not np.any((tb > 444.4) & (tb < 454.19))  # healthy again at the 454.197 s row
    before, after = tb[tb < 444.4], tb[tb > 454.19]
    assert before[0] < 417.7 and before[-1] > 444.3
    assert len(before) >= 25 * (444.3 - 417.6) * 0.99
    assert after[0] < 454.2 and len(after) >= 25 * (459.0 - 454.2) * 0.99
    line = [p for p in log.problems if "reported itself unhealthy" in p]
    assert len(line) == 1 and "EKF3 core 0" in line[0] and "not using GPS" in line[0], line
    assert "444.4-454.2 s boot" in line[0], line
    # what is left moves with its own velocity: no spurious drift left in it
    v_e = log.reference["vel_e"][(tb > 444.4) & (tb < 459.1)]
    assert np.all(np.abs(v_e) < 1.0), v_e


@needs(SITL41)
def test_a_healthy_sitl_reference_loses_no_row():
    # ArduCopter 4.1 SITL: both EKF3 cores report 0x1a33f/0x1ab3f/0x1b33f/0x1bb3f from the
    # first XKF4 on: every XKF1 row of core 0 stays
    log = read_log(SITL41)
    assert not any("reported itself unhealthy" in p for p in log.problems), log.problems
    assert len(log.reference["t"]) == 1963  # all of core 0's XKF1 rows (10 Hz, 196 s)


def _with_status(path, status):
    """The text log ``path`` with ``TS`` and ``SS`` in its XKF4 rows: ``status(t_s, core)``
    -> (TS, SS) at boot time ``t_s``."""
    out = []
    for line in path.read_text().splitlines():
        if line.startswith("FMT, 135,"):
            line = "FMT, 135, 30, XKF4, QBbBI, TimeUS,C,PI,TS,SS"
        elif line.startswith("XKF4,"):
            f = [x.strip() for x in line.split(",")]
            ts, ss = status(int(f[1]) / 1e6, int(f[2]))
            line = f"{line}, {ts}, {ss}"
        out.append(line)
    path.write_text("\n".join(out) + "\n")
    return path


def test_unhealthy_rows_of_the_chosen_core_only_are_dropped(tmp_path):
    # core 0 (primary): before 4 s boot const_pos_mode (not aligned); GPS lost at 16 s:
    # using_gps clears at 20 s, position and velocity time out at 24 s, the fix is back at
    # 26 s.  Core 1 is unhealthy all along and must not matter
    def status(t, core):
        if core == 1 or t < 4.0:
            return 0x13, 0x80A5
        if 20.0 <= t < 24.0:
            return 0x30, HEALTHY & ~(1 << 13)
        if 24.0 <= t < 26.0:
            return 0x33, 0x18025
        return 0x30, HEALTHY

    path = _with_status(text_log(tmp_path / "gps_loss.log", cores=(0, 1), primary=0),
                        status)
    log = read_log(path)
    assert log.meta["estimator"] == "EKF3 core 0"
    tb = _boot(log)
    assert tb[0] == pytest.approx(4.0, abs=1e-6)
    assert not np.any((tb >= 16.0) & (tb < 26.0))
    kept = np.round(tb * 10).astype(int)
    want = [k for k in range(40, 310) if not 160 <= k < 260]  # XKF1 at 10 Hz, 1-31 s
    assert list(kept) == want
    line = next(p for p in log.problems if "reported itself unhealthy" in p)
    # 1.1-3.9 s (1.0 s is PN = PE = 0, left out before) and 16.0-25.9 s
    assert line.startswith("reference: 129 rows (12.9 s) dropped where EKF3 core 0"), line
    assert "no GPS fused (40)" in line and "position timeout (49)" in line, line
    assert "(at 1.1-3.9, 16.0-25.9 s boot)" in line, line
    # core 1 on its own never reports a horizontal position (a bench log would not): its
    # rows are kept as they are, and the problems say so
    one = read_log(path, core=1)
    assert len(one.reference["t"]) == 300  # all its XKF1 rows, 1.0-30.9 s
    assert any("EKF3 core 1 never reported itself healthy" in p for p in one.problems)


@needs(PX4 / "real_quad_corrupt_msg_id.ulg")
def test_px4_reference_leaves_out_rows_ekf2_calls_unhealthy():
    # PX4 1.17: estimator_status.solution_status_flags 0x3bf (const_pos_mode) for the first
    # 12 rows of vehicle_global_position (408.9-411.1 s boot); 0x33f after it
    from pyulog import ULog

    path = PX4 / "real_quad_corrupt_msg_id.ulg"
    log = read_log(path)
    st = ULog(str(path), message_name_filter_list=["estimator_status"],
              disable_str_exceptions=True).get_dataset("estimator_status").data
    t_st = st["timestamp_sample"].astype(float) / 1e6 if "timestamp_sample" in st else \
        st["timestamp"].astype(float) / 1e6
    const = t_st[(st["solution_status_flags"].astype(int) & 0x80) != 0]
    tb = _boot(log)
    gap = np.min(np.abs(tb[:, None] - const[None, :]), axis=1)
    assert np.all(gap > 0.1), tb[gap <= 0.1]  # none next to a const_pos_mode status
    line = [p for p in log.problems if "reported itself unhealthy" in p]
    assert len(line) == 1 and line[0].startswith("reference: 12 rows"), line
    assert "const_pos_mode (12)" in line[0], line
    # a ground log whose EKF2 never had a horizontal position keeps its rows
    ground = read_log(PX4 / "real_vtol_ground_sample_small.ulg")
    assert len(ground.reference["t"]) == 635
    assert any("never reported itself healthy" in p for p in ground.problems)


def test_an_ekf_attitude_logged_as_euler_less_trim_is_put_in_the_vehicle_frame():
    # ArduPilot's EKF cores log quat.to_euler() - trim; the IMU is rotated by the trim into
    # the vehicle frame (to_vehicle_frame), so the reference must be that frame's attitude:
    # subtracting Euler angles is off by 3.5 deg of yaw at 30 deg of bank and 7 deg of trim
    from scipy.spatial.transform import Rotation

    from uavfusion.datasets.dataflash import untrimmed_attitude

    tx, ty = np.radians(0.6), np.radians(-7.0)
    R_a2v = Rotation.from_euler("ZYX", [0.0, ty, tx])
    C_nv = Rotation.from_euler("ZYX", np.radians([[100.0, 5.0, 30.0], [-20.0, -3.0, -45.0]]))
    ypr_a = (C_nv * R_a2v).as_euler("ZYX")  # the EKF's own (autopilot body) attitude
    logged = np.column_stack([ypr_a[:, 2] - tx, ypr_a[:, 1] - ty, ypr_a[:, 0]])
    got = untrimmed_attitude(logged, tx, ty)
    want = C_nv.as_euler("ZYX")[:, ::-1]
    assert np.allclose(got, want, atol=1e-9)
    assert np.max(np.abs(np.degrees(logged - want))) > 1.0  # the plain reading is off
