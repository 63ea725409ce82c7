"""Multirotor trajectories: polynomial motion in the local-level frame, attitude from the
thrust direction and the commanded yaw.

The segments (``MULTIROTOR_SEGMENT_TYPES`` in :mod:`~uavfusion.pipeline.truth.spec`) compile
to phases whose NED position is a polynomial in time (lines, steady accelerations) or a
circle whose angle is one (orbits), and whose yaw is a polynomial (or faces the orbit's
centre).  Speed changes follow smoothsteps: velocity ramps a degree-13 one (six vanishing
derivatives at both ends), acceleration and yaw ramps the nonic one of the fixed wing, so the
moments, which follow the snap (velocity ramps) or the yaw acceleration, stay twice
continuously differentiable and the RK4 integration keeps its order.

A multirotor's only large force is the rotor thrust along body -z, so its body z axis is
``b3 = -f_n / |f_n|`` with the specific force ``f_n = a_n + 2 omega_ie x v_n - g`` (the
transport rate, ~1e-6 of it, left out), and the commanded yaw ``psi`` fixes the rest:
``C_nb = Rz(psi) Ry(theta) Rx(phi)`` with ``Rz(-psi) b3 = (cos phi sin theta, -sin phi,
cos phi cos theta)``.  Jerk and snap give the Euler rates and accelerations in closed form;
:func:`~uavfusion.pipeline.truth.kinematics.path_kinematics` turns them into the body rates,
and the Earth terms and the inverse dynamics are those of the fixed wing.  With
``[vehicle] drag_coeff_per_s = c`` > 0 the rotors' induced drag ``-c (v_n - w_n)`` acts in the
horizontal plane (a rotor-drag model with the steady wind; turbulence and gusts are not
flown): the thrust is ``f_n`` less that drag, so the vehicle tilts into the wind and its
accelerometers read the drag in body x and y.  Without it (``c = 0``, the default) the
wind shows in the air-relative velocity only.
"""

from dataclasses import dataclass

import numpy as np
from numpy.polynomial import polynomial as P
from scipy.special import comb

from uavfusion.frames import UavfusionError
from uavfusion.frames import earth as E
from uavfusion.frames.attitude import wrap_pi
from uavfusion.pipeline.truth import kinematics as K
from uavfusion.pipeline.truth.waypoints import leg_vectors


def smoothstep_coeffs(order):
    """Coefficients (ascending powers of u) of the smoothstep on [0, 1] whose derivatives
    1..``order`` vanish at both ends (order 4: the nonic)."""
    c = np.zeros(2 * order + 2)
    for k in range(order + 1):
        c[order + 1 + k] = comb(order + k, k) * comb(2 * order + 1, order - k) * (-1) ** k
    return c


S9, S13 = smoothstep_coeffs(4), smoothstep_coeffs(6)
S13_INT = P.polyint(S13)        # velocity ramp -> position
S9_INT2 = P.polyint(S9, 2)      # acceleration ramp -> position
PEAK9 = float(P.polyval(0.5, P.polyder(S9)))
PEAK13 = float(P.polyval(0.5, P.polyder(S13)))


def _in_tau(cu, T):
    """Coefficients in u = tau / T to coefficients in tau."""
    return np.asarray(cu, float) / T ** np.arange(len(cu))


def _pad(c, m):
    out = np.zeros(m)
    out[:len(c)] = c
    return out


@dataclass(frozen=True)
class MPhase:
    """One phase: ``cp`` (3, m) NED position coefficients in tau = t - t0 (for an orbit:
    the centre in ``cp[:2, 0]``, the down position in ``cp[2]``), ``cy`` (m,) the yaw's or
    (orbit) ``cth`` the circle angle's; ``radius`` > 0 marks an orbit whose yaw is the
    angle + pi when ``face_center``."""

    t0: float
    T: float
    cp: np.ndarray
    cy: np.ndarray
    segment: int
    radius: float = 0.0
    cth: np.ndarray | None = None
    face_center: bool = False


M = 15  # polynomial length (degree 14: the integral of the degree-13 ramp)


