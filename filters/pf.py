"""Particle filter on GPS + baro with a kinematic (constant-velocity) model.

Particles carry the KF's 10 states (tangent-plane position and velocity, GPS Gauss-Markov
error, baro bias).  Proposal:

* ``"optimal"`` (default): the optimal importance density for linear-Gaussian measurements
  (Doucet, Godsill and Andrieu 2000): each particle is drawn from ``p(x_k | x_k-1, z_k)`` and
  weighted by ``p(z_k | x_k-1) = N(z; H F x, H Q H^T + R)``;
* ``"bootstrap"``: propagate with the process noise, weight by the likelihood.  Degenerate
  here: GPS velocity (0.1 m/s) is far narrower than the particles' spread after 0.2 s
  (measured on racetrack_landing: horizontal RMSE 4.0 m and NEES 1459 against 1.3 m and
  about 6 with the optimal proposal).

When the effective sample size
falls below ``resample_threshold * particles`` they are resampled (systematic by default,
the algorithms of filterpy.monte_carlo on the run's own Generator) and roughened with the
Liu-West shrinkage kernel ``a x + (1 - a) mean + h L eps`` (``L`` the Cholesky factor of the
particles' covariance, ``a = sqrt(1 - h^2)``), which keeps their mean and covariance; a
per-state jitter (Gordon's) would break the position / bias correlations and inflate the
cloud at every resampling.
Every random draw comes from the Generator the run passes in (derived from trajectory,
seed and filter id by the fusion pipeline).

Known limit: the GPS position error is Gauss-Markov (60 s correlation time by default),
but the PF has no states for it (``run`` says why): it takes that error as white, so it
believes that 5 Hz fixes average it down, and its position covariance is far too small when
the error is correlated (measured on the demo's racetrack, 50 Hz IMU, seed 1: horizontal
RMSE 2.1 m against the KF's 1.5 m, position NEES 178 against 3, with 1000 or 2000
particles alike).  Inflating the white variance by the correlation's factor
(1 + rho) / (1 - rho) instead lets the cloud drift along the position (RMSE 3 to 18 m); a
Rao-Blackwellized GPS-error state is the fix, not built yet.  On white GPS errors it is
consistent (the contract battery).

This PF is not driven by the IMU: it has no attitude (the IMU-driven particle filter is not
built yet).  The particle cloud and weights of every step are kept when ``keep_particles``
is set on the filter (the pipeline does when the run is recorded; ~24 kB a step for 2,000
particles).
"""

import dataclasses
from dataclasses import dataclass

import numpy as np

from uavfusion.filters import resample
from uavfusion.filters.base import chi2_gate, register
from uavfusion.filters.kf import KfConfig, initial, kinematic_output, measurement_models, transition
from uavfusion.filters.kinematic import events, measurement, tangent_velocity
from uavfusion.frames import UavfusionError
from uavfusion.frames.config import require


@dataclass(frozen=True, kw_only=True)
class PfConfig(KfConfig):
    type: str = "pf"
    particles: int = 2000
    resample: str = "systematic"
    resample_threshold: float = 0.5  #: resample when N_eff < threshold * particles
    roughening: float = 0.5  #: kernel width h (fraction of the cloud's spread); 0: off
    proposal: str = "optimal"

    def __post_init__(self):
        super().__post_init__()
        require(isinstance(self.particles, int) and self.particles >= 10, "particles",
                "must be a whole number >= 10")
        require(self.resample in resample.METHODS, "resample",
                f"must be one of {', '.join(resample.METHODS)}")
        require(0 < self.resample_threshold <= 1, "resample_threshold", "must be in (0, 1]")
        require(0 <= self.roughening < 1, "roughening", "must be in [0, 1)")
        require(self.proposal in ("optimal", "bootstrap"), "proposal",
                "must be optimal or bootstrap")


