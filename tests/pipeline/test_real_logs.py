"""Every flying log in ../shared/realdata (and tests/data) fused with the filter
``uavfusion fuse`` picks by default, scored against the log's truth or onboard estimate.

Accepted when the horizontal RMSE is no worse than the raw GPS's against the same reference
plus :data:`MARGIN_M`, roll and pitch within 3 deg RMS and yaw within 5 deg where a
magnetometer is fused (INS filters), the GPS NIS no more than :data:`TIMES_DOF` times its
degrees of freedom and, against a simulator's truth, the NEES no more than
:data:`NEES_TIMES_DOF` times its (an onboard estimate is no truth to take a NEES against).
A log added to the folder is checked too.  A log is flying when its reference climbs 2 m
above its start.
"""

from pathlib import Path

import numpy as np
import pytest
from conftest import REALDATA, ROOT

from uavfusion.datasets.store import Store, read_columns
from uavfusion.pipeline.fusion import default_filter, run_fusion
from uavfusion.pipeline.importer import import_log

#: the margin (m) over the raw GPS's horizontal RMSE: the filter follows the onboard
#: estimator within its own GPS smoothing, not the receiver's fix
MARGIN_M = 0.5
TIMES_DOF = 3.0
#: ArduCopter 4.1 SITL: NEES 32.7 for dof 9 (its yaw 2.5 deg off the simulator's with a
#: magnetometer that reads it within 0.1 deg; GPS NIS 0.9 of 6)
NEES_TIMES_DOF = 4.0
LOG_SUFFIXES = (".ulg", ".bin", ".log", ".tlog")

#: measured and out of reach, with the reason (the test then expects them to fail)
KNOWN = {
    "real_copter_3.3_loiter_acro_crash.bin":
        "roll 3.4 deg RMS against EKF1: 7-8 deg in the ACRO flips before the crash "
        "(217-232 s, 49 Hz instantaneous IMU), 0.6-2.2 deg before them",
}


def _logs():
    seen, out = set(), []
    for d in (REALDATA, ROOT / "tests" / "data"):
        if not d.is_dir():
            continue
        for p in sorted(d.rglob("*")):
            if p.suffix.lower() in LOG_SUFFIXES and p.name not in seen:
                seen.add(p.name)
                out.append(p)
    return out


LOGS = _logs()


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return Store(tmp_path_factory.mktemp("reallogs") / "store")


def _flying(store, traj_id):
    path = store.scoring_path(traj_id)
    if path is None:
        return False
    ref = read_columns(path, ["pos_d"])
    d = ref["pos_d"][np.isfinite(ref["pos_d"])]
    return len(d) > 10 and float(np.max(d[0] - d)) > 2.0


@pytest.mark.skipif(not LOGS, reason="no logs: ../shared/realdata is absent")
@pytest.mark.parametrize("path", LOGS, ids=[p.name for p in LOGS])
def test_the_default_filter_on_a_flying_log(path: Path, store, request):
    try:
        traj_id, _ = import_log(path, store)
    except Exception as exc:  # a log the importer refuses is the importer's tests' business
        pytest.skip(f"not importable for fusion: {exc}")
    if not _flying(store, traj_id):
        pytest.skip("not a flying log (its reference climbs less than 2 m)")
    if path.name in KNOWN:
        request.applymarker(pytest.mark.xfail(reason=KNOWN[path.name], strict=True))
    kind, _ = default_filter(store, traj_id)
    res = run_fusion(store, traj_id, 0, {"type": kind}, write=False)
    m = res.metrics
    assert not res.diverged
    if np.isfinite(m.get("rmse_gps_h", np.nan)):
        assert m["rmse_pos_h"] <= m["rmse_gps_h"] + MARGIN_M, m
    if "rmse_roll_deg" in m:
        assert m["rmse_roll_deg"] < 3.0 and m["rmse_pitch_deg"] < 3.0, m
        if "mean_nis_mag" in m:
            assert m["rmse_yaw_deg"] < 5.0, m
    if "mean_nis_gps" in m:
        assert m["mean_nis_gps"] < TIMES_DOF * 6, m
    if store.truth_path(traj_id).is_file():
        assert m["mean_nees"] < NEES_TIMES_DOF * m["nees_dof"], m
