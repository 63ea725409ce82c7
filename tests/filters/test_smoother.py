"""RTS smoothing (filters.smoother): the modified Bryson-Frazier pass equals the textbook RTS
on a linear model with the EKF's error dynamics; through a 30 s GPS outage in a turn the
smoothed position is far better than the filter's, its NEES stays consistent over seeds,
and without an outage smoothing makes nothing worse.

The flight: 10 s straight, a 150 deg coordinated turn at 20 deg of bank (~30 s at 40 m/s),
10 s straight; default sensors (consumer IMU 100 Hz, GPS 5 Hz, baro 10 Hz); the outage is
12-42 s, the whole turn.
"""

import numpy as np
import pytest
from scipy.stats import chi2

from uavfusion.datasets.store import Store
from uavfusion.filters import ekf as K
from uavfusion.filters.smoother import mbf_segment, rts
from uavfusion.pipeline.fusion import run_fusion
from uavfusion.pipeline.generate import generate_seeds
from uavfusion.pipeline.truth.simulate import simulate_to_store
from uavfusion.pipeline.truth.spec import spec_from_toml
from uavfusion.sensors.config import Selection, default_config

TURN = """
name = "smooth_turn"
rate_hz = 100
earth = "flat"
[start]
lat_deg = 40.4
lon_deg = -3.6
alt_m = 500.0
speed_mps = 40.0
heading_deg = 0.0
[[segment]]
type = "straight"
duration_s = 10
[[segment]]
type = "turn"
heading_change_deg = 150
bank_deg = 20
[[segment]]
type = "straight"
duration_s = 10
"""
OUTAGE = (12.0, 42.0)
SEEDS = (0, 1, 2)


def _dense_phi(lin):
    F = np.zeros((K.ND, K.NS))
    C = lin[:9].reshape(3, 3)
    f1, w1, w_ie, w_en = lin[9:12], lin[12:15], lin[15:18], lin[18:21]
    K.fill_F(F, C, C @ f1, f1, w1, w_ie, w_en)
    Phi = np.eye(K.NS)
    Phi[:K.ND] += F * lin[21]
    for g in range(K.IGE, K.IGE + 3):
        Phi[g, g] = lin[22]
    return Phi


