"""JSBSim as the truth source: the c172x flown along maneuvers by our autopilot gives a
truth table as self-consistent as the maneuver truth, obeys turn physics and crabs into a
crosswind with its ground track held."""

import numpy as np
import pytest
from conftest import stack, strapdown_errors, truth_residuals
from scipy.spatial.transform import Rotation

from uavfusion.frames import UavfusionError
from uavfusion.frames import earth as E
from uavfusion.pipeline.truth.spec import spec_from_toml

pytest.importorskip("jsbsim")
from uavfusion.pipeline.truth.jsbsim import simulate_jsbsim  # noqa: E402

TURN = """
name = "jsbsim_turn"
rate_hz = 100
earth = "wgs84"
[start]
lat_deg = 40.4
lon_deg = -3.6
alt_m = 1000.0
speed_mps = 50.0
heading_deg = 30.0
[[segment]]
type = "straight"
duration_s = 15
[[segment]]
type = "turn"
heading_change_deg = 200
bank_deg = 25
[[segment]]
type = "straight"
duration_s = 10
"""
STRAIGHT = TURN.replace("jsbsim_turn", "jsbsim_straight").split("[[segment]]")[0] + """
[[segment]]
type = "straight"
duration_s = 40
"""
LANDING = TURN.replace("jsbsim_turn", "jsbsim_landing").replace("alt_m = 1000.0", "alt_m = 600.0"
    ).replace("speed_mps = 50.0", "speed_mps = 45.0").split("[[segment]]")[0] + """
[[segment]]
type = "straight"
duration_s = 10
[[segment]]
type = "accelerate"
to_speed_mps = 38
duration_s = 15
[[segment]]
type = "landing"
glide_slope_deg = 3
flare_alt_m = 10
touchdown_speed_mps = 30
runway_alt_m = 560
"""
POS, VEL = ("pos_n", "pos_e", "pos_d"), ("vel_n", "vel_e", "vel_d")
QUAT, ACC, GYR = ("q_x", "q_y", "q_z", "q_w"), ("acc_x", "acc_y", "acc_z"), ("gyr_x", "gyr_y",
                                                                              "gyr_z")


@pytest.fixture(scope="module")
def turn():
    spec = spec_from_toml(TURN)
    return (spec, *simulate_jsbsim(spec))


def test_truth_is_self_consistent(turn):
    spec, truth, forces, info = turn
    r = truth_residuals(truth)
    # d(v_n)/dt = C_nb f_b + g_n - (2 w_ie + w_en) x v_n; JSBSim's J2 gravity differs from
    # the normal gravity of frames.earth by ~5e-5 m/s^2 (measured 2.1e-3 max, 1.4e-4 p99)
    err = np.abs(r["dv"])[2:-2]
    assert err.max() < 5e-3 and np.percentile(err, 99) < 5e-4, (err.max(), np.percentile(
        err, 99))
    assert np.abs(r["pos"])[2:-2, :2].max() < 1e-10
    assert np.abs(r["pos"])[2:-2, 2].max() < 1e-3
    # the stored inertial rates integrate to the attitude (step rotation = mean rate;
    # measured 4.5e-7 rad/s)
    w = r["w_nb"]
    assert np.abs(r["step"] - 0.5 * (w[1:] + w[:-1])).max() < 1e-5
    # a strapdown of the truth IMU stays on the truth
    pos_err, att_err = strapdown_errors(truth)
    assert pos_err.max() < 0.5
    assert att_err.max() < 1e-4
    # forces over the mass are the specific force; the engine burns fuel
    F = np.column_stack([forces["F_x"], forces["F_y"], forces["F_z"]])
    np.testing.assert_allclose(F / info["mass_kg"][:, None], stack(truth, *ACC), rtol=1e-12)
    assert info["mass_kg"][-1] < info["mass_kg"][0] - 0.05


