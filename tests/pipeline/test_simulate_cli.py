"""Store round trip, the CLI end to end, and bad trajectory specs."""

import json

import numpy as np
import pytest
from conftest import EXAMPLES, simulated

from uavfusion.datasets.store import read_columns, read_metadata
from uavfusion.pipeline.cli import main
from uavfusion.pipeline.truth.simulate import simulate_to_store
from uavfusion.pipeline.truth.spec import spec_from_toml


def run(capsys, *argv):
    main(list(argv))
    return capsys.readouterr().out


def test_store_round_trip(store):
    spec, truth, forces, _ = simulated("turn")
    traj_id, written = simulate_to_store(spec, store)
    assert written and traj_id == spec.traj_id
    back = read_columns(store.truth_path(traj_id))
    assert list(back) == list(truth)
    for k in truth:
        np.testing.assert_array_equal(back[k], truth[k])
    f = read_columns(store.forces_path(traj_id))
    np.testing.assert_array_equal(f["M_z"], forces["M_z"])
    meta = read_metadata(store.truth_path(traj_id))
    assert meta["kind"] == "truth" and meta["trajectory"] == traj_id
    assert spec_from_toml(meta["spec"]) == spec
    # the stored spec round-trips to the same id
    assert spec_from_toml(store.spec_path(traj_id).read_text()).traj_id == traj_id
    assert simulate_to_store(spec, store) == (traj_id, False)


def test_cli_end_to_end(tmp_path, capsys):
    st = str(tmp_path / "s")
    out = run(capsys, "--store", st, "simulate", str(EXAMPLES / "turn.toml"))
    traj_id = out.strip()
    assert traj_id.startswith("coordinated_turn-")
    path = tmp_path / "s" / "truth" / f"trajectory={traj_id}" / "truth.parquet"
    mtime = path.stat().st_mtime_ns
    out = run(capsys, "--store", st, "simulate", str(EXAMPLES / "turn.toml"))
    assert "already in the store" in out and path.stat().st_mtime_ns == mtime
    run(capsys, "--store", st, "simulate", str(EXAMPLES / "turn.toml"), "--force")
    assert path.stat().st_mtime_ns != mtime
    rows = json.loads(run(capsys, "datasets", "list", "--json", "--store", st))
    assert [r["trajectory"] for r in rows] == [traj_id]
    spec, truth, _, _ = simulated("turn")
    assert rows[0]["samples"] == len(truth["t"])
    assert rows[0]["rate_hz"] == pytest.approx(100.0)
    info = json.loads(run(capsys, "datasets", "show", "coordinated", "--json", "--store", st))
    assert info["duration_s"] == pytest.approx(truth["t"][-1])
    assert info["segments"] == ["straight", "turn", "straight"]
    assert "0 problems" in run(capsys, "datasets", "verify", "--store", st)
    run(capsys, "datasets", "rm", traj_id, "--store", st)
    assert json.loads(run(capsys, "datasets", "list", "--json", "--store", st)) == []


def test_env_var_names_the_store(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("UAVFUSION_STORE", str(tmp_path / "env"))
    run(capsys, "simulate", str(EXAMPLES / "turn.toml"))
    assert (tmp_path / "env" / "trajectories").is_dir()


BASE = (EXAMPLES / "turn.toml").read_text()


@pytest.mark.parametrize("edit, expect", [
    (('type = "turn"', 'type = "spiral"'), ["segment 1", "unknown segment type `spiral`"]),
    (("bank_deg = 30", "bank_degs = 30"), ["segment 1", "`bank_degs`", "did you mean `bank_deg`"]),
    (("heading_change_deg = 360\n", ""), ["segment 1", "missing required key",
                                          "`heading_change_deg`"]),
    (("duration_s = 10\n\n[[segment]]\ntype = \"turn\"",
      "duration_s = -10\n\n[[segment]]\ntype = \"turn\""), ["segment 0", "`duration_s`",
                                                            "positive"]),
    (("speed_mps = 40.0", "speed_mps = 0.0"), ["[start]", "`speed_mps`", "positive"]),
    # `wind` became a key (the [wind] table); an unknown key is still one clear line
    (("rate_hz = 100", "rate_hz = 100\nwinds = 3"), ["unknown key `winds`",
                                                    "did you mean `wind`"]),
    (("rate_hz = 100", "rate_hz = 100\nwind = 3"), ["[wind]", "must be a table"]),
])
def test_bad_spec_is_one_clear_line_and_writes_nothing(tmp_path, capsys, edit, expect):
    bad = tmp_path / "bad.toml"
    assert edit[0] in BASE
    bad.write_text(BASE.replace(edit[0], edit[1], 1))
    with pytest.raises(SystemExit) as exc:
        main(["--store", str(tmp_path / "s"), "simulate", str(bad)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("uavfusion: error:")
    assert "bad.toml" in err
    for e in expect:
        assert e in err, err
    assert not (tmp_path / "s").exists()


def test_missing_file_and_bad_toml(tmp_path, capsys):
    for content, expect in ((None, "no such file"), ("name = ", "not valid TOML")):
        p = tmp_path / "x.toml"
        if content is not None:
            p.write_text(content)
        with pytest.raises(SystemExit):
            main(["--store", str(tmp_path / "s"), "simulate", str(p)])
        assert expect in capsys.readouterr().err
