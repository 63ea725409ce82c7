"""Wind: crab in a steady crosswind, shear, gusts, Dryden sigma and correlation length."""

from functools import cache

import numpy as np
import pytest
from conftest import EXAMPLES, stack
from scipy.spatial.transform import Rotation

from uavfusion.frames import UavfusionError
from uavfusion.frames import earth as E
from uavfusion.pipeline.truth import wind as W
from uavfusion.pipeline.truth.flight import simulate
from uavfusion.pipeline.truth.spec import Wind, load_spec, spec_from_toml

CROSS = """
name = "crosswind"
rate_hz = 100
earth = "flat"
[start]
lat_deg = 40.4
lon_deg = -3.6
alt_m = 500.0
speed_mps = 50.0
heading_deg = 90.0
[wind]
speed_mps = {w}
from_deg = 0.0
[[segment]]
type = "straight"
duration_s = 60
[[segment]]
type = "turn"
heading_change_deg = 180
bank_deg = 25
[[segment]]
type = "straight"
duration_s = 30
"""


@cache
def crosswind(w=10.0):
    spec = spec_from_toml(CROSS.format(w=w), "crosswind.toml")
    return (spec, *simulate(spec))


def test_crosswind_crab_keeps_the_ground_track():
    spec, truth, _, _ = crosswind()
    leg = truth["t"] < 60.0
    v = stack(truth, "vel_n", "vel_e")[leg]
    course = np.arctan2(v[:, 1], v[:, 0])
    np.testing.assert_allclose(course, np.radians(90.0), atol=1e-9)  # the track holds
    assert np.abs(truth["pos_n"][leg]).max() < 1e-6  # no drift off the commanded line
    # wind from the north on an eastbound leg: head left, into it, by asin(w / V)
    np.testing.assert_allclose(course - truth["yaw"][leg], np.arcsin(10.0 / 50.0), atol=1e-9)
    # the air-relative velocity is the airspeed along the body x axis
    va = stack(truth, "vel_air_n", "vel_air_e", "vel_air_d")[leg]
    np.testing.assert_allclose(np.linalg.norm(va, axis=1), 50.0, atol=1e-6)
    x_b = Rotation.from_quat(stack(truth, "q_x", "q_y", "q_z", "q_w")[leg]).apply([1, 0, 0])
    np.testing.assert_allclose(va / 50.0, x_b, atol=1e-7)
    np.testing.assert_allclose(stack(truth, "wind_n", "wind_e", "wind_d")[leg],
                               np.tile([-10.0, 0, 0], (leg.sum(), 1)), atol=1e-12)
    # ground speed: V cos(delta) on a pure crosswind
    np.testing.assert_allclose(np.hypot(*v.T), 50.0 * np.cos(np.arcsin(0.2)), rtol=1e-9)


def test_windy_truth_is_self_consistent():
    spec, truth, forces, prof = crosswind()
    t = truth["t"]
    v_n = stack(truth, "vel_n", "vel_e", "vel_d")
    C_nb = Rotation.from_quat(stack(truth, "q_x", "q_y", "q_z", "q_w"))
    dv = np.gradient(v_n, t, axis=0)
    model = C_nb.apply(stack(truth, "acc_x", "acc_y", "acc_z")) + [0, 0, prof["g_ref"]]
    assert np.abs(dv - model)[1:-1].max() < 2e-3
    w = stack(truth, "gyr_x", "gyr_y", "gyr_z")
    step = (C_nb[:-1].inv() * C_nb[1:]).as_rotvec() / np.diff(t)[:, None]
    assert np.abs(step - 0.5 * (w[1:] + w[:-1])).max() < 1e-5
    assert np.abs(stack(truth, "pos_n", "pos_e", "pos_d") - prof["pos_n"]).max() < 0.01
    # the bank follows the air heading's rate: the turn stays coordinated (a still-air
    # bank would leave V d(delta)/dt = 0.83 m/s^2 of sideslip force here)
    assert np.abs(truth["acc_y"]).max() < 1e-3
    turn = (t > 61) & (t < 80)
    assert np.ptp(truth["roll"][turn]) > 0.05  # the bank varies around the still-air 25 deg


