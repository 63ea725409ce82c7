"""The ``uavfusion`` command line.

Every command that reports takes ``--json``.  Errors a user can cause print one line,
``uavfusion: error: ...``, and exit with status 2; nothing is written to the store then.
Heavy modules are imported inside the commands, so ``uavfusion --help`` is quick.
"""

import argparse
import sys

from uavfusion.frames import UavfusionError


def _store(args):
    from uavfusion.datasets.store import Store

    store = Store(args.store)
    store.check()  # an object store's bucket, in one line
    return store


def _executor_kind(args):
    """``--scheduler ADDR`` means the Dask executor."""
    return "dask" if getattr(args, "scheduler", None) else args.executor


def _print_json(obj):
    from uavfusion.pipeline.jsonout import dumps

    print(dumps(obj, indent=2))  # strict JSON: NaN and infinities as null


# -- simulate -----------------------------------------------------------------------------
def cmd_simulate(args):
    import time

    from uavfusion.pipeline.truth.simulate import load_spec, simulate_to_store

    if args.from_log:
        return _simulate_from_log(args)
    if not args.spec:
        raise UavfusionError("simulate: give a trajectory spec (TOML) or --from-log LOG_ID")
    spec = load_spec(args.spec)
    store = _store(args)
    t0 = time.perf_counter()
    traj_id, written = simulate_to_store(spec, store, force=args.force)
    if args.json:
        _print_json({"trajectory": traj_id, "written": written,
                     "seconds": time.perf_counter() - t0, "store": str(store.root)})
    else:
        note = "" if written else " (already in the store; --force rewrites)"
        print(f"{traj_id}{note}")


def _simulate_from_log(args):
    from uavfusion.datasets.store import read_columns, write_text
    from uavfusion.pipeline.truth.replay import ReplayConfig, measured_sensors, replay_to_store

    store = _store(args)
    log_id = store.resolve(args.from_log)
    cfg = ReplayConfig(rate_hz=args.rate_hz, source=args.source)
    traj_id, written, info = replay_to_store(store, log_id, cfg, force=args.force)
    out = {"trajectory": traj_id, "written": written, "log": log_id, **info}
    if args.sensors_out:
        truth = read_columns(store.truth_path(traj_id))
        text, measured = measured_sensors(store, log_id, truth, info["t0_log_s"])
        write_text(args.sensors_out, text)
        out["sensors_file"], out["measured"] = str(args.sensors_out), measured
    if args.json:
        _print_json(out)
        return
    note = "" if written else " (already in the store; --force rewrites)"
    print(f"{traj_id}{note}")
    r = info
    print(f"  replay of {log_id}'s {r['followed']} ({r['samples']} samples); spline residual "
          f"rms N/E/D {' / '.join(f'{x:.3f}' for x in r['residual_rms_m'])} m, max "
          f"{r['residual_max_m']:.3f} m; velocity vs the log's rms "
          f"{' / '.join(f'{x:.3f}' for x in r['vel_rms_mps'])} m/s", file=sys.stderr)
    if args.sensors_out:
        print(f"  sensors with the log's measured noise: {args.sensors_out}", file=sys.stderr)


# -- datasets -----------------------------------------------------------------------------
def cmd_datasets_list(args):
    from uavfusion.datasets.catalog import describe_all

    rows = describe_all(_store(args))
    if args.json:
        _print_json(rows)
        return
    if not rows:
        print(f"the store {_store(args).root} is empty")
        return
    print(f"{'trajectory':36} {'kind':10} {'duration_s':>10} {'samples':>9} {'rate_hz':>8} "
          f"{'seeds':>6} {'size_MB':>8}")
    for r in rows:
        print(f"{r['trajectory']:36} {r['kind']:10} {r['duration_s']:10.1f} {r['samples']:9d} "
              f"{r['rate_hz']:8.1f} {len(r['seeds']):6d} {r['size_bytes'] / 1e6:8.2f}")


