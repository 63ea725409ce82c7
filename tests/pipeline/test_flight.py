"""Physics of the truth flights: coordinated turns, self-consistency, closing the loop."""

import numpy as np
from conftest import simulated, stack, strapdown_errors, truth_residuals
from scipy.spatial.transform import Rotation

from uavfusion.frames import earth as E
from uavfusion.pipeline.estimation_errors import rotation_error
from uavfusion.pipeline.truth.trajectory import compile_phases

POS, VEL = ("pos_n", "pos_e", "pos_d"), ("vel_n", "vel_e", "vel_d")
QUAT, ACC, GYR = ("q_x", "q_y", "q_z", "q_w"), ("acc_x", "acc_y", "acc_z"), ("gyr_x", "gyr_y",
                                                                              "gyr_z")


def _g(spec):
    return float(E.gravity(np.radians(spec.start.lat_deg), spec.start.alt_m))


def test_coordinated_turn_rate_and_load_factor():
    spec, truth, _, _ = simulated("turn")
    g, V, bank = _g(spec), spec.start.speed_mps, np.radians(30.0)
    steady = np.abs(truth["roll"] - bank) < 1e-9
    assert steady.sum() > 500  # seconds of steady bank at 100 Hz
    heading_rate = np.gradient(np.unwrap(truth["yaw"]), truth["t"])[steady]
    np.testing.assert_allclose(heading_rate, g * np.tan(bank) / V, rtol=0.01)
    f = np.linalg.norm(stack(truth, *ACC), axis=1)[steady]
    np.testing.assert_allclose(f, g / np.cos(bank), rtol=0.01)
    # coordinated: no lateral specific force
    assert np.abs(truth["acc_y"][steady]).max() < 1e-6


def test_straight_and_level_flat():
    spec, truth, _, _ = simulated("turn")
    level = truth["t"] < 9.0
    np.testing.assert_allclose(stack(truth, *ACC)[level], np.tile([0, 0, -_g(spec)], (
        level.sum(), 1)), atol=1e-9)
    np.testing.assert_allclose(stack(truth, *GYR)[level], 0.0, atol=1e-12)


def test_straight_and_level_rotating_earth_sees_earth_and_transport_rate():
    spec, truth, _, _ = simulated("racetrack_landing")
    k = truth["t"] < 15.0
    lat = np.radians(truth["lat"][k])
    v_n = stack(truth, *VEL)[k]
    w_in = E.omega_ie_n(lat) + E.omega_en_n(lat, truth["alt"][k], v_n)
    C_bn = Rotation.from_quat(stack(truth, *QUAT)[k]).inv()
    np.testing.assert_allclose(stack(truth, *GYR)[k], C_bn.apply(w_in), atol=1e-10)
    # flying east: the Eotvos effect lightens the vertical specific force by
    # 2 Omega cos(lat) v_e + v_e^2 / (R_E + h)  (7.2 mm/s^2 at 60 m/s and 40 deg N)
    _, r_e = E.radii(lat)
    ve = v_n[:, 1]
    eotvos = 2 * E.OMEGA_IE * np.cos(lat) * ve + ve**2 / (r_e + truth["alt"][k])
    assert eotvos.min() > 7e-3
    np.testing.assert_allclose(-truth["acc_z"][k], E.gravity(lat, truth["alt"][k]) - eotvos,
                               atol=2e-5)


def test_truth_is_self_consistent_on_rotating_earth():
    _, truth, _, _ = simulated("racetrack_landing")
    r = truth_residuals(truth)
    assert np.abs(r["dv"])[1:-1].max() < 2e-3
    assert np.abs(r["pos"])[1:-1, :2].max() < 1e-10
    assert np.abs(r["pos"])[1:-1, 2].max() < 1e-3
    # integrating the body rate reproduces the attitude: step rotation = mean rate * dt
    # (per step, up to the trapezoid's dt^2/12 * d2(omega)/dt2, ~4e-6 rad/s in roll-in;
    # the cumulative check is the strapdown test below)
    w = r["w_nb"]
    assert np.abs(r["step"] - 0.5 * (w[1:] + w[:-1])).max() < 1e-5


def test_flat_position_derivative_is_velocity():
    _, truth, _, _ = simulated("straight_accel")
    # each step's displacement is the trapezoid of the velocity (error dt^3/12 v'')
    v = stack(truth, *VEL)
    dp = np.diff(stack(truth, *POS), axis=0)
    dt = np.diff(truth["t"])[:, None]
    trap = 0.5 * (v[1:] + v[:-1]) * dt
    jerk = np.abs(np.gradient(np.gradient(v, truth["t"], axis=0), truth["t"], axis=0)).max()
    assert np.abs(dp - trap).max() < 1.5 * dt.max() ** 3 / 12 * jerk + 1e-12


