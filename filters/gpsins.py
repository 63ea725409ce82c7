"""The loosely coupled GPS/INS measurement models the INS filters (EKF, UKF) share.

Each model forms the innovation ``y = z - h(x)`` of one measurement against the nominal INS
state ``x`` (layout in :mod:`uavfusion.filters.ekf`) and the rows of ``H`` with
``y = H dx + v`` for the error state ``dx`` (estimate minus truth), so the EKF uses ``H``
directly and the UKF applies it to its error sigma points (the models are linear in the
error state).  ``tests/filters/test_gpsins.py`` checks every ``H`` against a numerical
Jacobian of the innovation.

Time of validity: the filters step at IMU times; a measurement valid ``late`` seconds
before the step it is fused at is compared with the state moved back by ``late`` (the
position by the velocity, the velocity by the acceleration, the heading by its rate), and
``H`` carries the ``dp = dp_k - late dv_k`` coupling.

Magnetometer: the heading is the body field levelled with the estimated roll and pitch,
``psi_m = dec - atan2(m_y, m_x)``, less the estimated yaw and heading bias.  Its exact
linearization is ``y = -dtheta_D + tan(I) (cos D dtheta_N + sin D dtheta_E) - db_mag``
(``I`` the inclination, ``D`` the declination): a levelled heading does not depend on the
pitch, but a tilt error turns the vertical field into the horizontal.  :func:`mag_heading`
returns the yaw/bias row ``H`` and the tilt coefficients ``h_t``; the filters fuse the exact
row ``H + h_t`` with the tilt *considered* (a Schmidt update: the gain's tilt rows are zero,
the covariance is updated for that gain), so the iron's heading error (which follows the
heading) corrects no tilt, while the tilt's uncertainty and its correlations enter the
innovation's covariance and the update as they are (a slowly varying tilt error is not
white noise to add to R).
"""

import numpy as np

from uavfusion.filters.aiding import Aiding, register
from uavfusion.filters.ins import quat_to_dcm, radii_h
from uavfusion.frames import earth as E
from uavfusion.frames.attitude import wrap_angle
from uavfusion.frames.jit import njit

# the error state (NS = 38, documented in filters.ekf) and the nominal state (NX = 39):
# pos 0-2, vel 3-5, q 6-9, ba 10-12, bg 13-15, M 16-24, Ma 25-33, bb 34, ge 35-37, mb 38
NS = 38
IP, IV, IA, IBA, IBG, ISG, ISA, IBB, IGE, IMB = 0, 3, 6, 9, 12, 15, 24, 33, 34, 37
NX = 39
XBA, XBG, XM, XMA, XBB, XGE, XMB = 10, 13, 16, 25, 34, 35, 38
#: the IMU error states (b_a, b_g, M_g, M_a), contiguous in both: x[XBA:XBA + NIMU] and
#: dx[IBA:IBA + NIMU]
NIMU = IBB - IBA

_A = E.A


@njit(cache=True)
def curvature_drop(n, e):
    """Height (m) of the origin's tangent plane above the ellipsoid's level surface at the
    horizontal offset ``(n, e)`` (m): ``(n^2 + e^2) / (2 a)``."""
    return (n ** 2 + e ** 2) / (2.0 * _A)


@njit(cache=True)
def ellipsoid_height(x, flat, origin_h):
    """The height (m above the ellipsoid) of the nominal position ``x[0:3]``: on a flat
    Earth (NED in the origin's tangent plane) ``origin_h - d`` plus the curvature drop,
    else the geodetic height."""
    if flat:
        return origin_h - x[2] + curvature_drop(x[0], x[1])
    return x[2]


