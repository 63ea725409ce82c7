"""Multirotor truth: hover, tilt from the thrust, self-consistency, yaw, orbit, errors."""

from functools import cache

import numpy as np
import pytest
from conftest import stack, strapdown_errors, truth_residuals
from scipy.spatial.transform import Rotation

from uavfusion.frames import UavfusionError
from uavfusion.frames import earth as E
from uavfusion.pipeline.estimation_errors import rotation_error
from uavfusion.pipeline.truth import multirotor
from uavfusion.pipeline.truth.flight import simulate
from uavfusion.pipeline.truth.spec import spec_from_toml

POS, VEL = ("pos_n", "pos_e", "pos_d"), ("vel_n", "vel_e", "vel_d")
QUAT, ACC, GYR = ("q_x", "q_y", "q_z", "q_w"), ("acc_x", "acc_y", "acc_z"), ("gyr_x", "gyr_y",
                                                                              "gyr_z")
COPTER = """
name = "copter"
rate_hz = 200
earth = "{earth}"
vehicle = "multirotor"
[start]
lat_deg = 47.4
lon_deg = 8.5
alt_m = 500.0
speed_mps = 0.0
heading_deg = 30.0
[[segment]]
type = "hover"
duration_s = 3
[[segment]]
type = "vertical"
to_alt_m = 520
[[segment]]
type = "accelerate"
to_speed_mps = 10
accel_mps2 = 2.5
ramp_s = 1.0
[[segment]]
type = "straight"
duration_s = 2
[[segment]]
type = "accelerate"
to_speed_mps = 0
[[segment]]
type = "yaw"
heading_change_deg = -120
[[segment]]
type = "goto"
north_m = 30
east_m = -20
up_m = 5
[[segment]]
type = "orbit"
radius_m = 15
angle_deg = 270
[[segment]]
type = "hover"
duration_s = 2
"""


@cache
def flown(earth="wgs84"):
    spec = spec_from_toml(COPTER.format(earth=earth), "copter.toml")
    return (spec, *simulate(spec))


def _segment(spec, prof, kind):
    i = next(j for j, s in enumerate(spec.segments) if s.type == kind)
    return prof["segment"] == i


@pytest.mark.parametrize("earth", ["flat", "wgs84"])
def test_hover_specific_force_is_minus_g_along_body_z(earth):
    spec, truth, _, prof = flown(earth)
    hover = truth["t"] < 3.0
    g = E.gravity(np.radians(truth["lat"][hover]), truth["alt"][hover])
    f = stack(truth, *ACC)[hover]
    assert np.abs(f[:, 2] + g).max() < 1e-3
    assert np.abs(f[:, :2]).max() < 1e-3
    np.testing.assert_allclose(truth["yaw"][hover], np.radians(30.0), atol=1e-9)


def test_tilt_is_atan_of_the_horizontal_acceleration_over_g():
    spec, truth, _, prof = flown("flat")
    a = prof["a_n"]
    ah = np.hypot(a[:, 0], a[:, 1])
    steady = _segment(spec, prof, "accelerate") & (np.abs(ah - 2.5) < 1e-9)
    assert steady.sum() > 400  # > 2 s of steady 2.5 m/s^2
    C = Rotation.from_quat(stack(truth, *QUAT)[steady]).as_matrix()
    tilt = np.arccos(C[:, 2, 2])
    np.testing.assert_allclose(tilt, np.arctan(2.5 / prof["g_ref"]), atol=1e-9)
    # forward acceleration pitches the nose down, along the 30 deg yaw
    assert np.all(truth["pitch"][steady] < -0.2)
    np.testing.assert_allclose(truth["roll"][steady], 0.0, atol=1e-9)
    # the rotors push along body -z only
    assert np.abs(stack(truth, "acc_x", "acc_y")).max() < 1e-9


