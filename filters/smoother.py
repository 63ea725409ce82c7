"""Rauch-Tung-Striebel smoothing of a finished filter run (KF, EKF, UKF).

A filter run with ``record_smoother = True`` keeps in ``Output.extras["smoother"]`` what a
backward pass needs; :func:`smooth` turns that run into a new :class:`Output`: the
fixed-interval smoothed estimate at every step of the filter, with its covariance, scored
by the evaluation like any filter (the fusion pipeline stores it as ``<filter id>-rts``).

- KF (linear, 10 states): the textbook RTS recursion on the stored ``x_k|k``, ``P_k|k``
  and each step's ``F``, ``Q``: ``C = P_k|k F^T P_k+1|k^-1``,
  ``x_k|N = x_k|k + C (x_k+1|N - F x_k|k)``, ``P_k|N = P_k|k + C (P_k+1|N - P_k+1|k) C^T``.
- EKF and UKF (error state, 38): the same smoother in Bierman's modified Bryson-Frazier
  form, which needs no inverse of the 38 x 38 predicted covariance and no process noise:
  from ``lambda = 0, Lambda = 0`` at a segment's end, each accepted update (``H, K, S^-1,
  y`` recorded by the filter) is undone backwards,
  ``lambda <- (I - K H)^T lambda - H^T S^-1 y``,
  ``Lambda <- (I - K H)^T Lambda (I - K H) + H^T S^-1 H``, and each step's error transition
  ``Phi = I + F dt`` (F the EKF's error dynamics at the filter's estimate,
  :func:`uavfusion.filters.ekf.fill_F`) carries them one step back,
  ``lambda <- Phi^T lambda``, ``Lambda <- Phi^T Lambda Phi``.  The smoothed error of the
  filter's estimate at a step is ``-P_k|k lambda`` and its covariance
  ``P_k|k - P_k|k Lambda P_k|k`` (only the rows :data:`~uavfusion.filters.ekf.SROWS` of
  P are kept), folded into the nominal as the filters fold an update.  For the UKF the
  transition is this EKF linearization at the UKF's estimate (not an unscented RTS); its
  updates are exact as recorded (the GPS/INS models are linear in the error, so the
  unscented update is the linear one).

Equal to RTS for an optimal gain (tested against :func:`rts` on a linear model).  The
magnetometer's Schmidt (consider) update is undone with its actual gain, an approximation;
a GPS reset, a segment start and a divergence end the backward pass (no smoothing across
them).  Nothing new is estimated: the smoother's NIS columns are left out (they would
repeat the filter's).
"""

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation

from uavfusion.filters import ekf as K
from uavfusion.filters.ins import radii_h
from uavfusion.frames import UavfusionError
from uavfusion.frames import earth as E
from uavfusion.frames.jit import njit

SUFFIX = "-rts"  #: the smoothed run's filter id is the filter's with this suffix
SMOOTHABLE = ("kf", "ekf", "ukf")  #: filter types with a smoother


def rts(X, P, F, Q, breaks=None):
    """Textbook RTS smoother.

    Parameters
    ----------
    X : (n, d) filtered means ``x_k|k``.  P : (n, d, d) their covariances.
    F, Q : (n, d, d) the transition into step k and its process noise (row 0 unused).
    breaks : (n,) bool or None: steps whose estimate does not follow from the step before
        (a reset): the smoother does not carry information across into step k - 1.

    Returns
    -------
    Xs (n, d), Ps (n, d, d): ``x_k|N``, ``P_k|N``.
    """
    n = len(X)
    Xs, Ps = X.copy(), P.copy()
    for k in range(n - 2, -1, -1):
        if breaks is not None and breaks[k + 1]:
            continue
        Pp = F[k + 1] @ P[k] @ F[k + 1].T + Q[k + 1]
        C = np.linalg.solve(Pp, F[k + 1] @ P[k]).T  # P F^T Pp^-1 (Pp symmetric)
        Xs[k] = X[k] + C @ (Xs[k + 1] - F[k + 1] @ X[k])
        Ps[k] = P[k] + C @ (Ps[k + 1] - Pp) @ C.T
        Ps[k] = 0.5 * (Ps[k] + Ps[k].T)
    return Xs, Ps


