"""A store on S3 (moto's server on loopback, a real S3 API): a whole experiment gives the
metrics of a local store, a generation is listed only once published, and a client killed
with SIGKILL mid-run resumes to the same metrics."""

import json
import os
import signal
import subprocess
import sys
import time

import fsspec
import numpy as np
import pytest
from conftest import EXAMPLES, new_bucket, tiny_experiment

from uavfusion.datasets.store import PUBLISHED, Store, read_columns
from uavfusion.pipeline.cli import main
from uavfusion.pipeline.evaluate import evaluate
from uavfusion.pipeline.experiment import load_experiment
from uavfusion.pipeline.jsonout import dumps

#: what differs between two summaries of the same experiment: where, how long, what ran
PLACES = ("metrics_parquet", "report", "seconds", "recordings", "jobs")


def _run_json(capsys, argv):
    capsys.readouterr()
    main(argv)
    return json.loads(capsys.readouterr().out)


def _metrics(summary):
    return {k: v for k, v in summary.items() if k not in PLACES}


@pytest.fixture(scope="module")
def local(tmp_path_factory):
    """The experiment on a local store: its file and its summary."""
    d = tmp_path_factory.mktemp("local")
    f = tiny_experiment(d, extra='[record]\nrrd = "first_seed"\nfilters = ["kf"]\n')
    import contextlib
    import io

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        main(["--store", str(d / "store"), "run", str(f), "--workers", "1", "--json"])
    return f, json.loads(out.getvalue())