@njit(cache=True)
def gps_fix(x, fix_p, fix_v, flat, late, acc_n, y, H):
    """Innovation ``y`` (6,) and rows ``H`` (6, NS) of a GPS fix.

    Parameters
    ----------
    x : (NX,) nominal state.  fix_p : (3,) the fix: NED metres on a flat Earth, else
        lat, lon (rad), height (m).  fix_v : (3,) NED velocity (m/s).
    late : s the fix's time of validity lies before the state's.  acc_n : (3,) the
        navigation-frame acceleration (m/s^2) used to move the velocity back.
    """
    if flat:
        for i in range(3):
            y[i] = fix_p[i] - (x[i] - late * x[3 + i]) - x[XGE + i]
    else:
        lat, h = x[0], x[2]
        rn, re = radii_h(lat, h)
        y[0] = (fix_p[0] - lat) * rn + late * x[3] - x[XGE]
        y[1] = (fix_p[1] - x[1]) * re * np.cos(lat) + late * x[4] - x[XGE + 1]
        y[2] = -(fix_p[2] - h) + late * x[5] - x[XGE + 2]
    for i in range(3):
        y[3 + i] = fix_v[i] - (x[3 + i] - late * acc_n[i])
    for r in range(6):
        for c in range(NS):
            H[r, c] = 0.0
    for i in range(3):
        H[i, IP + i] = -1.0
        H[i, IV + i] = late
        H[i, IGE + i] = -1.0
        H[3 + i, IV + i] = -1.0


@njit(cache=True)
def baro_height(x, alt, flat, origin_h, late, y, H):
    """Innovation ``y`` (1,) and row ``H`` (1, NS) of a barometric height ``alt`` (m above
    the ellipsoid, bias included).  On a flat Earth the height is measured from the
    ellipsoid, which lies below the origin's tangent plane by ``(n^2 + e^2) / (2 a)``."""
    hh = ellipsoid_height(x, flat, origin_h)
    y[0] = alt - (hh + late * x[5]) - x[XBB]
    for c in range(NS):
        H[0, c] = 0.0
    H[0, IP + 2] = 1.0
    H[0, IV + 2] = -late
    H[0, IBB] = -1.0
    if flat:  # the curvature drop grows with the horizontal offset
        H[0, IP] = -x[0] / _A
        H[0, IP + 1] = -x[1] / _A


@njit(cache=True)
def levelled_heading(q, m_b, dec):
    """The magnetic heading (rad) of the body field ``m_b`` (3,) levelled with the roll and
    pitch of ``q`` (scalar-last), declination ``dec`` added."""
    C = np.empty((3, 3))
    quat_to_dcm(q, C)
    pitch = -np.arcsin(min(1.0, max(-1.0, C[2, 0])))
    roll = np.arctan2(C[2, 1], C[2, 2])
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    mx = cp * m_b[0] + sp * sr * m_b[1] + sp * cr * m_b[2]
    my = cr * m_b[1] - sr * m_b[2]
    return dec - np.arctan2(my, mx)


@njit(cache=True)
def yaw_of(q):
    """ZYX yaw (rad) of ``q`` (scalar-last)."""
    x, y, z, w = q[0], q[1], q[2], q[3]
    return np.arctan2(2.0 * (x * y + z * w), 1.0 - 2.0 * (y * y + z * z))


@njit(cache=True)
def mag_heading(x, m_b, dec, tan_incl, late, yaw_rate, y, H, h_tilt):
    """Innovation ``y`` (1,), the decoupled row ``H`` (1, NS) and the tilt coefficients
    ``h_tilt`` (2,) of a magnetometer heading (see the module docstring): the exact row is
    ``H`` plus ``h_tilt`` on ``(dtheta_N, dtheta_E)``.

    ``tan_incl``: tangent of the field's inclination (down positive), ``dec`` the
    declination; ``h_tilt = tan(I) (cos, sin)(dec - b_mag)``.  ``yaw_rate`` (rad/s)
    moves the heading back by ``late`` seconds."""
    psi_m = levelled_heading(x[6:10], m_b, dec)
    y[0] = wrap_angle(psi_m - (yaw_of(x[6:10]) - late * yaw_rate) - x[XMB])
    for c in range(NS):
        H[0, c] = 0.0
    H[0, IA + 2] = -1.0
    H[0, IMB] = -1.0
    # the tilt turns the vertical field into the horizontal one along its azimuth, which
    # the heading bias moves off the declination
    h_tilt[0] = tan_incl * np.cos(dec - x[XMB])
    h_tilt[1] = tan_incl * np.sin(dec - x[XMB])


