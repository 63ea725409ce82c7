"""JSBSim as the truth source: one of the aircraft the ``jsbsim`` package ships, flown along
a spec's maneuvers by a small autopilot, written as the same truth table (and forces and
moments) as :func:`uavfusion.pipeline.truth.flight.simulate`.

The spec's maneuvers give the reference flight (:func:`~uavfusion.pipeline.truth.trajectory.
profile`: position, velocity and bank over time); JSBSim's aircraft follows it as a real
aircraft can, on JSBSim's rotating WGS84 Earth, with its own aerodynamics, engine and mass
(fuel burns off), in the spec's ``[wind]`` (steady, turbulence and gusts, passed to JSBSim's
atmosphere every step).  A spec flies it with ``[vehicle] dynamics = "jsbsim"``
(``aircraft``: one of :data:`uavfusion.pipeline.truth.spec.AIRCRAFT`).  Optional dependency:
``pip install uavfusion[jsbsim]``.

The autopilot follows the reference's ground path at the reference's speed through the
air (state feedback on JSBSim's exact state, every step), as a mission autopilot does: in
wind the ground track holds, the heading differs from the course by the crab angle, and the
aircraft reaches each point of the path when the wind lets it (the flight lasts as long as
the path takes to fly, not the reference's time):

* guidance: the path point abreast of the aircraft (the nearest within a window ahead of
  the last one); course command = the path's course there less ``atan(e / L)`` (``e`` the
  cross-track error, ``L`` a look-ahead of ``LOOKAHEAD_S`` of flight); climb-rate command
  = the path's slope times the ground speed plus ``K_ALT`` times the height error;
* lateral: bank command = ``atan(kappa V_g^2 / g)`` (kappa the path's curvature, V_g the
  ground speed: the bank that holds the ground path's turn) + ``atan(V_g K_CHI dchi / g)``
  (dchi the course error), limited to ``BANK_MAX``; ailerons a PI of the bank error with
  roll-rate damping (the propeller's torque needs a steady aileron); the rudder drives the
  sideslip to zero (PI);
* longitudinal: pitch command = trimmed pitch + a PI of the climb-rate error, elevator from
  the pitch error with pitch-rate damping; throttle a PI of the airspeed error (the
  reference's speed) about its trimmed value.

Truth columns: ``lat/lon`` (geodetic, deg), ``alt`` (height above the ellipsoid,
``position/geod-alt-ft``), ``pos_*`` the NED offset from the start in its tangent plane,
``vel_*`` JSBSim's NED velocity relative to the Earth, ``q_*`` and ``roll/pitch/yaw`` from its
Euler angles (body to local-level NED), ``gyr_*`` the inertial body rates
(``velocities/[pqr]i-rad_sec``), ``acc_*`` the specific force at the centre of gravity, the
total non-gravitational body force over the mass (``forces/fb[xyz]-total-lbs``,
``inertia/mass-slugs``); forces and moments are the totals about the CG.  A JSBSim step
first moves the state (with the accelerations of the last step), then computes the forces
at the new state, so each row pairs the state at ``t_k`` with the forces computed from it.
"""

import math
import tempfile

import numpy as np
from scipy.spatial.transform import Rotation

from uavfusion.datasets.schema import FORCES, TRUTH, WIND
from uavfusion.frames import UavfusionError
from uavfusion.frames import earth as E
from uavfusion.frames.attitude import quat_to_euler_fast, wrap_pi
from uavfusion.pipeline.truth import wind as W
from uavfusion.pipeline.truth.kinematics import geodetic_to_ned
from uavfusion.pipeline.truth.trajectory import compile_phases, duration, profile

FT = 0.3048  #: m per foot
LBF = 4.4482216152605  #: N per pound-force
SLUG = 14.593902937206  #: kg per slug
LBF_FT = LBF * FT  #: N m per lbf ft

