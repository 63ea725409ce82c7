"""The store: roots it refuses, unreadable files named with their reason, repairs that
regenerate bit-identical data from a seed or say in one line why they cannot."""

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import EXAMPLES, ROOT

from uavfusion.datasets.store import Store, default_root, read_metadata, unreadable
from uavfusion.frames import UavfusionError
from uavfusion.pipeline.cli import main


# -- store roots --------------------------------------------------------------------------
@pytest.mark.parametrize("uri, why", [
    ("foo://b/x", "`foo://` is not a filesystem a store can live on"),
    ("http://host/s", "`http://` is not a filesystem"), ("https://host/s", "`https://` is not"),
    ("zip://a.zip", "`zip://` is not"), ("file://otherhost/x", "names a local path")])
def test_a_root_with_a_scheme_not_understood_is_refused(uri, why):
    with pytest.raises(UavfusionError) as exc:
        Store(uri)
    msg = str(exc.value)
    assert uri in msg and why in msg
    assert "\n" not in msg


@pytest.mark.parametrize("uri", ["s3://b/x", "S3://b/x/", "s3a://b/x"])
def test_an_object_store_root_is_a_upath_over_fsspec(uri):
    store = Store(uri)  # no request is made before the first read or write
    assert store.remote and store.root.protocol in ("s3", "s3a")
    assert str(store.spec_path("t")) == uri.lower().rstrip("/") + "/trajectories/t.toml"


def test_local_roots_and_file_uris_are_accepted(tmp_path, monkeypatch):
    assert Store(f"file://{tmp_path}/s").root == tmp_path / "s"
    assert Store(f"file://localhost{tmp_path}/a%20b").root == tmp_path / "a b"
    assert Store("rel/dir").root == Path("rel/dir")
    assert Store(tmp_path / "p").root == tmp_path / "p"
    monkeypatch.setenv("UAVFUSION_STORE", "s3://bucket/prefix")
    assert str(default_root()) == "s3://bucket/prefix"
    assert default_root("local") == Path("local")  # --store wins over the environment


@pytest.mark.parametrize("argv", [["--store", "foo://b/x", "datasets", "list"],
                                  ["datasets", "verify", "--repair", "--store", "zip://b/x"],
                                  ["--store", "http://b/x", "simulate", str(EXAMPLES /
                                                                           "turn.toml")]])
def test_the_cli_refuses_a_store_uri_not_understood_in_one_line(tmp_path, monkeypatch, capsys,
                                                               argv):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("uavfusion: error: store `") and "\n" not in err
    assert "is not a filesystem a store can live on" in err
    assert list(tmp_path.iterdir()) == []  # no folder named `s3:`


# -- unreadable files ---------------------------------------------------------------------
@pytest.fixture
def table_file(tmp_path):
    p = tmp_path / "t.parquet"
    t = pa.table({"t": [0.0, 0.01, 0.02]}).replace_schema_metadata(
        {b"uavfusion.kind": b'"truth"'})
    pq.write_table(t, p)
    return p


def test_unreadable_names_the_reason(table_file):
    p = table_file
    assert unreadable(p) is None and unreadable(p, full=True) is None
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    assert unreadable(p) == "Parquet magic bytes not found in footer"
    p.write_bytes(b"")
    assert unreadable(p) == "Parquet file size is 0 bytes"
    p.write_bytes(data[:-8] + b"\0\0\0\0PAR1")  # a footer length of zero
    assert unreadable(p) and "\n" not in unreadable(p)
    assert unreadable(p.with_name("none.parquet")) == "no such file"


def test_unreadable_metadata_is_a_reason_too(tmp_path):
    p = tmp_path / "m.parquet"
    pq.write_table(pa.table({"t": [0.0]}).replace_schema_metadata(
        {b"uavfusion.kind": b"\xff\xfe"}), p)
    assert unreadable(p).startswith("bad uavfusion metadata: 'utf-8' codec can't decode")


