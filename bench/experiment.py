"""Benchmark: N seeds x EKF on the 10-minute racetrack_landing with 1 and with 2 workers
(speedup) and the evaluation time over the N runs, in one run.  Prints JSON.

    python bench/experiment.py [--seeds 100] [--repeats 1]

Each timing is a whole N-seed experiment (``run_experiment``, as ``uavfusion run`` does:
the pool started, every job run, the pool shut down), its estimates deleted before it.
These virtual machines lose CPU to the host ("steal", up to half of it in one run here),
so every run reports the seconds stolen during it, and ``--repeats R`` runs the pair R
times in the order 1-2, 2-1, 1-2, ... (drift cancels); the walls are summed per worker
count.  Beside the walls: each job's own time in its worker (alone, and beside another),
and what is left of the wall (starting the workers, their first imports and kernel loads,
the last job's imbalance).  ``speedup_steal_corrected`` takes the stolen seconds out of the
walls (all of them with one worker, half with two: one share per busy vCPU).  Before each
run, a host control: the same fixed compute in two processes against one
(``machine.host_pair_ratio``); 2 over its mean is the speedup the host allowed at the time,
whatever the code.  The generation is not timed.
"""

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

from machine import Steal, host_pair_ratio

from uavfusion.datasets.store import Store
from uavfusion.pipeline.evaluate import evaluate
from uavfusion.pipeline.experiment import load_experiment
from uavfusion.pipeline.generate import generate_seeds
from uavfusion.pipeline.montecarlo import run_experiment
from uavfusion.pipeline.truth.simulate import load_spec, simulate_to_store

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
    ap.add_argument("--repeats", type=int, default=1)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        full = experiment(d, 0, args.seeds - 1)
        store = Store(Path(d) / "store")
        traj_id, _ = simulate_to_store(load_spec(SPEC), store)
        generate_seeds(store, traj_id, list(full.seeds), full.sensors, workers=2)
        times, steal, runs = {1: 0.0, 2: 0.0}, {1: 0.0, 2: 0.0}, []
        jobs = {1: [], 2: []}
        for r in range(args.repeats):
            for workers in ((1, 2) if r % 2 == 0 else (2, 1)):
                shutil.rmtree(store.root / "estimates", ignore_errors=True)
                host = host_pair_ratio()
                with Steal() as st:
                    t0 = time.perf_counter()
                    rep = run_experiment(full, store, workers=workers, progress=False)
                    wall = time.perf_counter() - t0
                assert len(rep.done) == len(full.seeds) and not rep.failed, rep.failed
                times[workers] += wall
                jobs[workers] += rep.job_seconds
                steal[workers] += st.seconds or 0.0
                runs.append({"workers": workers, "wall_s": round(wall, 2),
                             "job_s": round(sum(rep.job_seconds) / len(rep.job_seconds), 3),
                             "rest_s": round(wall - sum(rep.job_seconds) / workers, 2),
                             "steal_s": st.seconds, "host_pair_ratio": host})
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
        # the walls less the CPU stolen from the busy vCPUs: one worker loses its steal
        # (the idle vCPU is halted and accrues none), two workers half of both vCPUs' each
        "speedup_steal_corrected": round((times[1] - steal[1]) / (times[2] - steal[2] / 2), 3),
        # a job's own time in its worker, alone and beside another: without the rest of
        # the wall (rest_s) the speedup would be 2 x their ratio
        "job_s_1_worker": round(sum(jobs[1]) / len(jobs[1]), 3),
        "job_s_2_workers": round(sum(jobs[2]) / len(jobs[2]), 3),
        "job_speedup_ceiling": round(2 * sum(jobs[1]) / len(jobs[1]) * len(jobs[2])
                                     / sum(jobs[2]), 3),
        # the same fixed compute in two processes against one, just before each run: 2 /
        # its mean is what the host let two cores give at the time
        "host_ceiling": round(2 * len(runs) / sum(r["host_pair_ratio"] for r in runs), 3),
        "evaluation_s": round(t_eval, 3),
        "evaluation_with_figures_s": round(t_fig, 3),
        "steal_s": {"1_worker": round(steal[1], 2), "2_workers": round(steal[2], 2),
                    "evaluation": st.seconds},
        "runs": runs,
        "targets": {"speedup": 1.7, "evaluation_s": 2.0}}, indent=2))


if __name__ == "__main__":
    main()