def cmd_datasets_show(args):
    from uavfusion.datasets.catalog import describe

    store = _store(args)
    info = describe(store, store.resolve(args.id), detail=True)
    if getattr(args, "rrd", None) is not None:
        from uavfusion.pipeline.recording import record_dataset

        path = record_dataset(store, info["trajectory"], seed=args.seed, path=args.rrd or None)
        info["rrd"] = str(path)
    if args.json:
        _print_json(info)
        return
    for key in ("trajectory", "kind", "duration_s", "samples", "rate_hz", "size_bytes"):
        print(f"{key:12} {info[key]}")
    if info.get("segments"):
        print(f"{'segments':12} {', '.join(info['segments'])}")
    if info.get("metadata"):
        for k, v in info["metadata"].items():
            print(f"{'':12} {k}: {v}")
    for s in info["generations"]:
        sensors = ", ".join(f"{n} ({m['rows']} rows, {m['size_bytes'] / 1e3:.0f} kB)"
                            for n, m in s["sensors"].items())
        print(f"seed {s['seed']:<7} {sensors}")
    if "rrd" in info:
        print(f"recording   {info['rrd']}")


def cmd_datasets_verify(args):
    from uavfusion.datasets.catalog import verify

    store = _store(args)
    ids = [store.resolve(args.id)] if args.id else store.trajectories()
    if args.repair:
        from uavfusion.pipeline.repair import repair

        out = repair(store, ids)
        left = out["not_repaired"] + out["problems"]
        if args.json:
            _print_json(out)
        else:
            for line in out["repaired"] + left:
                print(line)
            print(f"{out['checked_files']} files checked, {len(out['repaired'])} repaired, "
                  f"{len(left)} problems left")
        if left:
            sys.exit(1)
        return
    problems, checked = verify(store, ids)
    if args.json:
        _print_json({"checked_files": checked, "problems": problems})
    else:
        for p in problems:
            print(p)
        print(f"{checked} files checked, {len(problems)} problems")
    if problems:
        sys.exit(1)


def cmd_datasets_rm(args):
    store = _store(args)
    traj_id = store.resolve(args.id)
    if args.seed is not None:
        if args.seed not in store.seeds(traj_id):
            raise UavfusionError(f"trajectory {traj_id} has no seed {args.seed}")
        store.remove_seed(traj_id, args.seed)
        print(f"removed seed {args.seed} of {traj_id}")
    else:
        store.remove_trajectory(traj_id)
        print(f"removed {traj_id}")


# -- generate -----------------------------------------------------------------------------
def cmd_generate(args):
    from uavfusion.pipeline.generate import generate_seeds
    from uavfusion.pipeline.seeds import parse_seeds
    from uavfusion.sensors.config import load_sensor_file

    store = _store(args)
    traj_id = store.resolve(args.trajectory)
    cfg = load_sensor_file(args.sensors) if args.sensors else load_sensor_file(None)
    seeds = parse_seeds(args.seeds)
    ex = close = None
    if _executor_kind(args) == "dask":
        from uavfusion.pipeline.montecarlo import executor

        ex, close = executor("dask", args.workers, args.scheduler)
    try:
        done = generate_seeds(store, traj_id, seeds, cfg, workers=args.workers,
                              progress=not args.json, executor=ex)
    finally:
        if close is not None:
            close()
    if args.json:
        _print_json({"trajectory": traj_id, "generated": done["generated"],
                     "skipped": done["skipped"]})
    else:
        print(f"{traj_id}: {len(done['generated'])} seeds generated, "
              f"{len(done['skipped'])} already present")


def load_filter_file(path, type_=None):
    """A filter TOML file: a ``[filter]`` table and an optional ``[sensors]`` table of what
    the filter sees per sensor (rate_hz, phase_s, dropout, outages)."""
    from uavfusion.filters.base import FUSABLE
    from uavfusion.frames.config import build, check_keys, load_toml
    from uavfusion.sensors.config import SELECT_KEYS, Selection

    data = load_toml(path) if path else {}
    source = str(path) if path else "--filter"
    check_keys(data, {"filter", "sensors"}, "the top level", source)
    table = dict(data.get("filter", {}))
    if type_:
        if "type" in table and table["type"] != type_:
            raise UavfusionError(f"--filter {type_} contradicts type = {table['type']!r} in "
                                 f"[filter] of {source}")
        table["type"] = type_
    selection = {}
    for name, sel in data.get("sensors", {}).items():
        if name not in FUSABLE:
            raise UavfusionError(f"unknown sensor `{name}` in [sensors] of {source} (one of "
                                 f"{', '.join(FUSABLE)})")
        check_keys(sel, SELECT_KEYS, f"[sensors.{name}]", source)
        selection[name] = build(Selection, sel, where=f"[sensors.{name}]", source=source)
    return table, selection, source


