"""JSBSim as a truth source: the c172x chasing the maneuvers, self-consistent, in wind."""

from functools import cache

import numpy as np
import pytest
from conftest import stack
from scipy.spatial.transform import Rotation

pytest.importorskip("jsbsim")

from uavfusion.frames import UavfusionError  # noqa: E402
from uavfusion.frames import earth as E  # noqa: E402
from uavfusion.pipeline.truth.flight import simulate  # noqa: E402
from uavfusion.pipeline.truth.spec import spec_from_toml  # noqa: E402

C172 = """
name = "c172_short"
rate_hz = 120
[start]
lat_deg = 40.4
lon_deg = -3.6
alt_m = 900.0
speed_mps = 50.0
heading_deg = 90.0
[vehicle]
dynamics = "jsbsim"
{wind}
[[segment]]
type = "straight"
duration_s = 40
[[segment]]
type = "turn"
heading_change_deg = 90
bank_deg = 20
roll_rate_dps = 5
[[segment]]
type = "straight"
duration_s = 20
"""
CROSSWIND = "[wind]\nspeed_mps = 8.0\nfrom_deg = 0.0\nground_alt_m = 600.0"


@cache
def flown(wind=""):
    spec = spec_from_toml(C172.format(wind=wind), "c172.toml")
    return (spec, *simulate(spec))


def test_jsbsim_truth_is_self_consistent():
    spec, truth, forces, ref = flown()
    t = truth["t"]
    lat, h = np.radians(truth["lat"]), truth["alt"]
    v_n = stack(truth, "vel_n", "vel_e", "vel_d")
    C_nb = Rotation.from_quat(stack(truth, "q_x", "q_y", "q_z", "q_w"))
    dv = np.gradient(v_n, t, axis=0)
    model = C_nb.apply(stack(truth, "acc_x", "acc_y", "acc_z")) + E.gravity_n(lat, h) - \
        np.cross(2 * E.omega_ie_n(lat) + E.omega_en_n(lat, h, v_n), v_n)
    assert np.abs(dv - model)[1:-1].max() < 2e-3
    r_n, r_e = E.radii(lat)
    rates = np.stack([v_n[:, 0] / (r_n + h), v_n[:, 1] / ((r_e + h) * np.cos(lat)),
                      -v_n[:, 2]], 1)
    num = np.gradient(np.stack([lat, np.radians(truth["lon"]), h], 1), t, axis=0)
    assert np.abs(num - rates)[1:-1, :2].max() < 1e-10
    assert np.abs(num - rates)[1:-1, 2].max() < 1e-3
    w_in = E.omega_ie_n(lat) + E.omega_en_n(lat, h, v_n)
    w_nb = stack(truth, "gyr_x", "gyr_y", "gyr_z") - C_nb.inv().apply(w_in)
    step = (C_nb[:-1].inv() * C_nb[1:]).as_rotvec() / np.diff(t)[:, None]
    # JSBSim's third-order Adams-Bashforth attitude, not our RK4: 5e-5 rad/s, not 1e-5
    assert np.abs(step - 0.5 * (w_nb[1:] + w_nb[:-1])).max() < 5e-5
    np.testing.assert_allclose(stack(forces, "F_x", "F_y", "F_z") / ref["jsbsim_mass_kg"],
                               stack(truth, "acc_x", "acc_y", "acc_z"), rtol=1e-3)


def test_jsbsim_aircraft_follows_the_maneuvers():
    spec, truth, _, ref = flown()
    d = stack(truth, "pos_n", "pos_e", "pos_d") - ref["pos_n"]
    assert np.hypot(d[:, 0], d[:, 1]).max() < 100.0
    assert np.abs(d[:, 2]).max() < 30.0
    course = np.degrees(np.arctan2(truth["vel_e"], truth["vel_n"]))
    assert abs(course[truth["t"] < 30].mean() - 90.0) < 3.0
    south = (course[-120:] - 180.0 + 180.0) % 360.0 - 180.0
    assert np.abs(south).max() < 5.0  # after the 90 deg right turn
    assert np.degrees(truth["roll"]).max() > 10.0  # banked to turn


def test_jsbsim_flies_the_wind():
    spec, truth, _, _ = flown(CROSSWIND)
    leg = (truth["t"] > 10) & (truth["t"] < 35)
    course = np.arctan2(truth["vel_e"], truth["vel_n"])[leg]
    crab = np.degrees(course - truth["yaw"][leg]).mean()
    va = np.linalg.norm(stack(truth, "vel_air_n", "vel_air_e", "vel_air_d")[leg], axis=1)
    # heads into the wind from the north: heading left of the course by about asin(w/V)
    assert abs(crab - np.degrees(np.arcsin(8.0 / va.mean()))) < 2.0
    np.testing.assert_allclose(stack(truth, "wind_n", "wind_e", "wind_d")[leg],
                               np.tile([-8.0, 0, 0], (leg.sum(), 1)), atol=1e-9)


def test_jsbsim_spec_errors():
    with pytest.raises(UavfusionError, match=r"`dynamics` in \[vehicle\] of c.toml: jsbsim "
                       "flies fixed wings only"):
        spec_from_toml(C172.format(wind="").replace('dynamics = "jsbsim"', 'dynamics = '
                       '"jsbsim"\ntype = "multirotor"'), "c.toml")
    bad = spec_from_toml(C172.format(wind="").replace('dynamics = "jsbsim"',
                                                      'dynamics = "jsbsim"\naircraft = "c999"'),
                         "c.toml")
    with pytest.raises(UavfusionError, match="JSBSim has no model 'c999'"):
        simulate(bad)
