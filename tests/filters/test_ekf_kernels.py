"""The EKF's structured covariance kernels equal the textbook dense products."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from uavfusion.filters import ekf as K


def _spd(rng, n):
    M = rng.standard_normal((n, n))
    return M @ M.T + n * np.eye(n)


def _dynamics(rng):
    """A random F with the filter's structure (``fill_F`` at random inputs: only the first
    ND rows, only the entries the error dynamics have), some of them zero."""
    F = np.zeros((K.ND, K.NS))
    C = np.linalg.qr(rng.standard_normal((3, 3)))[0]
    K.fill_F(F, C, *rng.standard_normal((5, 3)))
    return F * (rng.random(F.shape) < 0.8)


def test_the_structure_covers_every_entry_fill_f_sets():
    rng = np.random.default_rng(7)
    inside = np.zeros((K.ND, K.NS), bool)
    for r in range(K.ND):
        inside[r, K.F_NZ[r, :K.F_NNZ[r]]] = True
    for _ in range(20):
        F = np.zeros((K.ND, K.NS))
        K.fill_F(F, np.linalg.qr(rng.standard_normal((3, 3)))[0], *rng.standard_normal((5, 3)))
        assert not np.any(F[~inside])
        assert np.all(F[inside] != 0.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_propagate_cov_equals_phi_p_phi_t(seed):
    rng = np.random.default_rng(seed)
    P, F, qd = _spd(rng, K.NS), _dynamics(rng), rng.random(K.NS)
    dt, ea = 0.01, 0.993
    Phi = np.eye(K.NS)
    Phi[:K.ND] += F * dt
    for i in range(3):
        Phi[K.IGE + i, K.IGE + i] = ea
    want = Phi @ P @ Phi.T + np.diag(qd)
    K.propagate_cov(P, F, dt, ea, qd, np.empty((K.ND, K.NS)))
    assert np.max(np.abs(P - want)) < 1e-13 * np.max(np.abs(want))
    assert np.array_equal(P, P.T)


@pytest.mark.parametrize("m", [1, 6])
def test_update_equals_the_joseph_form(m):
    rng = np.random.default_rng(m)
    P = _spd(rng, K.NS) * 1e-2
    H = np.zeros((m, K.NS))
    for r in range(m):
        H[r, rng.choice(K.NS, 2, replace=False)] = rng.standard_normal(2)
    R = np.diag(rng.random(m) + 0.5)
    y = rng.standard_normal(m)
    S = H @ P @ H.T + R
    Kg = P @ H.T @ np.linalg.inv(S)
    A = np.eye(K.NS) - Kg @ H
    want = A @ P @ A.T + Kg @ R @ Kg.T
    # then the attitude rows turn with the nominal's correction (rotate_attitude_cov)
    G = np.eye(K.NS)
    G[K.IA:K.IA + 3, K.IA:K.IA + 3] = Rotation.from_rotvec(-(Kg @ y)[K.IA:K.IA + 3]).as_matrix()
    want = G @ want @ G.T
    x = np.zeros(K.NX)
    x[9] = 1.0
    nis, ok = K._update(x, P, y, H, R, 1e9, True)
    assert ok and nis == pytest.approx(y @ np.linalg.solve(S, y), rel=1e-12)
    assert np.max(np.abs(P - 0.5 * (want + want.T))) < 1e-13 * np.max(np.abs(want))
    assert np.array_equal(P, P.T)
    # the correction went into the nominal position (flat): x -= K y
    assert np.allclose(x[0:3], -(Kg @ y)[0:3], rtol=1e-12, atol=0)


def test_update_with_considered_states_equals_the_joseph_form_of_its_gain():
    # Schmidt: the considered states' rows of K are zero, so the gain is not the optimal
    # one, and only the Joseph form gives the covariance of the estimate it makes
    rng = np.random.default_rng(11)
    P = _spd(rng, K.NS) * 1e-2
    lo, hi = K.IA, K.IA + 2
    H = np.zeros((1, K.NS))
    H[0, [K.IA, K.IA + 1, K.IA + 2, K.IMB]] = rng.standard_normal(4)
    R, y = np.array([[0.3]]), np.array([0.4])
    S = H @ P @ H.T + R
    Kg = P @ H.T @ np.linalg.inv(S)
    Kg[lo:hi] = 0.0
    A = np.eye(K.NS) - Kg @ H
    want = A @ P @ A.T + Kg @ R @ Kg.T  # no attitude turn after a considered update
    assert np.max(np.abs(want - (P - Kg @ H @ P))) > 1e-6 * np.max(np.abs(want))
    x = np.zeros(K.NX)
    x[9] = 1.0
    nis, ok = K._update(x, P, y, H, R, 1e9, True, lo, hi)
    assert ok
    assert np.max(np.abs(P - 0.5 * (want + want.T))) < 1e-13 * np.max(np.abs(want))
    assert np.array_equal(P, P.T)


def test_update_keeps_its_accuracy_for_a_measurement_far_more_precise_than_the_prior():
    """R / H P H^T of 1e-10 on ill-conditioned covariances: the updated P within 1e-9 of
    the Joseph form in extended precision (each entry over its posterior sigmas), and
    positive definite.  Multiplied out as P - K U + W K^T, the same update erred by 1e-8
    (median) and lost definiteness at 1e-12."""
    rng = np.random.default_rng(3)
    errs = []
    for _ in range(30):
        sc = 10.0 ** rng.uniform(-6, 2, K.NS)
        Q = np.linalg.qr(rng.standard_normal((K.NS, K.NS)))[0]
        C = Q @ np.diag(10.0 ** rng.uniform(-9, 0, K.NS)) @ Q.T
        d = np.sqrt(np.diag(C))
        P = C / np.outer(d, d) * np.outer(sc, sc)
        P = 0.5 * (P + P.T)
        m = int(rng.choice([1, 3, 6]))
        H = np.zeros((m, K.NS))
        for r in range(m):
            H[r, r] = 1.0
            H[r, rng.integers(K.NS)] += rng.standard_normal()
        R = np.diag(1e-10 * np.diag(H @ P @ H.T))
        Pl, Hl, Rl = (np.asarray(a, np.longdouble) for a in (P, H, R))
        Si = np.linalg.inv((Hl @ Pl @ Hl.T + Rl).astype(float)).astype(np.longdouble)
        Si = Si @ (2 * np.eye(m) - (Hl @ Pl @ Hl.T + Rl) @ Si)  # one Newton step
        Kg = Pl @ Hl.T @ Si
        A = np.eye(K.NS) - Kg @ Hl
        want = (A @ Pl @ A.T + Kg @ Rl @ Kg.T).astype(float)
        x = np.zeros(K.NX)
        x[9] = 1.0
        assert K._update(x, P, np.zeros(m), H, R, np.inf, True)[1]
        s = np.sqrt(np.abs(np.diag(want)))
        errs.append(np.max(np.abs(P - want) / np.outer(s, s)))
        np.linalg.cholesky(P)  # positive definite
    assert np.median(errs) < 1e-9


def test_update_gates_and_refuses_a_singular_innovation_covariance():
    P = np.eye(K.NS)
    H = np.zeros((1, K.NS))
    H[0, 2] = 1.0
    x = np.zeros(K.NX)
    x[9] = 1.0
    P0 = P.copy()
    nis, ok = K._update(x, P, np.array([10.0]), H, np.array([[1.0]]), 9.0, True)
    assert not ok and nis == pytest.approx(50.0) and np.array_equal(P, P0)
    nis, ok = K._update(x, np.zeros((K.NS, K.NS)), np.array([1.0]), H, np.array([[0.0]]),
                        9.0, True)
    assert not ok and nis == np.inf


def test_reset_to_gps_takes_the_fix_and_its_covariance():
    # after a reset the fix's innovation is zero, position and velocity carry the fix's
    # errors (dp = w - de: covariance R_p + P_ee, correlated as -de) and P stays PSD
    rng = np.random.default_rng(5)
    P = _spd(rng, K.NS) * 1e-2
    x = np.zeros(K.NX)
    x[9] = 1.0
    x[K.XGE:K.XGE + 3] = [0.5, -0.2, 1.0]
    gps_p, gps_v = np.array([30.0, -12.0, -100.0]), np.array([25.0, 3.0, -1.0])
    R = np.diag([1.5**2, 1.5**2, 3.0**2, 0.1**2, 0.1**2, 0.1**2])
    y = np.concatenate([gps_p - x[0:3] - x[K.XGE:K.XGE + 3], gps_v - x[3:6]])
    before = P.copy()
    K.reset_to_gps(x, P, y, R, True)
    np.testing.assert_allclose(x[0:3] + x[K.XGE:K.XGE + 3], gps_p, atol=1e-12)
    np.testing.assert_allclose(x[3:6], gps_v, atol=1e-12)
    p, v, e = slice(K.IP, K.IP + 3), slice(K.IV, K.IV + 3), slice(K.IGE, K.IGE + 3)
    np.testing.assert_allclose(P[p, p], before[e, e] + R[:3, :3], rtol=1e-12)
    np.testing.assert_allclose(P[p, e], -before[e, e], rtol=1e-12)
    np.testing.assert_allclose(P[v, v], R[3:, 3:], rtol=1e-12)
    others = np.r_[K.IV + 3:K.NS]
    np.testing.assert_allclose(P[p][:, others], -before[e][:, others], rtol=1e-12)
    assert np.all(P[v][:, others] == 0.0)
    assert np.array_equal(P, P.T)
    assert np.linalg.eigvalsh(P).min() > -1e-12


@pytest.mark.parametrize("seed", [0, 1])
def test_the_covariance_turns_with_the_nominal(seed):
    """The attitude rows of P turn by the rotation the nominal's correction applies
    (``correct_nominal``: C_new = T C_old), so an error written as C_old phi (a body-frame
    rotation phi, e.g. the IMU's mounting) is C_new phi after it; the other rows stay."""
    rng = np.random.default_rng(seed)
    x = np.zeros(K.NX)
    q = rng.normal(size=4)
    x[6:10] = q / np.linalg.norm(q)
    x[0:3] = 0.7, -0.1, 500.0
    dth = rng.normal(size=3) * 0.05
    dx = np.zeros(K.NS)
    dx[K.IA:K.IA + 3] = dth
    C_old, C_new = np.empty((3, 3)), np.empty((3, 3))
    K.quat_to_dcm(x[6:10], C_old)
    K.correct_nominal(x, dx, True)
    K.quat_to_dcm(x[6:10], C_new)
    T = K.attitude_turn(dth)
    np.testing.assert_allclose(C_new, T @ C_old, atol=1e-12)
    phi = rng.normal(size=3) * 0.01
    v = np.zeros(K.NS)
    v[K.IA:K.IA + 3] = C_old @ phi
    v[K.IBA:K.IBA + 3] = rng.normal(size=3)  # a body-frame state moving with it
    P = np.outer(v, v) + np.eye(K.NS) * 1e-9
    K.rotate_attitude_cov(P, dth)
    w = v.copy()
    w[K.IA:K.IA + 3] = C_new @ phi
    np.testing.assert_allclose(P, np.outer(w, w) + np.eye(K.NS) * 1e-9, atol=1e-14)
