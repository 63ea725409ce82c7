"""From a trajectory spec to the kinematic profile and the six body force/moment series.

The spec's segments compile to *phases*.  In a phase, the airspeed ``V``, the flight-path
angle ``gamma``, the path bank ``phi`` and an optional rotation about one body axis ramp
from their start to their end values along a nonic smoothstep (zero rate, acceleration
and two more derivatives at both ends), so every segment joins the next with continuous position,
velocity, attitude, body rate and angular acceleration.

The path ("wind") frame ``w`` has ``C_nw = Rz(psi) Ry(gamma) Rx(phi)`` with body x along the
velocity; the heading obeys the coordinated-turn law ``psi_dot = g tan(phi) / V``.  The body
frame is the path frame turned by the accumulated single-axis rotations: ``C_nb = C_nw C_wb``.

:func:`profile` evaluates the flight on any time grid (vectorized): position, velocity,
acceleration, attitude, body rates and their derivatives, the specific force and, by inverse
dynamics for the vehicle's mass and inertia, the forces ``F_b`` (N) and moments ``M_b`` (N m)
that :mod:`uavfusion.pipeline.truth.flight` integrates forward.

In a steady wind (``[wind]``, :mod:`~uavfusion.pipeline.truth.wind`) the maneuvers are flown
relative to the air while the ground track keeps the commanded course ``chi``: ``V`` is the
airspeed, the body heads ``psi = chi - delta`` with the wind correction angle
``delta = asin(w_perp / (V cos gamma))`` (``w_perp`` the wind component to the right of the
course), and the ground velocity is the air velocity plus the wind.  The heading's rate and
acceleration take ``delta``'s by finite differences, and the bank becomes the coordinated
one for the air heading's rate, ``tan(phi) = V psi_dot / g`` (a ground-track circle flown
in wind needs a bank that varies around the still-air one).
Turbulence and gusts are not flown (an ideal autopilot rejects them): they appear in the
truth's wind and air-relative velocity only.
"""

from dataclasses import dataclass

import numpy as np
from scipy.integrate import simpson
from scipy.optimize import brentq
from scipy.spatial.transform import Rotation

from uavfusion.frames import UavfusionError
from uavfusion.frames import earth as E
from uavfusion.frames.attitude import wrap_pi
from uavfusion.pipeline.truth import kinematics as K
from uavfusion.pipeline.truth import wind as W
from uavfusion.pipeline.truth.waypoints import leg_vectors

_GL_X, _GL_W = np.polynomial.legendre.leggauss(96)
AXES = {"roll": 0, "pitch": 1, "yaw": 2}


@dataclass(frozen=True)
class Phase:
    """One smooth piece of the flight (times in s, speeds m/s, angles rad)."""

    t0: float
    T: float
    V0: float
    V1: float
    gam0: float
    gam1: float
    phi0: float
    phi1: float
    axis: int  # body axis of the extra rotation, -1 for none
    dalpha: float
    q_wb0: tuple  # body offset rotation at the phase start, [x, y, z, w]
    segment: int


def smoothstep(u):
    """Nonic smoothstep (zero derivatives up to the 4th at both ends) and its first two
    derivatives with respect to ``u`` in [0, 1].

    Four vanishing derivatives keep the moments (which follow the angular acceleration)
    twice continuously differentiable across phase boundaries, so the forward RK4
    integration keeps its fourth order there (a quintic ramp does not: docs/DESIGN.md).
    """
    u = np.clip(u, 0.0, 1.0)
    v = 1.0 - u
    s = u**5 * (126.0 + u * (-420.0 + u * (540.0 + u * (-315.0 + 70.0 * u))))
    s1 = 630.0 * u**4 * v**4
    s2 = 2520.0 * u**3 * v**3 * (1.0 - 2.0 * u)
    return s, s1, s2


PEAK = 630.0 / 256.0  # peak of s1: a ramp of size X over T has peak rate 2.46 X / T


def _quad(fn, T):
    """Integral over [0, T] of fn(tau) by 96-point Gauss-Legendre."""
    tau = 0.5 * T * (_GL_X + 1.0)
    return 0.5 * T * np.dot(_GL_W, fn(tau))


