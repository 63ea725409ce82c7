"""Every measurement model's H against a numerical Jacobian of its innovation.

The innovation ``y(x) = z - h(x)`` is formed against the nominal state; ``H`` must give
``y(truth (+) dx) = H dx`` for the error ``dx`` (estimate minus truth).  The measurement is
made exactly from the true state, so ``y(truth) = 0``; each error component is perturbed
in turn and the change of ``y`` compared with ``H``'s column.
"""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from uavfusion.filters import ekf as K
from uavfusion.filters import gpsins as G
from uavfusion.filters.ins import radii_h

LATE = 0.013  # s: the measurement is valid this long before the state


def true_state(flat):
    x = np.zeros(K.NX)
    x[0:3] = [120.0, -40.0, -300.0] if flat else [np.radians(40.4), np.radians(-3.6), 650.0]
    x[3:6] = [45.0, -12.0, 2.5]
    # a pitched, banked attitude: the old heading H had tan(pitch) terms that do not belong
    x[6:10] = Rotation.from_euler("ZYX", [2.3, 0.35, -0.4]).as_quat()
    x[K.XGE:K.XGE + 3] = [0.8, -0.5, 1.2]
    x[K.XBB] = 3.0
    x[K.XMB] = 0.02
    return x


def perturbed(x, j, eps, flat):
    """The estimate whose error (estimate minus truth) is eps along component j."""
    dx = np.zeros(K.NS)
    dx[j] = eps
    xe = x.copy()
    K.correct_nominal(xe, -dx, flat)  # correct_nominal subtracts an error
    return xe


def moved_back(x, flat, late):
    """Position of x ``late`` seconds earlier (lat/lon/h or NED)."""
    p = x[0:3].copy()
    if flat:
        return p - late * x[3:6]
    rn, re = radii_h(x[0], x[2])
    return p - late * np.array([x[3] / rn, x[4] / (re * np.cos(x[0])), -x[5]])


def numerical(f, x, flat, m):
    J = np.zeros((m, K.NS))
    for j in range(K.NS):
        eps = 1e-6 if K.IA <= j < K.IA + 3 else 1e-4
        J[:, j] = (f(perturbed(x, j, eps, flat)) - f(perturbed(x, j, -eps, flat))) / (2 * eps)
    return J


@pytest.mark.parametrize("flat", [True, False])
def test_gps_fix_h_is_the_jacobian_of_its_innovation(flat):
    x = true_state(flat)
    acc = np.array([0.3, -1.2, 0.1])
    fix_p = moved_back(x, flat, LATE)
    if flat:
        fix_p = fix_p + x[K.XGE:K.XGE + 3]
    else:
        rn, re = radii_h(x[0], x[2])
        ge = x[K.XGE:K.XGE + 3]
        fix_p = fix_p + np.array([ge[0] / rn, ge[1] / (re * np.cos(x[0])), -ge[2]])
    fix_v = x[3:6] - LATE * acc
    H = np.zeros((6, K.NS))

    def y(xe):
        out = np.zeros(6)
        G.gps_fix(xe, fix_p, fix_v, flat, LATE, acc, out, H)
        return out

    assert np.allclose(y(x), 0.0, atol=1e-6)
    J = numerical(y, x, flat, 6)
    y(x)
    # the velocity's coupling to the acceleration error (attitude, accel bias) over the
    # 13 ms is left out of H: below 1e-3 of a unit error
    assert np.allclose(H, J, atol=2e-3), np.argwhere(~np.isclose(H, J, atol=2e-3))
    assert H[0, K.IV] == pytest.approx(LATE) and H[0, K.IP] == -1.0


@pytest.mark.parametrize("flat", [True, False])
def test_baro_height_h_is_the_jacobian_of_its_innovation(flat):
    x = true_state(flat)
    origin_h = 610.0
    if flat:
        h = origin_h - x[2] + (x[0] ** 2 + x[1] ** 2) / (2 * 6378137.0)
    else:
        h = x[2]
    alt = h + LATE * x[5] + x[K.XBB]
    H = np.zeros((1, K.NS))

    def y(xe):
        out = np.zeros(1)
        G.baro_height(xe, alt, flat, origin_h, LATE, out, H)
        return out

    assert abs(y(x)[0]) < 1e-9
    J = numerical(y, x, flat, 1)
    y(x)
    assert np.allclose(H, J, atol=1e-5)


@pytest.mark.parametrize("flat", [True, False])
def test_rangefinder_h_is_the_jacobian_of_its_innovation(flat):
    # banked 0.4 rad and pitched 0.35 rad: the range is the height over cos(tilt), and a
    # tilt error changes it by the height times the tilt's slope
    x = true_state(flat)
    origin_h, ground = 610.0, 580.0 if flat else 560.0
    h = origin_h - x[2] + (x[0] ** 2 + x[1] ** 2) / (2 * 6378137.0) if flat else x[2]
    c = Rotation.from_quat(x[6:10]).as_matrix()[2, 2]
    r = (h + LATE * x[5] - ground) / c
    H = np.zeros((1, K.NS))

    def y(xe):
        out = np.zeros(1)
        G.range_to_ground(xe, r, flat, origin_h, ground, LATE, out, H)
        return out

    assert abs(y(x)[0]) < 1e-9
    J = numerical(y, x, flat, 1)
    y(x)
    assert np.allclose(H, J, atol=1e-5), (H[0, :9], J[0, :9])
    assert H[0, K.IP + 2] == pytest.approx(1.0 / c) and abs(H[0, K.IA]) > 1.0