K_ALT, K_CHI = 0.25, 0.3  #: height (1/s) and course (1/s) feedback gains
LOOKAHEAD_S = 10.0  #: cross-track look-ahead, seconds of flight at the ground speed
K_XI = 0.05  #: integral of the cross-track error (1/s): a steady side force leaves none
BANK_MAX = math.radians(40.0)
CLIMB_MAX = 6.0  #: m/s
#: climb-rate PI (rad per m/s, rad per m) and the pitch added in a bank per unit of
#: 1 / cos(bank) - 1 (the lift grows as the load factor)
K_VS = (0.08, 0.02, 0.25)
MAX_DURATION = 2.0  #: the path must be flown within this many times its planned time


def _fdm(spec, terrain_m, outdir, w):
    """A trimmed JSBSim at the spec's start in the wind ``w`` (3,) (NED m/s), the ground at
    ``terrain_m`` (m), its CSV outputs (if any) in ``outdir``."""
    try:
        import jsbsim
    except ImportError:
        raise UavfusionError("dynamics = \"jsbsim\" needs `pip install uavfusion[jsbsim]`") \
            from None
    jsbsim.FGJSBBase().debug_lvl = 0  # no banner on stdout
    fdm = jsbsim.FGFDMExec(None)
    fdm.set_debug_level(0)
    # the aircraft files name CSV outputs: into a folder that is removed, not the user's
    fdm.set_output_path(outdir)
    if not fdm.load_model(spec.vehicle.aircraft):
        raise UavfusionError(f"JSBSim could not load aircraft `{spec.vehicle.aircraft}`")
    fdm.disable_output()
    fdm.set_dt(1.0 / spec.rate_hz)
    st = spec.start
    # the start: the ground track along the heading, the airspeed the start speed; in a
    # crosswind the nose points into the wind by the crab angle
    chi = math.radians(st.heading_deg)
    u = np.array([math.cos(chi), math.sin(chi), 0.0])
    uw = float(u @ w)
    disc = uw * uw - float(w @ w) + st.speed_mps**2
    if disc <= 0.0 or uw + math.sqrt(disc) <= 1.0:
        raise UavfusionError(f"the wind {tuple(np.round(w, 2))} m/s is too strong for "
                             f"{st.speed_mps} m/s of airspeed along heading {st.heading_deg}")
    v_g = (uw + math.sqrt(disc)) * u
    v_air = v_g - w
    for k, v in {"ic/lat-geod-deg": st.lat_deg, "ic/long-gc-deg": st.lon_deg,
                 "ic/terrain-elevation-ft": terrain_m / FT, "ic/h-sl-ft": st.alt_m / FT,
                 "ic/vw-mag-fps": math.hypot(w[0], w[1]) / FT,
                 "ic/vw-dir-deg": math.degrees(math.atan2(w[1], w[0])),
                 "ic/psi-true-deg": math.degrees(math.atan2(v_air[1], v_air[0])),
                 "ic/vn-fps": v_g[0] / FT,
                 "ic/ve-fps": v_g[1] / FT, "ic/vd-fps": v_g[2] / FT}.items():
        fdm[k] = v
    # the attitude by Buss's second-order rule (JSBSim's default, rectangular, steps with the
    # body rate at the start of the step): the stored rates then integrate to the attitude
    fdm["simulation/integrator/position/rotational"] = 7
    fdm.run_ic()
    fdm["propulsion/set-running"] = -1
    fdm["fcs/mixture-cmd-norm"] = 0.9
    try:
        fdm["simulation/do_simple_trim"] = 1
    except Exception as exc:  # JSBSim raises its TrimFailureException as a plain error
        raise UavfusionError(f"JSBSim aircraft `{spec.vehicle.aircraft}` cannot trim at "
                             f"{st.speed_mps} m/s and {st.alt_m} m: start.speed_mps should be "
                             f"within its flight envelope ({exc})") from None
    fdm["atmosphere/wind-down-fps"] = w[2] / FT  # (the trim keeps only the horizontal wind)
    return fdm


def _clip(x, lo, hi):
    return lo if x < lo else hi if x > hi else x


