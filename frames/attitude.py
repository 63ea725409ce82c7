"""Batched attitude conversions in closed form, for the hot paths, and the angle wrap.

The conventions are :class:`scipy.spatial.transform.Rotation`'s, which the rest of the
code uses directly (``tests/frames/test_attitude.py`` holds these forms equal to it): Euler
angles are ZYX (yaw, pitch, roll), as ``(n, 3)`` arrays ordered ``[roll, pitch, yaw]``;
quaternions are Hamilton, scalar-last ``[x, y, z, w]`` ``(n, 4)``; DCMs are ``C_nb``
``(n, 3, 3)``.  The compiled scalar pieces of the filters are in
:mod:`uavfusion.filters.ins`.
"""

import numpy as np

from uavfusion.frames.jit import njit


def wrap_pi(angle):
    """Wrap angles (rad) into [-pi, pi): a number, an array, a sequence or a polars
    expression (of the same kind, a sequence as an array)."""
    a = np.asarray(angle) if isinstance(angle, list | tuple) else angle
    return (a + np.pi) % (2.0 * np.pi) - np.pi


# -- closed-form batched versions for hot paths ---------------------------------------------
# scipy 1.17's Rotation.from_euler and Rotation.__mul__ take ~1.2 us and ~0.6 us a rotation
# (1.5 s and 0.7 s for the 1.3 M half-step samples of a 1000 Hz, 10-minute flight); these
# closed forms take ~30 ns.  tests/frames/test_attitude.py checks them against Rotation.


def quat_from_euler_zyx(roll, pitch, yaw):
    """``q_nb`` ``(n, 4)`` ``[x, y, z, w]`` of ``Rz(yaw) Ry(pitch) Rx(roll)`` (closed form)."""
    cr, sr = np.cos(0.5 * np.asarray(roll)), np.sin(0.5 * np.asarray(roll))
    cp, sp = np.cos(0.5 * np.asarray(pitch)), np.sin(0.5 * np.asarray(pitch))
    cy, sy = np.cos(0.5 * np.asarray(yaw)), np.sin(0.5 * np.asarray(yaw))
    return np.stack([
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    ], axis=-1)


def rotate(C, v):
    """``C @ v`` for stacks ``(n, 3, 3)`` and ``(n, 3)``."""
    return np.einsum("nij,nj->ni", C, v)


def dcm_to_quat_fast(C):
    """Unit quaternions ``[x, y, z, w]`` ``(n, 4)`` of rotation matrices ``(n, 3, 3)``,
    Shepperd's method (the largest of w, x, y, z is computed from the diagonal)."""
    C = np.asarray(C, float)
    tr = C[:, 0, 0] + C[:, 1, 1] + C[:, 2, 2]
    d = np.stack([C[:, 0, 0], C[:, 1, 1], C[:, 2, 2], tr], axis=1)
    k = np.argmax(d, axis=1)
    q = np.empty((len(C), 4))
    for i in range(4):
        m = k == i
        if not m.any():
            continue
        c = C[m]
        if i == 3:
            s = np.sqrt(1.0 + tr[m]) * 2.0
            q[m] = np.stack([(c[:, 2, 1] - c[:, 1, 2]) / s, (c[:, 0, 2] - c[:, 2, 0]) / s,
                             (c[:, 1, 0] - c[:, 0, 1]) / s, 0.25 * s], 1)
        else:
            j, l_ = (i + 1) % 3, (i + 2) % 3
            s = np.sqrt(1.0 + c[:, i, i] - c[:, j, j] - c[:, l_, l_]) * 2.0
            v = np.empty((len(c), 4))
            v[:, i] = 0.25 * s
            v[:, j] = (c[:, j, i] + c[:, i, j]) / s
            v[:, l_] = (c[:, l_, i] + c[:, i, l_]) / s
            v[:, 3] = (c[:, l_, j] - c[:, j, l_]) / s
            q[m] = v
    return q / np.linalg.norm(q, axis=1, keepdims=True)


@njit(cache=True)
def wrap_angle(a):
    """One angle (rad) into [-pi, pi), compiled (:func:`wrap_pi` for arrays)."""
    return (a + np.pi) % (2.0 * np.pi) - np.pi


@njit(cache=True)
def quat_to_euler_fast(q):
    """ZYX Euler angles ``[roll, pitch, yaw]`` (n, 3) (rad) of unit quaternions ``[x, y, z, w]``
    (n, 4) in closed form: Bernardes and Viollet's (2022) method, as in scipy's ``as_euler``
    (at the gimbal lock the roll is set to 0, as scipy does), without scipy's per-rotation
    cost (numba)."""
    n = q.shape[0]
    out = np.empty((n, 3))
    for i in range(n):
        x, y, z, w = q[i, 0], q[i, 1], q[i, 2], q[i, 3]
        # intrinsic ZYX = extrinsic xyz: a, b, c, d of the paper for axes (0, 1, 2)
        a, b, c, d = w - y, x + z, y + w, z - x
        theta2 = 2.0 * np.arctan2(np.hypot(c, d), np.hypot(a, b))
        plus, minus = np.arctan2(b, a), np.arctan2(d, c)
        if theta2 <= 1e-7:  # gimbal lock (scipy's test): the whole turn in yaw
            roll, yaw = 0.0, 2.0 * plus
        elif np.pi - theta2 <= 1e-7:
            roll, yaw = 0.0, 2.0 * minus
        else:
            roll, yaw = plus - minus, plus + minus
        pitch = theta2 - 0.5 * np.pi
        out[i, 0], out[i, 1], out[i, 2] = wrap_angle(roll), pitch, wrap_angle(yaw)
    return out
