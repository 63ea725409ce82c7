"""Simulate a trajectory spec into the store (truth and forces), idempotently."""

from uavfusion.datasets.store import (
    Store,
    read_columns,
    table_from_columns,
    write_table,
    write_text,
)
from uavfusion.pipeline.truth.flight import simulate
from uavfusion.pipeline.truth.spec import load_spec, spec_from_toml


def simulate_to_store(spec, store, *, force=False):
    """Write ``spec``'s truth and forces to ``store`` unless already there.

    Returns ``(traj_id, written)``.  The truth and forces files are written first and the
    spec file last, so a trajectory is listed only once its data is complete.
    """
    traj_id = spec.traj_id
    if store.has_trajectory(traj_id) and not force:
        return traj_id, False
    truth, forces, _ = simulate(spec)
    meta = {"kind": "truth", "trajectory": traj_id, "spec": spec.to_toml(),
            "earth": spec.earth, "rate_hz": spec.rate_hz,
            "segments": [s.type for s in spec.segments]}
    write_table(store.truth_path(traj_id), table_from_columns(truth, meta))
    write_table(store.forces_path(traj_id), table_from_columns(forces, {**meta,
                                                                       "kind": "forces"}))
    write_text(store.spec_path(traj_id), spec.to_toml())
    return traj_id, True


def load_truth(store, traj_id):
    """The truth columns of a stored trajectory (or its reference table for imported logs;
    None for a log with neither)."""
    path = store.scoring_path(traj_id)
    return None if path is None else read_columns(path)


def load_stored_spec(store, traj_id):
    path = store.spec_path(traj_id)
    return spec_from_toml(path.read_text(), str(path))


__all__ = ["simulate_to_store", "load_truth", "load_stored_spec", "load_spec", "Store"]