class _Planner:
    """Turns multirotor segments into phases, tracking position, velocity, yaw and time."""

    def __init__(self, spec):
        st = spec.start
        self.spec = spec
        self.g = float(E.gravity(np.radians(st.lat_deg), st.alt_m))
        self.t = 0.0
        self.p, self.v = np.zeros(3), np.zeros(3)
        self.yaw = np.radians(st.heading_deg)
        self.phases = []

    def fail(self, i, key, msg):
        kind = self.spec.segments[i].type
        raise UavfusionError(f"`{key}` in segment {i} ({kind}): {msg}")

    def at_rest(self, i):
        if np.linalg.norm(self.v) > 1e-9:
            self.fail(i, "type", f"must start at rest, the vehicle moves at "
                      f"{np.linalg.norm(self.v):.2f} m/s (add an accelerate to 0 first)")

    # -- phase builders -----------------------------------------------------------------
    def add(self, T, extra_u=None, *, accel=None, dyaw=0.0, seg):
        """Position ``p + v tau + accel tau^2 / 2 + extra(tau / T)``, yaw ramp ``dyaw``."""
        cp = np.zeros((3, M))
        cp[:, 0], cp[:, 1] = self.p, self.v
        if accel is not None:
            cp[:, 2] = 0.5 * np.asarray(accel)
        if extra_u is not None:
            for j in range(3):
                cp[j] += _pad(_in_tau(extra_u[j], T), M)
        cy = _pad(_in_tau(dyaw * S9, T), M)
        cy[0] += self.yaw
        self.phases.append(MPhase(self.t, T, cp, cy, seg))
        self.p = np.array([P.polyval(T, c) for c in cp])
        self.v = np.array([P.polyval(T, P.polyder(c)) for c in cp])
        self.yaw += dyaw
        self.t += T

    def vel_ramp(self, T, dv, seg):
        self.add(T, [dvj * T * S13_INT for dvj in dv], seg=seg)

    def accel_ramp(self, T, a0, a1, seg):
        a0, a1 = np.asarray(a0, float), np.asarray(a1, float)
        self.add(T, [(a1[j] - a0[j]) * T * T * S9_INT2 for j in range(3)], accel=a0, seg=seg)

    def speed_profile(self, L, V, A):
        """Ramp time, speed and cruise time to cover ``L`` from rest to rest."""
        Tr = PEAK13 * V / A
        if V * Tr > L:
            V = np.sqrt(L * A / PEAK13)
            Tr = PEAK13 * V / A
        return Tr, V, (L - V * Tr) / V

    def line(self, d, V, A, seg):
        """From rest to rest along the NED vector ``d`` at up to ``V`` and ``A``."""
        L = float(np.linalg.norm(d))
        u = np.asarray(d, float) / L
        Tr, V, Tc = self.speed_profile(L, V, A)
        self.vel_ramp(Tr, V * u, seg)
        if Tc > 1e-9:
            self.add(Tc, seg=seg)
        self.vel_ramp(Tr, -V * u, seg)
        self.v[:] = 0.0

    def turn_yaw(self, dyaw, rate, seg):
        self.add(max(PEAK9 * abs(dyaw) / rate, 0.5), dyaw=dyaw, seg=seg)

    # -- segments -----------------------------------------------------------------------
    def hover(self, i, s):
        self.at_rest(i)
        self.add(s.duration_s, seg=i)

    def straight(self, i, s):
        self.add(s.duration_s, seg=i)

    def vertical(self, i, s):
        self.at_rest(i)
        dh = s.to_alt_m - (self.spec.start.alt_m - self.p[2])
        if abs(dh) < 1e-6:
            self.fail(i, "to_alt_m", f"equals the current altitude {s.to_alt_m} m")
        self.line([0.0, 0.0, -dh], s.speed_mps, s.accel_mps2, i)

    def goto(self, i, s):
        self.at_rest(i)
        self.line([s.north_m, s.east_m, -s.up_m], s.speed_mps, s.accel_mps2, i)

    def accelerate(self, i, s):
        vh = np.hypot(self.v[0], self.v[1])
        if abs(self.v[2]) > 1e-9:
            self.fail(i, "type", "must start in level flight or at rest")
        if vh > 1e-9:
            u = np.array([self.v[0], self.v[1], 0.0]) / vh
            if s.course_deg is not None:
                self.fail(i, "course_deg", "only from rest (the vehicle already moves)")
        else:
            c = self.yaw if s.course_deg is None else np.radians(s.course_deg)
            u = np.array([np.cos(c), np.sin(c), 0.0])
        dv = s.to_speed_mps - vh
        if abs(dv) < 1e-9:
            self.fail(i, "to_speed_mps", f"equals the current speed {vh:.2f} m/s")
        A, Tr = s.accel_mps2, s.ramp_s
        if abs(dv) < A * Tr:
            A, Th = abs(dv) / Tr, 0.0
        else:
            Th = (abs(dv) - A * Tr) / A
        a = np.sign(dv) * A * u
        self.accel_ramp(Tr, np.zeros(3), a, i)
        if Th > 1e-9:
            self.add(Th, accel=a, seg=i)
        self.accel_ramp(Tr, a, np.zeros(3), i)
        if s.to_speed_mps == 0:
            self.v[:] = 0.0

    def yaw_(self, i, s):
        self.turn_yaw(np.radians(s.heading_change_deg), np.radians(s.rate_dps), i)

    def orbit(self, i, s):
        self.at_rest(i)
        R, sg = s.radius_m, 1.0 if s.direction == "right" else -1.0
        if s.yaw == "center":
            toward = self.yaw
        else:
            toward = self.yaw + sg * 0.5 * np.pi
        c = self.p[:2] + R * np.array([np.cos(toward), np.sin(toward)])
        th0 = toward - np.pi  # so that the yaw facing the centre, th + pi, starts at toward
        Tr, V, Tc = self.speed_profile(R * np.radians(s.angle_deg), s.speed_mps, s.accel_mps2)
        arc, th = 0.0, th0
        for T, kind in ((Tr, "up"), (Tc, "cruise"), (Tr, "down")):
            if T <= 1e-9:
                continue
            cs = np.zeros(M)  # arc length in tau
            if kind == "up":
                cs[:len(S13_INT)] = _in_tau(V * T * S13_INT, T)
            elif kind == "cruise":
                cs[1] = V
            else:
                cs[1] = V
                cs[:len(S13_INT)] -= _in_tau(V * T * S13_INT, T)
            cth = sg * cs / R
            cth[0] += th
            cp = np.zeros((3, M))
            cp[:2, 0], cp[2, 0] = c, self.p[2]
            cy = np.zeros(M)
            cy[0] = self.yaw
            self.phases.append(MPhase(self.t, T, cp, cy, i, R, cth, s.yaw == "center"))
            th = float(P.polyval(T, cth))
            arc += float(P.polyval(T, cs))
            self.t += T
        self.p[:2] = c + R * np.array([np.cos(th), np.sin(th)])
        if s.yaw == "center":
            self.yaw = th + np.pi

    def waypoints(self, i, s):
        self.at_rest(i)
        st = self.spec.start
        lat0, lon0, h0 = np.radians(st.lat_deg), np.radians(st.lon_deg), st.alt_m
        flat = self.spec.earth == "flat"
        if flat:
            lat, lon, h = E.ned_to_geodetic(self.p[None], lat0, lon0, h0)
            here = (float(lat[0]), float(lon[0]), float(h[0]))
        else:  # the plan's NED offsets to geodetic, at the start's radii
            r_n, r_e = E.radii(lat0)
            here = (lat0 + self.p[0] / (r_n + h0), lon0 + self.p[1] / ((r_e + h0)
                    * np.cos(lat0)), h0 - self.p[2])
        legs = leg_vectors(here, np.asarray(s.points), flat)
        for d, pt in zip(legs, s.points, strict=True):
            if np.linalg.norm(d) < 1e-6:
                continue
            if s.yaw == "course" and np.hypot(d[0], d[1]) > 0.5:
                dyaw = wrap_pi(np.arctan2(d[1], d[0]) - self.yaw)
                if abs(dyaw) > 1e-6:
                    self.turn_yaw(dyaw, np.radians(s.yaw_rate_dps), i)
            self.line(d, pt[3] if pt[3] > 0 else s.speed_mps, s.accel_mps2, i)