def cmd_fuse(args):
    from uavfusion.pipeline.fusion import (
        format_summary,
        load_trajectory,
        make_filter,
        onboard_metrics,
        run_fusion,
    )

    store = _store(args)
    traj_id = store.resolve(args.trajectory)
    choice = ""
    if not args.filter and not args.config:
        from uavfusion.pipeline.fusion import default_filter

        if args.seed not in store.seeds(traj_id):
            raise UavfusionError(f"trajectory {traj_id} has no seed {args.seed}; give --filter "
                                 "TYPE (ekf, ukf, pf, kf) or --config FILTER.toml")
        args.filter, choice = default_filter(store, traj_id, args.seed)
        if choice:
            print(f"uavfusion: {choice}", file=sys.stderr)
    table, selection, source = load_filter_file(args.config, args.filter)
    make_filter(table, source)  # validate before loading any data
    if args.seed not in store.seeds(traj_id):
        raise UavfusionError(f"trajectory {traj_id} has no seed {args.seed} (have: "
                             f"{', '.join(map(str, store.seeds(traj_id))) or 'none'}); run "
                             f"`uavfusion generate {traj_id} --seeds {args.seed}`")
    recorder = None
    if args.rrd is not None or args.live is not None:
        from uavfusion.pipeline.recording import make_recorder

        recorder = make_recorder(store, path=args.rrd or None, live=args.live,
                                 particles_every=args.particles_every)
    res = run_fusion(store, traj_id, args.seed, table, source=source, selection=selection,
                     recorder=recorder, smooth=args.smooth)
    res.onboard = onboard_metrics(store, load_trajectory(store, traj_id))
    sm = res.smoothed
    if args.json:
        _print_json({"trajectory": traj_id, "seed": args.seed, "filter": res.filter_id,
                     "estimates": str(res.path), "diverged": res.diverged, "notes": res.notes,
                     "filter_choice": choice,
                     "rrd": getattr(res, "rrd", None), **res.metrics,
                     "seconds": res.seconds, "steps": res.steps,
                     **({"smoothed": {"filter": sm.filter_id, "estimates": str(sm.path),
                                      "seconds": sm.seconds, **sm.metrics}} if sm else {})})
    else:
        print(format_summary(res))
        if getattr(res, "rrd", None):
            print(f"  recording      {res.rrd}")
        if sm is not None:
            print(format_summary(sm))
    if res.diverged:
        print(f"uavfusion: error: {res.diverged}", file=sys.stderr)
        sys.exit(3)


def cmd_view(args):
    import tempfile

    from uavfusion.datasets.store import is_remote
    from uavfusion.pipeline import view

    path = view.find_recording(_store(args), args.target, args.seed, args.filter)
    with tempfile.TemporaryDirectory(prefix="uavfusion-view-") as d:
        if is_remote(path):  # the viewer reads a local file: a copy, removed afterwards
            from pathlib import Path

            local = Path(d) / path.name
            path.fs.get_file(path.path, str(local))
            path = local
        _view(args, path)


def _view(args, path):
    import time

    from uavfusion.pipeline import view

    if args.web:
        web = view.WebViewer(path, web_port=args.port)
        if not web.wait_ready():
            web.stop()
            raise UavfusionError("the Rerun web viewer did not start within 30 s")
        print(f"Rerun web viewer with {path}: {web.url}  (Ctrl-C stops it)", flush=True)
        try:
            while web.proc.poll() is None:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass
        finally:
            web.stop()
        return
    if not view.has_display():
        raise UavfusionError("no display (DISPLAY is not set): use `uavfusion view "
                             f"{args.target} --web` to serve the web viewer on 127.0.0.1")
    import subprocess

    subprocess.run(view.viewer_command(path), check=False)