def test_multirotor_truth_is_self_consistent_on_rotating_earth():
    _, truth, _, _ = flown("wgs84")
    r = truth_residuals(truth)
    assert np.abs(r["dv"])[1:-1].max() < 2e-3
    assert np.abs(r["pos"])[1:-1, :2].max() < 1e-10
    assert np.abs(r["pos"])[1:-1, 2].max() < 1e-3
    w_nb, step = r["w_nb"], r["step"]
    # a copter's attitude changes faster than an aircraft's (1 s acceleration ramps): the
    # trapezoid's dt^2/12 omega'' reaches 4e-5 rad/s, so the mean rate of each step is taken
    # to 4th order, (-w[i-1] + 13 w[i] + 13 w[i+1] - w[i+2]) / 24
    mean = (13 * (w_nb[1:-2] + w_nb[2:-1]) - w_nb[:-3] - w_nb[3:]) / 24
    assert np.abs(step[1:-1] - mean).max() < 1e-5
    assert np.abs(step - 0.5 * (w_nb[1:] + w_nb[:-1])).max() < 1e-4


def test_6dof_integration_reproduces_the_multirotor_profile():
    for earth in ("flat", "wgs84"):
        spec, truth, forces, prof = flown(earth)
        assert np.abs(stack(truth, *POS) - prof["pos_n"]).max() < 0.01
        assert np.abs(stack(truth, *VEL) - prof["v_n"]).max() < 1e-4
        assert np.abs(rotation_error(stack(truth, *QUAT), prof["q_nb"])).max() < 1e-6
        np.testing.assert_allclose(stack(forces, "F_x", "F_y", "F_z") / spec.vehicle.mass_kg,
                                   stack(truth, *ACC), atol=1e-12)


def test_strapdown_of_the_multirotor_imu_stays_on_the_truth():
    _, truth, _, _ = flown("wgs84")
    err, att = strapdown_errors(truth)
    assert err.max() < 0.05
    assert att.max() < 1e-5


def test_vertical_climb_and_yaw_in_place():
    spec, truth, _, prof = flown("flat")
    climb = _segment(spec, prof, "vertical")
    np.testing.assert_allclose(truth["alt"][climb][-1], 520.0, atol=1e-6)
    assert np.abs(stack(truth, "pos_n", "pos_e")[climb]).max() < 1e-9
    assert truth["vel_d"][climb].min() < -1.9  # 2 m/s climb
    yaw = _segment(spec, prof, "yaw")
    p = stack(truth, *POS)[yaw]
    assert np.abs(p - p[0]).max() < 1e-4  # in place (up to the RK4 integration)
    dyaw = np.unwrap(truth["yaw"][yaw])
    np.testing.assert_allclose(dyaw[-1] - dyaw[0], np.radians(-120), atol=1e-3)
    assert np.abs(stack(truth, "gyr_x", "gyr_y")[yaw]).max() < 1e-9  # level: yaw rate only


