"""Rao-Blackwellized particle filter on GPS + baro with a kinematic (constant-velocity) model.

The state is the KF's 10: tangent-plane position and velocity, the GPS Gauss-Markov
position error and the baro bias.  Particles sample the velocity (3); the other 7 states
are linear given a particle's velocity path, so each particle carries them as a Kalman
filter (the marginalized particle filter of Schon, Gustafsson and Nordlund 2005).  The
models are shared, so one covariance serves every particle and only the means differ: a
particle is 10 numbers, a column of ``Z`` (10, N), and the step runs in numba along the
particles.  The position is not sampled: GPS (position + error) and baro (bias - down)
cannot tell a vertical offset of the position from their errors, so a sampled offset would
stay fixed along each particle's path and be lost a little at every resampling
(docs/DESIGN.md, Filters, has the measurements behind these choices).

Proposal:

* ``"optimal"`` (default): each particle's joint (velocity, linear states) prediction is
  Gaussian, so it is weighted by ``p(z_k | its past) = N(z; H m, H S H^T + R)`` and its
  velocity drawn from the joint posterior given ``z_k`` (Doucet, Godsill and Andrieu 2000),
  the linear states conditioned on the draw;
* ``"bootstrap"``: the velocity drawn from the prediction, weighted by
  ``p(z_k | velocity, past)`` with the linear states marginalized, then their Kalman update
  (degenerate when the GPS velocity is much narrower than the drawn velocities' spread).

When the effective sample size falls below ``resample_threshold * particles`` they are
resampled (systematic by default, the algorithms of filterpy.monte_carlo on the run's own
Generator), roughened with the Liu-West shrinkage kernel and mapped to the weighted cloud's
mean and covariance (:func:`_resample`).  With ``roughening = 0`` there is no kernel and the
velocity drawn anew at every step parts the duplicates.  Every random draw comes from the
Generator the run passes in (derived from trajectory, seed and filter id by the fusion
pipeline).

The first GPS fix initializes the cloud and is not fused again.  A PF locked out by its
gate resets to a fix as the KF does (``gps_reset_s``, :mod:`uavfusion.filters.kinematic`)
and re-draws its cloud around the reset state.  The output's velocity is local-level NED
at the estimated position, as the KF's.

This PF is not driven by the IMU: it has no attitude.  The particle cloud (each particle's
position mean) and weights of every step are kept when ``keep_particles`` is set on the
filter (the pipeline does when the run is recorded), as float32: 16 bytes a particle a step.
"""

from dataclasses import dataclass

import numpy as np

from uavfusion.filters import resample
from uavfusion.filters.base import register
from uavfusion.filters.kf import KfConfig
from uavfusion.filters.kinematic import reset_to_fix, transition
from uavfusion.filters.loop import KinematicFilter
from uavfusion.frames.config import require
from uavfusion.frames.jit import njit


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


#: the filter's state order: the sampled velocity (3), then the linear states each particle
#: carries as a Kalman filter: position (3), GPS Gauss-Markov error (3), baro bias (1)
ORDER = np.array([3, 4, 5, 0, 1, 2, 6, 7, 8, 9])
BACK = np.argsort(ORDER)  #: back to the KF's order (position, velocity, GPS error, baro)
NS = 3


def _split(S):
    """Split a covariance (10, 10) over (sampled, linear) states for drawing: the Cholesky
    factor of the sampled block (NS, NS), the gain ``G`` (NS, 7) with
    ``E[l | x] = mean_l + (x - mean_x) G`` and the linear states' conditional covariance
    (7, 7)."""
    Sss, Ssl = S[:NS, :NS], S[:NS, NS:]
    G = np.linalg.solve(Sss, Ssl)
    Pl = S[NS:, NS:] - Ssl.T @ G
    return np.linalg.cholesky(Sss), G, 0.5 * (Pl + Pl.T)


NONE, OPTIMAL, BOOTSTRAP = 0, 1, 2  #: what :func:`_propagate` does with a measurement


