"""Monte Carlo runs of an experiment on an executor: local processes or Dask distributed.

Jobs are keyed by content: (trajectory, seed, sensor generation, filter config and what it
sees) name the estimates file and its metadata, with the hash of the code that made it
(``pipeline.fusion.code_key``), so a re-run skips what is done, an
interrupted experiment resumes where it stopped (writes are atomic: a killed job leaves no
partial file), and adding a filter runs only the new jobs.  Both executors are
``concurrent.futures`` executors (``Client.get_executor()`` for Dask), so the same code runs
on this machine and on a cluster; workers pin BLAS to one thread (small matrices only get
slower with more BLAS threads: measured on the filters).
"""

import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field

from uavfusion.datasets.store import Store, stored_metadata, write_text
from uavfusion.frames import UavfusionError
from uavfusion.pipeline.progress import Bar


@dataclass
class Job:
    seed: int
    name: str
    table: dict
    filter_id: str
    record: bool
    smooth: bool = False  #: also store the RTS-smoothed run (``<filter_id>-rts``)

    @property
    def key(self):
        return f"seed={self.seed}/filter={self.filter_id}"


@dataclass
class RunReport:
    exp_id: str
    traj_id: str
    done: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    failed: list = field(default_factory=list)  # (key, message)
    healed: list = field(default_factory=list)  # one line per damaged file re-made or re-run
    seconds: float = 0.0
    job_seconds: list = field(default_factory=list)  # each job's time in its worker (s)


ONE_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              "POLARS_MAX_THREADS": "1", "NUMBA_NUM_THREADS": "1"}


def _job(root, traj_id, seed, table, selection, record, smooth=False):
    """One fusion job in a worker process: returns (ok, message, seconds in the worker).

    The worker is one of N parallel jobs: BLAS, pyarrow and polars get one thread each
    (their own pools made two workers barely faster than one: 1.10x measured)."""
    from threadpoolctl import threadpool_limits

    _warm_worker()  # a no-op in a local worker (its initializer); a Dask worker's first
    from uavfusion.pipeline.fusion import run_fusion
    from uavfusion.pipeline.recording import make_recorder

    store = Store(root)  # a Path or, for an object store, a UPath with its options
    t0 = time.perf_counter()
    try:
        with threadpool_limits(1):
            rec = make_recorder(store) if record else None
            res = run_fusion(store, traj_id, seed, table, selection=selection, recorder=rec,
                             smooth=smooth)
        return True, res.diverged, time.perf_counter() - t0
    except Exception as exc:  # reported with the job's key; the others go on
        return False, f"{type(exc).__name__}: {exc}", time.perf_counter() - t0


#: the local worker pools a process keeps between runs (``run_experiment(keep_workers=
#: True)``), by worker count
_POOLS = {}


def _warm_worker():
    """A fusion worker's start, once a process: one thread for pyarrow, and the modules of
    a job imported (numpy, numba, pyarrow, polars, the filters registered), so that a
    job's time is its own.  The numba kernels load from their cache at their first call."""
    import pyarrow as pa

    pa.set_cpu_count(1)
    pa.set_io_thread_count(1)
    import polars  # noqa: F401  (the run's metrics)

    from uavfusion.pipeline import fusion, recording  # noqa: F401

    fusion.filter_registry()


def _local_pool(workers):
    """A pool of ``workers`` spawned processes, each started by :func:`_warm_worker`, with
    BLAS, polars and numba at one thread (:data:`ONE_THREAD`, read at import); the one kept
    from this process's last run when it is whole."""
    import multiprocessing as mp

    ex = _POOLS.get(workers)
    if ex is not None and not getattr(ex, "_broken", False) and \
            not getattr(ex, "_shutdown_thread", False):
        return ex
    old = {k: os.environ.get(k) for k in ONE_THREAD}
    os.environ.update(ONE_THREAD)  # inherited by the spawned workers
    try:
        ex = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                 initializer=_warm_worker)
        for _ in range(workers):  # each submission spawns a worker, with this environment
            ex.submit(int)
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    _POOLS[workers] = ex
    return ex


def shutdown_workers():
    """Stop the local worker pools kept by ``run_experiment(keep_workers=True)``."""
    for ex in _POOLS.values():
        ex.shutdown(wait=False, cancel_futures=True)
    _POOLS.clear()