class Path:
    """The reference flight as a ground path: position (m, 3), course (rad), curvature
    (1/m), slope (-v_d / v_h) and the airspeed (m/s) at each reference sample, and the
    index of the point abreast of the aircraft."""

    def __init__(self, ref, airspeed):
        v = ref["v_n"]
        vh = np.maximum(np.hypot(v[:, 0], v[:, 1]), 1e-3)
        chi = np.unwrap(np.arctan2(v[:, 1], v[:, 0]))
        t = ref["t"]
        self.p = ref["pos_n"].tolist()
        self.chi = chi.tolist()
        self.kappa = (np.gradient(chi, t) / vh).tolist() if len(t) > 1 else [0.0]
        self.slope = (-v[:, 2] / vh).tolist()
        self.speed = np.asarray(airspeed, float).tolist()
        self.h = ref["h"].tolist()
        self.window = 5  #: points past the nearest one the search looks at
        self.j = 0

    def advance(self, p_n):
        """Move forward to the path point nearest (horizontally) to ``p_n``: the first
        local minimum of the distance ahead, looking past ``self.window`` points of noise;
        returns its index."""
        p, j = self.p, self.j
        n = len(p)

        def d2(i):
            return (p[i][0] - p_n[0]) ** 2 + (p[i][1] - p_n[1]) ** 2
        best, d_best = j, d2(j)
        i = j + 1
        while i < n and i - best <= self.window:
            d = d2(i)
            if d <= d_best:
                best, d_best = i, d
            i += 1
        self.j = best
        return best

    @property
    def done(self):
        return self.j >= len(self.p) - 1


class Autopilot:
    """The path-following autopilot of the module docstring; :meth:`command` returns the
    aileron, elevator, rudder and throttle commands (normalized) for one step.  Plain
    ``math`` on scalars: it runs at every JSBSim step."""

    def __init__(self, fdm, dt, path, g):
        self.dt, self.path, self.g = dt, path, g
        self.theta0 = fdm["attitude/theta-rad"]
        self.thr0 = fdm["fcs/throttle-cmd-norm"]
        self.i_vs = self.i_v = self.i_e = 0.0
        # the integrators start at the trimmed aileron and rudder (no jolt at the start)
        self.i_phi = fdm["fcs/aileron-cmd-norm"] / 0.5
        self.i_beta = -fdm["fcs/rudder-cmd-norm"] / 0.5

    def command(self, fdm, p_n, v_n):
        """Commands from the position ``p_n`` and velocity ``v_n`` (3,) (NED from the start,
        m and m/s)."""
        dt, g, path = self.dt, self.g, self.path
        j = path.advance(p_n)
        phi, theta = fdm["attitude/phi-rad"], fdm["attitude/theta-rad"]
        p, q = fdm["velocities/p-rad_sec"], fdm["velocities/q-rad_sec"]
        # guidance
        Vg = max(math.hypot(v_n[0], v_n[1]), 1.0)
        chi_p = path.chi[j]
        pj = path.p[j]
        e = -math.sin(chi_p) * (p_n[0] - pj[0]) + math.cos(chi_p) * (p_n[1] - pj[1])
        self.i_e = _clip(self.i_e + dt * e, -200.0, 200.0)
        chi_cmd = chi_p - math.atan2(e + K_XI * self.i_e, max(LOOKAHEAD_S * Vg, 50.0))
        dchi = wrap_pi(chi_cmd - math.atan2(v_n[1], v_n[0]))
        bank_cmd = _clip(math.atan(path.kappa[j] * Vg * Vg / g)
                         + math.atan(Vg * K_CHI * dchi / g), -BANK_MAX, BANK_MAX)
        vs_cmd = _clip(path.slope[j] * Vg + K_ALT * (p_n[2] - pj[2]), -CLIMB_MAX, CLIMB_MAX)
        # lateral
        self.i_phi = _clip(self.i_phi + dt * (bank_cmd - phi), -2.0, 2.0)
        ail = 1.2 * (bank_cmd - phi) + 0.5 * self.i_phi - 0.25 * p
        beta = fdm["aero/beta-rad"]
        self.i_beta = _clip(self.i_beta + dt * beta, -2.0, 2.0)
        rud = -(2.0 * beta + 0.5 * self.i_beta)
        # longitudinal
        vs_err = vs_cmd + v_n[2]
        self.i_vs = _clip(self.i_vs + dt * vs_err, -20.0, 20.0)
        # in a bank the lift must grow by 1 / cos(bank): a little more pitch
        theta_cmd = (self.theta0 + K_VS[0] * vs_err + K_VS[1] * self.i_vs
                     + K_VS[2] * (1.0 / math.cos(phi) - 1.0))
        elev = -(2.5 * (theta_cmd - theta) - 0.6 * q)
        v_err = path.speed[j] - fdm["velocities/vt-fps"] * FT
        self.i_v = _clip(self.i_v + dt * v_err, -30.0, 30.0)
        thr = self.thr0 + 0.08 * v_err + 0.01 * self.i_v
        return (_clip(ail, -1.0, 1.0), _clip(elev, -1.0, 1.0), _clip(rud, -1.0, 1.0),
                _clip(thr, 0.0, 1.0))


