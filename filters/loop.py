"""The fusion loop, written once for every filter: :func:`run_steps`.

A run is a sequence of steps (the IMU samples of an INS filter, the aiding times of a
kinematic one).  At each step the filter predicts to the step's time, then every measurement
due at that time is taken, sensor by sensor in a fixed order: the filter's model turns it
into ``(z, H, R)``, the chi-square gate on its NIS (at ``gate_prob``) accepts or rejects it,
an accepted one is fused, and a GPS lock-out by the gate resets the filter to a fix
(``gps_reset_s``, :mod:`uavfusion.filters.lockout`); then the step ends (extra updates) and
the estimate is buffered, with a divergence check.  The loop owns the events, the gating
bookkeeping, the lock-out rule and the output buffers; a filter supplies its steps
(:class:`Steps`).

:class:`KinematicFilter` runs the loop for the kinematic (GPS + baro, no IMU) filters: the
first GPS fix (and a baro sample that sets the baro bias) initializes the state, every later
GPS fix and baro sample is a step.  The shared model (state order, F and Q, H and R, the
first fix, the output) is :mod:`uavfusion.filters.kinematic`.  A kinematic filter subclasses
it and supplies the textbook steps on its estimate ``x`` (10,) and covariance ``P`` (10, 10)
(filterpy's names):

* ``predict(F, Q)``: move the estimate over one step of the transition ``F`` with process
  noise ``Q`` (called when the step is longer than zero);
* ``update(z, H, R)``: fuse one accepted measurement ``z`` with model ``H``, noise ``R``.

Those two are all a new filter must write.  The hooks a filter may override, with their
defaults: ``initialize(x, P)`` (sets ``x``, ``P``), ``nis(z, H, R)`` (against ``x``, ``P``),
``reset(z, R)`` (re-initialize from a fix: :func:`~uavfusion.filters.kinematic.reset_to_fix`),
``position()`` (``x[:3]``, for the baro's curvature correction), ``end_step(k)`` (after the
step's measurements), ``estimate()`` (``x``, ``P`` buffered for step ``k``, in the order
``output_order`` maps to the model's) and
``finish(out)`` (extras on the :class:`~uavfusion.filters.base.Output`).

The INS filters (:mod:`uavfusion.filters.ukf`; :mod:`uavfusion.filters.ekf_loop` for the
EKF) run the same loop over the IMU steps of each segment with the models of
:mod:`uavfusion.filters.gpsins`; the EKF's compiled kernel
(:func:`uavfusion.filters.ekf.ekf_run`) is this loop with the EKF's steps inlined, for
speed, and is tested equal to :mod:`uavfusion.filters.ekf_loop`.
"""

import numpy as np

from uavfusion.filters import lockout
from uavfusion.filters.base import aiding_gates
from uavfusion.filters.kinematic import (
    events,
    initial,
    kinematic_output,
    measurement,
    measurement_models,
    reset_to_fix,
    tangent_velocity,
    transition,
)
from uavfusion.frames import UavfusionError

GPS, BARO = 0, 1  #: event kinds, the columns of the NIS / rejected buffers
DIVERGED = 3  #: the status :func:`run_steps` returns when the filter diverged


class Steps:
    """What a filter supplies to :func:`run_steps` (step ``k`` counts from the run's first).

    * ``advance(k)``: predict from step ``k - 1`` to step ``k`` (``k >= 1``);
    * ``begin_step(k)``: before the measurements of step ``k`` (default: nothing);
    * ``measure(j, i, k)``: ``(z, H, R, consider)`` of measurement ``i`` of sensor ``j`` at
      step ``k`` against the current estimate (``consider``: None, or ``(lo, hi)``, states
      the update must not correct);
    * ``gated_update(z, H, R, gate, consider)``: ``(nis, accepted)``: fuse the measurement
      when its NIS is at most ``gate``;
    * ``lockout_reset(z, R, j, i, k)``: re-initialize from the rejected GPS fix ``i``;
    * ``end_step(k)``: after the measurements (default: nothing);
    * ``record(k)``: buffer the estimate of step ``k``; False if it is not finite.
    """

    def begin_step(self, k):
        pass

    def end_step(self, k):
        pass


