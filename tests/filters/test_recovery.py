"""Every registered filter recovers from a GPS outage taken in a turn and from a lock-out
by its own gate; the IMU-free filters' output frame and first fix.

The flight: 10 s straight, 630 deg of coordinated turn at 35 deg of bank (10-74 s at
40 m/s, 6.9 m/s^2 of centripetal acceleration), 20 s straight; consumer IMU 100 Hz, GPS
5 Hz, baro 10 Hz.  A constant-velocity filter coasting through an outage in that turn ends
hundreds of metres off the track, far outside its own covariance, so every fix after the
outage is rejected by the gate: only a reset to the GPS brings it back.
"""

import dataclasses

import numpy as np
import pytest
import textbook_filter  # noqa: F401  (registers `textbook`: built with only predict/update)

from uavfusion.datasets.store import Store
from uavfusion.filters.base import Streams
from uavfusion.filters.kf import KF, KfConfig
from uavfusion.filters.kinematic import local_level_output, reset_to_fix
from uavfusion.filters.lockout import RESETS, new_state
from uavfusion.filters.lockout import accepted as lock_accepted
from uavfusion.filters.lockout import rejected as lock_rejected
from uavfusion.filters.model import assumed_from_params
from uavfusion.filters.pf import PF, PfConfig
from uavfusion.pipeline.fusion import filter_registry, run_fusion
from uavfusion.pipeline.generate import generate_seeds
from uavfusion.pipeline.truth.flight import simulate
from uavfusion.pipeline.truth.simulate import simulate_to_store
from uavfusion.pipeline.truth.spec import spec_from_toml
from uavfusion.sensors.config import Selection, default_config

TURN = """
name = "recovery_turn"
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
heading_change_deg = 630
bank_deg = 35
[[segment]]
type = "straight"
duration_s = 20
"""
FILTERS = sorted(filter_registry())
#: one GPS fix's horizontal error, 1 sigma (default GPS: 1.5 m Gauss-Markov and 1.5 m white
#: per axis)
SIGMA_H = float(np.hypot(1.5, 1.5) * np.sqrt(2.0))
SEEDS = (0, 1)
#: overconfident: the filter believes its sensors 100 times better than they are
MISTUNED = {"measurement_noise_scale": 0.01, "process_noise_scale": 0.01}
#: PF: fewer particles keep the battery quick (the cloud is re-drawn at each reset anyway)
FAST = {"pf": {"particles": 500}}


@pytest.fixture(scope="module")
def turn(tmp_path_factory):
    store = Store(tmp_path_factory.mktemp("recovery") / "store")
    traj_id, _ = simulate_to_store(spec_from_toml(TURN), store)
    generate_seeds(store, traj_id, list(SEEDS), default_config())
    return store, traj_id


def _final_error_h(res, last_s=2.0):
    c = res.columns
    k = c["t"] >= c["t"][-1] - last_s
    return float(np.sqrt(np.mean(c["err_pos_n"][k] ** 2 + c["err_pos_e"][k] ** 2)))


def _check_reset_timing(res, reset_s=5.0):
    """A reset fires only after fixes were rejected without a break for ``reset_s``."""
    out = res.output
    if "gps_reset" not in out.extras:
        return
    rej, fused = out.rejected["gps"], np.isfinite(out.nis["gps"])
    t_first = None
    for k in np.flatnonzero(fused):
        if out.extras["gps_reset"][k]:
            assert rej[k] and t_first is not None and out.t[k] - t_first > reset_s
            t_first = None
        elif rej[k]:
            t_first = out.t[k] if t_first is None else t_first
        else:
            t_first = None


