"""The INS filters correct the IMU with the exact inverse of its error model
(:func:`uavfusion.filters.ekf.imu_correct`), and stay consistent in attitude on a racetrack.

The first-order ``(I - M)(f_m - b)`` left ``M^2 f`` (a 3 % scale factor squared: 8e-3
m/s^2 of the 1 g) in every step, an error the filter believed it did not make.  On the
windy_racetrack flight with its wind off (12 seeds, root 2026: the consumer IMU 100 Hz, GPS
5 Hz, baro 10 Hz), a few seeds with large scale-factor and misalignment draws walked in
attitude after the turns: the time-averaged attitude NEES per seed was up to 26 (dof 3) and
its mean 6.40, out of the band 1.8-4.5; with the exact inverse 3.58 and at most 8.7.
"""

import numpy as np
import pytest
from attitude_nees import mean_band, per_seed_attitude_nees
from scipy.stats import chi2

from uavfusion.datasets.store import Store
from uavfusion.filters import ekf as K
from uavfusion.pipeline.generate import generate_seeds
from uavfusion.pipeline.truth.simulate import simulate_to_store
from uavfusion.pipeline.truth.spec import spec_from_toml
from uavfusion.sensors.config import sensors_from_dict


def test_propagate_inverts_the_imu_error_model_exactly():
    rng = np.random.default_rng(7)
    x = np.zeros(K.NX)
    x[6:10] = [0.0, 0.0, 0.0, 1.0]
    x[0:3] = [0.0, 0.0, -500.0]
    x[3:6] = [40.0, 0.0, 0.0]
    Mg = np.diag([0.02, -0.019, 0.015]) + 0.008 * rng.standard_normal((3, 3)) * (1 - np.eye(3))
    Ma = np.diag([-0.025, 0.012, -0.028]) + 0.008 * rng.standard_normal((3, 3)) * (1 - np.eye(3))
    bg, ba = np.array([1e-3, -2e-3, 5e-4]), np.array([0.1, -0.05, 0.08])
    x[K.XM:K.XM + 9], x[K.XMA:K.XMA + 9] = Mg.ravel(), Ma.ravel()
    x[K.XBG:K.XBG + 3], x[K.XBA:K.XBA + 3] = bg, ba
    w = np.array([0.26, 0.13, 0.15])  # roll-in of a banked turn (rad/s)
    f = np.array([0.4, -0.3, -12.8])  # m/s^2
    wm, fm = (np.eye(3) + Mg) @ w + bg, (np.eye(3) + Ma) @ f + ba  # the sensor's model
    f1, w1 = K.propagate(x, fm, fm, wm, wm, 0.01, True, 9.81, np.ones(K.N_PAR))
    # the first-order inverse was off by M^2 w: 7e-5 rad/s and 6e-3 m/s^2 here
    np.testing.assert_allclose(w1, w, rtol=0, atol=1e-12)
    np.testing.assert_allclose(f1, f, rtol=0, atol=1e-11)


CALM_RACETRACK = """
name = "calm_racetrack"
rate_hz = 200
earth = "wgs84"
[start]
lat_deg = 40.4
lon_deg = -3.6
alt_m = 800.0
speed_mps = 60.0
heading_deg = 90.0
[vehicle]
mass_kg = 25.0
inertia_kgm2 = [2.0, 3.0, 4.5]
[[segment]]
type = "straight"
duration_s = 20
[[segment]]
type = "racetrack"
leg_s = 60
bank_deg = 25
laps = 1
[[segment]]
type = "climb"
to_alt_m = 900
rate_mps = 4
[[segment]]
type = "racetrack"
leg_s = 40
bank_deg = 30
laps = 1
direction = "left"
"""
SEEDS = list(range(2026, 2038))
SKIP_S = 10.0


@pytest.fixture(scope="module")
def racetrack(tmp_path_factory):
    store = Store(tmp_path_factory.mktemp("calm_racetrack") / "store")
    traj_id, _ = simulate_to_store(spec_from_toml(CALM_RACETRACK), store)
    sensors = sensors_from_dict({"imu": {"preset": "consumer", "rate_hz": 100},
                                 "gps": {"rate_hz": 5}, "baro": {"rate_hz": 10}}, "<test>")
    generate_seeds(store, traj_id, SEEDS, sensors, workers=2)
    return store, traj_id


def test_attitude_nees_in_band_on_the_calm_racetrack(racetrack):
    store, traj_id = racetrack
    per_seed = per_seed_attitude_nees(store, traj_id, SEEDS, SKIP_S)
    n = len(per_seed)
    lo, hi = mean_band(n)
    assert lo < per_seed.mean() < hi, (np.round(per_seed, 2), lo, hi)
    # a seed's attitude error is persistent (its time average ~ one chi2(3) draw at most):
    # no seed beyond the 1 % quantile of the largest of n such draws
    assert per_seed.max() < chi2.ppf(0.99 ** (1 / n), 3), np.round(per_seed, 2)