def _state(fdm):
    """One row of JSBSim's state: lat, lon (rad), h (m), v_n (3), Euler (3), omega_ib_b (3)."""
    return [fdm["position/lat-geod-rad"], fdm["position/long-gc-rad"],
            fdm["position/geod-alt-ft"] * FT,
            fdm["velocities/v-north-fps"] * FT, fdm["velocities/v-east-fps"] * FT,
            fdm["velocities/v-down-fps"] * FT,
            fdm["attitude/phi-rad"], fdm["attitude/theta-rad"], fdm["attitude/psi-rad"],
            fdm["velocities/pi-rad_sec"], fdm["velocities/qi-rad_sec"],
            fdm["velocities/ri-rad_sec"]]


def _forces(fdm):
    """The forces JSBSim computed at its current state: body force (N, 3), moment (N m, 3) and
    the mass (kg)."""
    return [fdm["forces/fbx-total-lbs"] * LBF, fdm["forces/fby-total-lbs"] * LBF,
            fdm["forces/fbz-total-lbs"] * LBF, fdm["moments/l-total-lbsft"] * LBF_FT,
            fdm["moments/m-total-lbsft"] * LBF_FT, fdm["moments/n-total-lbsft"] * LBF_FT,
            fdm["inertia/mass-slugs"] * SLUG]


def gear_height(fdm):
    """Height (m) of the centre of gravity above the main wheels' contact points: the
    highest of the three lowest contact points (a tricycle's mains; JSBSim's structural z is
    up, in inches)."""
    z = []
    for i in range(32):
        try:
            z.append(fdm[f"gear/unit[{i}]/z-position"])
        except KeyError:
            break
    if len(z) < 3:
        return 0.0
    return (fdm["inertia/cg-z-in"] - sorted(z)[2]) * 0.0254


class TangentPlane:
    """Geodetic (rad, m) to NED (m) in the tangent plane at the start, on scalars (the
    guidance's position, every step; the same map as ``geodetic_to_ned``)."""

    def __init__(self, lat0, lon0, h0):
        self.o = self._ecef(lat0, lon0, h0)
        sl, cl, so, co = math.sin(lat0), math.cos(lat0), math.sin(lon0), math.cos(lon0)
        self.C = ((-sl * co, -sl * so, cl), (-so, co, 0.0), (-cl * co, -cl * so, -sl))

    @staticmethod
    def _ecef(lat, lon, h):
        sl, cl = math.sin(lat), math.cos(lat)
        N = E.A / math.sqrt(1.0 - E.E2 * sl * sl)
        return ((N + h) * cl * math.cos(lon), (N + h) * cl * math.sin(lon),
                (N * (1.0 - E.E2) + h) * sl)

    def __call__(self, lat, lon, h):
        x = self._ecef(lat, lon, h)
        d = (x[0] - self.o[0], x[1] - self.o[1], x[2] - self.o[2])
        return tuple(r[0] * d[0] + r[1] * d[1] + r[2] * d[2] for r in self.C)