def test_still_air_has_zero_wind_and_air_velocity_equal_to_ground_velocity():
    spec, truth, _, _ = crosswind(0.0)
    for c in ("n", "e", "d"):
        assert np.all(truth[f"wind_{c}"] == 0.0)
        np.testing.assert_array_equal(truth[f"vel_air_{c}"], truth[f"vel_{c}"])
    np.testing.assert_allclose(truth["yaw"][truth["t"] < 60], np.radians(90.0), atol=1e-12)


def test_too_strong_a_crosswind_is_an_error():
    spec = spec_from_toml(CROSS.format(w=60.0), "crosswind.toml")
    with pytest.raises(UavfusionError, match=r"\[wind\]: a crosswind of 60.0 m/s"):
        simulate(spec)


def test_shear_follows_the_power_law_smoothed_at_the_ground():
    w = Wind(speed_mps=5.0, from_deg=270.0, shear_exponent=1 / 7, ref_height_m=10.0)
    ws, dw, d2w = W.steady(w, np.array([np.sqrt(99.0), 80.0, 0.0]))
    np.testing.assert_allclose(ws[0], [0.0, 5.0, 0.0], atol=1e-12)  # from the west: east
    # h_eff = sqrt(h^2 + 1): the power law up high, finite slope at the ground
    np.testing.assert_allclose(ws[1, 1], 5.0 * (np.sqrt(6401.0) / 10) ** (1 / 7), rtol=1e-12)
    assert dw[2, 1] == 0.0 and 0 < ws[2, 1] < 5.0
    h = np.array([0.3, 2.0, 40.0])
    num = (W.steady(w, h + 1e-4)[0] - W.steady(w, h - 1e-4)[0]) / 2e-4
    np.testing.assert_allclose(dw_at := W.steady(w, h)[1], num, rtol=1e-6)
    num2 = (W.steady(w, h + 1e-4)[1] - W.steady(w, h - 1e-4)[1]) / 2e-4
    np.testing.assert_allclose(W.steady(w, h)[2], num2, rtol=1e-5, atol=1e-12)
    assert np.all(dw_at[:, 1] > 0)
    assert np.all(np.isfinite(d2w))


def test_gust_is_one_minus_cosine():
    spec = load_spec(EXAMPLES / "windy_racetrack.toml")
    t = np.arange(0, 200, 0.01)
    g = W.gusts(spec.wind, t)
    on = (t >= 100) & (t <= 104)
    assert np.all(g[~on] == 0)
    np.testing.assert_allclose(g[np.searchsorted(t, 102.0)], [3.0, 0.0, -2.0], atol=1e-9)
    np.testing.assert_allclose(g[on, 0], 1.5 * (1 - np.cos(2 * np.pi * (t[on] - 100) / 4)),
                               atol=1e-12)


def test_dryden_parameters_follow_mil_f_8785c():
    for level, kt in (("light", 15), ("moderate", 30), ("severe", 45)):
        s, L = W.dryden_parameters(level, 1000 * W.FT)
        # at 1000 ft the three axes meet: L = 1000 ft, sigma = 0.1 W20
        np.testing.assert_allclose(L, 1000 * W.FT, rtol=1e-12)
        np.testing.assert_allclose(s, 0.1 * kt * W.KNOT, rtol=1e-12)
    s, L = W.dryden_parameters("moderate", 100 * W.FT)
    k = 0.177 + 0.000823 * 100
    np.testing.assert_allclose(L, np.array([100 / k**1.2, 100 / k**1.2, 100]) * W.FT)
    np.testing.assert_allclose(s[0] / s[2], 1 / k**0.4)


def _acf(x, lags):
    x = x - x.mean(axis=1, keepdims=True)
    return np.array([np.mean(x[:, :x.shape[1] - k] * x[:, k:]) for k in lags])


