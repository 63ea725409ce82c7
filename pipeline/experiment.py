"""Experiment files: a whole Monte Carlo experiment from a few high-level properties.

::

    name = "racetrack_ekf_vs_ukf"
    trajectory = "racetrack_landing.toml"   # a spec file (relative to this file) or an id
    seeds = { count = 50, root = 2026 }       # or a list [1, 2, 3], or "0-49"
    [sensors]                                 # model keys and what the filters see
    imu = { preset = "consumer", rate_hz = 100 }
    gps = { rate_hz = 5, outages = [[300, 330]] }
    baro = { rate_hz = 10, quantization_m = 50 }
    [[filter]]
    name = "ekf"
    type = "ekf"
    [evaluation]
    alert_limit_h_m = 40   alert_limit_v_m = 50   integrity_risk = 1e-7   skip_s = 10
    score_rate_hz = 10                        # every filter scored on this time grid
    [record]
    rrd = "first_seed"                        # none | first_seed | all
    smooth = true                             # (top level) also the RTS-smoothed kf/ekf/ukf,
                                              # scored as filters named `<name>-rts`

``seeds = { count = N, root = R }`` means the seeds ``R, R + 1, ..., R + N - 1``; the root is
stored with the experiment.  Everything is validated before any job runs.
"""

from dataclasses import dataclass, field
from pathlib import Path

from uavfusion.frames import UavfusionError
from uavfusion.frames.config import (
    build,
    check_keys,
    content_hash,
    dump_toml,
    load_toml,
    non_negative,
    positive,
    require,
    to_dict,
)
from uavfusion.pipeline.seeds import parse_seeds
from uavfusion.sensors.config import SELECT_KEYS, Selection, SensorsConfig, sensor_from_table

TOP = {"name", "trajectory", "seeds", "sensors", "filter", "evaluation", "record", "smooth"}


@dataclass(frozen=True, kw_only=True)
class Evaluation:
    alert_limit_h_m: float = 40.0
    alert_limit_v_m: float = 50.0
    integrity_risk: float = 1e-7
    skip_s: float = 10.0
    #: every filter is scored at the times k / score_rate_hz (pipeline.evaluate, Hz)
    score_rate_hz: float = 10.0

    def __post_init__(self):
        positive(self.alert_limit_h_m, "alert_limit_h_m")
        positive(self.alert_limit_v_m, "alert_limit_v_m")
        require(0 < self.integrity_risk < 0.5, "integrity_risk", "must be in (0, 0.5)")
        non_negative(self.skip_s, "skip_s")
        positive(self.score_rate_hz, "score_rate_hz")
        require(self.score_rate_hz <= 500, "score_rate_hz",
                f"must be at most 500 Hz (the grid keeps steps within 1 ms of its times), "
                f"got {self.score_rate_hz!r}")


@dataclass(frozen=True, kw_only=True)
class Record:
    rrd: str = "none"  #: none | first_seed | all
    filters: tuple = ()  #: names of the filters to record (default: all)

    def __post_init__(self):
        require(self.rrd in ("none", "first_seed", "all"), "rrd",
                f"must be none, first_seed or all, got {self.rrd!r}")

    def wants(self, seed, first_seed, name):
        if self.rrd == "none" or (self.filters and name not in self.filters):
            return False
        return self.rrd == "all" or seed == first_seed


