import warnings

import numpy as np
from scipy.spatial.transform import Rotation

from uavfusion.frames import attitude as A


def _angles(n=500, seed=3):
    rng = np.random.default_rng(seed)
    return rng.uniform(-np.pi, np.pi, n), rng.uniform(-1.5, 1.5, n), rng.uniform(-np.pi, np.pi, n)


def _scipy_rpy(q):
    return Rotation.from_quat(q).as_euler("ZYX")[:, ::-1]


def test_euler_quat_round_trip():
    roll, pitch, yaw = _angles()
    rpy = A.quat_to_euler_fast(A.quat_from_euler_zyx(roll, pitch, yaw))
    np.testing.assert_allclose(rpy, np.stack([roll, pitch, yaw], 1), atol=1e-9)


def test_zyx_convention_is_yaw_then_pitch_then_roll():
    C = Rotation.from_quat(A.quat_from_euler_zyx(0.0, 0.0, np.pi / 2)).as_matrix()
    # yaw 90 deg: the body x axis points east
    np.testing.assert_allclose(C @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    C = Rotation.from_quat(A.quat_from_euler_zyx(0.0, 0.3, 0.0)).as_matrix()
    # nose up: the body x axis has a negative down component
    assert (C @ [1, 0, 0])[2] < 0


def test_closed_forms_match_scipy():
    roll, pitch, yaw = _angles(seed=4)
    q = A.quat_from_euler_zyx(roll, pitch, yaw)
    ref = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], 1))
    assert np.all(np.abs(np.abs(np.sum(q * ref.as_quat(), 1)) - 1) < 1e-12)
    R = Rotation.random(2000, random_state=8)
    qf = A.dcm_to_quat_fast(R.as_matrix())
    assert np.all(np.abs(np.abs(np.sum(qf * R.as_quat(), 1)) - 1) < 1e-12)
    v = np.random.default_rng(6).normal(size=(500, 3))
    np.testing.assert_allclose(A.rotate(ref.as_matrix(), v), ref.apply(v), atol=1e-12)


def test_fast_euler_matches_scipy_everywhere_and_at_the_gimbal_lock():
    rng = np.random.default_rng(3)
    q = Rotation.random(20000, random_state=rng).as_quat()
    err = A.wrap_pi(A.quat_to_euler_fast(q) - _scipy_rpy(q))
    assert np.abs(err).max() < 1e-12
    # near and at pitch = +-90 deg (scipy: the third angle, roll, is set to 0 in the lock)
    for pitch in (np.pi / 2, np.pi / 2 - 1e-9, -np.pi / 2 + 1e-12, np.pi / 2 - 1e-5):
        q = Rotation.from_euler("ZYX", [[0.3, pitch, 0.1]]).as_quat()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # scipy warns of the gimbal lock
            ref = _scipy_rpy(q)
        np.testing.assert_allclose(A.quat_to_euler_fast(q), ref, atol=1e-12)
        np.testing.assert_allclose(A.quat_to_euler_fast(q)[0, 1], pitch, atol=1e-12)


def test_wrap_pi_numbers_arrays_and_the_compiled_one_agree():
    a = np.linspace(-20, 20, 4001)
    w = A.wrap_pi(a)
    assert np.all((w >= -np.pi) & (w < np.pi))
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose([A.wrap_angle(x) for x in a[::40]], w[::40], atol=1e-12)
    assert A.wrap_pi(3 * np.pi / 2) == -np.pi / 2