@pytest.mark.parametrize("outage", [(20.0, 40.0), (12.0, 72.0)], ids=["20s", "60s"])
@pytest.mark.parametrize("kind", FILTERS)
def test_recovers_from_an_outage_in_a_turn(kind, outage, turn):
    store, traj_id = turn
    sel = {"gps": Selection(rate_hz=5.0, outages=(outage,))}
    after_reset = []
    for seed in SEEDS:
        res = run_fusion(store, traj_id, seed, {"type": kind, **FAST.get(kind, {})},
                         selection=sel, write=False)
        err = _final_error_h(res)
        assert err < 3.0 * SIGMA_H, (seed, err, res.metrics)
        # tracking again: the fixes of the last 5 s pass the gate
        c = res.columns
        k = (c["t"] > c["t"][-1] - 5.0) & np.isfinite(c["gps_nis"])
        assert np.mean(c["gps_rejected"][k]) < 0.2, (seed, np.mean(c["gps_rejected"][k]))
        _check_reset_timing(res)
        k = np.flatnonzero(res.output.extras.get("gps_reset", []))
        if "imu" not in filter_registry()[kind][0].fusable:
            # a constant-velocity model cannot follow the turn blind
            assert len(k) >= 1
        if len(k):  # an INS coasts through the outage: it needs no reset
            w = (c["t"] >= c["t"][k[0]]) & (c["t"] < c["t"][k[0]] + 3.0)
            after_reset.append(np.nanmean(c["nees_pos"][w]))
    if after_reset:
        # the reset's covariance is the fix's: neither over- nor far under-confident (dof 3;
        # measured 1.7-5.1 per seed, 4 seeds)
        assert 0.5 < np.mean(after_reset) < 9.0, after_reset


@pytest.mark.parametrize("kind", FILTERS)
def test_recovers_from_a_gate_lock_out(kind, turn):
    store, traj_id = turn
    rejected = resets = 0
    for seed in SEEDS:
        res = run_fusion(store, traj_id, seed, {"type": kind, **MISTUNED, **FAST.get(kind, {})},
                         write=False)
        err = _final_error_h(res)
        assert err < 3.0 * SIGMA_H, (seed, err, res.metrics)
        _check_reset_timing(res)
        rejected += int(np.sum(res.output.rejected["gps"]))
        resets += int(np.sum(res.output.extras["gps_reset"]))
    # the mistuned model did lock the filter out, and the reset is what brought it back
    assert rejected > 0 and resets > 0, (rejected, resets)


@pytest.mark.parametrize("cls,cfg_cls", [(KF, KfConfig), (PF, PfConfig)], ids=["kf", "pf"])
def test_kinematic_filters_never_reset_with_gps_reset_s_zero(cls, cfg_cls, turn):
    store, traj_id = turn
    sel = {"gps": Selection(rate_hz=5.0, outages=((20.0, 40.0),))}
    res = run_fusion(store, traj_id, 0, {"type": cls.type_name, "gps_reset_s": 0.0,
                                         **FAST.get(cls.type_name, {})},
                     selection=sel, write=False)
    assert not np.any(res.output.extras["gps_reset"])
    assert _final_error_h(res) > 100.0  # locked out for good, as before the reset existed
    on = run_fusion(store, traj_id, 0, {"type": cls.type_name, **FAST.get(cls.type_name, {})},
                    selection=sel, write=False)
    assert 1 <= np.sum(on.output.extras["gps_reset"]) <= 3


def test_gps_reset_clock_starts_at_the_first_rejection():
    r = new_state()
    assert not lock_rejected(r, 100.0, 5.0)  # the first fix after an outage is only gated
    assert not lock_rejected(r, 104.0, 5.0)
    assert lock_rejected(r, 105.2, 5.0) and r[RESETS] == 1
    assert not lock_rejected(r, 105.4, 5.0)  # the clock starts again
    lock_accepted(r)
    assert not lock_rejected(r, 200.0, 5.0)
    assert not lock_rejected(new_state(), 0.0, 0.0)
    never = new_state()
    lock_rejected(never, 0.0, 0.0)
    assert not lock_rejected(never, 1e6, 0.0)
    # one fix rejected before an outage and the first after it: no run of rejections yet
    # (the gap is longer than reset_s), only gated
    gap = new_state()
    assert not lock_rejected(gap, 100.0, 5.0)
    assert not lock_rejected(gap, 200.0, 5.0)
    assert not lock_rejected(gap, 204.0, 5.0) and lock_rejected(gap, 205.2, 5.0)


