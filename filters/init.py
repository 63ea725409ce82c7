"""Initial navigation state from the first measurements (never from the truth).

Position and velocity from the first GPS fix (or, with none, the origin held loosely), roll
and pitch from the mean specific force
of the first half second (the vehicle is assumed unaccelerated then), heading from the
magnetometer when it is fused or when the vehicle is too slow for a GPS course (< 3 m/s),
else from the GPS course.  The returned sigmas are what a filter
should put in P0.
"""

import numpy as np

from uavfusion.frames import UavfusionError
from uavfusion.frames import earth as E
from uavfusion.frames.attitude import quat_from_euler_zyx


def initial_state(streams, assumed, use_mag, no_gps_sigma_h=10.0):
    """``dict(t0, pos (3,), llh (3,), vel (3,), q (4,), sig_pos (3,), sig_vel, sig_rp, sig_yaw,
    gps_t, yaw, f_level)``.

    The state is valid at ``t0``, the first IMU step at or after the first GPS fix, the fix
    moved forward to it by its velocity; ``gps_t`` is that fix's time (the filter must not
    fuse it again).  Without a GPS fix the horizontal position is the origin's, with sigma
    ``no_gps_sigma_h`` (m), the height the first baro sample's and the velocity zero
    (``gps_t`` is NaN).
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
        rn, re = E.radii(llh[0])
        llh += late * np.array([vel[0] / (rn + llh[2]),
                                vel[1] / ((re + llh[2]) * np.cos(llh[0])), -vel[2]])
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
    if have_mag and (use_mag or speed <= 3.0):  # no usable course: the magnetometer
        mt = streams.mag["t"]
        a = min(int(np.searchsorted(mt, t0 - 1e-9)), len(mt) - 1)
        m = streams.mag["mag"][a:max(a + 1, int(np.searchsorted(mt, t0 + 0.5)))].mean(0)
        cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
        mx = cp * m[0] + sp * sr * m[1] + sp * cr * m[2]
        my = cr * m[1] - sr * m[2]
        dec = np.arctan2(streams.mag_field_n[1], streams.mag_field_n[0])
        yaw = float(dec - np.arctan2(my, mx))
        sig_yaw = float(np.hypot(assumed.mag_heading_bias_init, np.radians(2.0)))
    elif speed > 3.0:
        yaw = float(np.arctan2(vel[1], vel[0]))  # course: heading if there is no sideslip
        sig_yaw = float(np.hypot(assumed.gps_vel_sigma / speed, np.radians(3.0)))
    else:
        sig_yaw = np.pi
    q = quat_from_euler_zyx(roll, pitch, yaw)
    return dict(t0=t0, pos=pos, llh=llh, vel=vel, q=q, sig_pos=np.array([sig_h, sig_h, sig_v]),
                sig_vel=sig_vel, sig_rp=sig_rp, sig_yaw=sig_yaw, gps_t=t_fix, yaw=yaw,
                f_level=None if imu is None else f)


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