@dataclass(frozen=True)
class Experiment:
    name: str
    source: str
    trajectory: str  # a spec file path or a trajectory id
    seeds: tuple
    seed_root: int | None
    sensors: SensorsConfig
    selection: dict  # sensor -> Selection
    filters: tuple  # of filter tables (validated)
    evaluation: Evaluation
    record: Record
    text: str  # canonical TOML (the source of the id)
    resolved: str = ""  # the file with the trajectory id and the seed list written out
    traj_id: str = ""
    sensor_keys: dict = field(default_factory=dict)  # sensor -> the keys its table gave
    smooth: bool = False  #: also run the RTS smoother of each kf/ekf/ukf (filters.smoother)

    def smoothed(self, table):
        """Whether the filter of ``table`` is also smoothed in this experiment."""
        from uavfusion.filters.smoother import SMOOTHABLE

        return self.smooth and table.get("type") in SMOOTHABLE

    def check_trajectory(self, store, traj_id):
        """What can only be checked against the stored trajectory, before any job runs: an
        imported log has seed 0 and its own sensors (a ``[sensors]`` table may only select
        from them: rates, loss, outages)."""
        from uavfusion.pipeline.fusion import make_filter

        is_log = store.is_log(traj_id)
        if is_log:
            for name, keys in self.sensor_keys.items():
                extra = sorted(keys - SELECT_KEYS)
                if extra:
                    raise UavfusionError(
                        f"[sensors.{name}] in {self.source}: `{extra[0]}` models a sensor, "
                        f"but {traj_id} is an imported log (its measurements are the log's; "
                        f"only {', '.join(sorted(SELECT_KEYS))} apply)")
            if tuple(self.seeds) != (0,):
                raise UavfusionError(f"`seeds` in {self.source}: {traj_id} is an imported log, "
                                     "which has seed 0 only (seeds = [0])")
            have = set(store.sensors(traj_id, 0))
        else:
            have = {s.name for s in self.sensors.sensors}
        what = "the log does not have" if is_log else "[sensors] does not generate"
        for i, table in enumerate(self.filters):
            cfg, _ = make_filter(table, self.source, where=f"[[filter]] {i}",
                                 have=sorted(have) if is_log else None)
            missing = [s for s in cfg.sensors if s not in have]
            if missing:
                raise UavfusionError(f"[[filter]] {i} ({cfg.name or cfg.type}) of "
                                     f"{self.source} fuses {', '.join(missing)}, which {what}")

    @property
    def exp_id(self):
        return f"{self.name}-{content_hash(self.text)}"


def _seeds(value, source):
    if isinstance(value, dict):
        check_keys(value, {"count", "root"}, "`seeds`", source)
        count, root = value.get("count"), value.get("root", 0)
        if not (isinstance(count, int) and count >= 1) or not (isinstance(root, int)
                                                                and root >= 0):
            raise UavfusionError(f"`seeds` in {source}: count must be a whole number >= 1 and "
                                 f"root >= 0, got {value!r}")
        seeds, root_ = list(range(root, root + count)), root
    elif isinstance(value, list):
        if not value or not all(isinstance(s, int) for s in value):
            raise UavfusionError(f"`seeds` in {source}: a list of whole numbers, got {value!r}")
        seeds, root_ = value, None
    elif isinstance(value, str):
        seeds, root_ = parse_seeds(value), None
    else:
        raise UavfusionError(f"`seeds` in {source}: give {{count = N, root = R}}, a list or "
                             f"\"A-B\", got {value!r}")
    if any(s < 0 or s >= 2**32 for s in seeds):
        raise UavfusionError(f"`seeds` in {source}: seeds must be in 0..4294967295")
    if len(set(seeds)) != len(seeds):
        raise UavfusionError(f"`seeds` in {source}: seeds repeat")
    return tuple(seeds), root_


#: [evaluation] keys added after experiment ids were published: in the id only when they
#: differ from these defaults, so an existing experiment keeps its id (and its directory)
_NEW_EVALUATION_KEYS = {"score_rate_hz": 10.0}


def _hashed(ev):
    return {k: v for k, v in to_dict(ev).items()
            if not (k in _NEW_EVALUATION_KEYS and v == _NEW_EVALUATION_KEYS[k])}


