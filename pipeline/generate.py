"""Measurement generations: every sensor applied to every truth sample, per seed.

Randomness: each (trajectory, seed, sensor) gets its own Generator from
``SeedSequence(entropy=seed, spawn_key=(h(trajectory id), h(sensor name)))`` with ``h`` a
stable 32-bit hash, so a sensor's noise does not change when another sensor is added or
changed, and parallel workers give bit-identical data to a serial run.
"""

import os
from concurrent.futures import ProcessPoolExecutor, as_completed

import numpy as np

from uavfusion.datasets.schema import MEASUREMENTS_FORMAT, fixed_point
from uavfusion.datasets.store import (
    Store,
    metadata_or_reason,
    read_columns,
    stored_metadata,
    table_from_columns,
    write_table,
)
from uavfusion.frames import UavfusionError
from uavfusion.pipeline.progress import Bar
from uavfusion.pipeline.seeds import rng_for, stable_hash32  # noqa: F401 (their old home)
from uavfusion.pipeline.truth.simulate import load_truth
from uavfusion.sensors.config import MODELS

#: columns stored as float32 (their noise is far above float32's resolution) unless stored
#: in fixed point (datasets.schema.FIXED_POINT); the rest, time and geodetic coordinates,
#: stay float64
FLOAT32 = {n: m.float32 for n, m in MODELS.items()}


def generate_seed(truth, traj_id, seed, config, sensors=None, realized=None):
    """Dense tables ``{sensor: columns}`` of one seed (pure: nothing is written).

    A sensor's faults (:mod:`uavfusion.sensors.faults`) act on its fault-free table with
    their own stream ``rng_for(traj_id, seed, sensor, "faults")``; what they did (drawn
    windows, bursts) goes into the dict ``realized`` under the sensor's name."""
    from uavfusion.sensors import faults

    out = {}
    for spec in config.sensors:
        if sensors is None or spec.name in sensors:
            out[spec.name] = spec.simulate(truth, rng_for(traj_id, seed, spec.name))
            if spec.faults:
                out[spec.name], done = faults.apply(
                    spec.name, out[spec.name], truth, spec.faults, spec.params,
                    rng_for(traj_id, seed, spec.name, "faults"))
                if realized is not None:
                    realized[spec.name] = done
    return out


def _todo(store, traj_id, seed, config, force, healed, stored=None):
    """Sensors of this seed to (re)generate; raises if one is there from another config.

    A file that cannot be read (truncated, empty, a bad footer) is generated again from its
    seed, bit-identical to what it held (``healed`` gets a line naming it).  ``stored``:
    the files' ``(metadata, reason)`` read beforehand (``store.stored_metadata``)."""
    todo = []
    for spec in config.sensors:
        path = store.measurement_path(traj_id, seed, spec.name)
        if stored is not None:
            found = None if force else stored.get(path)
        else:
            found = metadata_or_reason(path) if path.is_file() and not force else None
        if found is not None:
            meta, bad = found
            if bad is not None:
                healed.append(f"regenerating {path}: unreadable ({bad})")
                todo.append(spec.name)
                continue
            have = meta.get("config_hash")
            if have == spec.config_hash:
                continue
            raise UavfusionError(
                f"seed {seed} of {traj_id} already holds `{spec.name}` generated from another "
                f"sensor config ({have} vs {spec.config_hash}); remove it with `uavfusion "
                f"datasets rm {traj_id} --seed {seed}` or pass --force")
        todo.append(spec.name)
    return todo


def write_seed(store, traj_id, seed, config, truth, sensors, *, fixed=True):
    """Generate and store the ``sensors`` of one seed: the noisy columns in fixed point
    (:func:`uavfusion.datasets.schema.fixed_point`, format 2), or with ``fixed=False`` as
    format 1 did (float32, the GPS's ``err_*`` kept); the faults' truth errors float32, their
    drawn windows in the metadata.  The seed is published last."""
    from uavfusion.sensors.faults import FAULT_COLUMNS

    realized = {}
    tables = generate_seed(truth, traj_id, seed, config, sensors, realized)
    for name, cols in tables.items():
        spec = config[name]
        meta = {"kind": "measurements", "trajectory": traj_id, "seed": seed, "sensor": name,
                "config_hash": spec.config_hash, "config": spec.model_toml(),
                "preset": spec.preset or ""}
        if name in realized:  # the faults' drawn windows: the truth of when each acted
            meta["faults"] = realized[name]
        steps = {}
        if fixed:
            cols, steps = fixed_point(name, cols, spec.params)
            meta.update(store_format=MEASUREMENTS_FORMAT, fixed_point=steps)
        faulty = set(FAULT_COLUMNS.get(name, ())) & set(cols)
        float32 = (set(FLOAT32.get(name, ())) | faulty) - set(steps)
        write_table(store.measurement_path(traj_id, seed, name),
                    table_from_columns(cols, meta, float32=float32))
    store.publish_seed(traj_id, seed)