@njit(cache=True)
def _propagate(Z, F, eps, L, G, H, z, Si, K, logw, mode):
    """One step of every particle, in place: the particles are the columns of ``Z``
    (10, N), so every loop below runs over the particles and vectorizes, and the sparse
    F and H cost only their non-zero entries.

    Predict ``F z``; with ``mode`` OPTIMAL first weigh by the innovation
    ``r = z - H F z`` (``logw -= r^T Si r / 2``) and move to the posterior mean
    ``+ K r`` (K (10, m)); draw the sampled states ``+ L eps`` (eps (NS, N)) and condition
    the linear states' means on the draw (``+ G^T L eps``); with BOOTSTRAP weigh the drawn
    particle and update its linear states only (K (7, m)).  NONE: predict and draw.
    """
    n, N = Z.shape
    m = z.shape[0]
    Y = _times(F, Z)
    R = np.empty((m, N))
    if mode == OPTIMAL:
        _weigh(Y, H, z, Si, R, logw)
        _add_times(Y, 0, K, R)
    D = _times(L, eps)
    for a in range(NS):
        for p in range(N):
            Z[a, p] = Y[a, p] + D[a, p]
    for a in range(n - NS):
        for p in range(N):
            Z[NS + a, p] = Y[NS + a, p]
    _add_times(Z, NS, G.T.copy(), D)
    if mode == BOOTSTRAP:
        _weigh(Z, H, z, Si, R, logw)
        _add_times(Z, NS, K, R)


@njit(cache=True)
def _times(A, X):
    """``A X`` for a small, maybe sparse ``A`` (r, c) and a wide ``X`` (c, N)."""
    out = np.zeros((A.shape[0], X.shape[1]))
    _add_times(out, 0, A, X)
    return out


@njit(cache=True)
def _add_times(Y, row, A, X):
    """``Y[row:row + r] += A X`` for ``A`` (r, c), ``X`` (c, N)."""
    r, c = A.shape
    N = X.shape[1]
    for a in range(r):
        for b in range(c):
            f = A[a, b]
            if f != 0.0:
                for p in range(N):
                    Y[row + a, p] += f * X[b, p]


@njit(cache=True)
def _weigh(Y, H, z, Si, R, logw):
    """Innovations ``R = z - H Y`` (m, N) of every particle and ``logw -= r^T Si r / 2``."""
    m, n = H.shape
    N = Y.shape[1]
    for a in range(m):
        for p in range(N):
            R[a, p] = z[a]
        for b in range(n):
            f = H[a, b]
            if f != 0.0:
                for p in range(N):
                    R[a, p] -= f * Y[b, p]
    for a in range(m):
        for b in range(m):
            f = 0.5 * Si[a, b]
            for p in range(N):
                logw[p] -= f * R[a, p] * R[b, p]


def _moments(Z, w):
    """Weighted mean (10,) and covariance (10, 10) of the particles (columns of ``Z``,
    weights summing to 1)."""
    mean = Z @ w
    D = Z - mean[:, None]
    return mean, (D * w) @ D.T


def _sqrt(C, inverse=False):
    """Symmetric square root of a covariance (or its pseudo-inverse), eigenvalues below
    1e-12 of the largest taken as zero."""
    s, U = np.linalg.eigh(0.5 * (C + C.T))
    keep = s > 1e-12 * max(s.max(), 0.0)
    r = np.zeros_like(s)
    r[keep] = 1.0 / np.sqrt(s[keep]) if inverse else np.sqrt(s[keep])
    return (U * r) @ U.T


def _resample(Z, w, resampler, h, rng):
    """Resample the particles (the columns of ``Z`` (10, N)) by their weights ``w``,
    roughen them and match the weighted cloud's mean and covariance.

    The roughening is the Liu-West shrinkage kernel on the rows jointly,
    ``Z <- a Z + (1 - a) mean + h L eps`` with ``a = sqrt(1 - h^2)``: it gives duplicates
    room and keeps the velocity / linear-state correlations (plain roughening inflates the
    cloud at every resampling).  The kernel keeps the moments only in expectation, so a
    last affine map sets the cloud's sample mean and covariance to the weighted cloud's
    (unbiased) ones.
    """
    N = len(w)
    m, C = _moments(Z, w)
    unbias = 1.0 - w @ w  # unbiased: the mean is estimated too
    if unbias > 1e-12:  # (all the weight on one particle: C = 0, nothing to unbias)
        C /= unbias
    Z = Z[:, resampler(w, rng)]
    root = _sqrt(C)
    if h:
        a = np.sqrt(1.0 - h * h)
        Z = a * Z + ((1.0 - a) * m)[:, None] + h * (root @ rng.standard_normal(Z.shape))
    mz, Cz = _moments(Z, np.full(N, 1.0 / N))
    # symmetric square roots: the map is the identity when the moments already agree;
    # directions without spread (l-means that are exact functions of x) stay without
    return np.ascontiguousarray(m[:, None] + (root @ _sqrt(Cz, inverse=True))
                                @ (Z - mz[:, None]))