def _same(a, b):
    """Two tables of columns equal bit for bit (NaN where the other has NaN)."""
    return a.keys() == b.keys() and all(
        np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f") for k in a)


def _close(a, b, path=""):
    """Equal structures, floats to 1e-12 relative."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            _close(a[k], b[k], f"{path}/{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _close(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert a == pytest.approx(b, rel=1e-12, abs=1e-15), path
    else:
        assert a == b, path


def _objects(uri):
    """The keys under a store URI, relative to it."""
    root = uri[len("s3://"):]
    return [p[len(root) + 1:] for p in fsspec.filesystem("s3", use_listings_cache=False)
            .find(root)]


@pytest.fixture(scope="module")
def on_s3(local, s3_env):
    """The same experiment run on S3: the store URI and the summary."""
    import contextlib
    import io

    f, _ = local
    uri, out = new_bucket(), io.StringIO()
    with contextlib.redirect_stdout(out):
        main(["--store", uri, "run", str(f), "--workers", "1", "--json"])
    return uri, json.loads(out.getvalue())


def test_an_experiment_on_s3_gives_the_metrics_of_a_local_store(local, on_s3, capsys):
    f, want = local
    s3_store, got = on_s3
    assert got["jobs"] == {"done": 8, "skipped": 0, "failed": []}
    assert _metrics(got) == _metrics(want)  # every number, exactly
    assert got["report"].startswith(s3_store) and got["recordings"][0].startswith(s3_store)
    objs = _objects(s3_store)
    for rel in [got["report"], got["metrics_parquet"], got["recordings"][0]] + [
            f"{s3_store}/experiments/{got['experiment']}/{p}"
            for p in got["figures"].values()]:
        assert rel[len(s3_store) + 1:] in objs, rel
    assert not [o for o in objs if o.endswith(".tmp")]
    assert sum(o.endswith(PUBLISHED) for o in objs) == 4
    listed = _run_json(capsys, ["--store", s3_store, "datasets", "list", "--json"])
    assert [(r["trajectory"], r["seeds"]) for r in listed] == [(got["trajectory"],
                                                                 [1, 2, 3, 4])]
    assert listed[0]["size_bytes"] > 1e6
    main(["--store", s3_store, "datasets", "verify"])  # exits 1 on any problem
    again = _run_json(capsys, ["--store", s3_store, "run", str(f), "--json"])
    assert again["jobs"]["skipped"] == 8 and _metrics(again) == _metrics(want)
    by_name = _run_json(capsys, ["--store", s3_store, "evaluate", "tiny", "--json"])
    # the experiment file read from the bucket (stored with its seeds listed: no root)
    assert by_name.pop("seed_root") is None
    assert _metrics(by_name) == {k: v for k, v in _metrics(want).items() if k != "seed_root"}


def test_a_generation_is_listed_only_once_published(local, on_s3, capsys):
    f, want = local
    s3_store, _ = on_s3
    store = Store(s3_store)
    traj_id = store.trajectories()[0]
    marker = store.seed_dir(traj_id, 3) / PUBLISHED
    marker.unlink()  # as if the writer had been killed after its last sensor file
    assert store.seeds(traj_id) == [1, 2, 4] and store.sensors(traj_id, 3) == []
    assert store.unpublished_seeds(traj_id) == [3]
    with pytest.raises(SystemExit):
        main(["--store", s3_store, "datasets", "verify"])
    assert "a generation that was not published" in capsys.readouterr().out
    got = _run_json(capsys, ["--store", s3_store, "run", str(f), "--json"])
    assert marker.is_file() and store.seeds(traj_id) == [1, 2, 3, 4]
    assert got["jobs"]["skipped"] == 8 and _metrics(got) == _metrics(want)
    marker.unlink()
    out = _run_json(capsys, ["--store", s3_store, "datasets", "verify", "--repair",
                             "--json"])
    assert len(out["repaired"]) == 1 and "not published" in out["repaired"][0]
    assert store.seeds(traj_id) == [1, 2, 4] and not store.unpublished_seeds(traj_id)


def test_kill_9_of_the_client_mid_run_then_resume_on_s3(local, s3_store, s3_env, capsys):
    f, want = local
    env = {**os.environ, **s3_env}
    cmd = [sys.executable, "-m", "uavfusion.pipeline.cli", "--store", s3_store, "run", str(f),
           "--workers", "1", "--json"]
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
                         start_new_session=True)
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < 120:  # kill once some, not all, runs are stored
            if sum(o.endswith("estimates.parquet") for o in _objects(s3_store)) >= 2:
                break
            time.sleep(0.05)
    finally:
        os.killpg(p.pid, signal.SIGKILL)  # the client and its worker process, by group id
        p.wait()
    done = sum(o.endswith("estimates.parquet") for o in _objects(s3_store))
    assert 1 <= done < 8
    got = _run_json(capsys, ["--store", s3_store, "run", str(f), "--workers", "1", "--json"])
    jobs = got["jobs"]
    # stored runs are skipped; but the one run with a recording is stored before its
    # recording is, and is run again when the kill fell between the two
    assert jobs["skipped"] + jobs["done"] == 8 and done - 1 <= jobs["skipped"] <= done, (
        done, jobs)
    assert _metrics(got) == _metrics(want)


# -- a Dask cluster: `dask scheduler` and two `dask worker` processes on 127.0.0.1 ---------
@pytest.fixture
def cluster(s3_env):
    """A scheduler and two workers (no nanny: a worker's pid is the worker), the store's
    environment theirs; yields (address, {name: Popen}), stops them by their pids."""
    from pathlib import Path

    from conftest import _free_port
    from dask.distributed import Client

    from uavfusion.pipeline.montecarlo import ONE_THREAD

    dask = str(Path(sys.executable).with_name("dask"))
    env = {**os.environ, **s3_env, **ONE_THREAD}
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    procs = {"scheduler": subprocess.Popen(
        [dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)}
    try:
        for name in ("w1", "w2"):
            procs[name] = subprocess.Popen(
                [dask, "worker", addr, "--name", name, "--nthreads", "1", "--no-nanny",
                 "--host", "127.0.0.1", "--no-dashboard"], env=env,
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        with Client(addr, timeout=60) as c:
            c.wait_for_workers(2, timeout=60)
        yield addr, procs
    finally:
        for p in reversed(procs.values()):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs.values():
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def test_a_dask_cluster_on_s3_survives_a_killed_worker(local, s3_store, s3_env, cluster,
                                                       capsys):
    f, want = local
    addr, procs = cluster
    cmd = [sys.executable, "-m", "uavfusion.pipeline.cli", "--store", s3_store, "run", str(f),
           "--scheduler", addr, "--json"]
    client = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                              env={**os.environ, **s3_env}, text=True)
    t0 = time.monotonic()
    while time.monotonic() - t0 < 120:  # the first runs are stored: kill a worker
        if sum(o.endswith("estimates.parquet") for o in _objects(s3_store)) >= 1:
            break
        time.sleep(0.02)
    os.kill(procs["w1"].pid, signal.SIGKILL)
    killed_at = sum(o.endswith("estimates.parquet") for o in _objects(s3_store))
    out, _ = client.communicate(timeout=120)
    assert procs["w1"].wait(10) == -signal.SIGKILL and client.returncode == 0
    assert killed_at < 8  # the worker died mid-run
    got = json.loads(out)
    assert got["jobs"] == {"done": 8, "skipped": 0, "failed": []}
    remote, here = Store(s3_store), Store(f.parent / "store")
    traj_id = got["trajectory"]
    runs = sorted(here.root.glob("estimates/*/seed=*/filter=*/estimates.parquet"))
    assert len(runs) == 8
    for p in runs:  # every run bit for bit the serial run's
        a = read_columns(remote.root / p.relative_to(here.root).as_posix())
        b = read_columns(p)
        assert _same(a, b), p
    # evaluated here: the serial run's summary exactly; on a worker (polars on one thread
    # there) the same to the last bits of a sum
    exp = load_experiment(f)
    summary, _ = evaluate(exp, remote, traj_id, figures=False)
    assert _metrics(json.loads(dumps(summary))) == {k: v for k, v in _metrics(want).items()
                                                    if k != "figures"}
    _close(_metrics(got), _metrics(want))
    # a generation on the cluster (the surviving worker) is bit-identical to a local one
    sensors = str(EXAMPLES / "sensors.toml")
    main(["--store", s3_store, "generate", got["trajectory"], "--seeds", "5-6", "--sensors",
          sensors, "--scheduler", addr, "--json"])
    main(["--store", str(f.parent / "store"), "generate", got["trajectory"], "--seeds", "5-6",
          "--sensors", sensors, "--json"])
    assert remote.seeds(got["trajectory"]) == [1, 2, 3, 4, 5, 6]
    for seed in (5, 6):
        names = here.sensors(got["trajectory"], seed)
        assert remote.sensors(got["trajectory"], seed) == names and len(names) >= 3
        for name in names:
            a = read_columns(remote.measurement_path(got["trajectory"], seed, name))
            b = read_columns(here.measurement_path(got["trajectory"], seed, name))
            assert _same(a, b)


def test_an_imported_log_on_s3_equals_the_local_import(s3_store, tmp_path, capsys):
    from conftest import ROOT

    log = str(ROOT / "tests" / "data" / "real_quad_bench_multi_ekf.ulg")
    main(["--store", s3_store, "import", log, "--allow-partial", "--json"])
    main(["--store", str(tmp_path / "local"), "import", log, "--allow-partial", "--json"])
    remote, here = Store(s3_store), Store(tmp_path / "local")
    (traj_id,) = here.trajectories()
    assert remote.trajectories() == [traj_id] and remote.seeds(traj_id) == [0]
    names = here.sensors(traj_id, 0)
    assert remote.sensors(traj_id, 0) == names and names
    for p in [here.measurement_path(traj_id, 0, n) for n in names] + [
            q for q in (here.reference_path(traj_id), here.truth_path(traj_id)) if q.is_file()]:
        other = remote.root / p.relative_to(here.root).as_posix()
        assert _same(read_columns(other), read_columns(p)), p
    capsys.readouterr()
    main(["--store", s3_store, "datasets", "verify"])
    assert "0 problems" in capsys.readouterr().out


def test_a_missing_bucket_is_named_in_one_line(s3_env, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--store", "s3://no-such-bucket-here/x", "datasets", "list"])
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and "\n" not in err
    assert "no bucket `no-such-bucket-here`" in err
