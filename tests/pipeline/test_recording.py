"""Recordings read back with rerun.chunk.RrdReader (no viewer)."""

import collections
import multiprocessing as mp
import os
import subprocess
import sys
import time
import urllib.parse
import urllib.request

import numpy as np
import pytest
from conftest import simulated
from rerun.chunk import RrdReader

from uavfusion.pipeline.cli import main
from uavfusion.pipeline.fusion import run_fusion
from uavfusion.pipeline.generate import generate_seeds
from uavfusion.pipeline.recording import make_recorder
from uavfusion.pipeline.truth.simulate import simulate_to_store
from uavfusion.sensors.config import default_config


@pytest.fixture
def turn(store):
    traj_id, _ = simulate_to_store(simulated("turn")[0], store)
    generate_seeds(store, traj_id, [0], default_config())
    return store, traj_id


def read(path):
    rows, batches = collections.Counter(), collections.defaultdict(list)
    reader = RrdReader(str(path))
    for ch in reader.stream():
        if not ch.is_static:  # static rows (names, coordinates) are not steps
            rows[ch.entity_path] += ch.num_rows
        batches[ch.entity_path].append(ch.to_record_batch())
    return reader, rows, batches


def column(batches, entity, name):
    """Rows of one component over the entity's non-static chunks, as a float array."""
    out = []
    for b in batches[entity]:
        if name in b.schema.names and "sim_time" in b.schema.names:
            out += b.column(name).to_pylist()
    return np.array(out, dtype=float)


def test_every_step_is_in_the_file_and_equals_the_estimates(turn, tmp_path):
    store, traj_id = turn
    path = tmp_path / "ekf.rrd"
    res = run_fusion(store, traj_id, 0, {"type": "ekf"}, recorder=make_recorder(store,
                                                                                path=path))
    reader, rows, batches = read(path)
    assert reader.store() is not None  # closed properly (footer written)
    assert reader.blueprints()  # the default blueprint is stored
    n = res.steps
    for e in ("/world/est/pose", "/world/truth/pose", "/world/est/cov", "/errors/pos_n",
              "/errors/pos_d", "/bias/gyr_bias_z", "/bias/acc_bias_x", "/nees",
              "/context/gyr"):
        assert rows[e] == n, (e, rows[e], n)
    assert rows["/nis/gps"] == np.sum(np.isfinite(res.columns["gps_nis"]))
    assert rows["/world/gps"] == len(res.gps["t"])
    # values: the bias estimate series equals the table; the error series is est - truth
    vals = column(batches, "/bias/gyr_bias_z", "Scalars:scalars")
    np.testing.assert_allclose(vals[:, 0], res.columns["gyr_bias_z"], rtol=1e-12)
    np.testing.assert_allclose(vals[:, 3], res.columns["true_gyr_bias_z"], rtol=1e-12)
    t = np.concatenate([b.column("sim_time").to_numpy().astype("timedelta64[ns]")
                        .astype(np.int64) for b in batches["/errors/pos_n"]
                        if "sim_time" in b.schema.names]) * 1e-9
    np.testing.assert_allclose(t, res.columns["t"], atol=1e-9)
    err = column(batches, "/errors/pos_n", "Scalars:scalars")
    truth = simulated("turn")[1]
    j = np.searchsorted(truth["t"], res.columns["t"] - 1e-9)
    np.testing.assert_allclose(err[:, 0], res.columns["pos_n"] - truth["pos_n"][j], atol=1e-9)
    np.testing.assert_allclose(err[:, 1], 3 * res.columns["pos_n_std"], rtol=1e-6)
    # the world is NED
    names = [n for b in batches["/world"] for n in b.schema.names]
    assert any("ViewCoordinates" in n for n in names)
    import rerun as rr
    vc = [b for b in batches["/world"] if any("ViewCoordinates" in n for n in b.schema.names)]
    col = next(n for n in vc[0].schema.names if "ViewCoordinates" in n)
    got = np.ravel(vc[0].column(col).to_pylist()[0])
    want = np.ravel(rr.ViewCoordinates.RIGHT_HAND_Z_DOWN.as_arrow_array().to_pylist()[0])
    np.testing.assert_array_equal(got, want)  # right-handed, z down: the NED world