class _Compiler:
    """Turns segments into phases, tracking speed, path angle, altitude and time."""

    def __init__(self, spec):
        st = spec.start
        self.g = float(E.gravity(np.radians(st.lat_deg), st.alt_m))
        self.V, self.gam, self.h, self.t = st.speed_mps, 0.0, st.alt_m, 0.0
        self.q_wb = Rotation.identity()
        self.phases = []
        self.spec = spec
        self.psi, self.ne = np.radians(st.heading_deg), np.zeros(2)  # still-air track

    _STATE = ("V", "gam", "h", "t", "q_wb", "psi", "ne")

    def snapshot(self):
        return {k: getattr(self, k) for k in self._STATE}, len(self.phases)

    def restore(self, snap):
        state, n = snap
        for k, v in state.items():
            setattr(self, k, v)
        del self.phases[n:]

    def ground_speed(self, vh, chi, h):
        """Ground speed (m/s) along the course ``chi`` at horizontal airspeed ``vh`` and
        height ``h`` in the steady wind (the crab of the module docstring)."""
        w = self.spec.wind
        if w is None or w.speed_mps == 0:
            return vh
        w_s = W.steady(w, np.atleast_1d(h) - W.ground_alt(self.spec))[0]
        w_perp = -w_s[:, 0] * np.sin(chi) + w_s[:, 1] * np.cos(chi)
        w_along = w_s[:, 0] * np.cos(chi) + w_s[:, 1] * np.sin(chi)
        return np.sqrt(np.maximum(vh**2 - w_perp**2, 0.0)) + w_along

    def advance(self, p, m=801):
        """Course and horizontal position after phase ``p`` (in the steady wind, on a fine
        grid), from the height at its start."""
        tau = np.linspace(0.0, p.T, m)
        row = np.array([[0.0, p.T, p.V0, p.V1, p.gam0, p.gam1, p.phi0, p.phi1, p.dalpha]])
        r = K.ramps(tau, np.zeros(m, np.int64), row, self.g)
        psi = K.cumulative_simpson(r[:, 11].copy(), tau[1], self.psi)
        h = K.cumulative_simpson(r[:, 0] * np.sin(r[:, 2]), tau[1], self.h)
        vg = self.ground_speed(r[:, 0] * np.cos(r[:, 2]), psi, h)
        self.ne = self.ne + np.array([simpson(vg * np.cos(psi), x=tau),
                                      simpson(vg * np.sin(psi), x=tau)])
        self.psi = float(psi[-1])

    def add(self, T, *, V1=None, gam1=None, phi0=0.0, phi1=0.0, axis=-1, dalpha=0.0, seg):
        V1 = self.V if V1 is None else V1
        gam1 = self.gam if gam1 is None else gam1
        p = Phase(self.t, T, self.V, V1, self.gam, gam1, phi0, phi1, axis, dalpha,
                  tuple(self.q_wb.as_quat()), seg)
        self.advance(p)
        self.h += self.dh(p)
        self.phases.append(p)
        self.t += T
        self.V, self.gam = V1, gam1
        if axis >= 0:
            rv = np.zeros(3)
            rv[axis] = dalpha
            self.q_wb = self.q_wb * Rotation.from_rotvec(rv)

    @staticmethod
    def dh(p):
        def f(tau):
            s, _, _ = smoothstep(tau / p.T)
            return (p.V0 + (p.V1 - p.V0) * s) * np.sin(p.gam0 + (p.gam1 - p.gam0) * s)
        return _quad(f, p.T)

    def dpsi_ramp(self, phi, T):
        """Heading change while banking from 0 to ``phi`` over T at the current speed."""
        return _quad(lambda tau: self.g * np.tan(phi * smoothstep(tau / T)[0]) / self.V, T)

    def fail(self, i, key, msg):
        kind = self.spec.segments[i].type
        raise UavfusionError(f"`{key}` in segment {i} ({kind}): {msg}")

    # -- segments -----------------------------------------------------------------------
    def straight(self, i, s):
        self.add(s.duration_s, seg=i)

    def accelerate(self, i, s):
        dv = s.to_speed_mps - self.V
        T = s.duration_s if s.duration_s is not None else abs(dv) / s.accel_mps2
        if T <= 0:
            self.fail(i, "to_speed_mps", f"equals the current speed {self.V:.2f} m/s")
        self.add(T, V1=s.to_speed_mps, seg=i)

    def turn(self, i, s, dpsi=None, bank_deg=None, roll_rate_dps=None):
        dpsi = np.radians(s.heading_change_deg) if dpsi is None else dpsi
        bank = np.radians(s.bank_deg if bank_deg is None else bank_deg)
        rate = np.radians(s.roll_rate_dps if roll_rate_dps is None else roll_rate_dps)
        sign = np.sign(dpsi)

        def ramp_T(phi):
            return max(PEAK * phi / rate, 0.5)

        def excess(phi):
            return 2.0 * self.dpsi_ramp(phi, ramp_T(phi)) - abs(dpsi)

        if excess(bank) > 0:  # a small turn: bank less, no steady part
            bank = brentq(excess, 1e-6, bank, xtol=1e-13)
            hold = 0.0
        else:
            hold = -excess(bank) / (self.g * np.tan(bank) / self.V)
        Tr = ramp_T(bank)
        self.add(Tr, phi0=0.0, phi1=sign * bank, seg=i)
        if hold > 1e-9:
            self.add(hold, phi0=sign * bank, phi1=sign * bank, seg=i)
        self.add(Tr, phi0=sign * bank, phi1=0.0, seg=i)

    def climb(self, i, s):
        dh = s.to_alt_m - self.h
        if dh * s.rate_mps <= 0:
            self.fail(i, "rate_mps", f"{s.rate_mps} m/s does not lead from {self.h:.1f} m to "
                      f"`to_alt_m` {s.to_alt_m} m (negative descends)")
        if abs(s.rate_mps) >= self.V:
            self.fail(i, "rate_mps", f"must be below the speed {self.V:.1f} m/s")
        self._path_change(i, dh, np.arcsin(s.rate_mps / self.V), np.radians(s.pitch_rate_dps))

    def _path_change(self, i, dh, gam, pitch_rate):
        def pieces(g):
            T = max(PEAK * abs(g) / pitch_rate, 0.5)
            up = Phase(0, T, self.V, self.V, 0.0, g, 0, 0, -1, 0, (0, 0, 0, 1), i)
            return T, self.dh(up)

        T, h1 = pieces(gam)
        if abs(2 * h1) > abs(dh):
            gam = brentq(lambda g: 2 * pieces(g)[1] - dh, 1e-9 * np.sign(dh), gam, xtol=1e-14)
            T, h1 = pieces(gam)
            hold = 0.0
        else:
            hold = (dh - 2 * h1) / (self.V * np.sin(gam))
        self.add(T, gam1=gam, seg=i)
        if hold > 1e-9:
            self.add(hold, seg=i)
        self.add(T, gam1=0.0, seg=i)

    def rotate(self, i, s):
        self.add(s.duration_s, axis=AXES[s.axis], dalpha=np.radians(s.angle_deg), seg=i)

    def racetrack(self, i, s):
        sign = 1.0 if s.direction == "right" else -1.0
        for _ in range(s.laps):
            for _ in range(2):
                self.add(s.leg_s, seg=i)
                self.turn(i, s, dpsi=sign * np.pi, bank_deg=s.bank_deg,
                          roll_rate_dps=s.roll_rate_dps)

    def landing(self, i, s):
        if abs(self.gam) > 1e-12:
            self.fail(i, "type", "a landing must start from level flight")
        runway = self.spec.start.alt_m if s.runway_alt_m is None else s.runway_alt_m
        gs = -np.radians(s.glide_slope_deg)
        v_app = self.V if s.approach_speed_mps is None else s.approach_speed_mps
        v_td = s.touchdown_speed_mps
        if v_td > v_app:
            self.fail(i, "touchdown_speed_mps", f"must not exceed the approach speed {v_app}")
        gam_td = -np.arctan(s.touchdown_sink_mps / v_td)
        if gam_td <= gs:
            self.fail(i, "touchdown_sink_mps", "gives a steeper path than the glide slope")
        T_p = max(PEAK * abs(gs) / np.radians(s.pitch_rate_dps), 0.5)
        pitch_down = Phase(0, T_p, self.V, self.V, 0.0, gs, 0, 0, -1, 0, (0, 0, 0, 1), i)

        def flare_loss(T):
            return -self.dh(Phase(0, T, v_app, v_td, gs, gam_td, 0, 0, -1, 0, (0, 0, 0, 1), i))

        try:
            T_f = brentq(lambda T: flare_loss(T) - s.flare_alt_m, 1e-3, 1e4, xtol=1e-12)
        except ValueError:
            self.fail(i, "flare_alt_m", "no flare duration gives this height loss")
        glide_h = self.h - runway - s.flare_alt_m + self.dh(pitch_down)
        if glide_h <= 0:
            self.fail(i, "runway_alt_m", f"the aircraft at {self.h:.1f} m is too low to fly "
                      f"the glide slope to a runway at {runway:.1f} m")
        T_g = glide_h / (np.sin(-gs) * 0.5 * (self.V + v_app))
        self.add(T_p, gam1=gs, seg=i)
        self.add(T_g, V1=v_app, seg=i)
        self.add(T_f, V1=v_td, gam1=gam_td, seg=i)

    def waypoints(self, i, s):
        """Fly over each waypoint, then turn straight at the next (see spec.Waypoints)."""
        st = self.spec.start
        lat0, lon0, h0 = np.radians(st.lat_deg), np.radians(st.lon_deg), st.alt_m
        flat = self.spec.earth == "flat"
        if flat:
            lat, lon, h = E.ned_to_geodetic(np.array([[*self.ne, h0 - self.h]]), lat0, lon0,
                                            h0)
            here = (float(lat[0]), float(lon[0]), float(h[0]))
        else:
            r_n, r_e = E.radii(lat0)
            here = (lat0 + self.ne[0] / (r_n + h0),
                    lon0 + self.ne[1] / ((r_e + h0) * np.cos(lat0)), self.h)
        legs = leg_vectors(here, np.asarray(s.points), flat)
        targets = np.array([*self.ne, self.h]) + np.cumsum(legs * [1, 1, -1], axis=0)
        for j, (tgt3, pt) in enumerate(zip(targets, s.points, strict=True)):
            tgt = tgt3[:2]  # and tgt3[2] the height as the flight integrates it
            if abs(self.gam) > 1e-12:
                self.fail(i, "type", "waypoints must start from level flight")
            self._turn_toward(i, s, j, tgt)
            if pt[3] > 0 and abs(pt[3] - self.V) > 1e-9:
                self.add(abs(pt[3] - self.V) / s.accel_mps2, V1=pt[3], seg=i)
            dh = tgt3[2] - self.h
            if abs(dh) > 1e-3:
                rate = np.sign(dh) * min(s.climb_rate_mps, 0.5 * self.V)
                self._path_change(i, dh, np.arcsin(rate / self.V), np.radians(2.0))
            rem = tgt - self.ne
            u = np.array([np.cos(self.psi), np.sin(self.psi)])
            along = float(rem @ u)
            if along < 0:
                self.fail(i, "points", f"waypoint {j} is passed before the aircraft reaches "
                          f"its speed and altitude ({-along:.0f} m too close): move it "
                          "further or raise climb_rate_mps")
            self.add(along / float(self.ground_speed(self.V, self.psi, self.h)[0]) if
                     self.spec.wind is not None else along / self.V, seg=i)
            miss = float(np.hypot(*(tgt - self.ne)))
            if miss > s.acceptance_m:
                self.fail(i, "points", f"the route misses waypoint {j} by {miss:.1f} m "
                          f"(acceptance_m {s.acceptance_m})")

    def _turn_toward(self, i, s, j, tgt):
        def heading_error():
            d = tgt - self.ne
            return wrap_pi(np.arctan2(d[1], d[0]) - self.psi)

        dpsi = heading_error()
        if abs(dpsi) < 1e-9:
            return
        snap = self.snapshot()
        for _ in range(60):
            self.turn(i, s, dpsi=dpsi, bank_deg=s.bank_deg, roll_rate_dps=s.roll_rate_dps)
            err = heading_error()
            if abs(err) < 1e-10:
                return
            self.restore(snap)
            dpsi += err
        radius = self.V**2 / (self.g * np.tan(np.radians(s.bank_deg)))
        self.fail(i, "points", f"waypoint {j} lies inside the turn (radius {radius:.0f} m at "
                  f"{s.bank_deg} deg of bank): move it further or raise bank_deg")


