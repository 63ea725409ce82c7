"""Benchmarks of an N-seed EKF experiment on the 10-minute racetrack_landing.  Prints JSON.

    python bench/experiment.py [--part scale|workers] [--seeds 100] [--repeats 1]

``--part scale`` (default): a job's seconds and where they go (load the truth, load and
select the streams, the filter, the estimates table with its errors and NEES, the run's
metrics, the Parquet write), every step stored and at ``output_rate_hz`` 10; MB a run and a
generation a seed; the evaluation of 100 and of 1,000 runs (4 seeds fused, their files
hard-linked under the other seeds' keys: generating 1,000 seeds would take longer than the
bench may), each in its own process with its peak RSS.  The same job, sizes and the 100-run
evaluation run on the code of ``--base`` (default: the merge-base with main) unpacked by
``git archive`` into a temporary directory and imported from there (PYTHONPATH), in the
same bench run: the ratios.  Its numba kernels compile there the first time (a minute).
Each variant (base and this code every step and at 10 Hz, and this code with the EKF's
``covariance_steps = 4`` option) is one process that runs a job whenever asked; the
variants' jobs interleave job by job, ``--repeats`` passes over the 4 seeds (the shared
host's bursts fall on all variants alike); each process's first job is not counted.

``--part workers``: each timing is a whole N-seed experiment (``run_experiment``, as
``uavfusion run`` does: the pool started, every job run, the pool shut down), its estimates
deleted before it, for three variants, each in its own process: the ``--base`` code, this
code, and this code with the workers kept between runs (``keep_workers``: a sweep of runs
in one Python process; one unmeasured run of each worker count first).  The variants
alternate and ``--repeats R`` runs each pair R times in the order 1-2, 2-1, ... (drift
cancels); the walls are summed per worker count.
These virtual machines lose CPU to the host ("steal", up to half of it in one run here),
so every run reports the seconds stolen during it.  Beside the walls: each job's own time
in its worker (alone, and beside another), and what is left of the wall (``rest_s``:
starting the workers, their first imports and kernel loads, the last job's imbalance).
``speedup_steal_corrected`` takes the stolen seconds out of the walls (all of them with
one worker, half with two: one share per busy vCPU).  Before each run, a host control:
the same fixed compute in two processes against one (``machine.host_pair_ratio``); 2
over its mean is the speedup the host allowed at the time, whatever the code.  The
generation is not timed.
"""

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

from machine import Steal, host_pair_ratio

# no uavfusion import at module level: every spawned worker imports this main module, as a
# worker of `uavfusion run` imports the CLI's (which imports nothing heavy); the functions
# import what they use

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
{extra}"""


def experiment(d, first, last, output_rate_hz=None, covariance_steps=None):
    """The bench experiment over seeds ``first..last`` (its file in ``d``); with
    ``covariance_steps``, the EKF's option (``filters.ekf.EkfConfig``)."""
    from uavfusion.pipeline.experiment import load_experiment

    extra = "" if output_rate_hz is None else f"output_rate_hz = {output_rate_hz}\n"
    tag = "" if output_rate_hz is None else f"-{output_rate_hz:g}hz"
    if covariance_steps is not None:
        extra += f"covariance_steps = {covariance_steps}\n"
        tag += f"-cov{covariance_steps}"
    f = Path(d) / f"bench-{first}-{last}{tag}.toml"
    f.write_text(EXPERIMENT.format(spec=SPEC, first=first, last=last, extra=extra))
    return load_experiment(f)


