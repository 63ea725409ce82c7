"""Errors against the truth and their NEES (pipeline.estimation_errors) against numpy and scipy."""

import numpy as np
from scipy.spatial.transform import Rotation

from uavfusion.pipeline.estimation_errors import error_columns, nees, rotation_error, truth_at


def test_nees_equals_a_numpy_solve_and_takes_the_pseudo_inverse_when_singular():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(500, 9, 9))
    P = A @ np.transpose(A, (0, 2, 1)) + 0.1 * np.eye(9)
    e = rng.normal(size=(500, 9))
    for idx in ([0, 1, 2], list(range(9)), [3, 4, 5, 6]):
        B = P[:, idx][:, :, idx]
        ref = np.einsum("ni,ni->n", e[:, idx], np.linalg.solve(B, e[:, idx][..., None])[..., 0])
        np.testing.assert_allclose(nees(e, P, idx), ref, rtol=1e-9)
    # a collapsed (rank-1) block: the pseudo-inverse, as numpy's pinv gives it
    P[0, :3, :3] = np.outer([1.0, 2.0, 0.0], [1.0, 2.0, 0.0])
    ref = e[0, :3] @ np.linalg.pinv(P[0, :3, :3]) @ e[0, :3]
    assert ref > 0 and np.isclose(nees(e, P, [0, 1, 2])[0], ref, rtol=1e-9)
    # not finite: NaN, the other rows untouched
    e[1, 2] = np.nan
    out = nees(e, P, [0, 1, 2])
    assert np.isnan(out[1]) and np.all(np.isfinite(out[2:]))


def test_rotation_error_is_the_rotation_vector_of_est_times_true_inverse():
    rng = np.random.default_rng(1)
    r_t = Rotation.random(1000, random_state=rng)
    small = Rotation.from_rotvec(rng.normal(scale=0.05, size=(1000, 3)))
    r_e = small * r_t
    np.testing.assert_allclose(rotation_error(r_e.as_quat(), r_t.as_quat()),
                               small.as_rotvec(), atol=1e-12)
    # sign of the quaternions does not matter, nor a zero error
    np.testing.assert_allclose(rotation_error(-r_e.as_quat(), r_t.as_quat()),
                               small.as_rotvec(), atol=1e-12)
    np.testing.assert_allclose(rotation_error(r_t.as_quat(), r_t.as_quat()), 0.0, atol=1e-15)


def _reference(t, yaw):
    q = Rotation.from_euler("ZYX", np.column_stack([yaw, 0 * t, 0 * t])).as_quat()
    cols = {"t": t, "roll": 0 * t, "pitch": 0 * t, "yaw": yaw, "pos_n": t, "pos_e": 0 * t,
            "pos_d": 0 * t, "vel_n": 1 + 0 * t, "vel_e": 0 * t, "vel_d": 0 * t}
    cols.update({c: q[:, i] for i, c in enumerate(("q_x", "q_y", "q_z", "q_w"))})
    return cols


def test_interpolated_reference_yaw_goes_the_short_way_across_180_deg():
    t = np.arange(0.0, 10.0, 1.0)
    yaw = np.radians(170.0 + 2.0 * t)  # 170 .. 188 deg, stored wrapped
    ref = _reference(t, (yaw + np.pi) % (2 * np.pi) - np.pi)
    tr, j = truth_at(ref, np.array([4.5, 5.5]))
    assert j is None  # interpolated
    np.testing.assert_allclose(np.degrees(tr["yaw"]) % 360, [179.0, 181.0], atol=1e-9)
    np.testing.assert_allclose(tr["pos_n"], [4.5, 5.5])


def test_error_columns_wrap_angles_and_blank_steps_far_from_a_reference():
    t = np.array([0.0, 1.0, 1.2, 3.0])
    ref_t = np.array([0.0, 1.0, 3.0])
    err = np.ones((4, 9))
    rpy = np.full((4, 3), np.radians(179.0))
    tr = {"roll": np.full(4, np.radians(-179.0)), "pitch": np.zeros(4), "yaw": np.zeros(4)}
    cols = error_columns(t, err, rpy, tr, reference_t=ref_t)
    np.testing.assert_allclose(np.degrees(cols["err_roll"]), -2.0)  # 358 deg the short way
    # 1.2 s is 0.2 s from the reference sample at 1 s: kept; 2 s is 1 s from any: blank
    assert np.isfinite(cols["err_pos_n"]).all()
    cols = error_columns(np.array([2.0]), err[:1], rpy[:1], {k: v[:1] for k, v in tr.items()},
                         reference_t=ref_t)
    assert np.isnan(cols["err_pos_n"][0]) and np.isnan(cols["err_yaw"][0])
    cols = error_columns(np.array([2.0]), err[:1], rpy[:1], {k: v[:1] for k, v in tr.items()})
    assert cols["err_pos_n"][0] == 1.0  # simulated: every step has its truth


def test_nees_blocks_equal_one_block_at_a_time():
    """The four NEES in one pass (a leading block from the first block's factor) equal
    each block's own: random covariances, a row with a NaN attitude error (the first
    block not finite: the position block on its own), a singular row (pseudo-inverse)."""
    from uavfusion.pipeline.estimation_errors import nees_blocks

    rng = np.random.default_rng(3)
    n = 200
    A = rng.normal(size=(n, 9, 9))
    P = A @ np.transpose(A, (0, 2, 1)) + 0.1 * np.eye(9)
    err = rng.normal(size=(n, 9))
    err[5, 7] = np.nan
    P[9] = np.outer(np.arange(1.0, 10.0), np.arange(1.0, 10.0))  # rank one
    blocks = [list(range(9)), [0, 1, 2], [3, 4, 5], [6, 7, 8]]
    got = nees_blocks(err, P, blocks)
    for b, row in zip(blocks, got, strict=True):
        np.testing.assert_array_equal(row, nees(err, P, b))
    assert np.isnan(got[0, 5]) and np.isfinite(got[1, 5]) and np.isnan(got[3, 5])
    assert np.all(np.isfinite(got[:, 9]))