def _run_and_report(exp, args):
    from uavfusion.pipeline.evaluate import format_table
    from uavfusion.pipeline.montecarlo import evaluate_on, run_experiment

    store = _store(args)
    kind = _executor_kind(args)
    report = run_experiment(exp, store, workers=args.workers, executor_kind=kind,
                            scheduler=args.scheduler, progress=not args.json)
    summary, _ = evaluate_on(exp, store, report.traj_id, executor_kind=kind,
                             scheduler=args.scheduler)
    summary["jobs"] = {"done": len(report.done), "skipped": len(report.skipped),
                       "failed": [{"job": k, "error": m} for k, m in report.failed]}
    summary["seconds"] = report.seconds
    rrds = sorted(str(p) for p in (store.root / "recordings" / f"trajectory={report.traj_id}")
                  .rglob("filter=*.rrd")) if (store.root / "recordings").is_dir() else []
    summary["recordings"] = rrds
    if args.json:
        _print_json(summary)
    else:
        print(format_table(summary))
        print(f"jobs: {len(report.done)} run, {len(report.skipped)} already done, "
              f"{len(report.failed)} failed ({report.seconds:.0f} s)")
        print(f"report:     {summary['report']}")
        print(f"metrics:    {summary['metrics_parquet']}")
        for r in rrds[:4]:
            print(f"recording:  {r}   (uavfusion view {r})")
    if report.failed:
        for k, m in report.failed:
            print(f"uavfusion: error: job {report.traj_id}/{k} failed: {m}", file=sys.stderr)
        sys.exit(1)


def cmd_run(args):
    from uavfusion.pipeline.experiment import load_experiment

    _run_and_report(load_experiment(args.experiment), args)


def cmd_demo(args):
    from importlib.resources import as_file, files

    from uavfusion.pipeline.experiment import load_experiment

    with as_file(files("uavfusion.examples") / "demo.toml") as p:
        exp = load_experiment(p)
    if not args.json:
        print(f"uavfusion demo: {exp.name}, {len(exp.seeds)} seeds, filters "
              f"{', '.join(t.get('name', t['type']) for t in exp.filters)}, store "
              f"{_store(args).root}", flush=True)
    _run_and_report(exp, args)


def cmd_evaluate(args):
    from uavfusion.pipeline.evaluate import format_table
    from uavfusion.pipeline.experiment import find_experiment
    from uavfusion.pipeline.montecarlo import evaluate_on

    store = _store(args)
    exp = find_experiment(store, args.experiment)
    traj_id = store.resolve(exp.traj_id)
    summary, _ = evaluate_on(exp, store, traj_id, executor_kind=_executor_kind(args),
                             scheduler=args.scheduler)
    if args.json:
        _print_json(summary)
    else:
        print(format_table(summary))
        print(f"report:     {summary['report']}")


def cmd_import(args):
    from uavfusion.pipeline.importer import import_log

    store = _store(args)
    traj_id, log = import_log(args.log, store, name=args.name,
                              allow_partial=args.allow_partial, instance=args.instance,
                              core=args.core)
    for p in log.problems:
        print(f"uavfusion: warning: {args.log}: {p}", file=sys.stderr)
    lag = log.meta["gps_latency"]
    print(f"uavfusion: {args.log}: reference: {log.meta.get('estimator', 'none')}; GPS "
          f"latency {lag['latency_s']:.3f} s ({lag['source']})", file=sys.stderr)
    counts = {k: len(v["t"]) for k, v in log.tables.items()}
    onboard = None
    if log.truth is not None:
        from uavfusion.pipeline.fusion import load_trajectory, onboard_metrics

        onboard = onboard_metrics(store, load_trajectory(store, traj_id))
    if args.json:
        _print_json({"trajectory": traj_id, "samples": counts, "problems": log.problems,
                     "reference": None if log.reference is None else len(log.reference["t"]),
                     "truth": None if log.truth is None else len(log.truth["t"]),
                     "onboard_vs_truth": onboard, "origin": log.origin,
                     "estimator": log.meta.get("estimator"), "gps_latency": lag})
    else:
        print(traj_id)