@njit(cache=True)
def _undo_update(lam, Lam, H, Kg, Si, y, m, G, W):
    """One update undone backwards (modified Bryson-Frazier), in place: ``lambda <-
    (I - K H)^T lambda - H^T S^-1 y``, ``Lambda <- (I - K H)^T Lambda (I - K H) +
    H^T S^-1 H``, with ``G = Lambda K`` and ``W = K^T G + S^-1``."""
    n = lam.shape[0]
    a = np.zeros(6)
    for r in range(m):
        s = 0.0
        for j in range(n):
            s += Kg[j, r] * lam[j]
        for c in range(m):
            s += Si[r, c] * y[c]
        a[r] = s
    for r in range(m):
        for j in range(n):
            h = H[r, j]
            if h != 0.0:
                lam[j] -= h * a[r]
    for i in range(n):
        for r in range(m):
            s = 0.0
            for j in range(n):
                s += Lam[i, j] * Kg[j, r]
            G[i, r] = s
    for r in range(m):
        for c in range(m):
            s = Si[r, c]
            for j in range(n):
                s += Kg[j, r] * G[j, c]
            W[r, c] = s
    # Lambda - H^T G^T - G H + H^T W H
    for r in range(m):
        for j in range(n):
            h = H[r, j]
            if h != 0.0:
                for i in range(n):
                    Lam[j, i] -= h * G[i, r]
                    Lam[i, j] -= h * G[i, r]
    for r in range(m):
        for c in range(m):
            w = W[r, c]
            for i in range(n):
                hi = H[r, i]
                if hi != 0.0:
                    for j in range(n):
                        hj = H[c, j]
                        if hj != 0.0:
                            Lam[i, j] += hi * w * hj


@njit(cache=True)
def _undo_rotation(lam, Lam, turn):
    """Undo, backwards, the turn of P's attitude rows that followed an update by the
    attitude correction ``turn`` (3,) (:func:`uavfusion.filters.ekf.rotate_attitude_cov`,
    ``e <- T e`` on the attitude error, ``T`` = :func:`~uavfusion.filters.ekf.attitude_turn`):
    ``lambda <- T^T lambda``, ``Lambda <- T^T Lambda T``."""
    if turn[0] == 0.0 and turn[1] == 0.0 and turn[2] == 0.0:
        return
    T = K.attitude_turn(turn)
    a = np.empty(3)
    for i in range(3):
        a[i] = T[0, i] * lam[K.IA] + T[1, i] * lam[K.IA + 1] + T[2, i] * lam[K.IA + 2]
    for i in range(3):
        lam[K.IA + i] = a[i]
    K.turn_attitude_rows(Lam, np.ascontiguousarray(T.T))