class Buffers:
    """The loop's per-step outputs: ``nis`` (n, m) NaN where no update, ``rej`` (n, m),
    ``reset`` (n,) and, when ``inn`` is given, the innovations (n, w), sensor ``j`` from
    column ``inn_at[j]``."""

    def __init__(self, nis, rej, reset, inn=None, inn_at=()):
        self.nis, self.rej, self.reset, self.inn, self.inn_at = nis, rej, reset, inn, inn_at


def run_steps(f, times, pending, gates, gps, reset_s, gstate, out, k0=0, tol=0.0):
    """Run the fusion loop (module docstring) of the steps ``f`` (:class:`Steps`) over the
    step times ``times`` (n,) (s).

    ``pending`` lists, for each sensor ``j`` in fusing order, ``(t, index)``: the times
    (sorted) and indices of its measurements; one is taken at the first step at or after
    its time (to ``tol`` s).  ``gates[j]``: sensor ``j``'s chi-square threshold; ``gps``:
    the sensor the lock-out rule watches (-1: none), with ``reset_s`` and the lock-out
    state ``gstate`` (:mod:`uavfusion.filters.lockout`).  Step ``k`` is row ``k0 + k`` of
    ``out`` (:class:`Buffers`).  Returns ``(0, n)``, or ``(DIVERGED, k)`` when step ``k``'s
    estimate is not finite or a factorization failed.
    """
    ptr = [0] * len(pending)
    k = 0
    try:
        for k in range(len(times)):
            t = times[k]
            kk = k0 + k
            if k > 0:
                f.advance(k)
            f.begin_step(k)
            for j, (at, idx) in enumerate(pending):
                while ptr[j] < len(at) and at[ptr[j]] <= t + tol:
                    i = idx[ptr[j]]
                    ptr[j] += 1
                    z, H, R, consider = f.measure(j, i, k)
                    if out.inn is not None:
                        out.inn[kk, out.inn_at[j]:out.inn_at[j] + len(z)] = z
                    d2, ok = f.gated_update(z, H, R, gates[j], consider)
                    out.nis[kk, j] = d2
                    if ok:
                        if j == gps:
                            lockout.accepted(gstate)
                        continue
                    out.rej[kk, j] = True
                    if j == gps and lockout.rejected(gstate, float(t), float(reset_s)):
                        f.lockout_reset(z, R, j, i, k)
                        out.reset[kk] = True
            f.end_step(k)
            if not f.record(k):
                return DIVERGED, k
    except np.linalg.LinAlgError:
        return DIVERGED, k
    return 0, len(times)