def compile_phases(spec):
    """The spec's segments as a list of :class:`Phase` and the reference gravity (m/s^2)."""
    c = _Compiler(spec)
    for i, seg in enumerate(spec.segments):
        getattr(c, seg.type)(i, seg)
    return c.phases, c.g


def duration(spec):
    """Flight duration (s)."""
    phases, _ = compile_phases(spec)
    return phases[-1].t0 + phases[-1].T


def phase_table(phases):
    """The phases as arrays for the kernels: ``(m, 9)`` ``t0, T, V0, V1, gam0, gam1, phi0,
    phi1, dalpha``, the rotation axis ``(m,)`` and the body offsets ``q_wb0`` ``(m, 4)``."""
    table = np.array([[p.t0, p.T, p.V0, p.V1, p.gam0, p.gam1, p.phi0, p.phi1, p.dalpha]
                      for p in phases])
    axis = np.array([p.axis for p in phases], dtype=np.int64)
    q_wb0 = np.array([p.q_wb0 for p in phases], dtype=float)
    return table, axis, q_wb0


def profile(spec, t, phases=None, g_ref=None):
    """Evaluate the kinematic profile and the inverse dynamics on the time grid ``t``.

    The equations are in the module docstring; the sample-by-sample work runs in the numba
    kernels of :mod:`uavfusion.pipeline.truth.kinematics`.

    Parameters
    ----------
    spec : TrajectorySpec
    t : ndarray (n,)
        Uniform, increasing times (s) starting at 0 (the quadratures of heading and position
        run along this grid, with Simpson's rule).

    Returns
    -------
    dict of ndarray
        ``t``; ``lat, lon, h`` (rad, rad, m); ``pos_n`` (n, 3) NED in the origin tangent
        plane; ``v_n, a_n`` (n, 3); ``q_nb`` (n, 4); ``omega_ib_b, domega_ib_b`` (n, 3);
        ``f_b`` (n, 3) specific force; ``F_b, M_b`` (n, 3); ``segment`` (n,) int.
    """
    if phases is None:
        phases, g_ref = compile_phases(spec)
    st = spec.start
    lat0, lon0, h0 = np.radians(st.lat_deg), np.radians(st.lon_deg), float(st.alt_m)
    t = np.ascontiguousarray(t, dtype=float)
    table, axis, q_wb0 = phase_table(phases)
    k = np.clip(np.searchsorted(table[:, 0], t, side="right") - 1, 0, len(phases) - 1)
    g = float(g_ref)
    r = K.ramps(t, k, table, g)
    dt = t[1] - t[0] if len(t) > 1 else 1.0
    psi = K.cumulative_simpson(r[:, 11].copy(), dt, np.radians(st.heading_deg))
    crab = spec.wind is not None and spec.wind.speed_mps > 0 and len(t) > 2
    if crab:  # psi is the course; head into the wind by the correction angle
        h_air = K.cumulative_simpson(r[:, 0] * np.sin(r[:, 2]), dt, h0)
        w_s, dw_dh, _ = W.steady(spec.wind, h_air - W.ground_alt(spec))
        vh = r[:, 0] * np.cos(r[:, 2])
        w_perp = -w_s[:, 0] * np.sin(psi) + w_s[:, 1] * np.cos(psi)
        if np.any(np.abs(w_perp) >= 0.95 * vh):
            raise UavfusionError(f"[wind]: a crosswind of {np.abs(w_perp).max():.1f} m/s "
                                 f"is too strong for the airspeed {vh.min():.1f} m/s")
        delta = np.arcsin(w_perp / vh)
        d1 = np.gradient(delta, t, edge_order=2)
        psi = psi - delta
        r[:, 11] -= d1
        r[:, 12] -= np.gradient(d1, t, edge_order=2)
        # the bank that keeps the turn coordinated at the air heading's rate
        r[:, 5] = np.arctan(r[:, 0] * r[:, 11] / g)
        r[:, 6] = np.gradient(r[:, 5], t, edge_order=2)
        r[:, 7] = np.gradient(r[:, 6], t, edge_order=2)
    v_n, a_n, q_nb, w_nb, dw_nb = K.path_kinematics(r, psi, k, axis, q_wb0)
    if crab:
        v_n += w_s
        a_n += dw_dh * (r[:, 0] * np.sin(r[:, 2]))[:, None]
    flat = spec.earth == "flat"
    if flat:
        pos_n = np.stack([K.cumulative_simpson(v_n[:, j].copy(), dt, 0.0) for j in range(3)],
                         axis=-1)
        lat, lon, h = E.ned_to_geodetic(pos_n, lat0, lon0, h0)
    else:
        lat, lon, h = K.geodetic_position(v_n, dt, lat0, lon0, h0)
        pos_n = K.geodetic_to_ned(lat, lon, h, lat0, lon0, h0)
    f_b, omega_ib_b, domega_ib_b = K.earth_terms(t, lat, h, v_n, a_n, q_nb, w_nb, dw_nb,
                                                 flat, g)
    inertia = np.asarray(spec.vehicle.inertia_kgm2, float)
    F_b, M_b = K.inverse_dynamics(f_b, omega_ib_b, domega_ib_b, float(spec.vehicle.mass_kg),
                                  inertia)
    segment = np.array([p.segment for p in phases])[k]
    return dict(t=t, lat=lat, lon=lon, h=h, pos_n=pos_n, v_n=v_n, a_n=a_n,
                q_nb=q_nb, omega_ib_b=omega_ib_b, domega_ib_b=domega_ib_b,
                f_b=f_b, F_b=F_b, M_b=M_b, segment=segment, g_ref=g)