def test_orbit_keeps_its_radius_and_faces_the_centre():
    spec, truth, _, prof = flown("flat")
    orb = _segment(spec, prof, "orbit")
    xy = stack(truth, "pos_n", "pos_e")[orb]
    start, yaw0 = xy[0], truth["yaw"][orb][0]
    centre = start + 15.0 * np.array([np.cos(yaw0), np.sin(yaw0)])
    np.testing.assert_allclose(np.linalg.norm(xy - centre, axis=1), 15.0, atol=1e-4)
    to_centre = np.arctan2(*(centre - xy)[:, ::-1].T)
    err = (truth["yaw"][orb] - to_centre + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(err).max() < 1e-5  # the integrated position, 2e-5 m off the circle
    ang = np.unwrap(np.arctan2(*(xy - centre)[:, ::-1].T))
    np.testing.assert_allclose(ang[-1] - ang[0], np.radians(270), atol=1e-6)


def test_phases_join_smoothly():
    spec, _, _, _ = flown("flat")
    phases, _ = multirotor.compile_phases(spec)
    for a, b in zip(phases[:-1], phases[1:], strict=True):
        ta, tb = np.array([a.t0 + a.T]), np.array([b.t0])
        pa, ya, _ = multirotor.motion([a], ta)
        pb, yb, _ = multirotor.motion([b], tb)
        np.testing.assert_allclose(pa[:, 0], pb[:, 0], atol=1e-6)
        np.testing.assert_allclose(ya[:, 0], yb[:, 0], atol=1e-9)


@pytest.mark.parametrize("edit, expect", [
    (('type = "hover"\nduration_s = 2', 'type = "goto"\nnorth_m = 5'), None),
    (('type = "straight"\nduration_s = 2', 'type = "goto"\nnorth_m = 5'),
     "`type` in segment 3 (goto): must start at rest"),
    (('type = "yaw"', 'type = "turn"'), "unknown segment type `turn` for a multirotor"),
    (('speed_mps = 0.0', 'speed_mps = 3.0'), "a multirotor starts at rest"),
    (('to_speed_mps = 0\n', 'to_speed_mps = -1\n'), "`to_speed_mps` in segment 4"),
])
def test_bad_multirotor_specs_name_the_segment_and_key(edit, expect):
    text = COPTER.format(earth="flat").replace(*edit, 1)
    if expect is None:
        spec_from_toml(text, "copter.toml")
        return
    with pytest.raises(UavfusionError, match=expect.replace("(", r"\(").replace(")", r"\)")):
        spec = spec_from_toml(text, "copter.toml")
        multirotor.compile_phases(spec)


@pytest.mark.parametrize("name", ["copter_mission", "windy_racetrack", "jsbsim_c172",
                                  "racetrack_landing"])
def test_canonical_spec_round_trips(name):
    from conftest import EXAMPLES

    from uavfusion.pipeline.truth.spec import load_spec

    spec = load_spec(EXAMPLES / f"{name}.toml")
    again = spec_from_toml(spec.to_toml(), "stored.toml")
    assert again == spec and again.traj_id == spec.traj_id
    if name == "racetrack_landing":  # ids of specs older than the new keys are unchanged
        assert spec.traj_id == "racetrack_landing-64cc2f"


WINDY = COPTER.replace('vehicle = "multirotor"', '[vehicle]\ntype = "multirotor"\n'
                       'drag_coeff_per_s = 0.3\n[wind]\nspeed_mps = 5.0\nfrom_deg = 270.0\n'
                       'shear_exponent = 0.2\nground_alt_m = 490.0')


@cache
def windy(earth):
    spec = spec_from_toml(WINDY.format(earth=earth), "windy_copter.toml")
    return (spec, *simulate(spec))


def test_rotor_drag_tilts_the_hovering_copter_into_the_wind():
    spec, truth, _, prof = windy("flat")
    hover = truth["t"] < 3.0
    w = 5.0 * (np.sqrt(10.0**2 + 1.0) / 10.0) ** 0.2  # 10 m above ground at the start
    tilt = np.arctan(0.3 * w / prof["g_ref"])
    C = Rotation.from_quat(stack(truth, *QUAT)[hover]).as_matrix()
    np.testing.assert_allclose(np.arccos(C[:, 2, 2]), tilt, atol=1e-9)
    up_b = -C[:, :, 2]  # the body's top, in NED: leans west, into the wind from the west
    assert np.all(up_b[:, 1] < -0.1)
    # the accelerometers read the drag: c w cos(tilt) in the body's horizontal plane
    f = stack(truth, *ACC)[hover]
    np.testing.assert_allclose(np.hypot(f[:, 0], f[:, 1]), 0.3 * w * np.cos(tilt), atol=1e-9)


def test_windy_copter_with_drag_is_self_consistent():
    for earth in ("flat", "wgs84"):
        spec, truth, _, prof = windy(earth)
        t = truth["t"]
        assert np.abs(stack(truth, *POS) - prof["pos_n"]).max() < 0.01
        assert np.abs(rotation_error(stack(truth, *QUAT), prof["q_nb"])).max() < 1e-6
        C_nb = Rotation.from_quat(stack(truth, *QUAT))
        lat, h = np.radians(truth["lat"]), truth["alt"]
        v_n = stack(truth, *VEL)
        w_in = E.omega_ie_n(lat) + E.omega_en_n(lat, h, v_n) if earth == "wgs84" else 0 * v_n
        w_nb = stack(truth, *GYR) - C_nb.inv().apply(w_in)
        step = (C_nb[:-1].inv() * C_nb[1:]).as_rotvec() / np.diff(t)[:, None]
        mean = (13 * (w_nb[1:-2] + w_nb[2:-1]) - w_nb[:-3] - w_nb[3:]) / 24
        assert np.abs(step[1:-1] - mean).max() < 1e-5
    # and the drag is what separates it from the still-air copter's attitude
    _, calm, _, _ = flown("flat")
    assert np.abs(truth["roll"] - calm["roll"]).max() > 0.05