def build_parser():
    p = argparse.ArgumentParser(
        prog="uavfusion",
        description="UAV sensor-fusion experiments: simulate truth flights, generate sensor "
                    "data, fuse with KF/EKF/UKF/PF, evaluate Monte Carlo runs.")
    p.add_argument("--store", help="store: a directory or an object-store URI such as "
                   "s3://bucket/prefix (default $UAVFUSION_STORE or ./uavfusion-store)")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def add(name, func, help_):
        sp = sub.add_parser(name, help=help_, description=help_)
        sp.set_defaults(func=func)
        sp.add_argument("--store", default=argparse.SUPPRESS, help="store directory")
        return sp

    sp = add("simulate", cmd_simulate, "simulate a trajectory spec (TOML) into a truth flight "
             "in the store and print its trajectory id")
    sp.add_argument("spec", nargs="?", help="trajectory spec file (TOML)")
    sp.add_argument("--from-log", metavar="LOG_ID",
                    help="replay an imported log (its simulator truth, else its onboard "
                    "estimate) as a truth flight that sensors can be generated on")
    sp.add_argument("--rate-hz", type=float, default=200.0,
                    help="--from-log: the truth's rate (default 200 Hz)")
    sp.add_argument("--source", default="auto",
                    help="--from-log: what to follow: truth, reference, or "
                    "estimates:FILTER_ID, a stored run on the log such as an RTS-smoothed "
                    "one (`fuse LOG --smooth`); default the truth where the log has one, "
                    "else the reference")
    sp.add_argument("--sensors-out", metavar="FILE",
                    help="--from-log: write a sensors file with the noise measured in the "
                    "log's own sensors")
    sp.add_argument("--force", action="store_true", help="rewrite even if already stored")
    sp.add_argument("--json", action="store_true", help="machine-readable output")

    sp = add("generate", cmd_generate, "generate dense sensor measurements for seeds of a "
             "stored trajectory")
    sp.add_argument("trajectory", help="trajectory id (or unique prefix)")
    sp.add_argument("--seeds", default="0", help="seeds: N, A-B or a comma list (default 0)")
    sp.add_argument("--sensors", help="sensors file (TOML); default: the consumer presets")
    sp.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    sp.add_argument("--executor", choices=("local", "dask"), default="local",
                    help="local processes (default) or Dask distributed")
    sp.add_argument("--scheduler", help="address of a running Dask scheduler (implies "
                    "--executor dask)")
    sp.add_argument("--json", action="store_true", help="machine-readable output")

    sp = add("fuse", cmd_fuse, "run one filter on one seed of a trajectory and store its "
             "estimates; prints RMSE against the truth and mean NIS")
    sp.add_argument("trajectory", help="trajectory id (or unique prefix)")
    sp.add_argument("--seed", type=int, default=0, help="measurement seed (default 0)")
    sp.add_argument("--filter", help="filter type: ekf, ukf, pf or kf (default: the ekf, or "
                    "the kf when the IMU is missing or too slow for an INS)")
    sp.add_argument("--config", help="filter file (TOML): [filter] and optional [sensors]")
    sp.add_argument("--rrd", nargs="?", const="", default=None, metavar="PATH",
                    help="record every step to a Rerun .rrd (default path in the store)")
    sp.add_argument("--live", nargs="?", const="127.0.0.1:9876", default=None,
                    metavar="ADDR", help="stream to a running Rerun viewer (gRPC)")
    sp.add_argument("--particles-every", type=int, default=1, metavar="K",
                    help="record the PF cloud every K-th step (default every step)")
    sp.add_argument("--smooth", action="store_true",
                    help="also store the RTS-smoothed run (kf, ekf, ukf) as <filter id>-rts")
    sp.add_argument("--json", action="store_true", help="machine-readable output")

    def executor_args(sp):
        sp.add_argument("--workers", type=int, default=None,
                        help="worker processes (default: the cores)")
        sp.add_argument("--executor", choices=("local", "dask"), default="local",
                        help="local process pool (default) or Dask distributed")
        sp.add_argument("--scheduler", help="address of a running Dask scheduler (implies "
                        "--executor dask)")
        sp.add_argument("--json", action="store_true", help="machine-readable output")

    sp = add("run", cmd_run, "run a whole experiment file: simulate, generate every seed, "
             "fuse every filter on every seed (resumable), evaluate")
    sp.add_argument("experiment", help="experiment file (TOML)")
    executor_args(sp)
    sp = add("demo", cmd_demo, "the shipped demo: racetrack_landing, 20 seeds, EKF vs UKF vs "
             "PF vs KF, one recording, in the store")
    executor_args(sp)
    sp = add("evaluate", cmd_evaluate, "evaluate an experiment over the store: RMSE, NEES/NIS, "
             "t-tests, integrity, figures, report")
    sp.add_argument("experiment", help="experiment file or the name of a stored experiment")
    sp.add_argument("--executor", choices=("local", "dask"), default="local",
                    help="evaluate here (default) or, with --scheduler, on a Dask worker")
    sp.add_argument("--scheduler", help="address of a running Dask scheduler")
    sp.add_argument("--json", action="store_true", help="machine-readable output")

    sp = add("import", cmd_import, "import a real flight log (PX4 .ulg, ArduPilot .bin/.log, "
             "MAVLink .tlog) into the store: "
             "measurements under seed 0, the autopilot's estimate as the reference")
    sp.add_argument("log", help="log file")
    sp.add_argument("--name", help="name of the trajectory (default: the file name)")
    sp.add_argument("--instance", type=int, default=0, help="sensor instance (default 0)")
    sp.add_argument("--core", type=int, default=None, metavar="N",
                    help="reference from EKF core N (ArduPilot) or EKF2 instance N (PX4) "
                         "(default: the primary)")
    sp.add_argument("--allow-partial", action="store_true",
                    help="store the log even without the minimum for fusion")
    sp.add_argument("--json", action="store_true", help="machine-readable output")

    sp = add("view", cmd_view, "open a recording in the Rerun viewer (or --web: serve the "
             "web viewer on 127.0.0.1 and print its URL)")
    sp.add_argument("target", help="a .rrd file or a trajectory id")
    sp.add_argument("--seed", type=int, default=None, help="seed of the recording (default 0)")
    sp.add_argument("--filter", help="filter id (prefix) of the recording")
    sp.add_argument("--web", action="store_true", help="serve the web viewer on loopback")
    sp.add_argument("--port", type=int, default=0, help="web viewer port (default: free)")

    ds = sub.add_parser("datasets", help="list, show, verify or remove what the store holds",
                        description="list, show, verify or remove what the store holds")
    ds.add_argument("--store", default=argparse.SUPPRESS, help="store directory")
    dsub = ds.add_subparsers(dest="datasets_command", required=True, metavar="ACTION")

    def dadd(name, func, help_):
        sp = dsub.add_parser(name, help=help_, description=help_)
        sp.set_defaults(func=func)
        sp.add_argument("--store", default=argparse.SUPPRESS, help="store directory")
        sp.add_argument("--json", action="store_true", help="machine-readable output")
        return sp

    dadd("list", cmd_datasets_list, "list the trajectories in the store")
    sp = dadd("show", cmd_datasets_show, "describe one trajectory and its generations")
    sp.add_argument("id", help="trajectory id (or unique prefix)")
    sp.add_argument("--rrd", nargs="?", const="", default=None, metavar="PATH",
                    help="also write truth and measurements to a Rerun recording")
    sp.add_argument("--seed", type=int, default=None, help="seed to record (default first)")
    sp = dadd("verify", cmd_datasets_verify, "re-read every file and check schema and metadata")
    sp.add_argument("id", nargs="?", help="trajectory id (default: all)")
    sp.add_argument("--repair", action="store_true",
                    help="re-simulate or regenerate unreadable files where they are "
                         "deterministic, delete unreadable estimates (the next run re-runs "
                         "them); one line per file")
    sp = dadd("rm", cmd_datasets_rm, "remove a trajectory (or one seed) from the store")
    sp.add_argument("id", help="trajectory id (or unique prefix)")
    sp.add_argument("--seed", type=int, help="remove only this seed")
    return p


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        args.func(args)
    except UavfusionError as exc:
        print(f"uavfusion: error: {exc}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("uavfusion: interrupted", file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":
    main()
