"""JSBSim aircraft as a truth source (``[vehicle] dynamics = "jsbsim"``, optional extra
``uavfusion[jsbsim]``).

The spec's maneuvers or waypoints are first compiled into the kinematic reference flight
(:mod:`~uavfusion.pipeline.truth.trajectory`); one of the aircraft the ``jsbsim`` package
ships (``aircraft``, default ``c172x``) then chases it: the model's own autopilot
(``c172ap``: heading hold by bank, altitude hold by pitch) gets the reference heading and
altitude ``LEAD_S`` ahead, the heading corrected by ``atan(cross-track / L1_M)``, and a PI
loop of ours sets the throttle for the reference airspeed less the along-track error / 20 s.
The wind of the spec (steady, turbulence, gusts, sampled along the reference) is passed to
JSBSim's atmosphere every step, so it is flown: the aircraft is carried and buffeted by it.

JSBSim integrates at ``1 / rate_hz`` with third-order Adams-Bashforth for rates and
positions (its default second-order scheme leaves 5e-3 m/s^2 between ``dv/dt`` and the
specific force); ``WARMUP_S`` of flight before ``t = 0`` let the trim and the integrator
settle.  The truth table takes JSBSim's geodetic position, NED velocity and attitude, the
specific force ``(aero + propulsion + ground forces) / m`` at the CG and the inertial body
rates; the forces file ``m f_b`` and JSBSim's total moments.  JSBSim's gravity (WGS84 J2)
and our normal gravity agree to the 1e-4 m/s^2 the self-consistency test sees.
"""

import contextlib
import io
import math
import os
import sys
import tempfile

import numpy as np

from uavfusion.frames import UavfusionError
from uavfusion.frames import earth as E
from uavfusion.frames.attitude import quat_to_euler_fast
from uavfusion.pipeline.truth import trajectory as fixed_wing
from uavfusion.pipeline.truth.kinematics import geodetic_to_ned
from uavfusion.pipeline.truth.wind import wind_field

FT, LBF, LBFFT = 0.3048, 4.4482216152605, 1.3558179483314
LEAD_S, WARMUP_S, L1_M = 2.0, 5.0, 150.0
AB3 = 3  # JSBSim integrator id: Adams-Bashforth 3
PROPS = ["position/lat-geod-rad", "position/long-gc-rad", "position/geod-alt-ft",
         "velocities/v-north-fps", "velocities/v-east-fps", "velocities/v-down-fps",
         "attitude/phi-rad", "attitude/theta-rad", "attitude/psi-rad",
         "forces/fbx-total-lbs", "forces/fby-total-lbs", "forces/fbz-total-lbs",
         "velocities/pi-rad_sec", "velocities/qi-rad_sec", "velocities/ri-rad_sec",
         "moments/l-total-lbsft", "moments/m-total-lbsft", "moments/n-total-lbsft",
         "inertia/mass-slugs", "velocities/vt-fps"]


def _jsbsim():
    try:
        import jsbsim
    except ImportError:
        raise UavfusionError("`dynamics = \"jsbsim\"` needs the jsbsim package: "
                             "pip install uavfusion[jsbsim]") from None
    return jsbsim


@contextlib.contextmanager
def _quiet():
    """Send the C library's stdout to /dev/null (JSBSim prints a banner when it starts and
    notes while loading a model; the CLI's ``--json`` output must stay JSON)."""
    sys.stdout.flush()
    saved = os.dup(1)
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        with contextlib.redirect_stdout(io.StringIO()):  # jsbsim forwards cout to Python
            yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(null)
        os.close(saved)


def _quat_from_euler(phi, theta, psi):
    """``q_nb`` [x, y, z, w] of ZYX Euler angles (n,)."""
    cr, sr = np.cos(phi / 2), np.sin(phi / 2)
    cp, sp = np.cos(theta / 2), np.sin(theta / 2)
    cy, sy = np.cos(psi / 2), np.sin(psi / 2)
    return np.stack([sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy], axis=1)


def simulate(spec, t_out, columns):
    """Fly the spec in JSBSim; returns ``(truth, forces, reference profile)`` like
    :func:`uavfusion.pipeline.truth.flight.simulate` (``columns``: its truth columns)."""
    with _quiet(), tempfile.TemporaryDirectory() as scratch:
        return _simulate(spec, t_out, columns, scratch)


