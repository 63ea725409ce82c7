"""The package's import graph (every import, module level or inside a function): no cycle,
the CLI imported by no module of the package, no import upward in DESIGN's layering."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("frames", "sensors", "filters", "datasets", "pipeline", "examples")


def modules():
    """``{dotted name: path}`` of every module of the package."""
    out = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            parts = f.relative_to(ROOT).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(("uavfusion", *parts))] = f
    return out


def import_graph():
    """``{module: set of modules it imports}``, within the package."""
    mods = modules()
    graph = {}
    for name, path in mods.items():
        deps = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                # `from pkg import mod` imports the module pkg.mod when there is one
                targets = [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in mods
                           else node.module for a in node.names]
            else:
                continue
            deps.update(t for t in targets if t in mods and t != name)
        graph[name] = deps
    return graph


def cycles(graph):
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_import_graph_has_no_cycle():
    assert cycles(import_graph()) == []


def test_the_cli_is_imported_by_no_module():
    graph = import_graph()
    users = sorted(m for m, deps in graph.items() if "uavfusion.pipeline.cli" in deps)
    assert users == []


#: DESIGN's layering, lowest first: frames <- sensors, filters <- datasets <- pipeline
LAYER = {"frames": 0, "examples": 0, "sensors": 1, "filters": 1, "datasets": 2, "pipeline": 3}


def test_no_package_imports_upward_or_sideways():
    up = []
    for m, deps in import_graph().items():
        for d in deps:
            a, b = m.split(".")[1], d.split(".")[1]
            if LAYER[b] > LAYER[a] or (LAYER[b] == LAYER[a] and a != b):
                up.append(f"{m} -> {d}")
    assert up == []


def test_the_sensor_list_is_declared_once_and_every_part_knows_it():
    # the sensor modules declare the generation's sensors (sensors.config.MODELS, found by
    # their MODEL), the aiding registry the fused ones (filters.aiding); every fused sensor
    # is generated, and the tables a filter run reads and fills follow the registry
    from uavfusion.filters.aiding import REGISTRY, innovation_columns
    from uavfusion.filters.base import AIDING, AIDING_DOF, FUSABLE
    from uavfusion.filters.ekf import Records
    from uavfusion.pipeline.fusion import STREAM_COLUMNS
    from uavfusion.sensors.config import MODELS
    assert list(MODELS)[:4] == ["imu", "gps", "baro", "mag"]
    assert AIDING == tuple(REGISTRY) and set(FUSABLE) <= set(MODELS)
    assert set(STREAM_COLUMNS) == set(FUSABLE)
    rec = Records({"t": [0.0, 1.0]})
    assert rec.nis.shape[1] == len(AIDING) == len(AIDING_DOF)
    assert rec.inn.shape[1] == innovation_columns(AIDING)[1] == sum(AIDING_DOF.values())


def test_an_ekf_job_in_a_fresh_worker_imports_no_scipy_stats(tmp_path):
    """A fusion worker's start and an EKF job import no scipy.stats (a third of a second at
    each worker's start, and more inside its first job)."""
    import subprocess
    import sys

    from uavfusion.datasets.store import Store
    from uavfusion.pipeline.generate import generate_seeds
    from uavfusion.pipeline.truth.simulate import load_spec, simulate_to_store
    from uavfusion.sensors.config import default_config

    store = Store(tmp_path / "store")
    traj, _ = simulate_to_store(load_spec(ROOT / "examples" / "turn.toml"), store)
    generate_seeds(store, traj, [0], default_config())
    code = f"""
import sys
from uavfusion.pipeline.montecarlo import _warm_worker
_warm_worker()
from uavfusion.datasets.store import Store
from uavfusion.pipeline.fusion import run_fusion
run_fusion(Store({str(store.root)!r}), {traj!r}, 0, {{"type": "ekf", "output_rate_hz": 10}})
print("scipy.stats" in sys.modules)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out[-1] == "False"