def field_angles(mag_field_n):
    """Declination (rad) and ``tan`` of the inclination of a NED field (3,), or (0, 0)."""
    if mag_field_n is None:
        return 0.0, 0.0
    m = np.asarray(mag_field_n, float)
    h = float(np.hypot(m[0], m[1]))
    return float(np.arctan2(m[1], m[0])), float(m[2] / max(h, 1e-12))


@njit(cache=True)
def level_from_gravity(x, f_b, y, H):
    """Innovation ``y`` (2,) and rows ``H`` (2, NS) of the accelerometer taken as gravity:
    the horizontal specific force in n is zero for an unaccelerated vehicle, ``y = -f_n``
    (N, E), its acceleration the noise.  What an AHRS levels with; the INS filters fuse it
    when they have no GPS, so that the tilt stays observable without a velocity reference.

    ``f_b`` (3,): the accelerometer sample (m/s^2); the bias of ``x`` is taken out."""
    C = np.empty((3, 3))
    quat_to_dcm(x[6:10], C)
    fn = np.zeros(3)
    for i in range(3):
        for j in range(3):
            fn[i] += C[i, j] * (f_b[j] - x[XBA + j])
    y[0], y[1] = -fn[0], -fn[1]
    for r in range(2):
        for c in range(NS):
            H[r, c] = 0.0
    # y = -a + f_n x dtheta + C dba: the rows N, E of [f_n x] and of C
    H[0, IA + 1], H[0, IA + 2] = -fn[2], fn[1]
    H[1, IA + 0], H[1, IA + 2] = fn[2], -fn[0]
    for j in range(3):
        H[0, IBA + j] = C[0, j]
        H[1, IBA + j] = C[1, j]


@njit(cache=True)
def level_variance(f_b, g, sigma):
    """Noise variance ((m/s^2)^2) of :func:`level_from_gravity` for the sample ``f_b``:
    ``sigma^2`` plus ``max(0, |f|^2 - g^2)``, the horizontal acceleration's square when the
    vertical one is zero (exact for a coordinated turn: ``|f| = g / cos phi``, horizontal
    ``g tan phi``); a maneuver shows in the specific force's magnitude."""
    m2 = f_b[0] ** 2 + f_b[1] ** 2 + f_b[2] ** 2
    return sigma * sigma + max(m2 - g * g, 0.0)


@njit(cache=True)
def range_to_ground(x, r, flat, origin_h, ground_h, late, y, H):
    """Innovation ``y`` (1,) and row ``H`` (1, NS) of a downward rangefinder's range ``r``
    (m) along the body z axis to level ground at ``ground_h`` (m above the ellipsoid).

    The range is the height above the ground over the cosine of the tilt,
    ``r = (h - ground_h) / c`` with ``c = C_nb[2, 2]`` the body z axis's down component
    (the height as :func:`baro_height` has it, moved back by ``late``; the attitude is not
    moved back: ``late`` is below one IMU step, 10 ms at 100 Hz, in which a 0.3 rad/s roll
    tilts the beam by 3 mrad, 0.1 % of the range at 20 deg of bank).  A tilt error
    ``dtheta`` changes ``c`` by ``dtheta_N u_E - dtheta_E u_N`` (``u = C_nb[:, 2]``)."""
    C = np.empty((3, 3))
    quat_to_dcm(x[6:10], C)
    c = max(C[2, 2], 1e-3)
    a = ellipsoid_height(x, flat, origin_h) + late * x[5] - ground_h
    y[0] = r - a / c
    for j in range(NS):
        H[0, j] = 0.0
    H[0, IP + 2] = 1.0 / c
    H[0, IV + 2] = -late / c
    if flat:
        H[0, IP] = -x[0] / (_A * c)
        H[0, IP + 1] = -x[1] / (_A * c)
    H[0, IA] = a / (c * c) * C[1, 2]
    H[0, IA + 1] = -a / (c * c) * C[0, 2]