def test_pf_recording_holds_particles_and_weights(turn, tmp_path):
    store, traj_id = turn
    path = tmp_path / "pf.rrd"
    res = run_fusion(store, traj_id, 0, {"type": "pf", "particles": 300},
                     recorder=make_recorder(store, path=path))
    _, rows, batches = read(path)
    assert rows["/world/particles"] == res.steps
    w = np.concatenate([np.concatenate(b.column(next(n for n in b.schema.names
                                                     if "weight" in n)).to_pylist())
                        for b in batches["/world/particles"]])
    assert len(w) == 300 * res.steps
    first = w[:300]
    assert first.sum() == pytest.approx(1.0, rel=1e-5)  # the weights of one step
    assert rows["/world/est/arrow"] == res.steps


def _worker(root, traj_id, path):
    from uavfusion.datasets.store import Store

    store = Store(root)
    run_fusion(store, traj_id, 0, {"type": "ekf"}, write=False,
               recorder=make_recorder(store, path=path))


def test_recording_from_a_worker_process_is_complete(turn, tmp_path):
    store, traj_id = turn
    path = tmp_path / "worker.rrd"
    # spawned, as the pipeline's workers are (montecarlo.executor): a fork after other tests
    # started threads (an S3 client's event loop, a Dask client) can deadlock on their locks
    p = mp.get_context("spawn").Process(target=_worker, args=(str(store.root), traj_id,
                                                              str(path)))
    p.start()
    p.join(300)
    assert p.exitcode == 0
    reader, rows, _ = read(path)
    assert reader.store() is not None
    res = run_fusion(store, traj_id, 0, {"type": "ekf"}, write=False)
    assert rows["/world/est/pose"] == res.steps


def test_default_path_in_the_store_and_cli(turn, capsys):
    store, traj_id = turn
    main(["--store", str(store.root), "fuse", traj_id, "--filter", "ekf", "--rrd"])
    out = capsys.readouterr().out
    files = list((store.root / "recordings" / f"trajectory={traj_id}" / "seed=0").glob("*.rrd"))
    assert len(files) == 1 and files[0].name.startswith("filter=ekf-")
    assert str(files[0]) in out


def _free_port():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_live_without_a_viewer_says_so_and_still_writes(turn, capsys):
    store, traj_id = turn
    port = _free_port()
    main(["--store", str(store.root), "fuse", traj_id, "--filter", "ekf", "--live",
          f"127.0.0.1:{port}"])
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no Rerun viewer listening" in err[0]
    assert list((store.root / "estimates").rglob("estimates.parquet"))