@pytest.mark.parametrize("flat", [True, False])
def test_magnetometer_heading_h_plus_tilt_terms_is_the_exact_jacobian(flat):
    x = true_state(flat)
    incl, dec = np.radians(54.0), np.radians(4.0)
    m_n = 48e-6 * np.array([np.cos(incl) * np.cos(dec), np.cos(incl) * np.sin(dec),
                            np.sin(incl)])
    # the body field that reads the true heading plus the heading bias x[XMB]
    C_nb = Rotation.from_quat(x[6:10]).as_matrix()
    m_b = C_nb.T @ Rotation.from_euler("z", -x[K.XMB]).apply(m_n)
    H = np.zeros((1, K.NS))
    h_tilt = np.zeros(2)

    def y(xe):
        out = np.zeros(1)
        G.mag_heading(xe, m_b, dec, np.tan(incl), 0.0, 0.0, out, H, h_tilt)
        return out

    assert abs(y(x)[0]) < 1e-9
    J = numerical(y, x, flat, 1)
    y(x)
    exact = H.copy()
    exact[0, K.IA:K.IA + 2] += h_tilt
    assert np.allclose(exact, J, atol=1e-5), (exact[0, K.IA:K.IA + 3], J[0, K.IA:K.IA + 3])
    # the decoupled row: yaw and heading bias only (the tilt goes to R, not to H)
    assert H[0, K.IA + 2] == -1.0 and H[0, K.IMB] == -1.0 and not H[0, K.IA:K.IA + 2].any()
    # the tilt coupling is tan(I) along the field's azimuth, whatever the pitch (0.35 rad)
    az = dec - x[K.XMB]
    assert h_tilt == pytest.approx(np.tan(incl) * np.array([np.cos(az), np.sin(az)]))


@pytest.mark.parametrize("flat", [True, False])
def test_gravity_levelling_h_is_the_jacobian_of_its_innovation(flat):
    x = true_state(flat)
    x[K.XBA:K.XBA + 3] = [0.05, -0.02, 0.1]
    C_nb = Rotation.from_quat(x[6:10]).as_matrix()
    f_b = C_nb.T @ np.array([0.0, 0.0, -9.81]) + x[K.XBA:K.XBA + 3]  # unaccelerated
    H = np.zeros((2, K.NS))

    def y(xe):
        out = np.zeros(2)
        G.level_from_gravity(xe, f_b, out, H)
        return out

    assert np.allclose(y(x), 0.0, atol=1e-9)
    J = numerical(y, x, flat, 2)
    y(x)
    assert np.allclose(H, J, atol=1e-5)


@pytest.mark.parametrize("rpy", [(0.5, 0.1, 1.0), (-0.3, -0.2, -2.5), (1.0, 0.4, 3.0),
                                 (0.6, -0.5, -1.0)])
def test_levelling_in_motion_recovers_roll_and_pitch_in_a_turn(rpy):
    from uavfusion.filters.alignment import level, level_in_motion

    roll, pitch, yaw = rpy
    C_nb = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
    f_n = np.array([2.0, -4.0, -9.81])  # accelerating: a turn's centripetal force
    assert level_in_motion(C_nb.T @ f_n, f_n, yaw) == pytest.approx((roll, pitch), abs=1e-9)
    g_n = np.array([0.0, 0.0, -9.81])
    assert level_in_motion(C_nb.T @ g_n, g_n, yaw) == pytest.approx(level(C_nb.T @ g_n))


def test_ukf_merwe_weights_are_filterpys():
    from filterpy.kalman import MerweScaledSigmaPoints

    from uavfusion.filters.ukf import merwe_weights

    for alpha, beta, kappa in ((1.0, 2.0, 0.0), (0.3, 2.0, 1.0)):
        pts = MerweScaledSigmaPoints(K.NS, alpha=alpha, beta=beta, kappa=kappa)
        Wm, Wc = merwe_weights(K.NS, alpha, beta, kappa)
        assert np.array_equal(Wm, pts.Wm) and np.array_equal(Wc, pts.Wc)


def test_ukf_clamps_an_unknown_heading_so_no_sigma_point_wraps():
    # an unknown heading (sigma pi, a hover with no magnetometer) put the UKF's yaw sigma
    # points at +-sqrt(38) pi = 19 rad: wrapped, they averaged to nonsense
    from uavfusion.filters.ukf import clamp_yaw

    rng = np.random.default_rng(3)
    A = rng.normal(size=(K.NS, K.NS)) * 0.01
    P = A @ A.T + np.eye(K.NS) * 1e-4
    i = K.IA + 2
    f = np.pi / np.sqrt(P[i, i])
    P[i, :] *= f
    P[:, i] *= f
    scale = 1.0**2 * K.NS
    Pc = clamp_yaw(P, scale)
    assert np.sqrt(scale * Pc[i, i]) <= 0.9 * np.pi + 1e-12
    d, dc = np.sqrt(np.diag(P)), np.sqrt(np.diag(Pc))
    assert np.allclose(Pc / np.outer(dc, dc), P / np.outer(d, d))  # correlations kept
    assert np.array_equal(np.delete(np.delete(Pc, i, 0), i, 1), np.delete(np.delete(P, i, 0), i, 1))
    np.linalg.cholesky(Pc)


def test_every_registered_aiding_sensor_has_its_jacobian_checked_here():
    # a new sensor registers its model (filters.aiding): its H must be tested in this file
    import inspect
    import sys

    from uavfusion.filters.aiding import REGISTRY

    tested = " ".join(n for n, _ in inspect.getmembers(sys.modules[__name__],
                                                       inspect.isfunction)
                      if n.startswith("test_") and "jacobian" in n)
    names = {"gps": "gps_fix", "baro": "baro_height", "mag": "magnetometer",
             "rangefinder": "rangefinder"}
    missing = [s for s in REGISTRY if names.get(s, s) not in tested]
    assert missing == [], f"no Jacobian test for {missing}"