def workers_runs(args):
    """``--part workers-runs`` (this code or the base's, in its own process): the N-seed
    experiment of ``--exp`` on ``--store`` with 1 and 2 workers in the order ``--order``,
    each run's wall, mean job, rest of the wall, steal and the host's pair ratio before
    it.  ``--keep``: the workers are kept between runs (``keep_workers``), after one
    unmeasured run of each count (their start), so each run is a warm pool's."""
    from uavfusion.datasets.store import Store
    from uavfusion.pipeline import montecarlo
    from uavfusion.pipeline.experiment import load_experiment
    from uavfusion.pipeline.montecarlo import run_experiment

    store, full = Store(args.store), load_experiment(Path(args.exp))
    order = [int(w) for w in args.order.split(",")]
    kw = {"keep_workers": True} if args.keep else {}
    if args.keep:
        for w in sorted(set(order)):
            shutil.rmtree(store.root / "estimates", ignore_errors=True)
            run_experiment(full, store, workers=w, progress=False, **kw)
    runs = []
    for w in order:
        shutil.rmtree(store.root / "estimates", ignore_errors=True)
        host = host_pair_ratio()
        with Steal() as st:
            t0 = time.perf_counter()
            rep = run_experiment(full, store, workers=w, progress=False, **kw)
            wall = time.perf_counter() - t0
        assert len(rep.done) == len(full.seeds) and not rep.failed, rep.failed
        job = sum(rep.job_seconds) / len(rep.job_seconds)
        runs.append({"workers": w, "wall_s": round(wall, 3), "job_s": round(job, 3),
                     "jobs_s": round(sum(rep.job_seconds), 3),
                     "rest_s": round(wall - sum(rep.job_seconds) / w, 2),
                     "steal_s": st.seconds or 0.0, "host_pair_ratio": host})
    if args.keep:
        montecarlo.shutdown_workers()
    return runs


def _speedups(runs):
    """The 1 over 2 workers figures of a variant's runs (walls and jobs summed)."""
    w = {n: [r for r in runs if r["workers"] == n] for n in (1, 2)}
    wall = {n: sum(r["wall_s"] for r in w[n]) for n in w}
    steal = {n: sum(r["steal_s"] for r in w[n]) for n in w}
    job = {n: sum(r["job_s"] for r in w[n]) / len(w[n]) for n in w}
    return {
        "wall_s_1_worker": round(wall[1] / len(w[1]), 2),
        "wall_s_2_workers": round(wall[2] / len(w[2]), 2),
        "speedup": round(wall[1] / wall[2], 3),
        # the walls less the CPU stolen from the busy vCPUs: one worker loses its steal
        # (the idle vCPU is halted and accrues none), two workers half of both vCPUs' each
        "speedup_steal_corrected": round((wall[1] - steal[1]) / (wall[2] - steal[2] / 2), 3),
        # a job's own time in its worker, alone and beside another: without the rest of
        # the wall (rest_s) the speedup would be 2 x their ratio
        "job_s_1_worker": round(job[1], 3), "job_s_2_workers": round(job[2], 3),
        "job_speedup_ceiling": round(2 * job[1] / job[2], 3),
        "rest_s_1_worker": round(sum(r["rest_s"] for r in w[1]) / len(w[1]), 2),
        "rest_s_2_workers": round(sum(r["rest_s"] for r in w[2]) / len(w[2]), 2)}


