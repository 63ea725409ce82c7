"""Initial navigation state from the first measurements (never from the truth).

Position and velocity from the first GPS fix (or, with none, the origin held loosely), roll
and pitch from the mean specific force
of the first half second (the vehicle is assumed unaccelerated then), heading from the
magnetometer when it is fused or when the vehicle is too slow for a GPS course (< 3 m/s),
else from the GPS course.  The returned sigmas are what a filter
should put in P0.
"""

import numpy as np

from uavfusion.filters.gpsins import field_angles, levelled_heading
from uavfusion.filters.ins import radii_h
from uavfusion.frames import UavfusionError
from uavfusion.frames.attitude import quat_from_euler_zyx, wrap_pi


def initial_state(streams, assumed, use_mag, no_gps_sigma_h=100.0, wind_sigma=0.0):
    """``dict(t0, pos (3,), llh (3,), vel (3,), q (4,), sig_pos (3,), sig_vel, sig_rp, sig_yaw,
    gps_t, yaw, f_level)``.

    The state is valid at ``t0``, the first IMU step at or after the first GPS fix, the fix
    moved forward to it by its velocity; ``gps_t`` is that fix's time (the filter must not
    fuse it again).  Without a GPS fix the horizontal position is the origin's, with sigma
    ``no_gps_sigma_h`` (m), the height the first baro sample's and the velocity zero
    (``gps_t`` is NaN).  ``wind_sigma`` (m/s, per horizontal axis): the unknown wind a
    heading from the GPS course allows for (:func:`heading`).
    """
    imu, gps = streams.imu, streams.gps
    t_first = float(imu["t"][0]) if imu is not None else float(streams.step_times[0])
    sig_h = np.hypot(assumed.gps_pos_white_h, assumed.gps_gm_h)
    sig_v = np.hypot(assumed.gps_pos_white_v, assumed.gps_gm_v)
    sig_vel = max(assumed.gps_vel_sigma, 0.05)
    if gps is not None and len(gps["t"]) and gps["t"][-1] >= t_first - 1e-9:
        j = int(np.searchsorted(gps["t"], t_first - 1e-9))
        t_fix = float(gps["t"][j])
        t0 = t_fix
        if imu is not None:
            t0 = float(imu["t"][min(np.searchsorted(imu["t"], t_fix - 1e-9), len(imu["t"]) - 1)])
        late = t0 - t_fix  # the fix moved forward to the first step at or after it
        vel = gps["vel"][j].copy()
        pos = gps["pos"][j] + vel * late
        llh = gps["llh"][j].copy()
        rn, re = radii_h(llh[0], llh[2])
        llh += late * np.array([vel[0] / rn, vel[1] / (re * np.cos(llh[0])), -vel[2]])
    else:
        if gps is not None and len(gps["t"]):
            raise UavfusionError("cannot initialize the filter: no GPS fix after its start")
        t0, t_fix = t_first, float("nan")
        lat0, lon0, h0 = streams.origin
        h = h0
        baro = streams.baro
        if baro is not None and len(baro["t"]):
            h = float(baro["alt"][min(np.searchsorted(baro["t"], t0), len(baro["t"]) - 1)])
        pos, llh, vel = np.array([0.0, 0.0, h0 - h]), np.array([lat0, lon0, h]), np.zeros(3)
        sig_h, sig_v = no_gps_sigma_h, max(assumed.baro_bias_init, 1.0)
        sig_vel = 3.0
    roll = pitch = yaw = 0.0
    sig_rp = np.radians(30.0)
    if imu is not None:
        k = (imu["t"] >= t0 - 1e-9) & (imu["t"] <= t0 + 0.5)
        f = imu["acc"][k].mean(axis=0)
        roll, pitch = level(f)
        sig_rp = float(np.hypot(assumed.accel_bias_init / 9.81, np.radians(1.0)))
    speed = float(np.hypot(vel[0], vel[1]))
    have_mag = streams.mag is not None and len(streams.mag["t"]) and \
        streams.mag_field_n is not None
    use_mag = have_mag and (use_mag or speed <= 3.0)  # no usable course: the magnetometer
    yaw, sig_yaw = heading(streams, t0, roll, pitch, vel, assumed, use_mag, wind_sigma)
    sig_level = 0.0
    acc = gps_acceleration(gps, t0, assumed.gps_vel_sigma)
    if imu is not None and acc is not None:
        g = 9.80665
        if sig_yaw < np.radians(30.0):
            # in flight (a restart after a gap, a log that starts in a turn) the specific
            # force is not gravity: level with the GPS acceleration taken out
            roll, pitch = level_in_motion(f, acc[0] - np.array([0.0, 0.0, g]), yaw)
            if use_mag:
                yaw, sig_yaw = heading(streams, t0, roll, pitch, vel, assumed, use_mag,
                                       wind_sigma)
            sig_level = acc[1] / g
        else:  # with no heading the acceleration cannot be put in the body frame
            sig_level = float(np.hypot(acc[1], np.linalg.norm(acc[0][:2]))) / g
    q = quat_from_euler_zyx(roll, pitch, yaw)
    return dict(t0=t0, pos=pos, llh=llh, vel=vel, q=q, sig_pos=np.array([sig_h, sig_h, sig_v]),
                sig_vel=sig_vel, sig_rp=sig_rp, sig_yaw=sig_yaw, gps_t=t_fix, yaw=yaw,
                f_level=None if imu is None else f, sig_level=sig_level,
                height_from_baro=not np.isfinite(t_fix) and streams.baro is not None and
                len(streams.baro["t"]) > 0)


