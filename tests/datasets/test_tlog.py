"""MAVLink telemetry import, and the same SITL flight as DataFlash and as tlog."""

import numpy as np
import pytest
from conftest import REALDATA

from uavfusion.datasets.store import read_columns, read_metadata
from uavfusion.pipeline.fusion import run_fusion
from uavfusion.pipeline.importer import import_log

AP = REALDATA / "ardupilot"
HOVER_TLOG = AP / "sitl_copter_hover.tlog"
HOVER_BIN = AP / "sitl_copter_hover.BIN"
QUADPLANE = AP / "sitl_quadplane_transition.tlog"
pytestmark = pytest.mark.skipif(not AP.is_dir(), reason=f"{AP} is not here (these logs are "
                                "read in place)")


def test_tlog_units_and_payload_time(store):
    traj_id, log = import_log(HOVER_TLOG, store)
    imu = read_columns(store.measurement_path(traj_id, 0, "imu"))
    f = np.linalg.norm(np.column_stack([imu[f"acc_{a}"] for a in "xyz"]), axis=1)
    assert np.median(f) == pytest.approx(9.81, rel=0.05)  # mG -> m/s^2
    mag = read_columns(store.measurement_path(traj_id, 0, "mag"))
    b = np.median(np.linalg.norm(np.column_stack([mag[f"mag_{a}"] for a in "xyz"]), axis=1))
    assert 15e-6 < b < 80e-6  # mgauss -> tesla
    for s in ("imu", "gps", "baro"):
        assert np.all(np.diff(read_columns(store.measurement_path(traj_id, 0, s))["t"]) > 0)
    # payload boot time, not the receive time (which is Unix time in a tlog)
    assert 0 < read_metadata(store.reference_path(traj_id))["t0_boot_s"] < 3600


def test_dataflash_and_tlog_of_the_same_flight_agree(store):
    a, _ = import_log(HOVER_BIN, store)
    b, _ = import_log(HOVER_TLOG, store)
    ra, rb = read_columns(store.reference_path(a)), read_columns(store.reference_path(b))
    ma, mb = read_metadata(store.reference_path(a)), read_metadata(store.reference_path(b))
    ta = ra["t"] + ma["t0_boot_s"]  # both on the autopilot's boot clock
    tb = rb["t"] + mb["t0_boot_s"]
    k = (tb > ta[0]) & (tb < ta[-1])
    assert k.sum() > 30
    lat = np.interp(tb[k], ta, ra["lat"])
    lon = np.interp(tb[k], ta, ra["lon"])
    dn = np.radians(lat - rb["lat"][k]) * 6.37e6
    de = np.radians(lon - rb["lon"][k]) * 6.37e6 * np.cos(np.radians(lat))
    assert np.percentile(np.hypot(dn, de), 95) < 1.0  # within the tlog's ~1 Hz sampling
    for c in ("roll", "pitch"):
        d = np.interp(tb[k], ta, np.unwrap(ra[c])) - rb[c][k]
        assert np.percentile(np.abs(np.degrees(d)), 90) < 10.0, c
    ga, gb = (read_columns(store.measurement_path(x, 0, "gps")) for x in (a, b))
    assert np.median(ga["alt"]) == pytest.approx(np.median(gb["alt"]), abs=1.0)


def test_kf_tracks_the_onboard_estimate_on_the_quadplane_telemetry(store):
    traj_id, _ = import_log(QUADPLANE, store)
    # a transition flight with 4 Hz GPS and 3 s gaps: a high maneuver PSD
    m = run_fusion(store, traj_id, 0, {"type": "kf", "accel_psd": 20.0}, write=False).metrics
    assert m["rmse_pos_h"] < 5.0, m