# -- repairs ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """A short simulated flight with seeds 0-1 of a tactical IMU and 2 of the consumer one."""
    from uavfusion.pipeline.generate import generate_seeds
    from uavfusion.pipeline.truth.simulate import load_spec, simulate_to_store
    from uavfusion.sensors.config import sensors_from_dict

    store = Store(tmp_path_factory.mktemp("gen") / "store")
    traj_id, _ = simulate_to_store(load_spec(EXAMPLES / "turn.toml"), store)
    tactical = sensors_from_dict({"imu": {"preset": "tactical"}, "gps": {}}, "t")
    generate_seeds(store, traj_id, [0, 1], tactical)
    generate_seeds(store, traj_id, [2], sensors_from_dict({"imu": {}, "gps": {}}, "c"))
    return store, traj_id


def _copy(generated, tmp_path):
    import shutil

    store, traj_id = generated
    other = Store(tmp_path / "copy")
    shutil.copytree(store.root, other.root)
    return other, traj_id


def _column_bytes(path):
    t = pq.read_table(path)
    return {c: t.column(c).to_numpy().tobytes() for c in t.column_names}


def test_repair_regenerates_from_the_config_of_the_other_seeds(generated, tmp_path, capsys):
    store, traj_id = _copy(generated, tmp_path)
    store.remove_seed(traj_id, 2)  # the other config
    p = store.measurement_path(traj_id, 1, "imu")
    cols, meta = _column_bytes(p), read_metadata(p)
    assert meta["preset"] == "tactical"
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 3])
    main(["--store", str(store.root), "datasets", "verify", "--repair"])
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines == [f"regenerated {p} from seed 1 (imu config {meta['config_hash']}): was "
                     "unreadable (Parquet magic bytes not found in footer)",
                     "6 files checked, 1 repaired, 0 problems left"]
    assert _column_bytes(p) == cols and read_metadata(p) == meta
    assert p.read_bytes() == data  # the writer is deterministic: the very same file


def test_repair_names_what_it_cannot_tell(generated, tmp_path, capsys):
    # no estimates of seed 0 say which IMU config it held, and the other seeds disagree
    # (seed 1 tactical, seed 2 consumer): named, not guessed
    store, traj_id = _copy(generated, tmp_path)
    p = store.measurement_path(traj_id, 0, "imu")
    p.write_bytes(b"")
    with pytest.raises(SystemExit) as exc:
        main(["--store", str(store.root), "datasets", "verify", "--repair"])
    assert exc.value.code == 1
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines == [f"cannot regenerate {p}: unreadable (Parquet file size is 0 bytes); no "
                     "estimates of seed 0 name its `imu` config and the other seeds hold 2 "
                     f"configs of it; run `uavfusion generate {traj_id} --seeds 0 --sensors "
                     "FILE`", "8 files checked, 0 repaired, 1 problems left"]
    assert p.stat().st_size == 0