def _draw(x, P, N, rng):
    """A new cloud of ``N`` equally weighted particles for the state ``x`` (10,) and
    covariance ``P`` (10, 10) (the KF's order): the velocity drawn from its marginal, each
    particle's linear-state means conditioned on its draw.  Returns ``Z`` (10, N), the
    linear states' shared covariance (7, 7), the log-weights and weights (N,)."""
    Z = np.tile(x[ORDER][:, None], (1, N))
    L, G, Pl = _split(P[np.ix_(ORDER, ORDER)])
    logw = np.full(N, -np.log(N))
    none1, none2 = np.zeros(0), np.zeros((0, 10))
    _propagate(Z, np.eye(10), rng.standard_normal((NS, N)), L, G, none2, none1, none2,
               none2, logw, NONE)
    return Z, Pl, logw, np.full(N, 1.0 / N)


@register("pf", PfConfig)
class PF(KinematicFilter):
    """Rao-Blackwellized particle filter (see the module docstring) on the shared loop
    (:class:`~uavfusion.filters.loop.KinematicFilter`).

    The particles are columns of ``Z`` (10, N) in the PF's order (``ORDER``), ``Pl`` (7, 7)
    the linear states' covariance, the same for every particle (the models are linear and
    shared: only the means depend on its path).  A step's measurements are gated against
    the predicted mixture and fused jointly in :meth:`end_step`; a reset draws a new cloud
    at the fix after the step's prediction, fusing none of the step's measurements.
    """

    smoothable = False  #: a particle cloud, not a linear filter's estimate

    def __init__(self, config, assumed, rng=None):
        super().__init__(config, assumed, rng)
        self.keep_particles = False  #: set by the pipeline when the run is recorded

    def initialize(self, x, P):
        N = self.config.particles
        self.Z, self.Pl, self.logw, self.w = _draw(x, P, N, self.rng)
        self.mean_z, self.C_z = _moments(self.Z, self.w)
        self.resampler = resample.METHODS[self.config.resample]
        self.ess, self.clouds = [], []
        self._H = {}  # each model's H in the PF's order, once
        self._begin(self._identity)

    _identity = (np.eye(10), np.eye(10) * 1e-10)  #: the first step: nothing moves

    def transition(self, dt):
        """The shared model's F, Q in the PF's order; Q + 1e-10 I keeps the sampled block
        positive definite."""
        key = round(dt, 9)
        if key not in self._trans:
            F, Q = transition(dt, self.config, self.assumed)
            Q = Q + np.eye(10) * 1e-10
            self._trans[key] = (F[np.ix_(ORDER, ORDER)], Q[np.ix_(ORDER, ORDER)])
        return self._trans[key]

    def _begin(self, FQ):
        """Start a step: each particle's joint (x, l) prediction has its own mean F z and
        one shared covariance Sig (:meth:`_sig`); the mixture's moments follow from the
        cloud's."""
        self.F, self.Q = FQ
        self.moved = FQ is not self._identity
        self.Sig = self.pred = None
        self.Hs, self.zs, self.Rs, self.fix = [], [], [], None

    def _sig(self):
        if self.Sig is None:
            Fl = self.F[:, NS:]
            self.Sig = Fl @ self.Pl @ Fl.T + self.Q
        return self.Sig

    def _order(self, H):
        Hp = self._H.get(id(H))
        if Hp is None or Hp[0] is not H:
            Hp = self._H[id(H)] = (H, H[:, ORDER])
        return Hp[1]

    def predict(self, F, Q):
        self._begin((F, Q))

    def _predicted(self):
        if self.pred is None:
            mean = self.F @ self.mean_z
            self.pred = mean, self.F @ self.C_z @ self.F.T + self._sig()
        return self.pred

    def position(self):
        return self._predicted()[0][NS:NS + 3]

    def nis(self, z, H, R):
        mean, Pp = self._predicted()
        H = self._order(H)
        y = z - H @ mean
        return float(y @ np.linalg.solve(H @ Pp @ H.T + R, y))

    def update(self, z, H, R):
        if self.fix is not None:
            return  # the cloud is re-drawn at this step's fix: nothing is fused into it
        self.Hs.append(self._order(H)), self.zs.append(z), self.Rs.append(R)

    def reset(self, z, R):
        # locked out by the gate: the cloud moves without this step's measurements and is
        # re-drawn at the fix (a baro sample of the same time is not fused into the
        # discarded cloud; the KF fuses it after its reset)
        self.fix = (z, R)
        self.Hs, self.zs, self.Rs = [], [], []

    def end_step(self, k):
        cfg, rng, N = self.config, self.rng, self.config.particles
        Z, F, Hs = self.Z, self.F, self.Hs
        if not self.moved and not Hs and self.fix is None:  # the first step, nothing to fuse
            self._keep()
            self._begin(self._identity)
            return
        Sig = self._sig()
        eps = rng.standard_normal((NS, N))
        none1, none2 = np.zeros(0), np.zeros((0, 10))
        if not Hs:
            L, G, Pl = _split(Sig)
            _propagate(Z, F, eps, L, G, none2, none1, none2, none2, self.logw, NONE)
        else:
            H = np.vstack(Hs)
            z = np.concatenate(self.zs)
            R = np.zeros((len(z), len(z)))
            o = 0
            for Ri in self.Rs:
                R[o:o + len(Ri), o:o + len(Ri)] = Ri
                o += len(Ri)
            if cfg.proposal == "optimal":
                # weight by p(z | the particle's past), draw from its joint posterior
                S = H @ Sig @ H.T + R
                Si = np.linalg.inv(S)
                K = Sig @ H.T @ Si
                Sp = Sig - K @ S @ K.T
                L, G, Pl = _split(0.5 * (Sp + Sp.T))
                _propagate(Z, F, eps, L, G, H, z, Si, K, self.logw, OPTIMAL)
            else:
                # draw from the prediction, weight by p(z | x, the past) with the
                # linear states marginalized, then their Kalman update
                L, G, Pl = _split(Sig)
                Hl = H[:, NS:]
                S = Hl @ Pl @ Hl.T + R
                Si = np.linalg.inv(S)
                K = Pl @ Hl.T @ Si
                Pl = Pl - K @ S @ K.T
                Pl = 0.5 * (Pl + Pl.T)
                _propagate(Z, F, eps, L, G, H, z, Si, K, self.logw, BOOTSTRAP)
        self.Pl = Pl
        logw = self.logw
        logw -= logw.max()
        w = np.exp(logw)
        total = w.sum()
        w /= total
        logw -= np.log(total)
        self.w = w
        ess = 1.0 / np.sum(w * w)
        if self.fix is not None:
            # re-initialize from the fix (filters.kinematic.reset_to_fix) and draw a new
            # cloud around it, as at the start; the baro bias keeps its moments
            mean_z, C_z = _moments(Z, w)
            C_z[NS:, NS:] += Pl
            x_r, P_r = reset_to_fix(mean_z[BACK], C_z[np.ix_(BACK, BACK)], *self.fix,
                                    self.assumed)
            self.Z, self.Pl, self.logw, self.w = _draw(x_r, P_r, N, rng)
        elif ess < cfg.resample_threshold * N:
            self.Z = _resample(Z, w, self.resampler, cfg.roughening, rng)
            self.w = np.full(N, 1.0 / N)
            self.logw = np.log(self.w)
        self.mean_z, self.C_z = _moments(self.Z, self.w)
        self._keep(ess)
        self._begin(self._identity)

    def _keep(self, ess=None):
        """Buffer the step's effective sample size and, if asked, its cloud (each
        particle's position, the mean it carries)."""
        self.ess.append(1.0 / np.sum(self.w * self.w) if ess is None else ess)
        if self.keep_particles:
            self.clouds.append((self.Z[NS:NS + 3].T.astype(np.float32),
                                self.w.astype(np.float32)))

    #: the loop buffers the PF's order and maps it to the KF's after the run
    output_order = BACK

    def estimate(self):
        C = self.C_z.copy()
        C[NS:, NS:] += self.Pl
        return self.mean_z, C

    def finish(self, out):
        out.extras["ess"] = np.array(self.ess)
        if self.keep_particles:
            out.extras["particles"] = self.clouds