def simulate_jsbsim(spec):
    """Fly ``spec`` (its start, maneuvers and rate) with JSBSim.

    A flight whose last segment is a landing touches down on a runway at the landing's
    height: the ground is put there when the landing segment begins (before, it lies
    far below the flight), and the landing's path is raised by the height of the centre
    of gravity above the main wheels, so that the wheels, not the centre of gravity, fly
    the glide slope and the flare.

    Parameters
    ----------
    spec : TrajectorySpec
        ``earth`` must be ``"wgs84"`` (JSBSim's Earth rotates and is round).

    Returns
    -------
    truth : dict of ndarray (n,)
        The columns of :data:`~uavfusion.pipeline.truth.flight.TRUTH_COLUMNS`, every
        ``1 / spec.rate_hz`` until the path's end (or the touchdown of a landing).
    forces : dict of ndarray (n,)
        :data:`~uavfusion.pipeline.truth.flight.FORCE_COLUMNS` (N, N m).
    info : dict
        ``ref``: the reference profile (:func:`~uavfusion.pipeline.truth.trajectory.profile`)
        whose ground path the autopilot followed; ``mass_kg`` (n,); ``path_index`` (n,)
        the path point abreast of the aircraft, ``cross_track_m`` (n,) the distance right of
        the path, ``height_error_m`` (n,) above it (the landing's raised path);
        ``touchdown`` the row of the touchdown (None: no landing).
    """
    if spec.earth != "wgs84":
        raise UavfusionError("dynamics = \"jsbsim\" needs earth = \"wgs84\" (JSBSim's Earth "
                             f"is round and rotates), got earth = {spec.earth!r}")
    phases, g_ref = compile_phases(spec)
    t_ref = np.arange(int(np.floor(duration(spec) * spec.rate_hz + 1e-9)) + 1) / spec.rate_hz
    ref = profile(spec, t_ref, phases, g_ref)
    # the spec's wind (steady with shear, turbulence, gusts) along the reference; its
    # profile flies relative to the air, so the airspeed is the ground velocity less the
    # steady wind
    yaw = quat_to_euler_fast(ref["q_nb"])[:, 2]
    wind = W.wind_field(spec, ref["t"], ref["h"], yaw, ref["v_n"])
    w_s = (W.steady(spec.wind, ref["h"] - W.ground_alt(spec))[0] if spec.wind is not None
           else np.zeros_like(wind))
    airspeed = np.linalg.norm(ref["v_n"] - w_s, axis=1)
    with tempfile.TemporaryDirectory(prefix="uavfusion-jsbsim-") as outdir:
        return _fly(spec, ref, wind, airspeed, outdir)


def simulate(spec, t_out, columns):
    """:func:`uavfusion.pipeline.truth.flight.simulate` for ``[vehicle] dynamics = "jsbsim"``:
    ``(truth, forces, ref)``, the truth with ``columns``; ``t_out`` (the reference's times)
    is not the truth's: the flight lasts as long as the path takes."""
    truth, forces, info = simulate_jsbsim(spec)
    missing = [c for c in columns if c not in truth]
    if missing:
        raise UavfusionError(f"JSBSim truth lacks columns {missing} (internal)")
    ref = {**info["ref"], "jsbsim_mass_kg": float(info["mass_kg"].mean())}
    return {c: truth[c] for c in columns}, forces, ref