def workers_main(args):
    import subprocess

    from uavfusion.datasets.store import Store
    from uavfusion.pipeline.evaluate import evaluate
    from uavfusion.pipeline.generate import generate_seeds
    from uavfusion.pipeline.truth.simulate import load_spec, simulate_to_store

    root = Path(__file__).resolve().parents[1]
    rev = args.base or subprocess.run(["git", "-C", str(root), "merge-base", "HEAD", "main"],
                                      check=True, capture_output=True, text=True).stdout.strip()
    sha, base_path = _base_code(rev)
    with tempfile.TemporaryDirectory() as d:
        full = experiment(d, 0, args.seeds - 1)
        store = Store(Path(d) / "store")
        traj_id, _ = simulate_to_store(load_spec(SPEC), store)
        generate_seeds(store, traj_id, list(full.seeds), full.sensors, workers=2)
        # base, this code (a fresh pool a run, as `uavfusion run`) and this code with kept
        # workers alternate, each pair in the order 1-2, 2-1, ... (drift cancels)
        runs = {"base": [], "new": [], "new_kept_workers": []}
        for r in range(args.repeats):
            order = "1,2" if r % 2 == 0 else "2,1"
            # (this code last: the evaluation below reads this code's run ids)
            for which in (("base", "new_kept_workers", "new") if r % 2 == 0
                          else ("new_kept_workers", "base", "new")):
                a = ["--part", "workers-runs", "--store", store.root, "--exp", full.source,
                     "--order", order] + (["--keep"] if which == "new_kept_workers" else [])
                runs[which] += _sub(a, base_path if which == "base" else None)
        with Steal() as st:
            t0 = time.perf_counter()
            evaluate(full, store, traj_id, figures=False)
            t_eval = time.perf_counter() - t0
    every = [r for v in runs.values() for r in v]
    out = {w: _speedups(v) for w, v in runs.items()}
    print(json.dumps({
        "benchmark": "experiment-workers", "spec": SPEC.name, "seeds": args.seeds,
        "filter": "ekf", "base": sha, **out,
        "wall_speedup_vs_base": {
            w: {n: round(out["base"][f"wall_s_{n}"] / out[w][f"wall_s_{n}"], 3)
                for n in ("1_worker", "2_workers")} for w in out if w != "base"},
        # the same fixed compute in two processes against one, just before each run: 2 /
        # its mean is what the host let two cores give at the time
        "host_ceiling": round(2 * len(every) / sum(r["host_pair_ratio"] for r in every), 3),
        "evaluation_s": round(t_eval, 3), "evaluation_steal_s": st.seconds,
        "runs": runs, "targets": {"speedup": 1.8}}, indent=2))


#: what a job's seconds are split into: the functions run_fusion calls, timed by their names
#: in pipeline.fusion (the same in the base code); estimates_table includes the errors and
#: the NEES, reported apart
PHASES = ("load_trajectory", "load_streams", "estimates_table", "errors_vs_truth", "nees",
          "nees_blocks", "run_metrics", "generation_key", "generation_metadata",
          "to_fixed_point", "table_from_columns", "write_table")


def _job_timer(store, traj_id, exp):
    """A function running one job of seed ``s`` (``run_fusion`` as a worker runs it: one
    thread) and returning its phases' seconds, total, CPU, filter (``Filter.run``) and MB
    written; the process's first job (kernel loads, the truth cache, as a worker's first)
    is run and not counted."""
    import pyarrow as pa
    from threadpoolctl import threadpool_limits

    import uavfusion.pipeline.fusion as F

    pa.set_cpu_count(1)
    pa.set_io_thread_count(1)
    threadpool_limits(1)
    acc = {n: 0.0 for n in PHASES}

    def timed(name, f):
        def g(*a, **k):
            t0 = time.perf_counter()
            try:
                return f(*a, **k)
            finally:
                acc[name] += time.perf_counter() - t0
        return g

    for name in PHASES:
        if hasattr(F, name):
            setattr(F, name, timed(name, getattr(F, name)))

    def job(seed):
        acc.update({n: 0.0 for n in PHASES})
        t0, c0 = time.perf_counter(), time.process_time()
        res = F.run_fusion(store, traj_id, seed, exp.filters[0], source=exp.source,
                           selection=exp.selection)
        row = {"total": time.perf_counter() - t0, "filter": res.seconds, **acc,
               # CPU seconds: less of what other processes take (not their caches)
               "cpu_total": time.process_time() - c0,
               "MB": res.path.stat().st_size / 1e6, "rows": len(res.columns["t"]),
               "path": str(res.path), "rmse_pos_h": res.metrics["rmse_pos_h"]}
        row["estimates_table"] -= row["errors_vs_truth"] + row["nees"] + row["nees_blocks"]
        row["rest"] = row["total"] - row["filter"] - sum(row[p] for p in PHASES)
        return row

    job(0)
    return job


