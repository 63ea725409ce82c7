"""Heal a damaged store: what cannot be read is made again where that is deterministic.

A simulated trajectory's truth and forces are re-simulated from its stored spec, and a
measurement file is generated again from its (trajectory, seed, sensor config): the
generation draws from ``generate.rng_for(trajectory, seed, sensor)`` only, so the new
file holds the same columns, bit for bit.  An unreadable estimates file is deleted, so
the next run of its experiment re-runs the job.  An imported log's tables came from the
log file and cannot be made again: they are named, with the fix (re-import the log).

A spec file is re-written from its truth's ``uavfusion.spec`` metadata.  Used on resume
(:func:`heal_trajectory` before generating, :func:`heal_seeds` after, from
``montecarlo.run_experiment``; ``generate_seeds`` and ``montecarlo.plan`` heal their own
files) and by ``uavfusion datasets verify --repair`` (:func:`repair`).
"""

import tomllib

from uavfusion.datasets.store import metadata_or_reason, unreadable, write_text
from uavfusion.frames import UavfusionError

TABLES = ("truth", "forces", "reference")


def _log_fix(store, traj_id):
    spec, _ = store.spec_or_reason(traj_id)
    src = (spec or {}).get("source")
    for p in ([] if src else [store.reference_path(traj_id), store.truth_path(traj_id)] + [
            store.measurement_path(traj_id, 0, s) for s in store.sensors(traj_id, 0)]):
        meta, _ = metadata_or_reason(p) if p.is_file() else (None, None)
        if meta and meta.get("source"):
            src = meta["source"]
            break
    src = src or "LOG"
    return (f"an imported log's data cannot be made again: re-import the log "
            f"(`uavfusion datasets rm {traj_id}` then `uavfusion import {src}`)")


def _tables(store, traj_id):
    return {"truth": store.truth_path(traj_id), "forces": store.forces_path(traj_id),
            "reference": store.reference_path(traj_id)}


def resimulate(store, traj_id):
    """Re-simulate a simulated trajectory's truth and forces from its stored spec.

    Raises
    ------
    UavfusionError
        One line, when the spec is missing, unreadable or names another trajectory.
    """
    from uavfusion.pipeline.truth.simulate import load_stored_spec, simulate_to_store

    path = store.spec_path(traj_id)
    try:
        spec = load_stored_spec(store, traj_id)
    except (OSError, ValueError, UavfusionError) as exc:
        raise UavfusionError(f"cannot re-simulate {traj_id}: its spec {path} is unusable "
                             f"({exc})") from None
    if spec.traj_id != traj_id:
        raise UavfusionError(f"cannot re-simulate {traj_id}: its spec {path} now simulates "
                             f"{spec.traj_id}")
    simulate_to_store(spec, store, force=True)


def heal_spec(store, traj_id):
    """Re-write an unreadable spec file of a simulated trajectory from its truth's metadata
    (``simulate_to_store`` stores the same text in both); return the reason it was
    unreadable, or None when it is readable.

    Raises
    ------
    UavfusionError
        One line, when the truth does not hold the spec (an imported log, a damaged truth).
    """
    from uavfusion.pipeline.truth.spec import spec_from_toml

    _, reason = store.spec_or_reason(traj_id)
    if reason is None:
        return None
    p, truth = store.spec_path(traj_id), store.truth_path(traj_id)
    meta, _ = metadata_or_reason(truth) if truth.is_file() else (None, None)
    text = (meta or {}).get("spec")
    simulated = (meta or {}).get("kind") == "truth" and "truth" not in meta and not (
        store.reference_path(traj_id).is_file())
    if not (simulated and isinstance(text, str)) or spec_from_toml(
            text, str(truth)).traj_id != traj_id:
        if store.reference_path(traj_id).is_file() or "truth" in (meta or {}):
            why = _log_fix(store, traj_id)
        elif meta is None:
            why = "its truth cannot be read either"
        else:
            why = "its truth does not hold its spec"
        raise UavfusionError(f"cannot re-make {p}: unreadable ({reason}); {why}")
    write_text(p, text)
    return reason