class KinematicFilter(Steps):
    """Base of the GPS + baro filters: the fusion loop (see the module docstring)."""

    #: set True before ``run`` to keep each step's F, Q and full x, P for an RTS smoother
    #: (:mod:`uavfusion.filters.smoother`: a linear filter's estimate and covariance)
    record_smoother = False
    smoothable = True  #: the estimate is a linear filter's: the KF's RTS smooths it
    #: a permutation taking the order :meth:`estimate` returns to the model's (None: same)
    output_order = None

    def __init__(self, config, assumed, rng=None):
        self.config, self.assumed = config, assumed
        self.rng = rng if rng is not None else np.random.default_rng(0)

    # --- the steps a filter supplies -------------------------------------------------------
    def predict(self, F, Q):
        raise NotImplementedError

    def update(self, z, H, R):
        raise NotImplementedError

    # --- hooks with defaults ------------------------------------------------------------------
    def initialize(self, x, P):
        self.x, self.P = x.copy(), P.copy()

    def nis(self, z, H, R):
        """Normalized innovation squared of ``z`` against the current estimate."""
        y = z - H @ self.x
        S = H @ self.P @ H.T + R
        return float(y @ np.linalg.solve(S, y))

    def reset(self, z, R):
        """Re-initialize from the GPS fix ``z`` (6,) with noise ``R`` (6, 6)."""
        self.initialize(*reset_to_fix(self.x, self.P, z, R, self.assumed))

    def position(self):
        return self.x[:3]

    def end_step(self, k):
        """Called after the measurements of step ``k`` were gated and fused."""

    def estimate(self):
        return self.x, self.P

    def finish(self, out):
        """Add extras to the run's :class:`~uavfusion.filters.base.Output`."""

    # --- the loop protocol (:class:`Steps`) -------------------------------------------------
    def advance(self, k):
        F, Q = self.transition(self._times[k] - self._times[k - 1])
        self.predict(F, Q)
        if self._Fs is not None:
            self._Fs[k], self._Qs[k] = F, Q

    def measure(self, j, i, k):
        z, H, R = measurement(self._streams, j, i, self._vel_t, self.position(), self._models)
        return z, H, R, None

    def gated_update(self, z, H, R, gate, consider):
        d2 = self.nis(z, H, R)
        if d2 > gate:
            return d2, False
        self.update(z, H, R)
        return d2, True

    def lockout_reset(self, z, R, j, i, k):
        self.reset(z, R)

    def record(self, k):
        self._X[k], self._P[k] = self.estimate()
        return True

    # --- the loop ------------------------------------------------------------------------------
    def transition(self, dt):
        """``(F, Q)`` over ``dt`` (s) of the shared model, computed once per distinct step."""
        key = round(dt, 9)
        if key not in self._trans:
            self._trans[key] = transition(dt, self.config, self.assumed)
        return self._trans[key]

    def run(self, streams):
        """Fuse ``streams`` (:class:`~uavfusion.filters.base.Streams`) into an
        :class:`~uavfusion.filters.base.Output`, one row per event time."""
        cfg, am = self.config, self.assumed
        if streams.gps is None or "gps" not in cfg.sensors:
            raise UavfusionError(f"filter {cfg.filter_id} needs GPS")
        x0, P0, t0, baro0 = initial(streams, am, cfg)
        self._trans = {}
        self.initialize(x0, P0)
        self._streams, self._models = streams, measurement_models(am, cfg)
        self._vel_t = tangent_velocity(streams)
        gates = aiding_gates(cfg.gate_prob, ("gps", "baro"))
        ev, times = events(streams, cfg.sensors, t0, baro0)
        self._times = times
        n = len(times)
        self._X, self._P = X, P = np.empty((n, 10)), np.empty((n, 10, 10))
        buf = Buffers(np.full((n, 2), np.nan), np.zeros((n, 2), bool), np.zeros(n, bool))
        self._Fs = Fs = np.tile(np.eye(10), (n, 1, 1)) if self.record_smoother else None
        self._Qs = Qs = np.zeros((n, 10, 10)) if self.record_smoother else None
        pending = [([e[0] for e in ev if e[1] == w], [e[2] for e in ev if e[1] == w])
                   for w in (GPS, BARO)]
        status, k = run_steps(self, times, pending, gates, GPS, cfg.gps_reset_s,
                              lockout.new_state(), buf)
        if status:
            raise np.linalg.LinAlgError(
                f"filter {cfg.filter_id} diverged at t = {times[k]:.3f} s")
        nis, rej, resets = buf.nis, buf.rej, buf.reset
        if self.output_order is not None:  # the filter's own state order, to the model's
            o = self.output_order
            X, P = X[:, o], P[:, o][:, :, o]
        out = kinematic_output(cfg, streams, np.array(times), X, P, nis, rej, resets)
        if Fs is not None:
            out.extras["smoother"] = {
                "kind": "kf", "X": X, "P": P, "F": Fs, "Q": Qs, "resets": resets,
                "output": lambda Xs, Ps: kinematic_output(
                    cfg, streams, np.array(times), Xs, Ps, np.full_like(nis, np.nan),
                    np.zeros_like(rej), resets)}
        self.finish(out)
        return out
