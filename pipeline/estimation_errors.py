"""A run's errors against the truth (or an imported log's reference) and their NEES.

The fusion computes them once, after the run, and stores them in the estimates table
(:data:`ERROR_COLUMNS`, ``nees*``), so the evaluation scans one file per run and joins
nothing.  Errors are estimate minus truth: position and velocity in NED (m, m/s); attitude
as the small rotation ``theta`` with ``C_est = (I + [theta x]) C_true`` (rad, n frame) for
the NEES, and as wrapped ZYX Euler differences for the RMSE tables.
"""

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from uavfusion.filters.base import AIDING
from uavfusion.filters.ins import cholesky, hamilton, quat_rotvec
from uavfusion.frames.attitude import quat_to_euler_fast, wrap_pi
from uavfusion.frames.jit import njit

QUAT = ("q_x", "q_y", "q_z", "q_w")
#: the errors (estimate - truth) the estimates table carries for the evaluation
ERROR_COLUMNS = ("err_pos_n", "err_pos_e", "err_pos_d", "err_vel_n", "err_vel_e", "err_vel_d",
                 "err_roll", "err_pitch", "err_yaw")
#: the columns every evaluation scans (stored plain-encoded: datasets.store.write_table)
EVALUATED_COLUMNS = ("t", *ERROR_COLUMNS, "pos_n_std", "pos_e_std", "pos_d_std", "pos_ne_cov",
                     "nees", *(f"{s}_nis" for s in AIDING))
#: an imported log's steps farther than this from a reference sample have no error (s)
REFERENCE_TOLERANCE_S = 0.25


def truth_at(truth, t):
    """Truth rows at times ``t`` (n,): the nearest sample where every ``t`` is within
    1 ms of one (simulated flights: the steps are truth samples), else linear interpolation
    with the attitude slerped and the Euler angles taken from the slerped quaternion.

    Returns the columns at ``t`` and the sample indices (None when interpolated).
    """
    tt = truth["t"]
    j = np.clip(np.searchsorted(tt, t), 0, len(tt) - 1)
    j0 = np.clip(j - 1, 0, len(tt) - 1)
    j = np.where(np.abs(tt[j0] - t) < np.abs(tt[j] - t), j0, j)
    if np.all(np.abs(tt[j] - t) < 1e-3):
        return {k: v[j] for k, v in truth.items()}, j
    angles = ("roll", "pitch", "yaw")
    out = {k: np.interp(t, tt, v) for k, v in truth.items() if k not in QUAT + angles}
    r = Slerp(tt, Rotation.from_quat(np.column_stack([truth[c] for c in QUAT])))
    q = r(np.clip(t, tt[0], tt[-1])).as_quat()
    out.update({c: q[:, i] for i, c in enumerate(QUAT)})
    rpy = quat_to_euler_fast(np.ascontiguousarray(q))
    out.update({a: rpy[:, i] for i, a in enumerate(angles) if a in truth})
    return out, None


def rotation_error(q_est, q_true):
    """``theta`` (n, 3) (rad) with ``C_est = exp([theta x]) C_true``: the rotation vector of
    ``q_est (x) q_true^-1`` (the shorter way round)."""
    return _rotation_error(np.ascontiguousarray(q_est, dtype=float),
                           np.ascontiguousarray(q_true, dtype=float))


@njit(cache=True)
def _rotation_error(qe, qt):
    out = np.empty((qe.shape[0], 3))
    for i in range(qe.shape[0]):
        out[i, 0], out[i, 1], out[i, 2] = quat_rotvec(*hamilton(
            qe[i, 0], qe[i, 1], qe[i, 2], qe[i, 3], -qt[i, 0], -qt[i, 1], -qt[i, 2], qt[i, 3]))
    return out


def errors_vs_truth(out, truth):
    """Errors ``[dp, dv, theta]`` (n, 9) of an :class:`~uavfusion.filters.base.Output`
    against the truth columns, and the truth at the steps."""
    tr, _ = truth_at(truth, out.t)
    dp = out.pos_n - np.column_stack([tr["pos_n"], tr["pos_e"], tr["pos_d"]])
    dv = out.vel_n - np.column_stack([tr["vel_n"], tr["vel_e"], tr["vel_d"]])
    if np.all(np.isfinite(out.q_nb)):
        th = rotation_error(out.q_nb, np.column_stack([tr[c] for c in QUAT]))
    else:
        th = np.full_like(dp, np.nan)
    return np.column_stack([dp, dv, th]), tr


