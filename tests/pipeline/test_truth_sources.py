"""The experiment machinery on the new truth sources: the copter mission, the windy racetrack
and the JSBSim Cessna examples, each run end to end on a short variant of its trajectory."""

import json
import re

import pytest
from conftest import EXAMPLES

from uavfusion.pipeline.cli import main

SHORT = {
    # the copter mission's route cut to take-off, two legs and a climb (about 50 s)
    "copter_mission": ('file = "copter_mission.plan"',
                       "points = [[47.3977, 8.5456, 508.0], [47.3984, 8.5456, 508.0, 8.0], "
                       "[47.3984, 8.5466, 512.0, 6.0]]", "[[segment]]\ntype = \"orbit\""),
    # the windy racetrack cut to a straight and one 180 deg turn (about 40 s)
    "windy_racetrack": (None, None, "[[segment]]\ntype = \"racetrack\""),
    # the JSBSim Cessna cut likewise
    "jsbsim_c172": (None, None, "[[segment]]\ntype = \"racetrack\""),
}


def _short_experiment(tmp_path, name, exp_name):
    spec = (EXAMPLES / f"{name}.toml").read_text()
    old, new, cut = SHORT[name]
    if old:
        spec = spec.replace(old, new)
    spec = spec[:spec.index(cut)]
    if name in ("windy_racetrack", "jsbsim_c172"):
        spec += "[[segment]]\ntype = \"turn\"\nheading_change_deg = 180\n"
    spec = re.sub(r'name = "[a-z_]+"', f'name = "{name}_short"', spec, count=1)
    (tmp_path / f"{name}_short.toml").write_text(spec)
    exp = (EXAMPLES / f"{exp_name}.toml").read_text()
    exp = exp.replace(f'"{name}.toml"', f'"{name}_short.toml"').replace("count = 10",
                                                                          "count = 1")
    f = tmp_path / f"{exp_name}.toml"
    f.write_text(exp)
    return f


@pytest.mark.parametrize("name, exp_name, rmse_h_max", [
    ("copter_mission", "copter_mission_ekf", 5.0),
    ("windy_racetrack", "windy_racetrack_ekf", 8.0),
    ("jsbsim_c172", "jsbsim_c172_ekf", 8.0),
])
def test_example_experiment_runs_on_the_source(tmp_path, capsys, name, exp_name, rmse_h_max):
    if name.startswith("jsbsim"):
        pytest.importorskip("jsbsim")
    f = _short_experiment(tmp_path, name, exp_name)
    assert main(["--store", str(tmp_path / "store"), "run", str(f), "--json"]) in (None, 0)
    out = json.loads(capsys.readouterr().out)
    assert not out["jobs"]["failed"] and out["jobs"]["done"] >= 2
    ekf = next(r for r in out["filters"] if r["filter"] == "ekf")
    # the EKF fuses the synthetic sensors of the new truth to GPS order (a few metres)
    assert 0 < ekf["rmse_pos_h"] < rmse_h_max, ekf["rmse_pos_h"]
