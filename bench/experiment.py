"""Benchmark: N seeds x EKF on the 10-minute racetrack_landing with 1 and with 2 workers
(speedup) and the evaluation time over the N runs, in one run.  Prints JSON.

    python bench/experiment.py [--seeds 100]
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

from uavfusion.datasets.store import Store
from uavfusion.pipeline.evaluate import evaluate
from uavfusion.pipeline.experiment import load_experiment
from uavfusion.pipeline.generate import generate_seeds
from uavfusion.pipeline.montecarlo import run_experiment
from uavfusion.pipeline.simulate import load_spec, simulate_to_store

SPEC = Path(__file__).resolve().parents[1] / "examples" / "racetrack_landing.toml"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=100)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        exp_file = Path(d) / "bench.toml"
        exp_file.write_text(f"""
name = "bench"
trajectory = "{SPEC}"
seeds = {{ count = {args.seeds}, root = 0 }}
[sensors]
imu = {{ preset = "consumer", rate_hz = 100 }}
gps = {{ rate_hz = 5 }}
baro = {{ rate_hz = 10 }}
[[filter]]
name = "ekf"
type = "ekf"
""")
        exp = load_experiment(exp_file)
        times = {}
        for workers in (1, 2):
            store = Store(Path(d) / f"store{workers}")
            traj_id, _ = simulate_to_store(load_spec(SPEC), store)
            generate_seeds(store, traj_id, list(exp.seeds), exp.sensors, workers=2)
            t0 = time.perf_counter()  # the fusion jobs only: generation is not timed
            run_experiment(exp, store, workers=workers, progress=False)
            times[workers] = time.perf_counter() - t0
        t0 = time.perf_counter()
        evaluate(exp, store, traj_id, figures=False)
        t_eval = time.perf_counter() - t0
        t0 = time.perf_counter()
        evaluate(exp, store, traj_id, figures=True)
        t_fig = time.perf_counter() - t0
    print(json.dumps({
        "benchmark": "experiment", "spec": SPEC.name, "seeds": args.seeds, "filter": "ekf",
        "wall_s_1_worker": round(times[1], 2), "wall_s_2_workers": round(times[2], 2),
        "speedup": round(times[1] / times[2], 3), "evaluation_s": round(t_eval, 3),
        "evaluation_with_figures_s": round(t_fig, 3),
        "targets": {"speedup": 1.7, "evaluation_s": 2.0}}, indent=2))


if __name__ == "__main__":
    main()