def test_an_imported_log_is_named_with_its_fix(tmp_path, capsys):
    from uavfusion.pipeline.importer import import_log

    store = Store(tmp_path / "s")
    traj_id, _ = import_log(ROOT / "tests" / "data" / "real_vtol_ground_sample_small.ulg",
                            store)
    p = store.measurement_path(traj_id, 0, "gps")
    data = p.read_bytes()
    p.write_bytes(data[:100])
    exp = tmp_path / "log.toml"
    exp.write_text(f'name = "log"\ntrajectory = "{traj_id}"\nseeds = [0]\n'
                   '[[filter]]\nname = "ekf"\ntype = "ekf"\n')
    with pytest.raises(SystemExit) as exc:
        main(["--store", str(store.root), "run", str(exp), "--workers", "1"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith(f"uavfusion: error: {p}: unreadable (")
    assert "re-import the log" in err and "real_vtol_ground_sample_small.ulg" in err
    with pytest.raises(SystemExit) as exc:
        main(["--store", str(store.root), "datasets", "verify", "--repair"])
    assert exc.value.code == 1
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith(f"cannot regenerate {p}: unreadable (") and "re-import" in lines[0]
    assert lines[-1].endswith("0 repaired, 1 problems left")
    assert p.read_bytes() == data[:100]  # left as it was
    spec = store.spec_path(traj_id)
    spec.write_text("kind = \"lo")  # a log's spec is the importer's, not in its tables
    with pytest.raises(SystemExit):
        main(["--store", str(store.root), "datasets", "verify", "--repair"])
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith(f"cannot re-make {spec}: unreadable (")
    assert "`uavfusion import real_vtol_ground_sample_small.ulg`" in lines[0]
    assert lines[1].startswith(f"not repaired {p}: unreadable (")


def test_an_unreadable_spec_is_rewritten_from_the_truth(generated, tmp_path, capsys):
    from uavfusion.pipeline.repair import heal_trajectory

    store, traj_id = _copy(generated, tmp_path)
    spec = store.spec_path(traj_id)
    text = spec.read_text()
    spec.write_text(text[: len(text) // 2] + "\n[[segment\n")
    with pytest.raises(UavfusionError, match="unreadable"):  # one line, not a traceback
        store.is_log(traj_id)
    with pytest.raises(SystemExit) as exc:
        main(["--store", str(store.root), "datasets", "verify"])
    assert exc.value.code == 1
    out = capsys.readouterr().out
    assert f"{spec}: unreadable (" in out and "1 problems" in out
    main(["--store", str(store.root), "datasets", "verify", "--repair"])
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2 and lines[0].startswith(f"rewrote {spec} from the truth's metadata")
    assert spec.read_text() == text
    spec.write_bytes(b"\xff\xfe")  # and on resume
    assert [x.split(":")[0] for x in heal_trajectory(store, traj_id)] == [f"rewriting {spec}"]
    assert spec.read_text() == text


def test_a_killed_write_s_temporary_file_is_named_and_deleted(generated, tmp_path, capsys):
    import os
    import time

    store, traj_id = _copy(generated, tmp_path)
    d = store.seed_dir(traj_id, 1)
    old, fresh = d / ".imu.parquet.k1l2.tmp", d / ".gps.parquet.w3r4.tmp"
    old.write_bytes(b"x" * 1000)
    fresh.write_bytes(b"y" * 10)  # a write that may be in progress: left alone
    os.utime(old, (time.time() - 3600, time.time() - 3600))
    with pytest.raises(SystemExit):
        main(["--store", str(store.root), "datasets", "verify"])
    out = capsys.readouterr().out.strip().splitlines()
    assert out == [f"{old}: a write that did not finish (1000 bytes, temporary)",
                   "8 files checked, 1 problems"]
    main(["--store", str(store.root), "datasets", "verify", "--repair"])
    assert capsys.readouterr().out.strip().splitlines()[0] == (
        f"deleted {old}: a write that did not finish")
    assert not old.exists() and fresh.exists()


def test_repair_json_lists_what_was_done_and_what_was_not(generated, tmp_path, capsys):
    import json

    store, traj_id = _copy(generated, tmp_path)
    store.remove_seed(traj_id, 2)
    good, bad = (store.measurement_path(traj_id, s, "gps") for s in (0, 1))
    original = _column_bytes(bad)
    bad.write_bytes(b"PAR1")
    main(["--store", str(store.root), "datasets", "verify", "--repair", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert out["checked_files"] == 6 and out["not_repaired"] == [] and out["problems"] == []
    assert len(out["repaired"]) == 1 and out["repaired"][0].startswith(f"regenerated {bad}")
    assert _column_bytes(bad) == original != _column_bytes(good)  # its own seed's noise


def test_metadata_strings_read_back_as_the_strings_written(tmp_path):
    # a hash of digits only once read back as an int, so a stored run never matched the
    # code that wrote it and every resume re-ran it
    from uavfusion.datasets.store import table_from_columns

    values = {"code": "690118461179", "flag": "true", "none": "null", "text": "a = 1\nb",
              "number": 3, "list": [1, "2"], "dict": {"a": 0.5}}
    p = tmp_path / "m.parquet"
    pq.write_table(table_from_columns({"t": [0.0, 1.0]}, metadata=values), p)
    meta = read_metadata(p)
    assert {k: meta[k] for k in values} == values
    raw = pq.read_schema(p).metadata
    assert raw[b"uavfusion.text"] == b"a = 1\nb"  # readable text in any Parquet tool