def heading(streams, t0, roll, pitch, vel, assumed, use_mag, wind_sigma=0.0):
    """Initial yaw and its sigma (rad): the magnetometer's levelled heading over the first
    half second, else the GPS course above 3 m/s, else unknown (sigma pi).

    The course is the heading of the velocity over the ground; the nose points along the
    velocity through the air.  A wind ``w`` across the track turns them apart by the crab
    angle ``atan(w / v)``: with the wind unknown, of sigma ``wind_sigma`` (m/s) across the
    track, the course's sigma includes ``atan(wind_sigma / v)`` (a 10 m/s crosswind at
    60 m/s is 9.5 deg; 3 deg alone made that start a 3-sigma heading error)."""
    speed = float(np.hypot(vel[0], vel[1]))
    if use_mag:
        mt = streams.mag["t"]
        a = min(int(np.searchsorted(mt, t0 - 1e-9)), len(mt) - 1)
        m = streams.mag["mag"][a:max(a + 1, int(np.searchsorted(mt, t0 + 0.5)))].mean(0)
        dec, _ = field_angles(streams.mag_field_n)
        psi = levelled_heading(quat_from_euler_zyx(roll, pitch, 0.0), m, dec)
        return float(psi), float(np.hypot(assumed.mag_heading_bias_init, np.radians(2.0)))
    if speed > 3.0:  # course: heading if there is no sideslip
        crab = np.arctan2(wind_sigma, speed)
        return float(np.arctan2(vel[1], vel[0])), float(np.sqrt(
            (assumed.gps_vel_sigma / speed) ** 2 + np.radians(3.0) ** 2 + crab**2))
    return 0.0, np.pi


def gps_acceleration(gps, t0, sigma_v, window_s=1.0):
    """``(a_n (3,), sigma (m/s^2))``: the GPS velocity's change over ``window_s`` from
    ``t0``, or None where it is not above three times its noise (an unaccelerated start,
    or too few fixes)."""
    if gps is None or len(gps["t"]) < 2:
        return None
    k = np.flatnonzero((gps["t"] >= t0 - 1e-9) & (gps["t"] <= t0 + window_s + 1e-9))
    if len(k) < 2 or gps["t"][k[-1]] - gps["t"][k[0]] < 0.3:
        return None
    dt = gps["t"][k[-1]] - gps["t"][k[0]]
    a = (gps["vel"][k[-1]] - gps["vel"][k[0]]) / dt
    sigma = np.sqrt(2.0) * max(sigma_v, 0.05) / dt
    return (a, float(sigma)) if np.linalg.norm(a) > 3.0 * sigma else None


def level_in_motion(f_b, f_n, yaw):
    """Roll and pitch (rad) that rotate the body specific force ``f_b`` (3,) onto its
    navigation-frame value ``f_n`` (3,) at heading ``yaw``: ``Ry(pitch) Rx(roll) f_b`` along
    ``Rz(-yaw) f_n``.  With ``f_n = (0, 0, -g)`` this is :func:`level`."""
    u = f_b / np.linalg.norm(f_b)
    c, s = np.cos(yaw), np.sin(yaw)
    w = np.array([c * f_n[0] + s * f_n[1], -s * f_n[0] + c * f_n[1], f_n[2]])
    w /= np.linalg.norm(w)
    # x of Ry(-p) w is the x of u: w_x cos p - w_z sin p = u_x
    r_, phi = np.hypot(w[0], w[2]), np.arctan2(w[2], w[0])
    p0 = level(f_b)[1]
    cands = [s_ * np.arccos(np.clip(u[0] / r_, -1.0, 1.0)) - phi for s_ in (1.0, -1.0)]
    pitch = min(cands, key=lambda p: abs(wrap_pi(p - p0)))
    cp, sp = np.cos(pitch), np.sin(pitch)
    v = np.array([cp * w[0] - sp * w[2], w[1], sp * w[0] + cp * w[2]])  # Ry(-p) w
    roll = np.arctan2(v[2], v[1]) - np.arctan2(u[2], u[1])
    return float(wrap_pi(roll)), float(wrap_pi(pitch))


def level(f):
    """Roll and pitch (rad) that align the measured specific force ``f`` (3,) with -down."""
    return (float(np.arctan2(-f[1], -f[2])), float(np.arctan2(f[0], np.hypot(f[1], f[2]))))


def leveling_jacobian(f, yaw):
    """``d theta_n / d f`` (3, 3): how an error in the leveling specific force tilts the
    initial attitude (n-frame small angles at heading ``yaw``)."""
    J = np.zeros((2, 3))
    for i in range(3):
        d = np.zeros(3)
        d[i] = 1e-6 * max(1.0, np.linalg.norm(f))
        J[:, i] = (np.subtract(level(f + d), level(f - d))) / (2 * d[i])
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.array([[c, -s], [s, c], [0.0, 0.0]])  # roll and pitch axes in n
    return T @ J
