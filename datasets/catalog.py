"""Describe and verify what a store holds (for ``uavfusion datasets``)."""

from uavfusion.datasets.schema import expected_columns
from uavfusion.datasets.store import (
    PUBLISHED,
    file_size,
    metadata_or_reason,
    parquet_metadata,
    read_metadata,
    read_table,
    reason_of,
)


def _t_range(path):
    t = read_table(path, columns=["t"]).column("t").to_numpy()
    return (float(t[0]), float(t[-1]), len(t)) if len(t) else (0.0, 0.0, 0)


def describe(store, traj_id, detail=False):
    """A dict describing one trajectory: kind, duration, samples, rate, size, seeds."""
    truth = store.scoring_path(traj_id)
    kind = "log" if store.is_log(traj_id) else "simulated"
    if truth is None and kind == "log" and store.sensors(traj_id, 0):  # no reference: the IMU
        truth = store.measurement_path(traj_id, 0, ("imu" if "imu" in store.sensors(
            traj_id, 0) else store.sensors(traj_id, 0)[0]))
    t0, t1, n = _t_range(truth) if truth is not None else (0.0, 0.0, 0)
    meta = read_metadata(truth) if truth is not None else {}
    if kind == "simulated" and "replay" in meta:  # a log replayed as truth (simulate --from-log)
        kind = "replay"
    size = sum(file_size(store.root / sub / f"trajectory={traj_id}") for sub in (
        "truth", "forces", "reference", "measurements", "estimates", "recordings"))
    seeds = store.seeds(traj_id)
    info = {"trajectory": traj_id, "kind": kind, "duration_s": t1 - t0, "samples": n,
            "rate_hz": (n - 1) / (t1 - t0) if t1 > t0 else 0.0, "size_bytes": size,
            "seeds": seeds, "segments": meta.get("segments", [])}
    if detail:
        info["metadata"] = {k: v for k, v in meta.items() if k in ("earth", "source", "vehicle",
                                                                    "firmware", "board",
                                                                    "truth", "estimator")}
        gens = []
        for seed in seeds:
            sensors = {}
            for name in store.sensors(traj_id, seed):
                p = store.measurement_path(traj_id, seed, name)
                sensors[name] = {"rows": parquet_metadata(p).num_rows,
                                 "size_bytes": p.stat().st_size}
            gens.append({"seed": seed, "sensors": sensors})
        info["generations"] = gens
    return info


def describe_all(store):
    return [describe(store, t) for t in store.trajectories()]


def check(store, traj_ids):
    """Re-read every Parquet file of the trajectories (and parse their spec files).

    Returns ``(findings, Parquet files checked)``; each finding is a dict ``{"trajectory",
    "path", "problem", "unreadable"}`` with ``unreadable`` the reason a file cannot be
    read (None for a readable file with a schema or metadata problem, and for a missing
    table), and ``"leftover": True`` for the temporary file of a killed write.
    """
    found, checked = [], 0
    for traj_id in traj_ids:
        _, bad_spec = store.spec_or_reason(traj_id)
        if bad_spec is not None:
            p = store.spec_path(traj_id)
            found.append({"trajectory": traj_id, "path": p, "unreadable": bad_spec,
                          "problem": f"{p}: unreadable ({bad_spec})"})
        files = [store.truth_path(traj_id), store.forces_path(traj_id),
                 store.reference_path(traj_id)]
        files = [f for f in files if f.is_file()]
        # a log may have neither table
        if not files and bad_spec is None and not store.is_log(traj_id):
            found.append({"trajectory": traj_id, "path": None, "unreadable": None,
                          "problem": f"{traj_id}: no truth or reference table"})
        for sub in ("measurements", "estimates"):
            d = store.root / sub / f"trajectory={traj_id}"
            files += sorted(d.rglob("*.parquet")) if d.is_dir() else []
        found += _leftovers(store, traj_id)
        for seed in store.unpublished_seeds(traj_id):
            d = store.seed_dir(traj_id, seed)
            found.append({"trajectory": traj_id, "path": d, "unreadable": None, "seed": seed,
                          "unpublished": True, "problem": f"{d}: a generation that was not "
                          f"published (no {PUBLISHED}: its writer was stopped); a run "
                          "generates it again, --repair deletes it"})
        for f in files:
            checked += 1
            meta, bad = metadata_or_reason(f)
            if bad is None:
                try:
                    table = read_table(f)
                except Exception as exc:  # any failure to read is a finding, not an error
                    bad = reason_of(exc)
            problems = [f"unreadable ({bad})"] if bad else _check_file(table, meta, traj_id)
            found += [{"trajectory": traj_id, "path": f, "unreadable": bad,
                       "problem": f"{f}: {p}"} for p in problems]
    return found, checked


#: a temporary file older than this is a write that was killed, not one in progress (s)
STALE_TMP_S = 600.0


def _leftovers(store, traj_id):
    """Temporary files of writes that never finished (a killed process leaves them)."""
    import time

    out, now = [], time.time()
    for sub in ("truth", "forces", "reference", "measurements", "estimates", "recordings"):
        d = store.root / sub / f"trajectory={traj_id}"
        for f in sorted(d.rglob(".*.tmp")) if d.is_dir() else []:
            if f.is_file() and now - f.stat().st_mtime > STALE_TMP_S:
                out.append({"trajectory": traj_id, "path": f, "unreadable": None,
                            "leftover": True, "problem": f"{f}: a write that did not finish "
                            f"({f.stat().st_size} bytes, temporary)"})
    return out


def verify(store, traj_ids):
    """Re-read every Parquet file of the trajectories; return (problems, files checked)."""
    found, checked = check(store, traj_ids)
    return [f["problem"] for f in found], checked


def _check_file(table, meta, traj_id):
    """The schema and metadata problems of a readable file (its table and metadata)."""
    out = []
    if meta.get("trajectory") != traj_id:
        out.append(f"metadata trajectory is {meta.get('trajectory')!r}, expected {traj_id!r}")
    kind = meta.get("kind")
    if kind is None:
        out.append("no `uavfusion.kind` metadata")
    expected = expected_columns(kind, meta.get("sensor"), meta.get("store_format", 1))
    missing = [c for c in expected if c not in table.column_names]
    if missing:
        out.append(f"missing columns {missing}")
    if "t" in table.column_names and table.num_rows > 1:
        t = table.column("t").to_numpy()
        if not (t[1:] >= t[:-1]).all():
            out.append("time `t` is not monotonic")
    if kind == "measurements" and "seed" not in meta:
        out.append("no `uavfusion.seed` metadata")
    return out