def _simulate(spec, t_out, columns, scratch):
    jsbsim = _jsbsim()
    st = spec.start
    dt = 1.0 / spec.rate_hz
    ref = fixed_wing.profile(spec, t_out)
    n = len(t_out)
    lead = min(int(round(LEAD_S / dt)), n - 1)
    idx = np.minimum(np.arange(n) + lead, n - 1)
    yaw_ref = quat_to_euler_fast(ref["q_nb"])[:, 2]  # the heading, crabbed in wind
    hdg_ref = np.degrees(yaw_ref)[idx]
    alt_ref_ft = ref["h"][idx] / FT
    v_ref = np.linalg.norm(ref["v_n"], axis=1)[idx] if spec.wind is None else None
    if v_ref is None:  # airspeed: the reference's ground velocity less the steady wind
        from uavfusion.pipeline.truth import wind as W
        w_s = W.steady(spec.wind, ref["h"] - W.ground_alt(spec))[0]  # at the reference
        v_ref = np.linalg.norm(ref["v_n"] - w_s, axis=1)[idx]
    wind = wind_field(spec, t_out, ref["h"], yaw_ref, ref["v_n"])
    course = np.arctan2(ref["v_n"][:, 1], ref["v_n"][:, 0])

    fdm = jsbsim.FGFDMExec(None)
    fdm.set_debug_level(0)
    fdm.set_output_path(scratch)  # the model's output.xml writes JSBout*.csv there
    loaded = fdm.load_model(spec.vehicle.aircraft)
    if not loaded:
        raise UavfusionError(f"`aircraft` in [vehicle]: JSBSim has no model "
                             f"{spec.vehicle.aircraft!r}")
    fdm.set_dt(dt)
    for kind in ("rate", "position"):
        for axis in ("rotational", "translational"):
            fdm[f"simulation/integrator/{kind}/{axis}"] = AB3
    # start WARMUP_S back along the initial heading, so that t = 0 is at the spec's start
    lat0, lon0, h0 = np.radians(st.lat_deg), np.radians(st.lon_deg), st.alt_m
    r_n, r_e = E.radii(lat0)
    back = st.speed_mps * WARMUP_S
    psi0 = np.radians(st.heading_deg)
    fdm["ic/lat-geod-deg"] = st.lat_deg - np.degrees(back * np.cos(psi0) / (r_n + h0))
    fdm["ic/long-gc-deg"] = st.lon_deg - np.degrees(back * np.sin(psi0) / ((r_e + h0)
                                                                           * np.cos(lat0)))
    fdm["ic/h-sl-ft"] = st.alt_m / FT
    fdm["ic/vt-fps"] = st.speed_mps / FT
    fdm["ic/psi-true-deg"] = st.heading_deg
    fdm.run_ic()
    fdm["propulsion/set-running"] = -1
    fdm["fcs/mixture-cmd-norm"] = 1.0
    try:
        fdm.do_trim(1)
    except Exception as exc:  # jsbsim raises its own TrimFailureError
        raise UavfusionError(f"[start]: JSBSim cannot trim the {spec.vehicle.aircraft} at "
                             f"{st.speed_mps} m/s and {st.alt_m} m ({exc})") from None
    fdm["ap/heading_hold"], fdm["ap/altitude_hold"] = 1, 1
    pm = fdm.get_property_manager()
    nodes = [pm.get_node(p) for p in PROPS]
    thr = pm.get_node("fcs/throttle-cmd-norm")
    hdg, alt = pm.get_node("ap/heading_setpoint"), pm.get_node("ap/altitude_setpoint")
    wn, we, wd = (pm.get_node(f"atmosphere/wind-{c}-fps") for c in ("north", "east", "down"))
    throttle0, integ = float(thr.get_double_value()), 0.0
    out = np.empty((n, len(PROPS)))
    warm = int(round(WARMUP_S / dt))
    # the loop runs once per step: plain floats and math, no numpy scalars
    kn, ke = r_n + h0, (r_e + h0) * math.cos(lat0)
    ref_n, ref_e = ref["pos_n"][:, 0].tolist(), ref["pos_n"][:, 1].tolist()
    cos_c, sin_c = np.cos(course).tolist(), np.sin(course).tolist()
    hdg_l, alt_l, v_l = hdg_ref.tolist(), alt_ref_ft.tolist(), v_ref.tolist()
    w_l = (wind / FT).tolist()
    lat_nd, lon_nd, vt_nd = nodes[0], nodes[1], nodes[-1]
    for k in range(-warm, n):
        j = k if k > 0 else 0
        # guidance: back onto the reference track (cross-track through the heading, L1
        # style; along-track through the airspeed)
        d_n = (lat_nd.get_double_value() - lat0) * kn - ref_n[j]
        d_e = (lon_nd.get_double_value() - lon0) * ke - ref_e[j]
        c, s_ = cos_c[j], sin_c[j]
        cross, along = -s_ * d_n + c * d_e, c * d_n + s_ * d_e
        hdg.set_double_value((hdg_l[j] - math.degrees(math.atan(cross / L1_M))) % 360.0)
        alt.set_double_value(alt_l[j])
        wj = w_l[j]
        wn.set_double_value(wj[0])
        we.set_double_value(wj[1])
        wd.set_double_value(wj[2])
        err = v_l[j] - min(max(along / 20.0, -5.0), 5.0) - vt_nd.get_double_value() * FT
        integ = min(max(integ + err * dt, -20.0), 20.0)
        thr.set_double_value(min(max(throttle0 + 0.05 * err + 0.01 * integ, 0.0), 1.0))
        if k >= 0:
            out[k] = [nd.get_double_value() for nd in nodes]
        if not fdm.run():
            raise UavfusionError("JSBSim stopped the simulation")
    lat, lon, h = out[:, 0], out[:, 1], out[:, 2] * FT
    if np.any(h - ref["h"].min() < -500):
        raise UavfusionError("the JSBSim aircraft lost the reference flight (500 m below it)")
    pos_n = geodetic_to_ned(lat, lon, h, lat0, lon0, h0)
    v_n = out[:, 3:6] * FT
    q = _quat_from_euler(out[:, 6], out[:, 7], out[:, 8])
    q = q * np.where(q[:, 3:4] < 0, -1.0, 1.0)
    rpy = quat_to_euler_fast(q)
    mass = out[:, 18] * 14.593902937
    f_b = out[:, 9:12] * LBF / mass[:, None]
    M_b = out[:, 15:18] * LBFFT
    cols = [t_out, *pos_n.T, *v_n.T, *q.T, *rpy.T, *f_b.T, *out[:, 12:15].T,
            np.degrees(lat), np.degrees(lon), h, *wind.T, *(v_n - wind).T]
    truth = dict(zip(columns, cols, strict=True))
    F_b = f_b * mass[:, None]
    forces = dict(zip(["t", "F_x", "F_y", "F_z", "M_x", "M_y", "M_z"],
                      [t_out, *F_b.T, *M_b.T], strict=True))
    ref["jsbsim_mass_kg"] = float(mass.mean())
    ref["g_check"] = E.gravity(lat, h)
    return truth, forces, ref