def test_strapdown_of_truth_imu_stays_within_1m_over_racetrack_landing():
    _, truth, _, _ = simulated("racetrack_landing")
    err, att = strapdown_errors(truth)
    assert truth["t"][-1] > 600
    assert err.max() < 1.0, err.max()
    assert att.max() < 1e-5, att.max()


def test_6dof_integration_of_forces_reproduces_the_profile():
    for name in ("racetrack_landing", "rotations", "turn"):
        _, truth, forces, prof = simulated(name)
        assert np.abs(stack(truth, *POS) - prof["pos_n"]).max() < 0.01
        assert np.abs(stack(truth, *VEL) - prof["v_n"]).max() < 1e-4
        assert np.abs(rotation_error(stack(truth, *QUAT), prof["q_nb"])).max() < 1e-6
        # and the forces are what the vehicle needs: F = m f
        spec = simulated(name)[0]
        np.testing.assert_allclose(stack(forces, "F_x", "F_y", "F_z") / spec.vehicle.mass_kg,
                                   stack(truth, *ACC), atol=1e-12)


def test_single_axis_rotation_moves_only_that_axis():
    _, truth, forces, _ = simulated("rotations")
    roll_phase = (truth["t"] > 5.0) & (truth["t"] < 8.0)
    assert np.abs(truth["gyr_x"][roll_phase]).max() > 0.1
    np.testing.assert_allclose(truth["gyr_y"][roll_phase], 0, atol=1e-12)
    np.testing.assert_allclose(truth["gyr_z"][roll_phase], 0, atol=1e-12)
    np.testing.assert_allclose(truth["roll"][np.searchsorted(truth["t"], 8.0)],
                               np.radians(30), atol=1e-9)
    # a pure roll about a principal axis needs only a roll moment
    assert np.abs(forces["M_x"][roll_phase]).max() > 0.01
    np.testing.assert_allclose(forces["M_y"][roll_phase], 0, atol=1e-12)


def test_racetrack_laps_close():
    spec, truth, _, _ = simulated("racetrack_landing")
    phases, _ = compile_phases(spec)
    rt = next(i for i, s in enumerate(spec.segments) if s.type == "racetrack")
    legs = [p for p in phases if p.segment == rt and p.phi0 == p.phi1 == 0.0]
    starts = [legs[j].t0 for j in range(0, len(legs), 2)]
    end = max(p.t0 + p.T for p in phases if p.segment == rt)
    idx = np.searchsorted(truth["t"], [*starts, end])
    xy = stack(truth, "pos_n", "pos_e")[idx]
    assert len(starts) == spec.segments[rt].laps == 2
    gaps = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    assert gaps.max() < 3.0, gaps
    # and the pattern is a real racetrack: two legs of 60 s at 70 m/s apart
    span = np.ptp(stack(truth, "pos_n", "pos_e")[idx[0]:idx[1]], axis=0)
    assert span.max() > 60 * 70 * 0.99


def test_landing_touches_down_on_the_runway():
    spec, truth, _, _ = simulated("racetrack_landing")
    np.testing.assert_allclose(truth["alt"][-1], spec.segments[-1].runway_alt_m, atol=0.05)
    speed = np.linalg.norm(stack(truth, *VEL)[-1])
    np.testing.assert_allclose(speed, spec.segments[-1].touchdown_speed_mps, rtol=1e-3)
    np.testing.assert_allclose(truth["vel_d"][-1], spec.segments[-1].touchdown_sink_mps,
                               rtol=1e-3)


def test_midpoint_forces_are_exact_for_cubics():
    from uavfusion.pipeline.truth.flight import with_midpoints

    t = np.arange(40) * 0.1
    y = np.column_stack([t**3 - 2 * t, 0.5 * t**2, np.ones_like(t)])
    tm = np.arange(79) * 0.05
    ref = np.column_stack([tm**3 - 2 * tm, 0.5 * tm**2, np.ones_like(tm)])
    np.testing.assert_allclose(with_midpoints(y), ref, atol=1e-12)


def test_kernel_simpson_is_scipys_rule():
    from scipy.integrate import cumulative_simpson

    from uavfusion.pipeline.truth.kinematics import cumulative_simpson as kernel

    y = np.random.default_rng(2).normal(size=(4, 101))
    for n in (2, 3, 4, 100, 101):
        np.testing.assert_allclose(kernel(y[0, :n].copy(), 0.1, 2.0),
                                   2.0 + cumulative_simpson(y[0, :n], dx=0.1, initial=0.0),
                                   atol=1e-13)