def test_live_to_a_viewer_started_by_the_test(turn, capsys):
    from uavfusion.pipeline.view import rerun_binary

    store, traj_id = turn
    port = _free_port()
    srv = subprocess.Popen([rerun_binary(), "--serve-grpc", "--bind", "127.0.0.1", "--port",
                            str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                           start_new_session=True)
    try:
        from uavfusion.pipeline.recording import _listening

        t0 = time.monotonic()
        while not _listening("127.0.0.1", port) and time.monotonic() - t0 < 30:
            time.sleep(0.2)
        main(["--store", str(store.root), "fuse", traj_id, "--filter", "ekf", "--live",
              f"127.0.0.1:{port}"])
        captured = capsys.readouterr()
        assert "no Rerun viewer" not in captured.err
        assert srv.poll() is None  # the viewer took the stream and is still up
    finally:
        os.killpg(srv.pid, 15)
        srv.wait(10)


def test_view_builds_the_command_and_fails_cleanly_without_display(turn, tmp_path, capsys,
                                                                    monkeypatch):
    from uavfusion.pipeline import view

    store, traj_id = turn
    path = tmp_path / "v.rrd"
    run_fusion(store, traj_id, 0, {"type": "kf"}, write=False,
               recorder=make_recorder(store, path=path))
    cmd = view.viewer_command(path)
    assert cmd[0].endswith("rerun") and cmd[1] == str(path)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    with pytest.raises(SystemExit) as exc:
        main(["--store", str(store.root), "view", str(path)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "no display" in err and "--web" in err


def test_view_web_serves_a_page_on_loopback(turn, tmp_path):
    from uavfusion.pipeline.view import WebViewer

    store, traj_id = turn
    path = tmp_path / "w.rrd"
    run_fusion(store, traj_id, 0, {"type": "kf"}, write=False,
               recorder=make_recorder(store, path=path))
    web = WebViewer(path)
    try:
        assert web.wait_ready()
        assert web.url.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(f"http://127.0.0.1:{web.web_port}/", timeout=20) as r:
            assert r.status == 200
        file_url = urllib.parse.unquote(web.url.split("url=")[1].split("&")[0])
        with urllib.request.urlopen(file_url, timeout=20) as r:
            assert r.status == 200 and r.headers["Access-Control-Allow-Origin"] == "*"
            assert len(r.read()) == path.stat().st_size
    finally:
        web.stop()
    assert web.proc.poll() is not None


def test_datasets_show_rrd_records_truth_and_the_baro_generation_steps(turn, capsys):
    store, traj_id = turn
    main(["--store", str(store.root), "datasets", "show", traj_id, "--rrd", "--json"])
    import json

    info = json.loads(capsys.readouterr().out)
    _, rows, _ = read(info["rrd"])
    n = len(simulated("turn")[1]["t"])
    for e in ("/baro/ideal", "/baro/noisy", "/baro/noisy_biased", "/baro/quantized",
              "/world/truth/pose", "/imu/gyr_x"):
        assert rows[e] == n, e



def test_chunked_ekf_run_equals_the_whole_run_and_streams_as_it_goes(turn):
    from uavfusion.pipeline.fusion import load_streams, load_trajectory, make_filter

    store, traj_id = turn
    traj = load_trajectory(store, traj_id)
    cfg, cls = make_filter({"type": "ekf"})
    streams, assumed, _ = load_streams(store, traj, 0, cfg.sensors)
    whole = cls(cfg, assumed).run(streams)
    seen = []
    chunked = cls(cfg, assumed).run(streams, on_chunk=lambda part: seen.append(part.t[-1]),
                                    chunk_s=5.0)
    assert len(seen) == pytest.approx(whole.t[-1] / 5.0, abs=1.5)  # one per 5 s of flight
    assert seen[0] < whole.t[-1] / 5  # handed over long before the end
    np.testing.assert_array_equal(chunked.pos_n, whole.pos_n)
    np.testing.assert_array_equal(chunked.P, whole.P)
    for s in whole.nis:
        np.testing.assert_array_equal(chunked.nis[s], whole.nis[s])
    for name, (v, sd) in whole.biases.items():
        np.testing.assert_array_equal(chunked.biases[name][0], v)
        np.testing.assert_array_equal(chunked.biases[name][1], sd)


def test_live_recording_in_chunks_holds_every_step(turn, tmp_path):
    store, traj_id = turn
    path = tmp_path / "live.rrd"
    port = _free_port()  # nobody listens: the file still gets the chunked stream
    res = run_fusion(store, traj_id, 0, {"type": "ekf"},
                     recorder=make_recorder(store, path=path, live=f"127.0.0.1:{port}"))
    _, rows, _ = read(path)
    for e in ("/world/est/pose", "/errors/pos_e", "/bias/gyr_bias_x", "/nees"):
        assert rows[e] == res.steps, e