def test_dryden_sigma_and_correlation_length_over_seeds():
    sigma, length = W.dryden_parameters("moderate", 50.0)
    V, dt, n = 40.0, 0.02, 40000
    tau = length / V
    runs = np.stack([W.dryden(n, dt, sigma, length, V, np.random.default_rng([s, 9]))
                     for s in range(12)])
    std = runs.std(axis=1).mean(axis=0)
    np.testing.assert_allclose(std, sigma, rtol=0.1)
    for j in range(3):
        lags = np.arange(0, int(3 * tau[j] / dt))
        r = _acf(runs[:, :, j], lags) / _acf(runs[:, :, j], [0])[0]
        # u: exp(-x); v, w: (1 - x / 2) exp(-x), x = lag / tau: the lag where each
        # falls to its value at x = 1 estimates tau, hence L = V tau
        level = np.exp(-1.0) if j == 0 else 0.5 * np.exp(-1.0)
        k = np.argmax(r < level)
        lag = (k - 1 + (r[k - 1] - level) / (r[k - 1] - r[k])) * dt
        np.testing.assert_allclose(lag * V, length[j], rtol=0.1)


def test_turbulence_is_a_property_of_the_trajectory_and_its_seed():
    base = CROSS.format(w=5.0).replace("from_deg = 0.0", 'from_deg = 0.0\nturbulence = "light"'
                                       "\nground_alt_m = 400.0")
    a = spec_from_toml(base, "a.toml")
    b = spec_from_toml(base.replace('"light"', '"light"\nseed = 1'), "b.toml")
    assert a.traj_id != b.traj_id
    ta, tb, ta2 = simulate(a)[0], simulate(b)[0], simulate(a)[0]
    np.testing.assert_array_equal(ta["wind_d"], ta2["wind_d"])
    assert np.abs(ta["wind_d"] - tb["wind_d"]).max() > 0.1
    # turbulence is not flown: the ground truth is the steady-wind one
    np.testing.assert_array_equal(ta["vel_n"], tb["vel_n"])
    s, _ = W.dryden_parameters("light", 100.0)
    assert 0.3 * s[2] < ta["wind_d"].std() < 3 * s[2]


def test_bad_wind_keys_name_the_key():
    text = CROSS.format(w=5.0)
    with pytest.raises(UavfusionError, match="`turbulence` in \\[wind\\] of x.toml: must be "
                       "one of none, light, moderate, severe"):
        spec_from_toml(text.replace("from_deg = 0.0", 'from_deg = 0.0\nturbulence = "gale"'),
                       "x.toml")
    with pytest.raises(UavfusionError, match="unknown key `speed` in \\[wind\\]"):
        spec_from_toml(text.replace("speed_mps = 5.0", "speed = 5.0"), "x.toml")
    assert E.OMEGA_IE > 0


COPTER = """
name = "gusty_hover"
rate_hz = 100
earth = "flat"
[start]
lat_deg = 40.4
lon_deg = -3.6
alt_m = 600.0
speed_mps = 0.0
heading_deg = 0.0
[vehicle]
type = "multirotor"
[wind]
speed_mps = 8.0
from_deg = 0.0
ground_alt_m = 550.0
turbulence = "moderate"
[[segment]]
type = "hover"
duration_s = 10
{yaw}[[segment]]
type = "hover"
duration_s = 30
"""


def test_turbulence_does_not_turn_with_a_copter_yawing_in_place():
    # the field's axes are the relative mean wind's (MIL-HDBK-1797), not the vehicle's:
    # a copter turning 180 deg where it hovers sees the same gusts in NED (they flipped
    # sign when the axes followed the yaw)
    still = simulate(spec_from_toml(COPTER.format(yaw=""), "c.toml"))[0]
    yawed = simulate(spec_from_toml(COPTER.format(
        yaw='[[segment]]\ntype = "yaw"\nheading_change_deg = 180\n'), "c.toml"))[0]
    n = min(len(still["t"]), len(yawed["t"]))
    assert np.abs(np.degrees(yawed["yaw"][-1])) > 170.0
    k = slice(0, n)
    for c in ("wind_n", "wind_e", "wind_d"):
        np.testing.assert_allclose(yawed[c][k], still[c][k], atol=1e-12, err_msg=c)
    assert still["wind_n"].std() > 0.3  # turbulent