def plan(exp, store, traj_id, notes=None):
    """All jobs of the experiment and whether each is already done.

    A job whose estimates file cannot be read (truncated, empty, a bad footer or
    metadata) is to do again; ``notes``, a list, gets one line for each such file."""
    from uavfusion.filters.smoother import SUFFIX
    from uavfusion.pipeline.fusion import (
        code_key,
        generation_key,
        log_sensors,
        make_filter,
        output_rate,
        run_id,
    )

    jobs, todo = [], []
    first = exp.seeds[0]
    gens = {}
    have = log_sensors(store, traj_id)
    for table in exp.filters:
        cfg, _ = make_filter(table, exp.source, have=have)
        fid = run_id(cfg, exp.selection, output_rate(table, exp.source))
        name = cfg.name or cfg.type
        for seed in exp.seeds:
            jobs.append(Job(seed, name, table, fid, exp.record.wants(seed, first, name),
                            exp.smoothed(table)))
    fids = [(j.filter_id, j.filter_id + SUFFIX) if j.smooth else (j.filter_id,) for j in jobs]
    paths = [store.estimates_path(traj_id, j.seed, f)
             for j, fs in zip(jobs, fids, strict=True) for f in fs]
    stored = stored_metadata(store, "estimates", traj_id, paths)
    for job, fs in zip(jobs, fids, strict=True):
        current = True
        for f in fs:
            path = store.estimates_path(traj_id, job.seed, f)
            meta, bad = stored.get(path, (None, None))
            if bad is not None and notes is not None:
                notes.append(f"re-running {path}: unreadable ({bad})")
            if meta is not None and job.seed not in gens:
                gens[job.seed] = generation_key(store, traj_id, job.seed)
            current = current and meta is not None and meta.get(
                "generation") == gens[job.seed] and meta.get("code") == code_key()
        if current and (not job.record or _recording(store, traj_id, job).is_file()):
            continue
        todo.append(job)
    return jobs, _submission_order(todo)


def _submission_order(todo):
    """Each filter's first job first, then the rest filter by filter.

    The first job of a filter in a fresh environment compiles its numba kernels (the EKF's
    ~13 s, the UKF's ~10 s), and workers that all start on the same filter compile the same
    kernels side by side; started on different filters they compile different ones, and
    later jobs load them from numba's cache.  The rest stay grouped by filter, so the last
    jobs are of one filter and the tail stays even."""
    first, rest, seen = [], [], set()
    for job in todo:
        (rest if job.filter_id in seen else first).append(job)
        seen.add(job.filter_id)
    return first + rest


def _recording(store, traj_id, job):
    from uavfusion.pipeline.recording import default_rrd_path

    return default_rrd_path(store, traj_id, job.seed, job.filter_id)


def executor(kind="local", workers=None, scheduler=None):
    """A ``concurrent.futures`` executor and a function closing it.

    ``dask`` with ``scheduler`` connects to a running cluster (``dask scheduler`` and
    ``dask worker`` processes, dask-jobqueue, dask-kubernetes); without, it starts a
    LocalCluster of ``workers`` processes on 127.0.0.1 with no dashboard."""
    workers = workers or os.cpu_count() or 1
    if kind == "local":
        ex = _local_pool(workers)

        def close(keep=False):
            """``keep``: leave the workers running for this process's next run (warm);
            else they exit (the pool is dropped)."""
            if keep and not getattr(ex, "_broken", False):
                return
            _POOLS.pop(workers, None)
            # the workers' exit (0.3 s of interpreter teardown with numba and polars
            # loaded) need not hold up the evaluation; a job still running after an error
            # finishes in its worker and writes atomically, as before
            ex.shutdown(wait=False, cancel_futures=True)
        return ex, close
    if kind == "dask":
        try:
            import dask
            from dask.distributed import Client, LocalCluster
        except ImportError:
            raise UavfusionError("the dask executor needs `pip install uavfusion[dask]`") from None
        # Dask's nanny sets MALLOC_TRIM_THRESHOLD_=65536, which cost numpy tasks 21 % here
        dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
                         **{f"distributed.nanny.pre-spawn-environ.{k}": v
                            for k, v in ONE_THREAD.items()}})
        if scheduler:
            try:
                client = Client(scheduler, timeout=30)
            except OSError as exc:
                raise UavfusionError(f"--scheduler {scheduler}: cannot connect ({exc})") \
                    from None
            cluster = None
        else:
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                   host="127.0.0.1", dashboard_address=None)
            client = Client(cluster)
        ex = client.get_executor()

        def close(keep=False):
            client.close()
            if cluster is not None:
                cluster.close()
        return ex, close
    raise UavfusionError(f"unknown executor `{kind}` (local or dask)")