def phases(store, traj_id, seeds, exp, reps=1):
    """Each job of ``seeds`` x ``reps``: :func:`_job_timer`'s row."""
    job = _job_timer(store, traj_id, exp)
    return [job(seed) for _ in range(reps) for seed in seeds]


def phases_server(store, traj_id, exp):
    """``--part phases-server``: a job a seed read from stdin, its row (JSON) on stdout."""
    import sys

    job = _job_timer(store, traj_id, exp)
    print("ready", flush=True)
    for line in sys.stdin:
        print(json.dumps(job(int(line))), flush=True)


class _Servers:
    """One ``--part phases-server`` process a variant (this code, or the base's on its
    PYTHONPATH), each asked for one job at a time: the variants' jobs interleave job by
    job, so a burst of the other processes on the host falls on all of them alike."""

    def __init__(self, specs):
        import os
        import subprocess
        import sys

        self.procs = {}
        for which, (store, exp, pythonpath) in specs.items():
            env = {**os.environ,
                   "POLARS_MAX_THREADS": os.environ.get("POLARS_MAX_THREADS", "2")}
            if pythonpath:
                env["PYTHONPATH"] = pythonpath
            self.procs[which] = subprocess.Popen(
                [sys.executable, __file__, "--part", "phases-server", "--store", str(store),
                 "--exp", str(exp)], env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                text=True)
        for which, p in self.procs.items():
            if p.stdout.readline().strip() != "ready":
                raise RuntimeError(f"the phases server of {which} did not start")

    def job(self, which, seed):
        p = self.procs[which]
        p.stdin.write(f"{seed}\n")
        p.stdin.flush()
        return json.loads(p.stdout.readline())

    def close(self):
        for p in self.procs.values():
            p.stdin.close()
            p.wait()


def _median_job(jobs):
    """The median of each phase over the jobs (each process's first is not among them:
    :func:`phases`)."""
    import numpy as np

    use = jobs
    keys = ["total", "cpu_total", "filter", *PHASES, "rest", "MB"]
    return {k: round(float(np.median([j[k] for j in use])), 4) for k in keys} | {
        "rows": use[0]["rows"], "jobs": len(use)}


def _peak_rss_mb():
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _link_runs(store, traj_id, paths, n):
    """Hard-link the estimates ``paths`` of seeds 0..k-1 under seeds k..n-1 (round robin)."""
    import os

    for s in range(len(paths), n):
        src = Path(paths[s % len(paths)])
        p = store.estimates_path(traj_id, s, src.parent.name[7:])
        p.parent.mkdir(parents=True, exist_ok=True)
        if not p.exists():
            os.link(src, p)