def compile_phases(spec):
    """The multirotor spec's segments as a list of :class:`MPhase` and the reference
    gravity (m/s^2)."""
    pl = _Planner(spec)
    for i, seg in enumerate(spec.segments):
        getattr(pl, "yaw_" if seg.type == "yaw" else seg.type)(i, seg)
    return pl.phases, pl.g


def _derivs(c, tau, n):
    """Value and first ``n`` derivatives of the polynomial ``c`` at ``tau``: (n + 1, len)."""
    out = []
    for _ in range(n + 1):
        out.append(P.polyval(tau, c))
        c = P.polyder(c)
    return np.array(out)


def motion(phases, t):
    """Position, velocity, acceleration, jerk, snap ``(5, n, 3)`` and the yaw with its two
    derivatives ``(3, n)`` of the phases on the times ``t``."""
    n = len(t)
    pv = np.zeros((5, n, 3))
    yw = np.zeros((3, n))
    starts = np.array([p.t0 for p in phases])
    k = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(phases) - 1)
    for j, ph in enumerate(phases):
        idx = np.nonzero(k == j)[0]
        if not len(idx):
            continue
        tau = t[idx] - ph.t0
        if ph.radius == 0.0:
            for m in range(3):
                pv[:, idx, m] = _derivs(ph.cp[m], tau, 4)
            yw[:, idx] = _derivs(ph.cy, tau, 2)
            continue
        th = _derivs(ph.cth, tau, 4)
        t1, t2, t3, t4 = th[1], th[2], th[3], th[4]
        z = ph.radius * np.exp(1j * th[0])
        zs = [z, 1j * t1 * z, (1j * t2 - t1**2) * z,
              (1j * t3 - 3 * t1 * t2 - 1j * t1**3) * z,
              (1j * t4 - 4 * t1 * t3 - 3 * t2**2 - 6j * t1**2 * t2 + t1**4) * z]
        for d, zd in enumerate(zs):
            pv[d, idx, 0], pv[d, idx, 1] = zd.real, zd.imag
        pv[0, idx, 0] += ph.cp[0, 0]
        pv[0, idx, 1] += ph.cp[1, 0]
        pv[0, idx, 2] = ph.cp[2, 0]
        if ph.face_center:
            yw[:, idx] = th[:3] + np.array([np.pi, 0.0, 0.0])[:, None]
        else:
            yw[:, idx] = _derivs(ph.cy, tau, 2)
    segment = np.array([p.segment for p in phases])[k]
    return pv, yw, segment