def test_turn_follows_the_path_and_obeys_turn_physics(turn):
    spec, truth, _, info = turn
    t = truth["t"]
    assert abs(t[-1] - info["ref"]["t"][-1]) < 2.0  # no wind: on the reference's schedule
    assert np.abs(info["cross_track_m"]).max() < 10.0
    assert np.abs(info["height_error_m"]).max() < 10.0
    # the steady part of the turn: rate = g tan(bank) / V, coordinated (no lateral force)
    roll = truth["roll"]
    k = (t > 25.0) & (t < 30.0)
    assert np.degrees(roll[k]).mean() == pytest.approx(25.0, abs=2.0)
    V = np.linalg.norm(stack(truth, *VEL), axis=1)
    rate = np.gradient(np.unwrap(np.arctan2(truth["vel_e"], truth["vel_n"])), t)
    g = float(E.gravity(np.radians(spec.start.lat_deg), spec.start.alt_m))
    # (a real aircraft's lift tilts with its angle of attack and sideslip, its thrust along
    # the nose: measured 3.6 % from the ideal; exactly, V dchi/dt is the specific force
    # normal to the ground velocity, to the Coriolis term)
    np.testing.assert_allclose(rate[k].mean(), (g * np.tan(roll[k]) / V[k]).mean(), rtol=0.05)
    f_n = Rotation.from_quat(stack(truth, *QUAT)).apply(stack(truth, *ACC))
    chi = np.arctan2(truth["vel_e"], truth["vel_n"])
    f_normal = -np.sin(chi) * f_n[:, 0] + np.cos(chi) * f_n[:, 1]
    np.testing.assert_allclose((V * rate)[k].mean(), f_normal[k].mean(), rtol=0.005)
    assert np.abs(truth["acc_y"][k]).mean() < 0.1
    # level: the lift's vertical part carries the weight
    np.testing.assert_allclose(f_n[k, 2].mean(), -g, rtol=0.01)


def test_crosswind_crabs_and_holds_the_ground_track():
    # 8 m/s from the left of a 30 deg track (from 300 deg: the air moves towards 120 deg)
    w = 8.0
    spec = spec_from_toml(STRAIGHT + f"[wind]\nspeed_mps = {w}\nfrom_deg = 300.0\n")
    wind = np.array([w * np.cos(np.radians(120.0)), w * np.sin(np.radians(120.0)), 0.0])
    truth, _, info = simulate_jsbsim(spec)
    k = truth["t"] > 5.0
    np.testing.assert_allclose(stack(truth, "wind_n", "wind_e", "wind_d")[k],
                               np.tile(wind, (k.sum(), 1)), atol=1e-9)
    course = np.degrees(np.arctan2(truth["vel_e"], truth["vel_n"]))[k]
    assert np.abs(course - 30.0).max() < 1.0
    assert np.abs(info["cross_track_m"]).max() < 3.0
    # heading - course = -asin(w_perp / V_air): the nose into the wind
    v_air = stack(truth, *VEL)[k] - wind
    crab = np.degrees(np.arcsin(w / np.linalg.norm(v_air, axis=1)))
    d = (np.degrees(truth["yaw"][k]) - course + 180.0) % 360.0 - 180.0
    np.testing.assert_allclose(d.mean(), -crab.mean(), atol=0.3)


def test_bad_input_is_named():
    with pytest.raises(UavfusionError, match="earth = \"wgs84\""):
        simulate_jsbsim(spec_from_toml(TURN.replace('"wgs84"', '"flat"')))
    with pytest.raises(UavfusionError, match="too strong"):  # a 60 m/s headwind
        simulate_jsbsim(spec_from_toml(STRAIGHT + "[wind]\nspeed_mps = 60.0\nfrom_deg = 30.0\n"))


def test_a_long_leg_stays_on_the_tangent_plane_path():
    # 8 km from the start the tangent plane is 5 m above the local level (d^2 / 2R): the
    # guidance works in the plane the path is in
    spec = spec_from_toml(STRAIGHT.replace("duration_s = 40", "duration_s = 160"))
    truth, _, info = simulate_jsbsim(spec)
    assert np.hypot(truth["pos_n"][-1], truth["pos_e"][-1]) > 7500.0
    assert np.abs(info["height_error_m"]).max() < 1.5
    assert np.abs(info["cross_track_m"]).max() < 3.0


