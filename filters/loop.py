"""The fusion loop of the kinematic (GPS + baro, no IMU) filters, written once.

:class:`KinematicFilter` runs the loop: the first GPS fix (and a baro sample that sets the
baro bias) initializes the state, then every later GPS fix and baro sample is an event in
time order; at each event time the filter predicts, every measurement of that time is gated
(chi-square on its NIS at ``gate_prob``), an accepted one is fused, a GPS lock-out by the
gate resets the filter to a fix (``gps_reset_s``, :mod:`uavfusion.filters.lockout`),
and the estimate is buffered.  The shared model (state order, F and Q, H and R, the first
fix, the output) is :mod:`uavfusion.filters.kinematic`.

A filter subclasses it and supplies the textbook steps on its estimate ``x`` (10,) and
covariance ``P`` (10, 10) (filterpy's names):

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
"""

import numpy as np

from uavfusion.filters.base import chi2_gate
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
from uavfusion.filters.lockout import GpsReset
from uavfusion.frames import UavfusionError

GPS, BARO = 0, 1  #: event kinds, the columns of the NIS / rejected buffers


class KinematicFilter:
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
        models = measurement_models(am, cfg)
        vel_t = tangent_velocity(streams)
        gates = (chi2_gate(cfg.gate_prob, 6), chi2_gate(cfg.gate_prob, 1))
        ev, times = events(streams, cfg.sensors, t0, baro0)
        n = len(times)
        X, P = np.empty((n, 10)), np.empty((n, 10, 10))
        nis, rej = np.full((n, 2), np.nan), np.zeros((n, 2), bool)
        resets, lockout = np.zeros(n, bool), GpsReset(cfg.gps_reset_s)
        t_prev, j = t0, 0
        Fs = np.tile(np.eye(10), (n, 1, 1)) if self.record_smoother else None
        Qs = np.zeros((n, 10, 10)) if self.record_smoother else None
        for k, t in enumerate(times):
            dt = t - t_prev
            t_prev = t
            if dt > 0:
                F, Q = self.transition(dt)
                self.predict(F, Q)
                if Fs is not None:
                    Fs[k], Qs[k] = F, Q
            while j < len(ev) and ev[j][0] == t:
                _, which, i = ev[j]
                j += 1
                z, H, R = measurement(streams, which, i, vel_t, self.position(), models)
                d2 = self.nis(z, H, R)
                nis[k, which] = d2
                if d2 > gates[which]:
                    rej[k, which] = True
                    if which == GPS and lockout.rejected(t):
                        self.reset(z, R)
                        resets[k] = True
                    continue
                if which == GPS:
                    lockout.accepted()
                self.update(z, H, R)
            self.end_step(k)
            X[k], P[k] = self.estimate()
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
