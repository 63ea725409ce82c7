"""Benchmark: N seeds x EKF on the 10-minute racetrack_landing with 1 and with 2 workers
(speedup) and the evaluation time over the N runs, in one run.  Prints JSON.

    python bench/experiment.py [--seeds 100] [--rounds 5]

These virtual machines lose minutes at a time to the host ("steal": up to half the CPU
in one run here), which made a 1-worker run and a 2-worker run minutes apart incomparable
(speedups from 1.3x to 2.3x).  So the seeds are split into rounds and each round runs with
1 and with 2 workers back to back (the order alternating), and the walls are summed per
worker count: both see the same machine.  The generation is not timed.
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

from machine import Steal

from uavfusion.datasets.store import Store
from uavfusion.pipeline.evaluate import evaluate
from uavfusion.pipeline.experiment import load_experiment
from uavfusion.pipeline.generate import generate_seeds
from uavfusion.pipeline.montecarlo import run_experiment
from uavfusion.pipeline.simulate import load_spec, simulate_to_store

SPEC = Path(__file__).resolve().parents[1] / "examples" / "racetrack_landing.toml"


EXPERIMENT = """
name = "bench"
trajectory = "{spec}"
seeds = "{first}-{last}"
[sensors]
imu = {{ preset = "consumer", rate_hz = 100 }}
gps = {{ rate_hz = 5 }}
baro = {{ rate_hz = 10 }}
[[filter]]
name = "ekf"
type = "ekf"
"""


def experiment(d, first, last):
    f = Path(d) / f"bench-{first}-{last}.toml"
    f.write_text(EXPERIMENT.format(spec=SPEC, first=first, last=last))
    return load_experiment(f)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        full = experiment(d, 0, args.seeds - 1)
        stores = {w: Store(Path(d) / f"store{w}") for w in (1, 2)}
        for store in stores.values():
            traj_id, _ = simulate_to_store(load_spec(SPEC), store)
            generate_seeds(store, traj_id, list(full.seeds), full.sensors, workers=2)
        times, steal, rounds = {1: 0.0, 2: 0.0}, {1: 0.0, 2: 0.0}, []
        jobs = {1: [], 2: []}
        edges = [round(i * args.seeds / args.rounds) for i in range(args.rounds + 1)]
        for r in range(args.rounds):
            exp = experiment(d, edges[r], edges[r + 1] - 1)
            row = {"seeds": len(exp.seeds)}
            for workers in ((1, 2) if r % 2 == 0 else (2, 1)):
                with Steal() as st:
                    t0 = time.perf_counter()
                    rep = run_experiment(exp, stores[workers], workers=workers, progress=False)
                    wall = time.perf_counter() - t0
                assert len(rep.done) == len(exp.seeds) and not rep.failed, rep.failed
                times[workers] += wall
                jobs[workers] += rep.job_seconds
                steal[workers] += st.seconds or 0.0
                row[f"wall_s_{workers}"] = round(wall, 2)
                row[f"steal_s_{workers}"] = st.seconds
            rounds.append(row)
        store = stores[2]
        with Steal() as st:
            t0 = time.perf_counter()
            evaluate(full, store, traj_id, figures=False)
            t_eval = time.perf_counter() - t0
        t0 = time.perf_counter()
        evaluate(full, store, traj_id, figures=True)
        t_fig = time.perf_counter() - t0
    print(json.dumps({
        "benchmark": "experiment", "spec": SPEC.name, "seeds": args.seeds, "filter": "ekf",
        "wall_s_1_worker": round(times[1], 2), "wall_s_2_workers": round(times[2], 2),
        "speedup": round(times[1] / times[2], 3),
        # a job's own time in its worker, alone and beside another: the ceiling of the
        # speedup is 2 x their ratio; the rest of the wall is starting the workers
        "job_s_1_worker": round(sum(jobs[1]) / len(jobs[1]), 3),
        "job_s_2_workers": round(sum(jobs[2]) / len(jobs[2]), 3),
        "job_speedup_ceiling": round(2 * sum(jobs[1]) / len(jobs[1]) * len(jobs[2])
                                     / sum(jobs[2]), 3),
        "evaluation_s": round(t_eval, 3),
        "evaluation_with_figures_s": round(t_fig, 3),
        "steal_s": {"1_worker": round(steal[1], 2), "2_workers": round(steal[2], 2),
                    "evaluation": st.seconds},
        "rounds": rounds,
        "targets": {"speedup": 1.7, "evaluation_s": 2.0}}, indent=2))


if __name__ == "__main__":
    main()