def heal_trajectory(store, traj_id):
    """Before a run: re-simulate an unreadable truth or forces table; return one line each.

    Raises
    ------
    UavfusionError
        One line naming the file, for what cannot be made again (an imported log's tables
        or measurements, a simulated trajectory without a usable spec).
    """
    spec_bad = heal_spec(store, traj_id)
    lines = [] if spec_bad is None else [
        f"rewriting {store.spec_path(traj_id)}: unreadable ({spec_bad})"]
    bad = {p: r for p in _tables(store, traj_id).values()
           if p.is_file() and (r := unreadable(p)) is not None}
    if store.is_log(traj_id):
        bad.update({p: r for s in store.sensors(traj_id, 0)
                    if (r := unreadable(p := store.measurement_path(traj_id, 0, s)))})
        if bad:
            p, r = next(iter(bad.items()))
            more = f" (and {len(bad) - 1} more files)" if len(bad) > 1 else ""
            raise UavfusionError(f"{p}: unreadable ({r}){more}; {_log_fix(store, traj_id)}")
        return lines
    if bad:
        resimulate(store, traj_id)
    return lines + [f"re-simulating {p}: unreadable ({r})" for p, r in bad.items()]


def _stored_configs(store, sensor):
    """The configs of ``sensor`` the store's experiments name, and its default config:
    ``{config_hash: SensorSpec}``."""
    from uavfusion.sensors.config import sensor_from_table

    out = {}
    d = store.root / "experiments"
    for f in sorted(d.glob("*/experiment.toml")) if d.is_dir() else []:
        try:
            table = tomllib.loads(f.read_text()).get("sensors", {}).get(sensor)
            if isinstance(table, dict):
                spec = sensor_from_table(sensor, table, str(f))
                out.setdefault(spec.config_hash, spec)
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError, UavfusionError):
            continue  # an experiment file that does not parse tells nothing
    spec = sensor_from_table(sensor, {}, "<defaults>")
    out.setdefault(spec.config_hash, spec)
    return out


def sensor_spec(store, traj_id, seed, sensor):
    """The sensor config an unreadable measurement file was generated with.

    Its hash is in the metadata of the seed's estimates (``generation``); the config itself
    in any readable generation of that sensor with that hash, else in an experiment file
    of the store, else it is the sensor's default config.  Without estimates, the other
    seeds' generations of the sensor must agree on one config.

    Returns
    -------
    SensorSpec
        With the default selection (the selection does not change a generation).

    Raises
    ------
    UavfusionError
        When no readable file tells the config.
    """
    from uavfusion.frames.config import build
    from uavfusion.sensors.config import MODELS, Selection, SensorSpec

    want = None
    d = store.root / "estimates" / f"trajectory={traj_id}" / f"seed={seed}"
    for e in sorted(d.rglob("estimates.parquet")) if d.is_dir() else []:
        meta, _ = metadata_or_reason(e)
        if meta and isinstance(meta.get("generation"), dict) and sensor in meta["generation"]:
            want = meta["generation"][sensor]
            break
    configs = {}
    for s in store.seeds(traj_id):
        p = store.measurement_path(traj_id, s, sensor)
        if s != seed and p.is_file():
            meta, _ = metadata_or_reason(p)
            if meta and meta.get("config_hash") and meta.get("config"):
                configs.setdefault(meta["config_hash"], meta)
    if want is not None and want not in configs:
        spec = _stored_configs(store, sensor).get(want)
        if spec is None:
            raise UavfusionError(f"no readable generation or experiment of the store holds "
                                 f"its `{sensor}` config {want}")
        return SensorSpec(sensor, spec.params, spec.preset, Selection(), spec.faults)
    if want is None and len(configs) != 1:
        raise UavfusionError(
            f"no estimates of seed {seed} name its `{sensor}` config and the other seeds hold "
            f"{len(configs)} configs of it" if configs else
            f"no other seed holds a `{sensor}` generation to take its config from")
    meta = configs[want] if want is not None else next(iter(configs.values()))
    cfg = tomllib.loads(meta["config"])
    params = build(MODELS[sensor].params, cfg["params"], where=f"[{sensor}]", source="metadata")
    from uavfusion.sensors.faults import fault_from_table

    flts = tuple(fault_from_table(sensor, f, where=f"[[{sensor}.fault]] {i}", source="metadata")
                 for i, f in enumerate(cfg.get("fault", [])))
    spec = SensorSpec(sensor, params, cfg.get("preset") or None, Selection(), flts)
    if spec.config_hash != meta["config_hash"]:
        raise UavfusionError(f"the `{sensor}` config stored with hash {meta['config_hash']} "
                             f"now hashes to {spec.config_hash} (made by other code)")
    return spec


def regenerate(store, traj_id, seed, sensor):
    """Generate one sensor of one seed again, from the config :func:`sensor_spec` finds."""
    from uavfusion.pipeline.generate import write_seed
    from uavfusion.pipeline.truth.simulate import load_truth
    from uavfusion.sensors.config import SensorsConfig

    spec = sensor_spec(store, traj_id, seed, sensor)
    write_seed(store, traj_id, seed, SensorsConfig((spec,)), load_truth(store, traj_id),
               [sensor])
    return spec