@njit(cache=True)
def _back_through(lam, Lam, lin, F, B):
    """``lambda <- Phi^T lambda``, ``Lambda <- Phi^T Lambda Phi`` for the step whose
    linearization is ``lin`` (:data:`~uavfusion.filters.ekf.NLIN`,): ``Phi = I + E``, E
    being ``F dt`` in the first ND rows and ``ea - 1`` on the GPS-error diagonal."""
    n = lam.shape[0]
    C = np.empty((3, 3))
    f1, w1, w_ie, w_en, fn = np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    for i in range(3):
        for j in range(3):
            C[i, j] = lin[3 * i + j]
        f1[i], w1[i], w_ie[i], w_en[i] = lin[9 + i], lin[12 + i], lin[15 + i], lin[18 + i]
    for i in range(3):
        fn[i] = C[i, 0] * f1[0] + C[i, 1] * f1[1] + C[i, 2] * f1[2]
    for r in range(K.ND):
        for j in range(n):
            F[r, j] = 0.0
    K.fill_F(F, C, fn, f1, w1, w_ie, w_en)
    dt, eam1 = lin[21], lin[22] - 1.0
    for r in range(K.ND):
        for j in range(n):
            F[r, j] *= dt
    # E^T lambda (from the old lambda)
    d = np.zeros(n)
    for r in range(K.ND):
        lr = lam[r]
        for j in range(n):
            d[j] += F[r, j] * lr
    for g in range(K.IGE, K.IGE + 3):
        d[g] += eam1 * lam[g]
    for j in range(n):
        lam[j] += d[j]
    # B = Lambda E, then Lambda + B + B^T + E^T B
    for i in range(n):
        for j in range(n):
            B[i, j] = 0.0
    for r in range(K.ND):
        for j in range(n):
            e = F[r, j]
            if e != 0.0:
                for i in range(n):
                    B[i, j] += Lam[i, r] * e
    for g in range(K.IGE, K.IGE + 3):
        for i in range(n):
            B[i, g] += Lam[i, g] * eam1
    EtB = np.zeros((n, n))
    for r in range(K.ND):
        for i in range(n):
            e = F[r, i]
            if e != 0.0:
                for j in range(n):
                    EtB[i, j] += e * B[r, j]
    for g in range(K.IGE, K.IGE + 3):
        for j in range(n):
            EtB[g, j] += eam1 * B[g, j]
    for i in range(n):
        for j in range(n):
            Lam[i, j] += B[i, j] + B[j, i] + EtB[i, j]
    for i in range(n):  # symmetric up to rounding
        for j in range(i):
            s = 0.5 * (Lam[i, j] + Lam[j, i])
            Lam[i, j] = s
            Lam[j, i] = s


@njit(cache=True)
def mbf_segment(lin, Pr, rows, u_step, u_m, u_H, u_K, u_Si, u_y, u_turn, n_upd, breaks, dX,
                Ps):
    """The backward pass over one segment's steps 0..n-1 (see the module docstring).

    ``lin`` (n, NLIN): each step's linearization (NaN: no transition into it).
    ``Pr`` (n, R, NS): rows ``rows`` (R,) of ``P_k|k``.  ``u_*``: the accepted updates in
    the order they were made, ``u_step`` their steps.  ``breaks`` (n,) bool: steps across
    which nothing is carried back (a reset).  Fills ``dX`` (n, R), the smoothed error of
    the filter's estimate (estimate minus truth), and ``Ps`` (n, R, R)."""
    n, nr = Pr.shape[0], Pr.shape[1]
    ns = Pr.shape[2]
    lam = np.zeros(ns)
    Lam = np.zeros((ns, ns))
    F = np.zeros((K.ND, ns))
    B = np.empty((ns, ns))
    G = np.empty((ns, 6))
    W = np.empty((6, 6))
    P = np.empty((nr, ns))
    u = n_upd - 1
    for k in range(n - 1, -1, -1):
        for r in range(nr):
            for j in range(ns):
                P[r, j] = Pr[k, r, j]
        # the smoothed error -P lambda and covariance P - P Lambda P^T (BLAS products:
        # the loops' strided column reads cost 4 times more)
        d = P @ lam
        A = P @ Lam
        S = A @ P.T
        for r in range(nr):
            dX[k, r] = -d[r]
            for c in range(nr):
                Ps[k, r, c] = P[r, rows[c]] - 0.5 * (S[r, c] + S[c, r])
        while u >= 0 and u_step[u] == k:
            _undo_rotation(lam, Lam, u_turn[u])
            _undo_update(lam, Lam, u_H[u], u_K[u], u_Si[u], u_y[u], u_m[u], G, W)
            u -= 1
        if breaks[k] or k == 0 or not np.isfinite(lin[k, 21]):
            for i in range(ns):
                lam[i] = 0.0
                for j in range(ns):
                    Lam[i, j] = 0.0
            continue
        _back_through(lam, Lam, lin[k], F, B)