def error_columns(t, err, rpy, tr, reference_t=None):
    """:data:`ERROR_COLUMNS`: position and velocity errors (m, m/s, NED) and Euler angle
    errors (rad, wrapped into [-pi, pi)); against an imported log's reference (its sample
    times ``reference_t``) NaN where none is within :data:`REFERENCE_TOLERANCE_S`."""
    e = np.column_stack([err[:, :6], rpy - np.column_stack([tr["roll"], tr["pitch"],
                                                            tr["yaw"]])])
    e[:, 6:] = wrap_pi(e[:, 6:])
    if reference_t is not None:
        tt = reference_t
        j = np.clip(np.searchsorted(tt, t), 1, len(tt) - 1)
        gap = np.minimum(np.abs(tt[j] - t), np.abs(t - tt[j - 1]))
        e[gap > REFERENCE_TOLERANCE_S] = np.nan
    return dict(zip(ERROR_COLUMNS, e.T, strict=True))


def nees(err, P, idx):
    """NEES ``e_i^T B^-1 e_i`` of the error components ``idx`` with the matching block ``B``
    of each row's covariance ``P`` (n, 9, 9); NaN where either is not finite.  A singular
    block (a collapsed covariance) takes its pseudo-inverse."""
    return nees_blocks(err, P, [idx])[0]


def nees_blocks(err, P, blocks):
    """:func:`nees` of each of ``blocks`` (lists of error components), in one pass over the
    rows (each row's covariance read once): ``(len(blocks), n)``."""
    m = max(len(b) for b in blocks)
    idx = np.full((len(blocks), m), -1, dtype=np.int64)
    for i, b in enumerate(blocks):
        idx[i, :len(b)] = b
    return _nees(np.ascontiguousarray(err), np.ascontiguousarray(P), idx,
                 np.array([len(b) for b in blocks], dtype=np.int64))


@njit(cache=True)
def _nees(err, P, idx_all, sizes):
    n, nb, mm = err.shape[0], sizes.shape[0], idx_all.shape[1]
    out = np.full((nb, n), np.nan)
    B_all = np.empty((nb, mm, mm))
    L_all = np.empty((nb, mm, mm))  # only their lower triangles are written and read
    y = np.empty(mm)
    v = np.empty(mm)
    # a block whose components lead the first block's: its NEES is the first block's sum
    # over them (the Cholesky factor of a leading block is the factor's leading block;
    # the same operations in the same order), where the first block was finite and PD
    lead = np.zeros(nb, np.bool_)
    for blk in range(1, nb):
        lead[blk] = sizes[blk] <= sizes[0]
        for a in range(sizes[blk]):
            if idx_all[blk, a] != idx_all[0, a]:
                lead[blk] = False
    partial = np.empty(mm)  # the first block's sum after each component
    for r in range(n):
        e = err[r]
        first_ok = False
        for blk in range(nb):
            m = sizes[blk]
            if lead[blk] and first_ok:
                out[blk, r] = partial[m - 1]
                continue
            idx = idx_all[blk]
            B, L = B_all[blk, :m, :m], L_all[blk, :m, :m]
            finite = True
            for a in range(m):
                if not np.isfinite(e[idx[a]]):
                    finite = False
                for b in range(m):
                    B[a, b] = P[r, idx[a], idx[b]]
                    if not np.isfinite(B[a, b]):
                        finite = False
            if not finite:
                continue
            if cholesky(B, L):  # B = L L^T, then |L^-1 e|^2
                q = 0.0
                for a in range(m):
                    s = e[idx[a]]
                    for k in range(a):
                        s -= L[a, k] * y[k]
                    y[a] = s / L[a, a]
                    q += y[a] * y[a]
                    if blk == 0:
                        partial[a] = q
                out[blk, r] = q
                if blk == 0:
                    first_ok = True
            else:
                for a in range(m):
                    v[a] = e[idx[a]]
                out[blk, r] = v[:m] @ (np.linalg.pinv(B.copy()) @ v[:m])
    return out