def _sub(args, pythonpath=None):
    """This file run with ``args`` in a new process (the base code on ``pythonpath``):
    its JSON."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "POLARS_MAX_THREADS": os.environ.get("POLARS_MAX_THREADS", "2")}
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    p = subprocess.run([sys.executable, __file__, *map(str, args)], env=env,
                       capture_output=True, text=True)
    if p.returncode:
        raise RuntimeError(f"{' '.join(map(str, args))} failed:\n{p.stderr}")
    out = p.stdout
    return json.loads(out.strip().splitlines()[-1])


def _base_code(rev):
    """The package at git ``rev`` unpacked under /tmp (kept: its numba cache lives there);
    returns the PYTHONPATH that imports it as ``uavfusion``."""
    import subprocess

    root = Path(__file__).resolve().parents[1]
    sha = subprocess.run(["git", "-C", str(root), "rev-parse", rev], check=True,
                         capture_output=True, text=True).stdout.strip()
    d = Path(tempfile.gettempdir()) / f"uavfusion-bench-base-{sha[:12]}"
    if not (d / "py" / "uavfusion").exists():
        (d / "src").mkdir(parents=True, exist_ok=True)
        archive = subprocess.run(["git", "-C", str(root), "archive", sha], check=True,
                                 capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(d / "src")], input=archive, check=True)
        (d / "py").mkdir(exist_ok=True)
        (d / "py" / "uavfusion").symlink_to(d / "src")
    return sha[:12], str(d / "py")


def scale_main(args):
    import subprocess

    from uavfusion.datasets.store import Store, file_size
    from uavfusion.pipeline.generate import write_seed
    from uavfusion.pipeline.truth.simulate import load_spec, load_truth, simulate_to_store

    root = Path(__file__).resolve().parents[1]
    rev = args.base or subprocess.run(["git", "-C", str(root), "merge-base", "HEAD", "main"],
                                      check=True, capture_output=True, text=True).stdout.strip()
    sha, base_path = _base_code(rev)
    k = 4  # seeds fused; the evaluations link their files under more seeds
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        new, old = Store(d / "new"), Store(d / "old")
        traj_id, _ = simulate_to_store(load_spec(SPEC), new)
        for sub in ("trajectories", "truth", "forces"):
            shutil.copytree(new.root / sub, old.root / sub)
        exp = experiment(d, 0, k - 1)
        truth = load_truth(new, traj_id)
        for s in range(k):  # this code's generation, and the base's format
            write_seed(new, traj_id, s, exp.sensors, truth, None)
            write_seed(old, traj_id, s, exp.sensors, truth, None, fixed=False)
        gen_mb = {"new": file_size(new.seed_dir(traj_id, 0)) / 1e6,
                  "base": file_size(old.seed_dir(traj_id, 0)) / 1e6}
        e10 = experiment(d, 0, k - 1, 10)
        variants = {"base": exp, "every_step": exp, "base_10hz": e10, "10hz": e10,
                    # the EKF's option (off by default): P once every 4 IMU steps
                    "10hz_cov4_option": experiment(d, 0, k - 1, 10, 4)}
        servers = _Servers({w: (old.root, e.source, base_path) if w.startswith("base")
                            else (new.root, e.source, None) for w, e in variants.items()})
        jobs = {w: [] for w in variants}
        try:
            for r in range(args.repeats * k):  # job by job, the order turned each time
                order = list(variants) if r % 2 == 0 else list(reversed(variants))
                for which in order:
                    jobs[which].append(servers.job(which, r % k))
        finally:
            servers.close()
        job = {w: _median_job(j) for w, j in jobs.items()}
        evals = {}
        for which, store, n, py in () if args.jobs_only else (
                ("10hz", new, 100, None), ("10hz", new, 1000, None),
                ("every_step", new, 100, None), ("base", old, 100, base_path)):
            _link_runs(store, traj_id, [j["path"] for j in jobs[which][:k]], n)
            e = experiment(d, 0, n - 1, 10 if which == "10hz" else None)
            evals[f"{which}_{n}_runs"] = _sub(["--part", "evaluate", "--store", store.root,
                                               "--exp", e.source], py)
    rmse = {w: round(j[0]["rmse_pos_h"], 6) for w, j in jobs.items()}
    print(json.dumps({
        "benchmark": "experiment-scale", "spec": SPEC.name, "filter": "ekf", "base": sha,
        "job_s": {w: j["total"] for w, j in job.items()},
        "job_speedup_vs_base": {
            w: round(job["base_10hz" if "10hz" in w else "base"]["total"] / j["total"], 2)
            for w, j in job.items() if not w.startswith("base")},
        # the fastest job of each: the least disturbed by the other processes of a shared
        # host (a median moves with their bursts)
        "job_s_min": {w: round(min(r["total"] for r in jobs[w]), 4) for w in jobs},
        "job_speedup_vs_base_min": {
            w: round(min(r["total"] for r in jobs["base_10hz" if "10hz" in w else "base"])
                     / min(r["total"] for r in jobs[w]), 2)
            for w in jobs if not w.startswith("base")},
        "filter_s_min": {w: round(min(r["filter"] for r in jobs[w]), 4) for w in jobs},
        "job_outside_filter_s_min": {
            w: round(min(r["total"] - r["filter"] for r in jobs[w]), 4) for w in jobs},
        "job_cpu_s": {w: j["cpu_total"] for w, j in job.items()},
        "job_cpu_speedup_vs_base": {
            w: round(job["base_10hz" if "10hz" in w else "base"]["cpu_total"] / j["cpu_total"],
                     2) for w, j in job.items() if not w.startswith("base")},
        # what is not the filter (Filter.run: the kernel and its Python around it)
        "job_outside_filter_s": {w: round(j["total"] - j["filter"], 4)
                                 for w, j in job.items()},
        "job_outside_filter_speedup_vs_base": {
            w: round((job[b]["total"] - job[b]["filter"]) / (j["total"] - j["filter"]), 2)
            for w, j in job.items() if not w.startswith("base")
            for b in ["base_10hz" if "10hz" in w else "base"]},
        "filter_us_a_step": {w: round(1e6 * j["filter"] / job["every_step"]["rows"], 2)
                             for w, j in job.items()},
        "job_phases_s": job,
        "estimates_MB_a_run": {w: j["MB"] for w, j in job.items()},
        "generation_MB_a_seed": {w: round(v, 3) for w, v in gen_mb.items()},
        "evaluation": evals,
        "evaluation_speedup_vs_base_100_runs": {
            w: round(evals["base_100_runs"]["evaluation_s"] / evals[f"{w}_100_runs"]
                     ["evaluation_s"], 2) for w in ("10hz", "every_step") if evals},
        "seed0_rmse_pos_h": rmse,
        "notes": "runs beyond the 4 fused are hard links of their files under other seeds; "
                 "the base evaluates its own estimates (every step, format 1)",
        "targets": {"job_s": 0.2, "estimates_MB_a_run": 3, "generation_MB_a_seed": 4,
                    "evaluation_s_1000_runs": 10}}, indent=2))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--part", choices=("scale", "workers", "workers-runs", "phases",
                                       "phases-server", "evaluate"),
                    default="scale")
    ap.add_argument("--seeds", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--base", help="git revision of the code to compare with (default: "
                                   "the merge-base with main)")
    ap.add_argument("--jobs-only", action="store_true",
                    help="--part scale: the jobs, sizes and phases only (no evaluations)")
    # the parts run in a new process (this code or the base's)
    ap.add_argument("--store")
    ap.add_argument("--exp")
    ap.add_argument("--seed-list")
    ap.add_argument("--order", default="1,2")
    ap.add_argument("--keep", action="store_true")
    args = ap.parse_args()
    from uavfusion.datasets.store import Store
    from uavfusion.pipeline.evaluate import evaluate
    from uavfusion.pipeline.experiment import load_experiment

    if args.part == "workers":
        return workers_main(args)
    if args.part == "scale":
        return scale_main(args)
    if args.part == "workers-runs":
        return print(json.dumps(workers_runs(args)))
    store, exp = Store(args.store), load_experiment(Path(args.exp))
    traj_id = store.trajectories()[0]
    if args.part == "phases":
        seeds = [int(s) for s in args.seed_list.split(",")]
        print(json.dumps(phases(store, traj_id, seeds, exp)))
    elif args.part == "phases-server":
        phases_server(store, traj_id, exp)
    else:
        rss0 = _peak_rss_mb()
        t0 = time.perf_counter()
        evaluate(exp, store, traj_id, figures=False)
        print(json.dumps({"runs": len(exp.seeds),
                          "evaluation_s": round(time.perf_counter() - t0, 2),
                          "peak_rss_MB": round(_peak_rss_mb()),
                          "rss_after_imports_MB": round(rss0)}))


if __name__ == "__main__":
    main()
