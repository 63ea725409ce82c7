"""ArduPilot DataFlash import (GPL logs read in place from ../shared/realdata)."""

import numpy as np
import pytest
from conftest import REALDATA

from uavfusion.datasets.store import read_columns, read_metadata
from uavfusion.pipeline.fusion import run_fusion
from uavfusion.pipeline.importer import import_log

AP = REALDATA / "ardupilot"
HOVER = AP / "sitl_copter_hover.BIN"
PLANE = AP / "real_plane_ground_ekf2_ekf3.BIN"
TRUNC = AP / "real_copter_4.6_truncated_80k.bin"
pytestmark = pytest.mark.skipif(not AP.is_dir(), reason=f"{AP} is not here (GPL logs are read "
                                "in place, never copied into the repository)")


@pytest.mark.parametrize("path", [HOVER, PLANE])
def test_import_units_and_time(path, store):
    traj_id, log = import_log(path, store)
    for s in ("imu", "gps", "baro", "mag"):
        c = read_columns(store.measurement_path(traj_id, 0, s))
        assert np.all(np.diff(c["t"]) > 0), s
    imu = read_columns(store.measurement_path(traj_id, 0, "imu"))
    f = np.linalg.norm(np.column_stack([imu[f"acc_{a}"] for a in "xyz"]), axis=1)
    assert np.median(f) == pytest.approx(9.81, rel=0.05)  # both sit or hover
    if path == PLANE:  # carried on the ground; the SITL hover log spins (its gyros read ~2 rad/s)
        w = np.linalg.norm(np.column_stack([imu[f"gyr_{a}"] for a in "xyz"]), axis=1)
        assert np.median(w) < 0.05
    mag = read_columns(store.measurement_path(traj_id, 0, "mag"))
    b = np.median(np.linalg.norm(np.column_stack([mag[f"mag_{a}"] for a in "xyz"]), axis=1))
    assert 15e-6 < b < 80e-6  # milligauss -> tesla
    gps = read_columns(store.measurement_path(traj_id, 0, "gps"))
    assert np.all(np.ptp(np.column_stack([gps["pos_n"], gps["pos_e"]]), axis=0) < 100)
    meta = read_metadata(store.reference_path(traj_id))
    assert meta["kind"] == "reference" and meta["format"] == "dataflash"
    assert meta["firmware"].startswith(("ArduCopter", "ArduPlane"))


@pytest.mark.parametrize("path", [HOVER, PLANE])
def test_ekf_tracks_the_onboard_estimate(path, store):
    traj_id, _ = import_log(path, store)
    m = run_fusion(store, traj_id, 0, {"type": "ekf"}, write=False).metrics
    assert m["rmse_pos_h"] < 3.0 and m["rmse_roll_deg"] < 5 and m["rmse_pitch_deg"] < 5, m


def test_truncated_modern_log_imports_with_instance_columns(store):
    traj_id, log = import_log(TRUNC, store, allow_partial=True)
    imu = read_columns(store.measurement_path(traj_id, 0, "imu"))
    assert len(imu["t"]) > 5
    assert read_metadata(store.reference_path(traj_id))["firmware"].startswith("ArduCopter V4.6")


def test_sitl_log_brings_the_simulator_truth(store):
    # SIM (attitude as [w, x, y, z], position) and SIM2 (velocity): ArduPilot's EKF3 in
    # SITL is within 0.03 m and 0.13 deg of it in roll (measured); a wrong quaternion order
    # or frame would show as tens of degrees
    from uavfusion.pipeline.fusion import load_trajectory, onboard_metrics

    traj_id, log = import_log(HOVER, store)
    meta = read_metadata(store.truth_path(traj_id))
    assert meta["truth"] == "simulator" and len(log.truth["t"]) > 400
    o = onboard_metrics(store, load_trajectory(store, traj_id))
    assert o["rmse_pos_h"] < 0.2 and o["rmse_pos_d"] < 0.3, o
    assert max(o["rmse_roll_deg"], o["rmse_pitch_deg"]) < 0.5 and o["rmse_yaw_deg"] < 5, o
    m = run_fusion(store, traj_id, 0, {"type": "kf"}, write=False).metrics
    assert m["rmse_pos_h"] < 0.2 and m["rmse_pos_d"] < 0.2, m  # GPS, baro and SIM agree