_W = {}


def _init_worker(root, traj_id):
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    _W["store"] = Store(root)
    _W["truth"] = load_truth(_W["store"], traj_id)


def _work(traj_id, seed, config, sensors):
    write_seed(_W["store"], traj_id, seed, config, _W["truth"], sensors)
    return seed


def _work_on(root, traj_id, seed, config, sensors):
    """One seed on an executor's worker (a Dask worker: no initializer), the truth read
    once per worker process and trajectory."""
    if _W.get("key") != (str(root), traj_id):
        _init_worker(root, traj_id)
        _W["key"] = (str(root), traj_id)
    return _work(traj_id, seed, config, sensors)


def generate_seeds(store, traj_id, seeds, config, *, workers=1, force=False, progress=False,
                   healed=None, executor=None):
    """Generate and store the given seeds; returns ``{"generated": [...], "skipped": [...]}``.

    ``executor``, a ``concurrent.futures`` executor (``montecarlo.executor``: a Dask
    cluster's), runs the seeds instead of ``workers`` local processes.

    Everything is validated before the first file is written (rates against the truth
    rate, conflicting earlier generations).  Unreadable files of the seeds are generated
    again, with one line each appended to the list ``healed`` (or, without a list, printed
    on stderr or above the bar).
    """
    if store.is_log(traj_id):
        raise UavfusionError(f"{traj_id} is an imported log: its measurements are the log's "
                             "(seed 0); sensor data are generated for simulated trajectories")
    path = store.scoring_path(traj_id)
    if path is None:
        raise UavfusionError(f"no truth for trajectory {traj_id} in {store.root}")
    # the times only: a resumed or repeated run has nothing to generate (the whole truth
    # is a fifth of a second to read), the serial path reads the rest when it needs it
    dense = 1.0 / float(np.median(np.diff(read_columns(path, ["t"])["t"])))
    for spec in config.sensors:
        r = spec.selection.rate_hz
        if r is not None and r > dense * (1 + 1e-9):
            raise UavfusionError(f"`rate_hz` {r} of [{spec.name}] is above the truth rate "
                                 f"{dense:g} Hz of {traj_id}")
    lines = []
    stored = None
    if store.remote:  # one listing and concurrent footer reads, not two requests a file
        stored = stored_metadata(store, "measurements", traj_id, [
            store.measurement_path(traj_id, s, spec.name) for s in seeds
            for spec in config.sensors])
    plan = {s: _todo(store, traj_id, s, config, force, lines, stored) for s in seeds}
    jobs = [s for s in seeds if plan[s]]
    skipped = [s for s in seeds if not plan[s]]
    published = set(store.seeds(traj_id))
    for s in skipped:  # complete, but killed before it was published (an object store)
        if s not in published:
            store.publish_seed(traj_id, s)
    bar = Bar(progress, len(jobs), f"generating {traj_id}", unit="seeds")
    if healed is None:
        for line in lines:
            bar.log(line)
    else:
        healed += lines
    if executor is not None:
        futs = [executor.submit(_work_on, store.root, traj_id, s, config, plan[s]) for s in jobs]
        for f in as_completed(futs):
            f.result()
            bar.advance()
    elif workers <= 1 or len(jobs) <= 1:
        truth = load_truth(store, traj_id) if jobs else None
        for s in jobs:
            write_seed(store, traj_id, s, config, truth, plan[s])
            bar.advance()
    else:
        with ProcessPoolExecutor(workers, initializer=_init_worker,
                                 initargs=(store.root, traj_id)) as ex:
            futs = [ex.submit(_work, traj_id, s, config, plan[s]) for s in jobs]
            for f in as_completed(futs):
                f.result()
                bar.advance()
    bar.close()
    return {"generated": jobs, "skipped": skipped}