def test_mbf_equals_rts_on_a_linear_model():
    """A linear KF with the EKF's Phi (random attitudes, forces, rates), sparse H of 6
    and 1 rows and the EKF's turn of the attitude rows after each update: the MBF pass on
    its records gives the RTS smoothed mean and covariance."""
    rng = np.random.default_rng(7)
    n, ns = 60, K.NS
    lin = np.full((n, K.NLIN), np.nan)
    for k in range(1, n):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        Cq = np.empty((3, 3))
        K.quat_to_dcm(q, Cq)
        lin[k, :9] = Cq.ravel()
        lin[k, 9:21] = rng.normal(size=12) * [3, 3, 10, .3, .3, .3, 1e-4, 1e-4, 1e-4,
                                              1e-5, 1e-5, 1e-5]
        lin[k, 21], lin[k, 22] = 0.01, np.exp(-0.01 / 60)
    A = rng.normal(size=(ns, ns))
    P = A @ A.T / ns + np.eye(ns) * 0.1
    Q = np.diag(rng.uniform(1e-6, 1e-3, ns))
    x = np.zeros(ns)
    X, Ps, Fs, Qs = np.zeros((n, ns)), np.zeros((n, ns, ns)), np.zeros((n, ns, ns)), \
        np.zeros((n, ns, ns))
    ups = []
    Gk = np.tile(np.eye(ns), (n, 1, 1))  # each step's turns of the attitude rows, composed
    for k in range(n):
        if k:
            Phi = _dense_phi(lin[k])
            x, P = Phi @ x, Phi @ P @ Phi.T + Q
            Fs[k], Qs[k] = Phi, Q
        for m in ((6,) if k % 5 == 0 else ()) + ((1,) if k % 2 == 0 else ()):
            H = np.zeros((m, ns))
            H[np.arange(m), rng.choice(ns, m, replace=False)] = 1.0
            H[:, rng.choice(ns, 2, replace=False)] += rng.normal(size=(m, 2))
            R = np.eye(m) * 0.5
            y = rng.normal(size=m) - H @ x  # innovation of some measurement
            S = H @ P @ H.T + R
            Kg = P @ H.T @ np.linalg.inv(S)
            x = x + Kg @ y
            IKH = np.eye(ns) - Kg @ H
            P = IKH @ P @ IKH.T + Kg @ R @ Kg.T
            # the attitude rows turn with the correction, as the filters' P does
            # (ekf.rotate_attitude_cov): a linear map of the error after the update
            G = np.eye(ns)
            turn = (Kg @ y)[K.IA:K.IA + 3]
            G[K.IA:K.IA + 3, K.IA:K.IA + 3] = K.attitude_turn(turn)
            x, P = G @ x, G @ P @ G.T
            Gk[k] = G @ Gk[k]
            ups.append((k, m, H, Kg, np.linalg.inv(S), y, turn))
        X[k], Ps[k] = x, P
    # the reference RTS in each step's coordinates before its turns: the transition into
    # step k is then Phi_k Gk_(k-1), and its smoothed estimates are turned back
    Gi = np.linalg.inv(Gk)
    Ft = Fs.copy()
    Ft[1:] = Fs[1:] @ Gk[:-1]
    Xt, Pt = rts(np.einsum("kij,kj->ki", Gi, X), Gi @ Ps @ np.transpose(Gi, (0, 2, 1)), Ft, Qs)
    Xs = np.einsum("kij,kj->ki", Gk, Xt)
    Pss = Gk @ Pt @ np.transpose(Gk, (0, 2, 1))
    rows = K.SROWS
    nu = len(ups)
    u_step = np.array([u[0] for u in ups])
    u_m = np.array([u[1] for u in ups])
    u_H, u_K = np.zeros((nu, 6, ns)), np.zeros((nu, ns, 6))
    u_Si, u_y, u_turn = np.zeros((nu, 6, 6)), np.zeros((nu, 6)), np.zeros((nu, 3))
    for i, (_, m, H, Kg, Si, y, turn) in enumerate(ups):
        u_H[i, :m], u_K[i, :, :m], u_Si[i, :m, :m], u_y[i, :m] = H, Kg, Si, y
        u_turn[i] = turn
    dX, Pm = np.zeros((n, len(rows))), np.zeros((n, len(rows), len(rows)))
    mbf_segment(lin, Ps[:, rows, :], rows, u_step, u_m, u_H, u_K, u_Si, u_y, u_turn, nu,
                np.zeros(n, bool), dX, Pm)
    # MBF: the smoothed correction of the filtered estimate (for the EKF: its error)
    np.testing.assert_allclose(X[:, rows] + dX, Xs[:, rows], atol=1e-8, rtol=1e-6)
    np.testing.assert_allclose(Pm, Pss[:, rows][:, :, rows], atol=1e-8, rtol=1e-6)
    assert np.max(np.abs(Xs - X)) > 0.1  # the smoother did change the estimates


@pytest.fixture(scope="module")
def turn(tmp_path_factory):
    store = Store(tmp_path_factory.mktemp("smooth") / "store")
    traj_id, _ = simulate_to_store(spec_from_toml(TURN), store)
    generate_seeds(store, traj_id, list(SEEDS), default_config())
    return store, traj_id


def _rms3(c, mask):
    e = np.column_stack([c["err_pos_n"], c["err_pos_e"], c["err_pos_d"]])[mask]
    return float(np.sqrt(np.nanmean(np.sum(e**2, axis=1))))


def _grid(c, rate=10.0):
    """Rows on the 10 Hz scoring grid (the KF's steps are its aiding epochs)."""
    tk = np.round(c["t"] * rate)
    keep = np.abs(c["t"] * rate - tk) < 1e-3 * rate
    return tk[keep].astype(int), keep