def experiment_from_dict(data, source, base_dir):
    from uavfusion.pipeline.fusion import make_filter

    check_keys(data, TOP, "the top level", source)
    for key in ("name", "trajectory", "seeds", "filter"):
        if key not in data:
            raise UavfusionError(f"missing required key `{key}` at the top level of {source}")
    seeds, root = _seeds(data["seeds"], source)
    sensor_specs, selection = [], {}
    raw_sensors = data.get("sensors", {"imu": {}, "gps": {}, "baro": {}})
    # a stored trajectory may be an imported log, with its own sensors: checked against the
    # store (Experiment.check_trajectory), before any job runs
    deferred = not str(data["trajectory"]).endswith(".toml")
    for name, table in raw_sensors.items():
        spec = sensor_from_table(name, table, source, where=f"[sensors.{name}]")
        sensor_specs.append(spec)
        selection[name] = build(Selection, {k: v for k, v in table.items() if k in SELECT_KEYS},
                                where=f"[sensors.{name}]", source=source)
    filters, names = [], set()
    if not isinstance(data["filter"], list):
        raise UavfusionError(f"`filter` in {source} must be an array of tables [[filter]]")
    for i, table in enumerate(data["filter"]):
        cfg, _ = make_filter(table, source, where=f"[[filter]] {i}")
        missing = [s for s in cfg.sensors if s not in raw_sensors]
        if missing and not deferred:
            raise UavfusionError(f"[[filter]] {i} ({cfg.name or cfg.type}) of {source} fuses "
                                 f"{', '.join(missing)}, which [sensors] does not generate")
        label = cfg.name or cfg.type
        if label in names:
            raise UavfusionError(f"[[filter]] {i} of {source}: the name `{label}` is used twice")
        names.add(label)
        filters.append(table)
    ev = build(Evaluation, data.get("evaluation", {}), where="[evaluation]", source=source)
    rec = build(Record, data.get("record", {}), where="[record]", source=source)
    unknown = [f for f in rec.filters if f not in names]
    if unknown:
        raise UavfusionError(f"`filters` in [record] of {source}: no filter named "
                             f"{', '.join(unknown)} (have {', '.join(sorted(names))})")
    smooth = data.get("smooth", False)
    if not isinstance(smooth, bool):
        raise UavfusionError(f"`smooth` at the top level of {source} must be true or false, "
                             f"got {smooth!r}")
    traj = data["trajectory"]
    if not isinstance(traj, str):
        raise UavfusionError(f"`trajectory` in {source} must be a spec file or a trajectory id")
    traj_id = traj
    if traj.endswith(".toml"):
        from uavfusion.pipeline.truth.spec import load_spec

        p = Path(traj)
        if not p.is_absolute():
            p = base_dir / p
        if not p.is_file():
            raise UavfusionError(f"`trajectory` in {source}: {p}: no such spec file")
        traj = str(p)
        traj_id = load_spec(p).traj_id
    resolved = {**data, "trajectory": traj_id, "seeds": list(seeds)}
    canonical = dump_toml({"name": data["name"], "trajectory": traj_id,
                           "seeds": list(seeds), "sensors": {
                               s.name: {**to_dict(s.params), **to_dict(selection[s.name])}
                               for s in sensor_specs},
                           "filter": list(filters), "evaluation": _hashed(ev),
                           **({"smooth": True} if smooth else {})})
    return Experiment(name=str(data["name"]), source=source, trajectory=traj, seeds=seeds,
                      seed_root=root, sensors=SensorsConfig(tuple(sensor_specs)),
                      selection=selection, filters=tuple(filters), evaluation=ev, record=rec,
                      text=canonical, resolved=dump_toml(resolved), traj_id=traj_id,
                      sensor_keys={n: set(t) for n, t in data.get("sensors", {}).items()},
                      smooth=smooth)


def load_experiment(path):
    from uavfusion.datasets.store import is_remote

    if is_remote(path):  # an experiment stored on an object store (find_experiment)
        import tomllib

        try:
            data = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise UavfusionError(f"{path}: no such file") from None
        except tomllib.TOMLDecodeError as exc:
            raise UavfusionError(f"{path}: not valid TOML ({exc})") from None
        return experiment_from_dict(data, str(path), path.parent)
    path = Path(path)
    return experiment_from_dict(load_toml(path), str(path), path.parent)


def find_experiment(store, name):
    """An experiment by file path, or by name / id stored in the store."""
    p = Path(name)
    if p.suffix == ".toml" and p.is_file():
        return load_experiment(p)
    d = store.root / "experiments"
    hits = sorted(x for x in d.iterdir() if (x / "experiment.toml").is_file() and (
        x.name == name or x.name.rsplit("-", 1)[0] == name)) if d.is_dir() else []
    exact = [x for x in hits if x.name == name]
    hits = exact or hits
    if not hits:
        raise UavfusionError(f"no experiment `{name}` (a file or a name in {d})")
    if len(hits) > 1:
        raise UavfusionError(f"`{name}` is ambiguous: {', '.join(x.name for x in hits)}")
    return load_experiment(hits[0] / "experiment.toml")