@register("pf", PfConfig)
class PF:
    """Bootstrap particle filter (see the module docstring)."""

    def __init__(self, config, assumed, rng=None):
        self.config, self.assumed = config, assumed
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.keep_particles = False  #: set by the pipeline when the run is recorded

    def run(self, streams):
        cfg, rng = self.config, self.rng
        # No Gauss-Markov GPS-error states: only p + e is measured, and particles
        # random-walk along that ridge (measured: a 5 m error estimate against its 1.5 m
        # prior).  The correlated error is taken as white with its whole variance instead.
        am = dataclasses.replace(
            self.assumed, gps_pos_white_h=float(np.hypot(self.assumed.gps_pos_white_h,
                                                         self.assumed.gps_gm_h)),
            gps_pos_white_v=float(np.hypot(self.assumed.gps_pos_white_v,
                                           self.assumed.gps_gm_v)), gps_gm_h=0.0, gps_gm_v=0.0)
        if streams.gps is None or "gps" not in cfg.sensors:
            raise UavfusionError(f"filter {cfg.filter_id} needs GPS")
        N = cfg.particles
        x0, P0, t0 = initial(streams, am, cfg)
        X = rng.multivariate_normal(x0, P0, size=N, method="cholesky")
        w = np.full(N, 1.0 / N)
        models = measurement_models(am, cfg)
        vel_t = tangent_velocity(streams)
        gates = (chi2_gate(cfg.gate_prob, 6), chi2_gate(cfg.gate_prob, 1))
        resampler = resample.METHODS[cfg.resample]
        ev = [e for e in events(streams, cfg.sensors) if e[0] >= t0]
        times = sorted({e[0] for e in ev})
        n = len(times)
        Xm, Pm = np.empty((n, 10)), np.empty((n, 10, 10))
        nis, rej = np.full((n, 2), np.nan), np.zeros((n, 2), bool)
        ess = np.empty(n)
        clouds = []
        k, t_prev, j, cache, trans = -1, t0, 0, {}, {}
        logw = np.log(w)
        for t in times:
            k += 1
            dt = t - t_prev
            t_prev = t
            key_t = round(dt, 9)
            if key_t not in trans:
                F_, Q_ = transition(dt, cfg, am) if dt > 0 else (np.eye(10), np.zeros((10, 10)))
                Q_ = Q_ + np.eye(10) * 1e-10  # the dead GPS-error states have no process noise
                trans[key_t] = (F_, Q_, np.linalg.cholesky(Q_))
            F, Q, LQ = trans[key_t]
            Xp = X @ F.T  # noise-free prediction of every particle
            # gate each measurement of this time against the predicted particle cloud
            Hs, zs, Rs = [], [], []
            if j < len(ev) and ev[j][0] == t:  # the predicted cloud, once per time step
                mean = w @ Xp
                D = Xp - mean
                Pp = (D * w[:, None]).T @ D + Q
            while j < len(ev) and ev[j][0] == t:
                _, which, i = ev[j]
                j += 1
                z, H, R = measurement(streams, which, i, vel_t, mean[:3], models)
                y = z - H @ mean
                d2 = float(y @ np.linalg.solve(H @ Pp @ H.T + R, y))
                nis[k, which] = d2
                if d2 > gates[which]:
                    rej[k, which] = True
                    continue
                Hs.append(H), zs.append(z), Rs.append(R)
            if Hs:
                H = np.vstack(Hs)
                z = np.concatenate(zs)
                R = np.zeros((len(z), len(z)))
                o = 0
                for Ri in Rs:
                    R[o:o + len(Ri), o:o + len(Ri)] = Ri
                    o += len(Ri)
                if cfg.proposal == "optimal":
                    key = (round(dt, 9), len(z))
                    if key not in cache:
                        Qi = np.linalg.inv(Q)
                        Ri_ = np.linalg.inv(R)
                        Sig = np.linalg.inv(Qi + H.T @ Ri_ @ H)
                        S = H @ Q @ H.T + R
                        cache[key] = (Sig, Sig @ Qi, Sig @ H.T @ Ri_,
                                      np.linalg.cholesky(0.5 * (Sig + Sig.T)),
                                      np.linalg.inv(S))
                    Sig, A, B, L, Si = cache[key]
                    r = z[None, :] - Xp @ H.T
                    logw = logw - 0.5 * np.einsum("ni,ij,nj->n", r, Si, r)
                    X = Xp @ A.T + (B @ z)[None, :] + rng.standard_normal((N, 10)) @ L.T
                else:
                    X = Xp + rng.standard_normal((N, 10)) @ LQ.T
                    r = z[None, :] - X @ H.T
                    logw = logw - 0.5 * np.einsum("ni,ij,nj->n", r, np.linalg.inv(R), r)
            else:
                X = Xp + rng.standard_normal((N, 10)) @ LQ.T
            logw -= logw.max()
            w = np.exp(logw)
            w /= w.sum()
            with np.errstate(divide="ignore"):
                logw = np.log(w)
            ess[k] = 1.0 / np.sum(w * w)
            if ess[k] < cfg.resample_threshold * N:
                X = X[resampler(w, rng)]
                w = np.full(N, 1.0 / N)
                logw = np.log(w)
                if cfg.roughening:
                    # Liu-West shrinkage kernel: x <- a x + (1 - a) mean + h L eps with
                    # a = sqrt(1 - h^2) keeps the cloud's mean and covariance while giving
                    # duplicates room.  Plain roughening inflates the cloud every resample
                    # (measured on the linear benchmark: NEES 198 with K = 0.2, collapse;
                    # drift to 14 m RMSE with K = 1).
                    h = cfg.roughening
                    m = X.mean(axis=0)
                    D = X - m
                    C = D.T @ D / N
                    L = np.linalg.cholesky(C + np.eye(10) * 1e-12 * np.trace(C))
                    a = np.sqrt(1.0 - h * h)
                    X = a * X + (1.0 - a) * m + h * rng.standard_normal((N, 10)) @ L.T
            mean = w @ X
            D = X - mean
            Xm[k], Pm[k] = mean, (D * w[:, None]).T @ D
            if self.keep_particles:
                clouds.append((X[:, :3].astype(np.float32), w.astype(np.float32)))
        out = kinematic_output(cfg, streams, np.array(times), Xm, Pm, nis, rej)
        out.extras["ess"] = ess
        if self.keep_particles:
            out.extras["particles"] = clouds
        return out
