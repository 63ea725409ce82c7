import numpy as np

from uavfusion.frames import earth as E


def test_ecef_known_points():
    r = E.geodetic_to_ecef(0.0, 0.0, 0.0)
    np.testing.assert_allclose(r, [E.A, 0, 0], atol=1e-9)
    r = E.geodetic_to_ecef(np.pi / 2, 0.0, 100.0)
    np.testing.assert_allclose(r, [0, 0, E.B + 100.0], atol=1e-6)


def test_geodetic_ecef_round_trip():
    rng = np.random.default_rng(1)
    lat = rng.uniform(-1.55, 1.55, 1000)
    lon = rng.uniform(-np.pi, np.pi, 1000)
    h = rng.uniform(-500, 50_000, 1000)
    lat2, lon2, h2 = E.ecef_to_geodetic(E.geodetic_to_ecef(lat, lon, h))
    np.testing.assert_allclose(lat2, lat, atol=1e-12)
    np.testing.assert_allclose(lon2, lon, atol=1e-12)
    np.testing.assert_allclose(h2, h, atol=1e-6)


def test_ned_round_trip_and_axes():
    lat0, lon0, h0 = np.radians(40.4), np.radians(-3.6), 600.0
    _, r_e = E.radii(lat0)
    # a point 1 km north is at +n, one 100 m above is at -d
    lat, lon, h = E.ned_to_geodetic(np.array([[1000.0, 0, 0], [0, 0, -100.0]]), lat0, lon0, h0)
    assert lat[0] > lat0 and abs(lon[0] - lon0) < 1e-12
    np.testing.assert_allclose(h[1], 700.0, atol=1e-6)
    p = np.random.default_rng(2).normal(0, 5000, (100, 3))
    back = E.geodetic_to_ned(*E.ned_to_geodetic(p, lat0, lon0, h0), lat0, lon0, h0)
    np.testing.assert_allclose(back, p, atol=1e-6)


def test_normal_gravity_values():
    # WGS84 normal gravity: 9.7803253359 at the equator, 9.8321849378 at the poles
    np.testing.assert_allclose(E.gravity(0.0, 0.0), 9.7803253359, rtol=1e-10)
    np.testing.assert_allclose(E.gravity(np.pi / 2, 0.0), 9.8321849378, rtol=1e-10)
    # free-air gradient about -3.086e-6 s^-2
    dg = E.gravity(0.7, 1000.0) - E.gravity(0.7, 0.0)
    np.testing.assert_allclose(dg, -3.086e-3, rtol=0.01)


def test_earth_and_transport_rates():
    w = E.omega_ie_n(np.radians(45.0))
    np.testing.assert_allclose(np.linalg.norm(w), E.OMEGA_IE)
    np.testing.assert_allclose(w[0], -w[2])
    # flying east at the equator: transport rate about north is v / (R_E + h)
    w_en = E.omega_en_n(0.0, 0.0, np.array([0.0, 100.0, 0.0]))
    np.testing.assert_allclose(w_en, [100.0 / E.A, 0, 0], rtol=1e-12)