def thrust_attitude(f, f1, f2, yaw, yaw1, yaw2):
    """Euler angles ``phi, theta`` and their first two derivatives (each (n,)) that put body
    z along ``-f`` (n, 3) under the yaw ``yaw``, from ``f`` and its derivatives."""
    r = np.linalg.norm(f, axis=1)
    r1 = np.einsum("ij,ij->i", f, f1) / r
    r2 = (np.einsum("ij,ij->i", f1, f1) + np.einsum("ij,ij->i", f, f2) - r1**2) / r
    u = f / r[:, None]
    u1 = f1 / r[:, None] - f * (r1 / r**2)[:, None]
    u2 = (f2 / r[:, None] - 2 * f1 * (r1 / r**2)[:, None] - f * (r2 / r**2)[:, None]
          + 2 * f * (r1**2 / r**3)[:, None])
    b, b1, b2 = -u, -u1, -u2
    c, s = np.cos(yaw), np.sin(yaw)

    def rz(x):  # Rz(-yaw) x
        return np.stack([c * x[:, 0] + s * x[:, 1], -s * x[:, 0] + c * x[:, 1], x[:, 2]], 1)

    def J(x):  # d/dpsi Rz(-psi) = J Rz(-psi)
        return np.stack([x[:, 1], -x[:, 0], np.zeros(len(x))], 1)

    w = rz(b)
    B1, B2 = rz(b1), rz(b2)
    w1 = B1 + yaw1[:, None] * J(w)
    w2 = B2 + yaw1[:, None] * J(B1) + yaw2[:, None] * J(w) + yaw1[:, None] * J(w1)
    phi = np.arcsin(np.clip(-w[:, 1], -1, 1))
    cph, sph = np.cos(phi), np.sin(phi)
    phi1 = -w1[:, 1] / cph
    phi2 = (-w2[:, 1] + sph * phi1**2) / cph
    theta = np.arctan2(w[:, 0], w[:, 2])
    D = w[:, 0] ** 2 + w[:, 2] ** 2
    N = w[:, 2] * w1[:, 0] - w[:, 0] * w1[:, 2]
    N1 = w[:, 2] * w2[:, 0] - w[:, 0] * w2[:, 2]
    D1 = 2 * (w[:, 0] * w1[:, 0] + w[:, 2] * w1[:, 2])
    theta1 = N / D
    theta2 = (N1 * D - N * D1) / D**2
    return phi, phi1, phi2, theta, theta1, theta2


