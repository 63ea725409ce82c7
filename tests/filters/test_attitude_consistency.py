"""The EKF's attitude block stays consistent through turns (filters.ekf.rotate_attitude_cov).

The flight: 60 s straight, a 180 deg right turn at 30 deg of bank (~22 s at 40 m/s), 20 s
straight, a 180 deg left turn, 20 s straight.  The consumer IMU (100 Hz) with a 0.2 deg/s
turn-on gyro bias (a poor boot calibration) and 0.01 rad misalignments, GPS 5 Hz, baro
10 Hz.  In the straight minute the heading drifts by degrees; the turn corrects it.  The
IMU's own rotation (antisymmetric gyro and accelerometer misalignment with the attitude)
and the tilt against the accelerometer bias are directions no fix sees, held in P through
the estimated attitude: a correction that turned the nominal without turning P made the
filter gain information on them (these six seeds: attitude NEES 21.7 for dof 3 before,
4.17 after, the band 1.4-5.3; twenty seeds after: 4.01, the UKF 4.37).
"""

import numpy as np
import pytest
from attitude_nees import mean_band, per_seed_attitude_nees

from uavfusion.datasets.store import Store
from uavfusion.pipeline.generate import generate_seeds
from uavfusion.pipeline.truth.simulate import simulate_to_store
from uavfusion.pipeline.truth.spec import spec_from_toml
from uavfusion.sensors.config import sensors_from_dict

TURNS = """
name = "consistency_turns"
rate_hz = 100
earth = "flat"
[start]
lat_deg = 40.4
lon_deg = -3.6
alt_m = 500.0
speed_mps = 40.0
heading_deg = 0.0
[[segment]]
type = "straight"
duration_s = 60
[[segment]]
type = "turn"
heading_change_deg = 180
bank_deg = 30
[[segment]]
type = "straight"
duration_s = 20
[[segment]]
type = "turn"
heading_change_deg = -180
bank_deg = 30
[[segment]]
type = "straight"
duration_s = 20
"""
SEEDS = list(range(6))
SKIP_S = 10.0


@pytest.fixture(scope="module")
def turns(tmp_path_factory):
    store = Store(tmp_path_factory.mktemp("turns") / "store")
    traj_id, _ = simulate_to_store(spec_from_toml(TURNS), store)
    sensors = sensors_from_dict({
        "imu": {"preset": "consumer", "rate_hz": 100, "gyro_bias_sigma": float(np.radians(0.2)),
                "gyro_misalignment_sigma": 0.01, "accel_misalignment_sigma": 0.01},
        "gps": {"rate_hz": 5}, "baro": {"rate_hz": 10}}, "<test>")
    generate_seeds(store, traj_id, SEEDS, sensors, workers=2)
    return store, traj_id


def test_attitude_nees_inside_chi2_bounds_through_turns(turns):
    store, traj_id = turns
    # one time-averaged NEES per seed; their mean over N seeds ~ chi2(N dof) / N
    per_seed = per_seed_attitude_nees(store, traj_id, SEEDS, SKIP_S)
    lo, hi = mean_band(len(per_seed))
    assert lo < per_seed.mean() < hi, (np.round(per_seed, 2), lo, hi)