def _band_fraction(runs, dof):
    """Fraction of grid epochs whose N-run average NEES is inside the 95 % chi-square band
    ``chi2(N dof) / N`` (Bar-Shalom 5.4), over the epochs all runs have."""
    common = set.intersection(*(set(tk) for tk, _ in runs))
    avg = np.mean([[dict(zip(tk, v, strict=True))[e] for e in sorted(common)]
                   for tk, v in runs], axis=0)
    n = len(runs)
    lo, hi = chi2.ppf(0.025, n * dof) / n, chi2.ppf(0.975, n * dof) / n
    return float(np.mean((avg >= lo) & (avg <= hi))), float(np.mean(avg))


@pytest.mark.parametrize("kind", ["ekf", "ukf", "kf"])
def test_smoothing_through_a_30s_outage(kind, turn):
    store, traj_id = turn
    sel = {"gps": Selection(rate_hz=5.0, outages=(OUTAGE,))}
    seeds = SEEDS if kind != "ukf" else SEEDS[:2]
    runs = {"filter": [], "smoothed": []}
    for seed in seeds:
        res = run_fusion(store, traj_id, seed, {"type": kind}, selection=sel, write=False,
                         smooth=True)
        f, s = res.columns, res.smoothed.columns
        assert res.smoothed.filter_id == res.filter_id + "-rts"
        m = (f["t"] >= OUTAGE[0]) & (f["t"] <= OUTAGE[1])
        e_f, e_s = _rms3(f, m), _rms3(s, m)
        print(kind, seed, "outage RMSE 3D filter", round(e_f, 3), "smoothed", round(e_s, 3))
        assert e_s <= 0.5 * e_f, (seed, e_f, e_s)
        for name, c in (("filter", f), ("smoothed", s)):
            tk, keep = _grid(c)
            runs[name].append((tk, c["nees"][keep]))
    dof = 9 if kind != "kf" else 6
    frac_f, mean_f = _band_fraction(runs["filter"], dof)
    frac_s, mean_s = _band_fraction(runs["smoothed"], dof)
    print(kind, "NEES in band: filter", round(frac_f, 3), round(mean_f, 2), "smoothed",
          round(frac_s, 3), round(mean_s, 2))
    if kind != "kf":  # a constant-velocity KF cannot follow a turn blind (see below)
        assert frac_s >= 0.9, (frac_s, mean_s)
        assert 0.5 * dof < mean_s < 1.5 * dof


@pytest.mark.parametrize("kind", ["ekf", "kf"])
def test_smoothing_without_an_outage_makes_nothing_worse(kind, turn):
    """Over the seeds, no RMSE of the smoothed runs is above the filter's.  Per run it can
    be: the position error is mostly the GPS's Gauss-Markov error (tau 60 s, longer than
    the flight), one slow draw a run; over 6 seeds the EKF's horizontal RMSE went from
    1.48 to 1.40 m while 2 of the 6 runs were worse (1.00 -> 1.43 m, 1.61 -> 1.80 m)."""
    store, traj_id = turn
    keys = ("rmse_pos_h", "rmse_pos_d", "rmse_vel_3d")
    if kind != "kf":
        keys += ("rmse_roll_deg", "rmse_pitch_deg", "rmse_yaw_deg")
    f, s = [], []
    for seed in SEEDS:
        res = run_fusion(store, traj_id, seed, {"type": kind}, write=False, smooth=True)
        f.append([res.metrics[k] for k in keys])
        s.append([res.smoothed.metrics[k] for k in keys])
    f, s = np.mean(f, axis=0), np.mean(s, axis=0)
    print(kind, dict(zip(keys, zip(np.round(f, 3), np.round(s, 3), strict=True),
                         strict=True)))
    for k, a, b in zip(keys, f, s, strict=True):
        assert b <= a, (k, a, b)