def heal_seeds(store, traj_id, seeds, skip=()):
    """After an experiment's generation: regenerate the seeds' other unreadable measurement
    files (sensors an earlier experiment generated: a run's generation key reads them all);
    return one line each.  Sensors in ``skip`` (the experiment's: just checked) are not
    read again.

    Raises
    ------
    UavfusionError
        One line, when a file's sensor config cannot be told (:func:`sensor_spec`).
    """
    lines = []
    for seed in seeds:
        for sensor in store.sensors(traj_id, seed):
            if sensor in skip:
                continue
            p = store.measurement_path(traj_id, seed, sensor)
            if (r := unreadable(p)) is None:
                continue
            try:
                regenerate(store, traj_id, seed, sensor)
            except UavfusionError as exc:
                raise UavfusionError(f"cannot regenerate {p}: unreadable ({r}); {exc}; "
                                     f"remove the seed (`uavfusion datasets rm {traj_id} "
                                     f"--seed {seed}`) or regenerate it") from None
            lines.append(f"regenerating {p}: unreadable ({r})")
    return lines


def repair(store, traj_ids):
    """``datasets verify --repair``: check every file, make again what cannot be read.

    Returns
    -------
    dict
        ``checked_files``; ``repaired``, one line per file made again or deleted;
        ``not_repaired``, one line per unreadable file that could not be; ``problems``,
        the readable files' other findings (left as they are).
    """
    from uavfusion.datasets.catalog import check

    found, checked = check(store, traj_ids)
    done, left = [], []
    for f in found:
        if f.get("leftover"):
            f["path"].unlink(missing_ok=True)
            done.append(f"deleted {f['path']}: a write that did not finish")
        elif f.get("unpublished"):
            store.remove_unpublished(f["trajectory"], f["seed"])
            done.append(f"deleted {f['path']}: a generation that was not published (the next "
                        "run generates it again)")
    others = [f["problem"] for f in found if not f["unreadable"] and not f.get("leftover")
              and not f.get("unpublished")]
    for traj_id in traj_ids:
        bad = {f["path"]: f["unreadable"] for f in found
               if f["trajectory"] == traj_id and f["unreadable"]}
        if not bad:
            continue
        spec = store.spec_path(traj_id)
        if spec in bad:
            try:
                heal_spec(store, traj_id)
                done.append(f"rewrote {spec} from the truth's metadata: was unreadable "
                            f"({bad.pop(spec)})")
            except UavfusionError as exc:  # a log or not: what can be made is unknown
                left.append(str(exc))
                left += [f"not repaired {p}: unreadable ({r}); the spec of {traj_id} is "
                         "unreadable" for p, r in bad.items() if p != spec]
                continue
        is_log = store.is_log(traj_id)
        rel = {p: p.relative_to(store.root).parts[0] for p in bad}
        tables = {p: r for p, r in bad.items() if rel[p] in TABLES}
        truth_ok = True
        if tables and is_log:
            left += [f"cannot re-make {p}: unreadable ({r}); {_log_fix(store, traj_id)}"
                     for p, r in tables.items()]
        elif tables:
            try:
                resimulate(store, traj_id)
                done += [f"re-simulated {p} from {store.spec_path(traj_id)}: was unreadable "
                         f"({r})" for p, r in tables.items()]
            except UavfusionError as exc:
                truth_ok = False
                left += [f"cannot re-simulate {p}: unreadable ({r}); {exc}"
                         for p, r in tables.items()]
        for p, r in bad.items():
            if rel[p] == "estimates":
                p.unlink(missing_ok=True)
                done.append(f"deleted {p}: unreadable ({r}); the next run re-runs it")
            elif rel[p] == "measurements" and is_log:
                left.append(f"cannot regenerate {p}: unreadable ({r}); "
                            f"{_log_fix(store, traj_id)}")
            elif rel[p] == "measurements":
                seed, sensor = int(p.parent.name[5:]), p.stem
                if not truth_ok:
                    left.append(f"cannot regenerate {p}: unreadable ({r}); its truth cannot "
                                "be re-simulated")
                    continue
                try:
                    spec = regenerate(store, traj_id, seed, sensor)
                    done.append(f"regenerated {p} from seed {seed} ({sensor} config "
                                f"{spec.config_hash}): was unreadable ({r})")
                except UavfusionError as exc:
                    left.append(f"cannot regenerate {p}: unreadable ({r}); {exc}; run "
                                f"`uavfusion generate {traj_id} --seeds {seed} --sensors "
                                "FILE`")
    return {"checked_files": checked, "repaired": done, "not_repaired": left,
            "problems": others}