def _fly(spec, ref, wind, airspeed, outdir):
    lands = spec.segments[-1].type == "landing"
    landing = ref["segment"] == len(spec.segments) - 1 if lands else np.zeros(len(ref["t"]),
                                                                                bool)
    runway = float(ref["h"][-1])
    below = float(ref["h"].min()) - 300.0  # the ground before any landing
    fdm = _fdm(spec, below, outdir, wind[0])
    lift = gear_height(fdm) if lands else 0.0
    ref = {**ref, "pos_n": ref["pos_n"] - np.where(landing, lift, 0.0)[:, None] * [0, 0, 1]}
    st = spec.start
    lat0, lon0, h0 = math.radians(st.lat_deg), math.radians(st.lon_deg), st.alt_m
    g = float(E.gravity(lat0, h0))
    path = Path(ref, airspeed)
    ap = Autopilot(fdm, 1.0 / spec.rate_hz, path, g)
    ned = TangentPlane(lat0, lon0, h0)
    in_landing = landing.tolist()
    n_max = int(MAX_DURATION * len(ref["t"])) + 1
    S, Fo = np.empty((n_max, 12)), np.empty((n_max, 7))
    J = np.empty(n_max, np.int64)
    k, ground, touchdown = 0, below, None
    n_ref = len(wind)
    gusty = bool(np.any(wind != wind[0]))
    w_l = (wind / FT).tolist()
    while True:
        if k:
            if gusty:  # the wind of this time of the flight (steady + turbulence + gusts)
                wk = w_l[min(k, n_ref - 1)]
                fdm["atmosphere/wind-north-fps"] = wk[0]
                fdm["atmosphere/wind-east-fps"] = wk[1]
                fdm["atmosphere/wind-down-fps"] = wk[2]
            fdm.run()  # the state at t_k (moved by the accelerations at t_k-1), its forces
        S[k], Fo[k] = _state(fdm), _forces(fdm)
        row = S[k]
        p_n = ned(row[0], row[1], row[2])
        cmd = ap.command(fdm, p_n, row[3:6].tolist())
        J[k] = path.j
        for name, c in zip(("aileron", "elevator", "rudder", "throttle"), cmd, strict=True):
            fdm[f"fcs/{name}-cmd-norm"] = c
        k += 1
        if in_landing[path.j] and ground != runway:
            ground = runway
            fdm["position/terrain-elevation-asl-ft"] = runway / FT
        if fdm["gear/wow"]:
            if not in_landing[path.j]:
                raise UavfusionError(f"the JSBSim {spec.vehicle.aircraft} touched the ground at "
                                     f"t = {k / spec.rate_hz:.1f} s of {spec.name}, before "
                                     "its landing")
            touchdown = k - 1
            break
        if path.done:
            break
        if k == n_max:
            raise UavfusionError(f"the JSBSim {spec.vehicle.aircraft} did not reach the end of "
                                 f"{spec.name} in {MAX_DURATION:g} x its planned time (a wind "
                                 f"too strong for a {st.speed_mps} m/s flight?)")
    S, Fo = S[:k], Fo[:k]
    t = np.arange(k) / spec.rate_hz
    lat, lon, h = S[:, 0], S[:, 1], S[:, 2]
    pos_n = geodetic_to_ned(lat, lon, h, lat0, lon0, h0)
    q = Rotation.from_euler("ZYX", S[:, [8, 7, 6]]).as_quat()
    q = q * np.where(q[:, 3:4] < 0, -1.0, 1.0)  # one hemisphere, w >= 0
    rpy = quat_to_euler_fast(q)
    f_b = Fo[:, 0:3] / Fo[:, 6:7]
    w_k = wind[np.minimum(np.arange(k), n_ref - 1)]
    cols = [t, *pos_n.T, *S[:, 3:6].T, *q.T, *rpy.T, *f_b.T, *S[:, 9:12].T,
            np.degrees(lat), np.degrees(lon), h, *w_k.T, *(S[:, 3:6] - w_k).T]
    truth = dict(zip([*TRUTH, *WIND], cols, strict=True))
    forces = dict(zip(FORCES, [t, *Fo[:, 0:3].T, *Fo[:, 3:6].T], strict=True))
    j = J[:k]
    chi = np.asarray(path.chi)[j]
    d = pos_n - ref["pos_n"][j]
    return truth, forces, {"ref": ref, "mass_kg": Fo[:, 6], "path_index": j,
                           "touchdown": touchdown,
                           "cross_track_m": -np.sin(chi) * d[:, 0] + np.cos(chi) * d[:, 1],
                           "height_error_m": -d[:, 2]}