def _steady_wind_derivatives(spec, h, v_n, a_n):
    """The steady wind at the heights ``h`` and its first two time derivatives (n, 3), by
    the chain rule through ``h' = -v_d``, ``h'' = -a_d``."""
    n = len(h)
    if spec.wind is None or spec.wind.speed_mps == 0:
        z = np.zeros((n, 3))
        return z, z, z
    from uavfusion.pipeline.truth import wind as W

    w, dw_dh, d2w_dh2 = W.steady(spec.wind, h - W.ground_alt(spec))
    h1, h2 = -v_n[:, 2:3], -a_n[:, 2:3]
    return w, dw_dh * h1, d2w_dh2 * h1 * h1 + dw_dh * h2


def profile(spec, t, phases=None, g_ref=None):
    """The multirotor's kinematic profile and inverse dynamics on the time grid ``t``: the
    same dictionary as :func:`uavfusion.pipeline.truth.trajectory.profile`."""
    if phases is None:
        phases, g_ref = compile_phases(spec)
    st = spec.start
    lat0, lon0, h0 = np.radians(st.lat_deg), np.radians(st.lon_deg), float(st.alt_m)
    t = np.ascontiguousarray(t, dtype=float)
    g = float(g_ref)
    pv, yw, segment = motion(phases, t)
    v_n, a_n = np.ascontiguousarray(pv[1]), np.ascontiguousarray(pv[2])
    dt = t[1] - t[0] if len(t) > 1 else 1.0
    flat = spec.earth == "flat"
    if flat:
        pos_n = np.ascontiguousarray(pv[0])
        lat, lon, h = E.ned_to_geodetic(pos_n, lat0, lon0, h0)
    else:
        lat, lon, h = K.geodetic_position(v_n, dt, lat0, lon0, h0)
        pos_n = K.geodetic_to_ned(lat, lon, h, lat0, lon0, h0)
    gv = np.array([0.0, 0.0, g])
    f, f1, f2 = a_n - gv, pv[3].copy(), pv[4].copy()
    if not flat:  # the Coriolis part of the specific force tilts the thrust too
        om2 = 2.0 * E.omega_ie_n(lat)
        f += np.cross(om2, v_n)
        f1 += np.cross(om2, a_n)
        f2 += np.cross(om2, pv[3])
    c = float(spec.vehicle.drag_coeff_per_s)
    if c > 0:  # rotor drag -c (v - w) horizontally: the thrust makes up the rest
        # the height the wind sees: on a flat Earth the tangent plane's, h0 - pos_d
        w, w1, w2 = _steady_wind_derivatives(spec, h0 - pos_n[:, 2] if flat else h, v_n, a_n)
        for x, d in ((f, v_n - w), (f1, a_n - w1), (f2, pv[3] - w2)):
            x[:, :2] += c * d[:, :2]
    phi, phi1, phi2, th, th1, th2 = thrust_attitude(f, f1, f2, yw[0], yw[1], yw[2])
    r = np.zeros((len(t), 13))
    r[:, 2], r[:, 3], r[:, 4] = th, th1, th2
    r[:, 5], r[:, 6], r[:, 7] = phi, phi1, phi2
    r[:, 11], r[:, 12] = yw[1], yw[2]
    _, _, q_nb, w_nb, dw_nb = K.path_kinematics(r, np.ascontiguousarray(yw[0]),
                                                np.zeros(len(t), np.int64),
                                                np.array([-1], np.int64),
                                                np.array([[0.0, 0.0, 0.0, 1.0]]))
    f_b, omega_ib_b, domega_ib_b = K.earth_terms(t, lat, h, v_n, a_n, q_nb, w_nb, dw_nb,
                                                 flat, g)
    inertia = np.asarray(spec.vehicle.inertia_kgm2, float)
    F_b, M_b = K.inverse_dynamics(f_b, omega_ib_b, domega_ib_b, float(spec.vehicle.mass_kg),
                                  inertia)
    return dict(t=t, lat=lat, lon=lon, h=h, pos_n=pos_n, v_n=v_n, a_n=a_n,
                q_nb=q_nb, omega_ib_b=omega_ib_b, domega_ib_b=domega_ib_b,
                f_b=f_b, F_b=F_b, M_b=M_b, segment=segment, g_ref=g)


def duration(phases):
    return phases[-1].t0 + phases[-1].T