def _ins_output(out, rec):
    """The smoothed :class:`Output` of an EKF/UKF run ``out`` with its smoother records."""
    t = out.t
    n = len(t)
    rows = K.SROWS
    nr = len(rows)
    dX = np.zeros((n, nr))
    Ps = np.full((n, nr, nr), np.nan)
    resets = np.asarray(out.extras.get("gps_reset", np.zeros(n, bool)), bool)
    done = np.zeros(n, bool)
    for _k0, seg_t, srec in rec["segments"]:
        lin, Pr, u_step, u_m, u_H, u_K, cnt, u_Si, u_y, u_turn = srec
        j = np.searchsorted(t, seg_t)
        ok = (j < n) & (np.abs(t[np.minimum(j, n - 1)] - seg_t) <= 1e-9)
        m = len(ok) if ok.all() else int(np.argmin(ok))  # rows up to a divergence
        if m == 0:
            continue
        jj = j[:m]
        nu = int(cnt[0])
        if nu >= len(u_step):
            raise UavfusionError("smoother: more updates than recorded (internal)")
        keep = u_step[:nu] < m
        d = np.zeros((m, nr))
        p = np.zeros((m, nr, nr))
        mbf_segment(lin[:m], Pr[:m], rows, u_step[:nu][keep],
                    u_m[:nu][keep], u_H[:nu][keep], u_K[:nu][keep], u_Si[:nu][keep],
                    u_y[:nu][keep], u_turn[:nu][keep], int(keep.sum()), resets[jj], d, p)
        dX[jj], Ps[jj], done[jj] = d, p, True
    # fold the smoothed errors into the filter's estimate as an update is folded
    pos = out.pos_n.copy()
    dp = dX[:, 0:3]
    if rec["flat"]:
        pos -= dp
    else:
        origin = rec["origin"]
        lat, lon, h = E.ned_to_geodetic(pos, *origin)
        rn, re = radii_h(lat, h)
        lat2 = lat - dp[:, 0] / rn
        lon2 = lon - dp[:, 1] / (re * np.cos(lat))
        pos = E.geodetic_to_ned(lat2, lon2, h + dp[:, 2], *origin)
    vel = out.vel_n - dX[:, 3:6]
    q = (Rotation.from_rotvec(-dX[:, 6:9]) * Rotation.from_quat(out.q_nb)).as_quat()
    q[q[:, 3] < 0] *= -1.0
    P9 = Ps[:, :9, :9].copy()
    P9[~done] = out.P[~done]
    biases = dict(out.biases)
    names = {iP: name for name, (_, iP) in K.OUTPUT_STATES.items()}
    for r, idx in enumerate(rows):
        name = names.get(int(idx))
        if name in biases:
            v, s = biases[name]
            sd = np.sqrt(np.abs(Ps[:, r, r]))
            biases[name] = (v - dX[:, r], np.where(done, sd, s))
    return dataclasses.replace(
        out, pos_n=np.where(done[:, None], pos, out.pos_n), vel_n=vel, q_nb=q, P=P9,
        biases=biases, nis={}, rejected={}, innovations={},
        extras={k: v for k, v in out.extras.items() if k in ("gps_reset", "segment")},
        notes=[*out.notes, "RTS smoothed (fixed interval, all data): not a real-time estimate"])


def _kf_output(out, rec):
    Xs, Ps = rts(rec["X"], rec["P"], rec["F"], rec["Q"])
    s = rec["output"](Xs, Ps)
    return dataclasses.replace(
        s, nis={}, rejected={}, innovations={}, diverged=out.diverged,
        notes=[*out.notes, "RTS smoothed (fixed interval, all data): not a real-time "
               "estimate"])


def smooth(out):
    """The RTS-smoothed :class:`Output` of a filter run made with ``record_smoother`` set."""
    rec = out.extras.get("smoother")
    if rec is None:
        raise UavfusionError("smoothing needs a run with `record_smoother` set (kf, ekf, ukf)")
    if rec["kind"] == "kf":
        return _kf_output(out, rec)
    return _ins_output(out, rec)
