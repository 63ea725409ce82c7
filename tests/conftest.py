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
