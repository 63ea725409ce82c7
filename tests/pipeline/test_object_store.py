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
import pytest
from conftest import new_bucket, tiny_experiment

from uavfusion.datasets.store import PUBLISHED, Store
from uavfusion.pipeline.cli import main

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
    assert got["jobs"]["skipped"] == done and got["jobs"]["done"] == 8 - done
    assert _metrics(got) == _metrics(want)