def _say(lines):
    """Damaged files re-made or re-run: one line each on stderr (the JSON stays on stdout)."""
    import sys

    for line in lines:
        print(line, file=sys.stderr)


def run_experiment(exp, store, *, workers=None, executor_kind="local", scheduler=None,
                   progress=True, evaluate=True, console=None, keep_workers=False):
    """Simulate if needed, generate every seed, run every job, then evaluate.

    ``keep_workers`` (the local executor): the worker processes stay up for this process's
    next run (:func:`shutdown_workers` stops them), which then starts no process, imports
    nothing and loads no kernel: the 1-2 s a run's workers take to start (a sweep of many
    small experiments in one Python process).

    On the ``dask`` executor the generation runs on the cluster too (one task a seed), and
    the workers read and write the store themselves: an object store (``s3://...``) when
    they run on other machines.  A worker that dies takes its running task with it; Dask
    runs it again on another worker (writes are atomic, so nothing half-written stays)."""
    from uavfusion.pipeline.generate import generate_seeds
    from uavfusion.pipeline.repair import heal_seeds, heal_trajectory
    from uavfusion.pipeline.truth.simulate import load_spec, simulate_to_store

    t0 = time.perf_counter()
    if exp.trajectory.endswith(".toml"):
        traj_id, _ = simulate_to_store(load_spec(exp.trajectory), store)
    else:
        traj_id = store.resolve(exp.trajectory)
    if not store.has_trajectory(traj_id):
        raise UavfusionError(f"no truth for {traj_id}")
    report = RunReport(exp.exp_id, traj_id)
    report.healed += heal_trajectory(store, traj_id)
    exp.check_trajectory(store, traj_id)
    exp_dir = store.root / "experiments" / exp.exp_id
    write_text(exp_dir / "experiment.toml", exp.resolved or exp.text)
    ex = close = None
    ok = False
    try:
        if not store.is_log(traj_id):
            gen_ex = None
            if executor_kind == "dask":
                ex, close = executor(executor_kind, workers, scheduler)
                gen_ex = ex
            generate_seeds(store, traj_id, list(exp.seeds), exp.sensors, workers=workers or 1,
                           progress=progress, healed=report.healed, executor=gen_ex)
            report.healed += heal_seeds(store, traj_id, exp.seeds, skip=exp.sensors.names())
        _say(report.healed)
        notes = []
        jobs, todo = plan(exp, store, traj_id, notes)
        _say(notes)
        report.healed += notes
        report.skipped = [j.key for j in jobs if j not in todo]
        if todo:
            if ex is None:
                ex, close = executor(executor_kind, workers, scheduler)
            _run_jobs(ex, exp, store, traj_id, todo, report,
                      Bar(progress, len(todo), exp.exp_id, unit="runs", console=console))
        ok = True
    finally:
        if close is not None:
            close(keep=keep_workers and ok)
    report.seconds = time.perf_counter() - t0
    return report


def _run_jobs(ex, exp, store, traj_id, todo, report, bar):
    try:
        futs = {ex.submit(_job, store.root, traj_id, j.seed, j.table, exp.selection,
                          j.record, j.smooth): j for j in todo}
        for f in as_completed(futs):
            j = futs[f]
            try:
                ok, msg, seconds = f.result()
                report.job_seconds.append(seconds)
            except Exception as exc:  # a worker that died
                ok, msg = False, f"{type(exc).__name__}: {exc}"
            (report.done.append(j.key) if ok else report.failed.append((j.key, msg)))
            if ok and msg:
                bar.log(f"job {j.key}: {msg}")
            if not ok:
                bar.log(f"job {traj_id}/{j.key} failed: {msg}")
            bar.advance()
    finally:
        bar.close()


def _evaluate_task(exp, root, traj_id, figures):
    from uavfusion.pipeline.evaluate import evaluate

    return evaluate(exp, Store(root), traj_id, figures=figures)


def evaluate_on(exp, store, traj_id, *, executor_kind="local", scheduler=None, figures=True):
    """``evaluate`` here, or with a scheduler on one of its Dask workers (next to the data:
    the store is read there, and only the summary and the per-run table come back)."""
    if executor_kind != "dask" or not scheduler:
        from uavfusion.pipeline.evaluate import evaluate

        return evaluate(exp, store, traj_id, figures=figures)
    ex, close = executor("dask", None, scheduler)
    try:
        return ex.submit(_evaluate_task, exp, store.root, traj_id, figures).result()
    finally:
        close()
