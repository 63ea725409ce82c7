"""WGS84 Earth model: geodetic <-> ECEF <-> local NED, normal gravity, Earth and transport rates.

All functions are batched: latitude/longitude/height arrays of shape ``(n,)`` and vectors of
shape ``(n, 3)`` (a single ``(3,)`` vector also works).  Angles in radians, lengths in metres.
"""

import numpy as np

A = 6378137.0  #: WGS84 semi-major axis (m)
F = 1.0 / 298.257223563  #: WGS84 flattening
E2 = F * (2.0 - F)  #: first eccentricity squared
B = A * (1.0 - F)  #: semi-minor axis (m)
OMEGA_IE = 7.292115e-5  #: Earth rotation rate (rad/s)
GM = 3.986004418e14  #: gravitational constant (m^3/s^2)
G_EQ = 9.7803253359  #: normal gravity at the equator (m/s^2)
G_POLE = 9.8321849378  #: normal gravity at the poles (m/s^2)
_K = B * G_POLE / (A * G_EQ) - 1.0  # Somigliana constant
_M = OMEGA_IE**2 * A**2 * B / GM


def radii(lat):
    """Meridian and transverse radii of curvature ``(R_N, R_E)`` (m) at latitude ``lat``."""
    s2 = np.sin(lat) ** 2
    w = np.sqrt(1.0 - E2 * s2)
    return A * (1.0 - E2) / w**3, A / w


def geodetic_to_ecef(lat, lon, h):
    """Geodetic (rad, rad, m) to ECEF position ``(n, 3)`` (m)."""
    lat, lon, h = np.broadcast_arrays(*(np.asarray(x, dtype=float) for x in (lat, lon, h)))
    _, r_e = radii(lat)
    cl = np.cos(lat)
    return np.stack(
        [(r_e + h) * cl * np.cos(lon), (r_e + h) * cl * np.sin(lon),
         (r_e * (1.0 - E2) + h) * np.sin(lat)],
        axis=-1,
    )


def ecef_to_geodetic(r_e):
    """ECEF ``(n, 3)`` (m) to geodetic ``(lat, lon, h)`` (rad, rad, m).

    Bowring's initial value refined by two Newton-style iterations: sub-millimetre
    everywhere from the Earth's centre region out to orbit.
    """
    r_e = np.asarray(r_e, dtype=float)
    x, y, z = r_e[..., 0], r_e[..., 1], r_e[..., 2]
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    ep2 = E2 / (1.0 - E2)
    theta = np.arctan2(z * A, p * B)
    lat = np.arctan2(z + ep2 * B * np.sin(theta) ** 3, p - E2 * A * np.cos(theta) ** 3)
    for _ in range(2):
        _, r_n = radii(lat)
        h = p * np.cos(lat) + z * np.sin(lat) - A * A / r_n
        lat = np.arctan2(z, p * (1.0 - E2 * r_n / (r_n + h)))
    _, r_n = radii(lat)
    h = p * np.cos(lat) + z * np.sin(lat) - A * A / r_n
    return lat, lon, h


def C_en(lat, lon):
    """Rotation matrices ``(n, 3, 3)`` taking NED vectors at (lat, lon) into ECEF."""
    lat, lon = np.broadcast_arrays(np.asarray(lat, float), np.asarray(lon, float))
    sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    return np.stack(
        [np.stack([-sl * co, -so, -cl * co], -1),
         np.stack([-sl * so, co, -cl * so], -1),
         np.stack([cl, np.zeros_like(cl), -sl], -1)],
        axis=-2,
    )


def geodetic_to_ned(lat, lon, h, lat0, lon0, h0):
    """Geodetic points to NED ``(n, 3)`` in the tangent plane at (lat0, lon0, h0)."""
    d_e = geodetic_to_ecef(lat, lon, h) - geodetic_to_ecef(lat0, lon0, h0)
    return d_e @ C_en(lat0, lon0)  # row-vector form of C_ne @ d_e


def ned_to_geodetic(pos_n, lat0, lon0, h0):
    """NED positions ``(n, 3)`` in the tangent plane at (lat0, lon0, h0) to geodetic."""
    r_e = geodetic_to_ecef(lat0, lon0, h0) + np.asarray(pos_n, float) @ C_en(lat0, lon0).T
    return ecef_to_geodetic(r_e)


def gravity(lat, h):
    """Normal gravity magnitude (m/s^2): Somigliana on the ellipsoid, second-order in height."""
    s2 = np.sin(lat) ** 2
    g0 = G_EQ * (1.0 + _K * s2) / np.sqrt(1.0 - E2 * s2)
    return g0 * (1.0 - 2.0 / A * (1.0 + F + _M - 2.0 * F * s2) * h + 3.0 / A**2 * h**2)


def gravity_n(lat, h):
    """Normal gravity vector in NED ``(n, 3)``; down component only (deflection ignored)."""
    g = np.asarray(gravity(lat, h), float)
    z = np.zeros_like(g)
    return np.stack([z, z, g], axis=-1)


def omega_ie_n(lat):
    """Earth rotation rate in NED ``(n, 3)`` (rad/s)."""
    lat = np.asarray(lat, float)
    return OMEGA_IE * np.stack([np.cos(lat), np.zeros_like(lat), -np.sin(lat)], axis=-1)


def omega_en_n(lat, h, v_n):
    """Transport rate ``(n, 3)`` (rad/s): rotation of NED over the ellipsoid at velocity v_n."""
    v_n = np.asarray(v_n, float)
    r_n, r_e = radii(lat)
    ve = v_n[..., 1]
    return np.stack(
        [ve / (r_e + h), -v_n[..., 0] / (r_n + h), -ve * np.tan(lat) / (r_e + h)], axis=-1
    )
