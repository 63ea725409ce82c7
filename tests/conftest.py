import dataclasses
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from uavfusion.pipeline.truth.flight import simulate
from uavfusion.pipeline.truth.spec import load_spec

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
REALDATA = ROOT.parent / "shared" / "realdata"


@cache
def simulated(name, **changes):
    """(spec, truth, forces, profile) of an example, cached for the session."""
    spec = load_spec(EXAMPLES / f"{name}.toml")
    if changes:
        spec = dataclasses.replace(spec, **changes)
    return (spec, *simulate(spec))


def stack(d, *names):
    return np.stack([d[n] for n in names], axis=1)


VEL, QUAT = ("vel_n", "vel_e", "vel_d"), ("q_x", "q_y", "q_z", "q_w")
ACC, GYR = ("acc_x", "acc_y", "acc_z"), ("gyr_x", "gyr_y", "gyr_z")


def truth_residuals(truth):
    """How far a rotating-Earth truth table is from its own equations, every sample:

    ``dv`` (n, 3) ``d(v_n)/dt - (C_nb f_b + g_n - (2 w_ie + w_en) x v_n)`` (m/s^2, central
    differences), ``pos`` (n, 3) the numerical rates of (lat, lon, h) less those of
    ``v_n``, ``step`` (n-1, 3) each step's rotation over its length (rad/s) and ``w_nb``
    (n, 3) the body rate relative to the local level (rad/s), to compare with it."""
    from scipy.spatial.transform import Rotation

    from uavfusion.frames import earth as E

    t = truth["t"]
    lat, h = np.radians(truth["lat"]), truth["alt"]
    v_n = stack(truth, *VEL)
    C_nb = Rotation.from_quat(stack(truth, *QUAT))
    w_in = E.omega_ie_n(lat) + E.omega_en_n(lat, h, v_n)
    model = C_nb.apply(stack(truth, *ACC)) + E.gravity_n(lat, h) - np.cross(
        2 * E.omega_ie_n(lat) + E.omega_en_n(lat, h, v_n), v_n)
    r_n, r_e = E.radii(lat)
    rates = np.stack([v_n[:, 0] / (r_n + h), v_n[:, 1] / ((r_e + h) * np.cos(lat)),
                      -v_n[:, 2]], 1)
    num = np.gradient(np.stack([lat, np.radians(truth["lon"]), h], 1), t, axis=0)
    return {"dv": np.gradient(v_n, t, axis=0) - model, "pos": num - rates,
            "step": (C_nb[:-1].inv() * C_nb[1:]).as_rotvec() / np.diff(t)[:, None],
            "w_nb": stack(truth, *GYR) - C_nb.inv().apply(w_in)}


def strapdown_errors(truth):
    """Position (m) and attitude (rad) errors (n,) of a strapdown of the truth's own IMU
    (``acc_*``, ``gyr_*``) started at its first sample, on the rotating Earth."""
    from uavfusion.filters.ins import strapdown
    from uavfusion.frames import earth as E
    from uavfusion.pipeline.estimation_errors import rotation_error

    lat0, lon0, h0 = np.radians(truth["lat"][0]), np.radians(truth["lon"][0]), truth["alt"][0]
    x0 = np.zeros(10)
    x0[:3] = lat0, lon0, h0
    x0[3:6], x0[6:10] = stack(truth, *VEL)[0], stack(truth, *QUAT)[0]
    X = strapdown(x0, truth["t"], stack(truth, *ACC), stack(truth, *GYR), False, 0.0)
    p = E.geodetic_to_ned(X[:, 0], X[:, 1], X[:, 2], lat0, lon0, h0)
    p0 = E.geodetic_to_ned(*(np.radians(truth[c]) if c != "alt" else truth[c]
                             for c in ("lat", "lon", "alt")), lat0, lon0, h0)
    return (np.linalg.norm(p - p0, axis=1),
            np.linalg.norm(rotation_error(X[:, 6:10], stack(truth, *QUAT)), axis=1))


@pytest.fixture
def store(tmp_path):
    from uavfusion.datasets.store import Store

    return Store(tmp_path / "store")


# -- a real S3 API on loopback: moto's server mode ---------------------------------------
def _free_port():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def s3_endpoint():
    """``moto_server`` on 127.0.0.1 (a subprocess, stopped by its pid): its URL."""
    import shutil
    import signal
    import socket
    import subprocess
    import sys
    import time

    exe = shutil.which("moto_server") or str(Path(sys.executable).with_name("moto_server"))
    port = _free_port()
    proc = subprocess.Popen([exe, "-H", "127.0.0.1", "-p", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.monotonic()
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            break
        except OSError:
            if proc.poll() is not None or time.monotonic() - t0 > 30:
                proc.kill()
                raise RuntimeError("moto_server did not start") from None
            time.sleep(0.1)
    yield f"http://127.0.0.1:{port}"
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@pytest.fixture(scope="session")
def s3_env(s3_endpoint):
    """The environment a real bucket would be reached with, pointed at the loopback S3,
    for the session (subprocesses get it with ``os.environ``)."""
    env = {"AWS_ENDPOINT_URL": s3_endpoint, "AWS_ACCESS_KEY_ID": "testing",
           "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1",
           "AWS_REGION": "us-east-1"}
    with pytest.MonkeyPatch.context() as mp:
        for k, v in env.items():
            mp.setenv(k, v)
        for k in ("AWS_PROFILE", "AWS_SESSION_TOKEN", "AWS_SECURITY_TOKEN"):
            mp.delenv(k, raising=False)
        yield env


def new_bucket():
    """A fresh bucket on the loopback S3 (with ``s3_env`` in force): a store URI under it."""
    import uuid

    import fsspec

    bucket = f"uavf-{uuid.uuid4().hex[:12]}"
    fsspec.filesystem("s3", use_listings_cache=False).mkdir(bucket)
    return f"s3://{bucket}/store"


@pytest.fixture
def s3_store(s3_env):
    """A store URI in a fresh bucket of the loopback S3."""
    return new_bucket()


#: a 36 s flight (straight, a 90 degree turn, straight): small Monte Carlo experiments
TINY_TRAJECTORY = """
name = "tiny_turn"
rate_hz = 100
earth = "flat"
[start]
lat_deg = 40.4
lon_deg = -3.6
alt_m = 500.0
speed_mps = 40.0
heading_deg = 0.0
[vehicle]
mass_kg = 25.0
inertia_kgm2 = [2.0, 3.0, 4.5]
[[segment]]
type = "straight"
duration_s = 12
[[segment]]
type = "turn"
heading_change_deg = 90
bank_deg = 30
[[segment]]
type = "straight"
duration_s = 10
"""


def tiny_experiment(d, seeds=4, extra=""):
    """An experiment file on :data:`TINY_TRAJECTORY` in ``d``: ``seeds`` seeds, EKF and KF."""
    (d / "tiny_turn.toml").write_text(TINY_TRAJECTORY)
    f = d / "tiny.toml"
    f.write_text(f"""
name = "tiny"
trajectory = "tiny_turn.toml"
seeds = {{ count = {seeds}, root = 1 }}
[sensors]
imu = {{ preset = "consumer", rate_hz = 100 }}
gps = {{ rate_hz = 5 }}
baro = {{ rate_hz = 10 }}
[[filter]]
name = "ekf"
type = "ekf"
[[filter]]
name = "kf"
type = "kf"
[evaluation]
skip_s = 5
{extra}""")
    return f