def test_reset_covariance_is_a_fresh_start_from_the_fix():
    # dp = w - de: the position carries the fix's white noise and the GPS-error state's
    # error, so P_pp = R_p + sigma_gm^2 and P_pe = -sigma_gm^2; velocity R_v; the baro bias
    # keeps its estimate and variance, uncorrelated with the reset states
    am = dataclasses.replace(_exact_assumed(), gps_gm_h=1.5, gps_gm_v=2.5)
    rng = np.random.default_rng(3)
    A = rng.standard_normal((10, 10))
    x, P = rng.standard_normal(10), A @ A.T
    z = rng.standard_normal(6)
    Rg = np.diag([2.25, 2.25, 9.0, 0.01, 0.01, 0.01])
    xr, Pr = reset_to_fix(x, P, z, Rg, am)
    np.testing.assert_array_equal(xr[:6], z)
    np.testing.assert_array_equal(xr[6:9], 0.0)
    assert xr[9] == x[9] and Pr[9, 9] == P[9, 9]
    gm2 = np.array([1.5, 1.5, 2.5]) ** 2
    np.testing.assert_allclose(Pr[:3, :3], np.diag(gm2) + Rg[:3, :3])
    np.testing.assert_allclose(Pr[:3, 6:9], -np.diag(gm2))
    np.testing.assert_allclose(Pr[6:9, 6:9], np.diag(gm2))
    np.testing.assert_allclose(Pr[3:6, 3:6], Rg[3:6, 3:6])
    np.testing.assert_array_equal(Pr[3:6, [0, 1, 2, 6, 7, 8, 9]], 0.0)
    np.testing.assert_array_equal(Pr[9, :9], 0.0)
    np.testing.assert_array_equal(Pr, Pr.T)
    assert np.all(np.linalg.eigvalsh(Pr) > 0)


# -- the IMU-free filters' output frame and first fix ---------------------------------------

FAR = """
name = "far_from_origin"
rate_hz = 50
earth = "wgs84"
[start]
lat_deg = 40.4
lon_deg = -3.6
alt_m = 500.0
speed_mps = 80.0
heading_deg = 45.0
[[segment]]
type = "straight"
duration_s = 120
"""


def _exact_gps_streams(truth, spec, rate_hz=5.0, flat=False):
    """Streams with GPS fixes equal to the truth (tangent-plane position, local-level
    velocity) at ``rate_hz``, no baro."""
    step = int(round(1.0 / (rate_hz * float(np.median(np.diff(truth["t"]))))))
    j = np.arange(0, len(truth["t"]), step)
    gps = {"t": truth["t"][j],
           "pos": np.column_stack([truth[c][j] for c in ("pos_n", "pos_e", "pos_d")]),
           "llh": np.column_stack([np.radians(truth["lat"][j]), np.radians(truth["lon"][j]),
                                   truth["alt"][j]]),
           "vel": np.column_stack([truth[c][j] for c in ("vel_n", "vel_e", "vel_d")])}
    s = spec.start
    origin = (np.radians(s.lat_deg), np.radians(s.lon_deg), float(s.alt_m))
    return Streams(imu=None, aiding=dict(gps=gps), origin=origin, flat=flat), j


def _exact_assumed():
    return dataclasses.replace(assumed_from_params(None, None, None, None, 0.01),
                               gps_pos_white_h=0.01, gps_pos_white_v=0.01, gps_gm_h=0.0,
                               gps_gm_v=0.0, gps_vel_sigma=1e-3)


@pytest.fixture(scope="module")
def far():
    spec = spec_from_toml(FAR)
    return spec, simulate(spec)[0]