def test_landing_touches_down_on_the_runway_mains_first():
    spec = spec_from_toml(LANDING)
    truth, _, info = simulate_jsbsim(spec)
    k = info["touchdown"]
    assert k == len(truth["t"]) - 1
    ref = info["ref"]
    # on the runway (the wheels: the centre of gravity 1.37 m above them), nose up, a
    # gentle sink, near the reference's touchdown (measured: 74 m short, 0.7 m/s, 2.2 deg;
    # the c172 cannot bleed its approach speed in the flare as fast as the reference does)
    assert 0.5 < truth["alt"][k] - 560.0 < 2.0
    assert truth["pitch"][k] > 0.0
    assert truth["vel_d"][k] < 1.5
    d = np.hypot(truth["pos_n"][k] - ref["pos_n"][-1, 0], truth["pos_e"][k] - ref["pos_n"][-1, 1])
    assert d < 200.0


# --- through the spec: [vehicle] dynamics = "jsbsim" and the spec's [wind] ----------------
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


def test_spec_flies_jsbsim_in_its_crosswind():
    from uavfusion.pipeline.truth.flight import TRUTH_COLUMNS, simulate

    spec = spec_from_toml(C172.format(wind=CROSSWIND), "c172.toml")
    truth, forces, ref = simulate(spec)
    assert list(truth) == TRUTH_COLUMNS
    leg = (truth["t"] > 10) & (truth["t"] < 35)
    course = np.arctan2(truth["vel_e"], truth["vel_n"])[leg]
    assert np.degrees(np.abs(course - np.radians(90.0))).max() < 1.0  # the track holds
    crab = np.degrees(course - truth["yaw"][leg]).mean()
    va = np.linalg.norm(stack(truth, "vel_air_n", "vel_air_e", "vel_air_d")[leg], axis=1)
    # heads into the wind from the north: heading left of the course by asin(w / V_air)
    assert abs(crab - np.degrees(np.arcsin(8.0 / va.mean()))) < 0.5
    np.testing.assert_allclose(stack(truth, "wind_n", "wind_e", "wind_d")[leg],
                               np.tile([-8.0, 0, 0], (leg.sum(), 1)), atol=1e-9)
    assert abs(va.mean() - 50.0) < 1.0  # the maneuvers' speed is the airspeed
    after = truth["t"] > truth["t"][-1] - 5.0  # after the 90 deg right turn: south
    south = np.degrees(np.arctan2(truth["vel_e"], truth["vel_n"]))[after] % 360.0
    assert np.abs(south - 180.0).max() < 3.0


def test_spec_turbulence_buffets_the_aircraft():
    from uavfusion.pipeline.truth.flight import simulate

    turb = CROSSWIND + '\nturbulence = "moderate"'
    truth, _, _ = simulate(spec_from_toml(C172.format(wind=turb), "c172.toml"))
    calm, _, _ = simulate(spec_from_toml(C172.format(wind=CROSSWIND), "c172.toml"))
    k = (truth["t"] > 5) & (truth["t"] < 35)
    kc = (calm["t"] > 5) & (calm["t"] < 35)
    assert np.std(truth["wind_e"][k]) > 0.3  # the turbulence is in the truth's wind
    # and flown: the vertical specific force scatters more than in the steady wind
    assert np.std(truth["acc_z"][k]) > 3.0 * np.std(calm["acc_z"][kc])


def test_spec_errors_name_the_key():

    with pytest.raises(UavfusionError, match=r"`dynamics` in \[vehicle\] of c.toml: jsbsim "
                       "flies fixed wings only"):
        spec_from_toml(C172.format(wind="").replace('dynamics = "jsbsim"', 'dynamics = '
                       '"jsbsim"\ntype = "multirotor"'), "c.toml")
    with pytest.raises(UavfusionError, match=r"`aircraft` in \[vehicle\] of c.toml: must be "
                       "one of c172x, c172p, c172r"):
        spec_from_toml(C172.format(wind="").replace(
            'dynamics = "jsbsim"', 'dynamics = "jsbsim"\naircraft = "c999"'), "c.toml")
