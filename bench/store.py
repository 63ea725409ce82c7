"""Benchmark: a small experiment on a local store against the same on S3 (moto's server on
loopback), and on a Dask cluster (a scheduler and two workers on 127.0.0.1) over that S3.
Prints JSON.

    python bench/store.py [--seeds 4] [--repeats 1] [--no-cluster]

The experiment: examples/turn.toml (a 64 s flight at 100 Hz), EKF and KF, ``--seeds``
seeds.  Each timing is a whole experiment on a fresh store: ``run_experiment`` (simulate,
generate, every job on one worker process, as ``uavfusion run --workers 1``) then
``evaluate`` with its figures.  ``--repeats R`` alternates local, s3, s3, local, ...
(drift cancels) and sums the walls per store.  ``job_s`` is the median of the jobs' own
times in their worker (loading the seed, the filter, the errors, the write).  moto is an
S3 API in Python on this machine: a request costs it a few milliseconds, where a real
bucket costs tens, so ``s3_over_local`` is a lower bound for the request-bound part.
"""

import argparse
import json
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

from machine import Steal

from uavfusion.datasets.store import Store
from uavfusion.pipeline.evaluate import evaluate
from uavfusion.pipeline.experiment import load_experiment
from uavfusion.pipeline.montecarlo import ONE_THREAD, evaluate_on, run_experiment

SPEC = Path(__file__).resolve().parents[1] / "examples" / "turn.toml"
EXPERIMENT = """
name = "bench_store"
trajectory = "{spec}"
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
"""


def _port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(port, proc, what):
    t0 = time.monotonic()
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            return
        except OSError:
            if proc.poll() is not None or time.monotonic() - t0 > 60:
                raise RuntimeError(f"{what} did not start") from None
            time.sleep(0.1)


def _bucket():
    import fsspec

    name = f"bench-{uuid.uuid4().hex[:10]}"
    fsspec.filesystem("s3", use_listings_cache=False).mkdir(name)
    return f"s3://{name}/store"


def _one(exp, root, **kw):
    store = Store(root)
    with Steal() as st:
        t0 = time.perf_counter()
        rep = run_experiment(exp, store, workers=1, progress=False, **kw)
        t1 = time.perf_counter()
        if kw.get("scheduler"):
            evaluate_on(exp, store, rep.traj_id, executor_kind="dask",
                        scheduler=kw["scheduler"])
        else:
            evaluate(exp, store, rep.traj_id)
        t2 = time.perf_counter()
    assert not rep.failed, rep.failed
    return {"run_s": t1 - t0, "evaluate_s": t2 - t1, "wall_s": t2 - t0,
            "job_s": statistics.median(rep.job_seconds), "steal_s": st.seconds}


def _sum(rows):
    return {k: sum(r[k] for r in rows) if k != "job_s" else statistics.median(
        r[k] for r in rows) for k in rows[0] if rows[0][k] is not None}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--no-cluster", action="store_true")
    args = ap.parse_args()
    bindir = Path(sys.executable).parent
    procs = []
    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "bench_store.toml"
        f.write_text(EXPERIMENT.format(spec=SPEC, seeds=args.seeds))
        exp = load_experiment(f)
        port = _port()
        env = {"AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}", "AWS_ACCESS_KEY_ID": "bench",
               "AWS_SECRET_ACCESS_KEY": "bench", "AWS_DEFAULT_REGION": "us-east-1"}
        os.environ.update(env)
        try:
            procs.append(subprocess.Popen(
                [str(bindir / "moto_server"), "-H", "127.0.0.1", "-p", str(port)],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
            _wait(port, procs[-1], "moto_server")
            _one(exp, Path(d) / "warm")  # numba kernels loaded, caches warm
            rows = {"local": [], "s3": []}
            for i in range(args.repeats):
                for kind in (("local", "s3") if i % 2 == 0 else ("s3", "local")):
                    root = Path(d) / f"{kind}{i}" if kind == "local" else _bucket()
                    rows[kind].append(_one(exp, root))
                    if kind == "local":
                        shutil.rmtree(root)
            out = {"experiment": f"{SPEC.name}, {args.seeds} seeds x ekf+kf, 1 worker",
                   "repeats": args.repeats, "local": _sum(rows["local"]),
                   "s3": _sum(rows["s3"])}
            out["s3_over_local"] = out["s3"]["wall_s"] / out["local"]["wall_s"]
            if not args.no_cluster:
                sport = _port()
                addr = f"tcp://127.0.0.1:{sport}"
                wenv = {**os.environ, **ONE_THREAD}
                procs.append(subprocess.Popen(
                    [str(bindir / "dask"), "scheduler", "--host", "127.0.0.1", "--port",
                     str(sport), "--no-dashboard"], env=wenv, stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL))
                _wait(sport, procs[-1], "dask scheduler")
                for name in ("w1", "w2"):
                    procs.append(subprocess.Popen(
                        [str(bindir / "dask"), "worker", addr, "--name", name, "--nthreads",
                         "1", "--no-nanny", "--host", "127.0.0.1", "--no-dashboard"],
                        env=wenv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
                from dask.distributed import Client

                with Client(addr, timeout=60) as c:
                    c.wait_for_workers(2, timeout=60)
                _one(exp, _bucket(), executor_kind="dask", scheduler=addr)  # warm workers
                out["cluster_s3"] = _one(exp, _bucket(), executor_kind="dask",
                                         scheduler=addr)
                out["cluster_s3"]["workers"] = 2
        finally:
            for p in reversed(procs):
                p.send_signal(signal.SIGTERM)
            for p in procs:
                try:
                    p.wait(15)
                except subprocess.TimeoutExpired:
                    p.kill()
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