@pytest.mark.parametrize("cls,cfg_cls", [(KF, KfConfig), (PF, PfConfig)], ids=["kf", "pf"])
def test_velocity_is_local_level_ned_far_from_the_origin(cls, cfg_cls, far):
    # 9.6 km from the origin the local level is tilted 1.5 mrad from the tangent plane: a
    # tangent-plane velocity scored as NED is 0.12 m/s off at 80 m/s, the whole error
    # against exact GPS
    spec, truth = far
    streams, j = _exact_gps_streams(truth, spec)
    cfg = cfg_cls(sensors=("gps",), accel_psd=1e-3, **({"particles": 200} if cls is PF else {}))
    out = cls(cfg, _exact_assumed(), np.random.default_rng(1)).run(streams)
    v_true = streams.gps["vel"]
    assert len(out.t) == len(j) and np.allclose(out.t, streams.gps["t"])
    far_k = out.t > 100.0
    err = np.linalg.norm((out.vel_n - v_true)[far_k], axis=1)
    assert np.max(err) < 0.01, np.max(err)
    # the velocity NEES with the rotated covariance is that of an exact-GPS filter
    e = (out.vel_n - v_true)[far_k]
    Pv = out.P[far_k, 3:6, 3:6]
    nees_v = np.einsum("ni,nij,nj->n", e, np.linalg.inv(Pv), e)
    assert np.mean(nees_v) < 10.0, np.mean(nees_v)


def test_local_level_output_rotates_velocity_and_its_covariance(far):
    spec, truth = far
    streams, j = _exact_gps_streams(truth, spec)
    k = j[-1:]
    pos_t = np.column_stack([truth[c][k] for c in ("pos_n", "pos_e", "pos_d")])
    v_n = np.column_stack([truth[c][k] for c in ("vel_n", "vel_e", "vel_d")])
    from uavfusion.filters.kinematic import C_n_t

    C = C_n_t(streams, pos_t)[0]
    v_t = C.T @ v_n[0]
    assert np.linalg.norm(v_t - v_n[0]) > 0.1  # far enough to matter
    X = np.zeros((1, 10))
    X[0, 0:3], X[0, 3:6] = pos_t[0], v_t
    # a covariance elongated along the velocity, correlated with the north position
    u = v_t / np.linalg.norm(v_t)
    P = np.eye(10)[None] * 1e-4
    P[0, 3:6, 3:6] += np.outer(u, u)
    P[0, 0, 3:6] = P[0, 3:6, 0] = 0.5 * u
    vel, P6 = local_level_output(streams, X, P)
    np.testing.assert_allclose(vel[0], v_n[0], atol=1e-6)
    un = v_n[0] / np.linalg.norm(v_n[0])
    np.testing.assert_allclose(P6[0, 3:6, 3:6], np.outer(un, un) + np.eye(3) * 1e-4, atol=1e-9)
    np.testing.assert_allclose(P6[0, 0, 3:6], 0.5 * un, atol=1e-9)
    np.testing.assert_allclose(P6[0, :3, :3], P[0, :3, :3])
    flat = dataclasses.replace(streams, flat=True)
    vel_f, P6_f = local_level_output(flat, X, P)
    np.testing.assert_array_equal(vel_f, X[:, 3:6])
    np.testing.assert_array_equal(P6_f, P[:, :6, :6])


@pytest.mark.parametrize("cls,cfg_cls", [(KF, KfConfig), (PF, PfConfig)], ids=["kf", "pf"])
def test_first_fix_initializes_and_is_not_fused_again(cls, cfg_cls, far):
    spec, truth = far
    streams, _ = _exact_gps_streams(truth, spec)
    am = dataclasses.replace(_exact_assumed(), gps_pos_white_h=1.5, gps_pos_white_v=3.0,
                             gps_gm_h=1.0, gps_gm_v=2.0)
    cfg = cfg_cls(sensors=("gps",), **({"particles": 200} if cls is PF else {}))
    out = cls(cfg, am, np.random.default_rng(1)).run(streams)
    assert out.t[0] == streams.gps["t"][0]
    assert np.isnan(out.nis["gps"][0])  # no update at the initializing fix
    assert np.sum(np.isfinite(out.nis["gps"])) == len(streams.gps["t"]) - 1
    # the first step's position covariance is the fresh start's, sigma_gm^2 + sigma_w^2
    np.testing.assert_allclose(np.diagonal(out.P[0, :3, :3]),
                               [1.0 + 1.5**2, 1.0 + 1.5**2, 4.0 + 9.0], rtol=1e-6)