# ---- the aiding sensors, declared once (filters.aiding) ----------------------------------

_E3 = np.zeros((0, 3))


def _stack(tab, cols):
    return np.column_stack([tab[c] for c in cols])


def _measure_gps(st, v, v2, late, z, H):
    gps_fix(st.x, v, v2, st.flat, late, st.gps_acc_n(), z, H)


def _measure_baro(st, v, v2, late, z, H):
    baro_height(st.x, v, st.flat, st.origin_h, late, z, H)


def _measure_mag(st, v, v2, late, z, H):
    h_tilt = np.empty(2)
    mag_heading(st.x, v, st.dec, st.tan_incl, late, st.heading_rate(), z, H, h_tilt)
    H[0, IA], H[0, IA + 1] = h_tilt  # the exact row, the tilt considered (Schmidt)
    return IA, IA + 2


def _measure_range(st, v, v2, late, z, H):
    range_to_ground(st.x, v, st.flat, st.origin_h, st.assumed_of("rangefinder")["ground"], late,
                    z, H)


register(Aiding(
    name="gps", dim=6, kernel=True, value_shape=(3,),
    columns=("lat", "lon", "alt", "pos_n", "pos_e", "pos_d", "vel_n", "vel_e", "vel_d"),
    innovations=("gps_innov_pos_n", "gps_innov_pos_e", "gps_innov_pos_d", "gps_innov_vel_n",
                 "gps_innov_vel_e", "gps_innov_vel_d"),
    stream=lambda tab: dict(
        t=tab["t"], pos=_stack(tab, ("pos_n", "pos_e", "pos_d")),
        llh=np.column_stack([np.radians(tab["lat"]), np.radians(tab["lon"]), tab["alt"]]),
        vel=_stack(tab, ("vel_n", "vel_e", "vel_d"))),
    values=lambda s, flat: (s["pos"] if flat else s["llh"], s["vel"]),
    measure=_measure_gps))
register(Aiding(
    name="baro", dim=1, kernel=True, value_shape=(), columns=("alt",), innovations=("baro_innov",),
    stream=lambda tab: dict(t=tab["t"], alt=tab["alt"]),
    values=lambda s, flat: (s["alt"], _E3), measure=_measure_baro))
register(Aiding(
    name="mag", dim=1, kernel=True, value_shape=(3,), columns=("mag_x", "mag_y", "mag_z"),
    innovations=("mag_innov",),
    stream=lambda tab: dict(t=tab["t"], mag=_stack(tab, ("mag_x", "mag_y", "mag_z"))),
    values=lambda s, flat: (s["mag"], _E3), measure=_measure_mag))


def _range_stream(tab):
    r = np.asarray(tab["range"], float)
    ok = np.isfinite(r)  # no return: out of range
    return dict(t=np.asarray(tab["t"], float)[ok], range=r[ok])


def _range_assumed(p):
    if p is None:
        return {"sigma": 0.05, "ground": 0.0, "latency": 0.0, "scale": 0.0}
    q = p.quantization_m
    return {"sigma": float(np.sqrt(p.noise_sigma_m**2 + q**2 / 12)),
            "ground": float(p.ground_alt_m), "latency": float(p.latency_s),
            "scale": float(p.scale_sigma)}


def _range_notes(a):
    if not a.get("scale"):
        return []
    return [f"rangefinder: its scale error (1 sigma {a['scale']:g}) is not estimated; the "
            f"height it gives is biased by up to that fraction of the range while its sigma "
            f"claims the noise's: the height's NEES is not a consistency test"]


register(Aiding(
    name="rangefinder", dim=1, value_shape=(), columns=("range",),
    innovations=("rangefinder_innov",),
    stream=_range_stream, values=lambda s, flat: (s["range"], _E3), measure=_measure_range,
    assume=_range_assumed, notes=_range_notes,
    noise=lambda a, scale_r: np.array([[max(a["sigma"], 1e-3) ** 2 * scale_r]])))
