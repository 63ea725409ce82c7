"""Benchmark: one seed of all four default sensors on the 10-minute racetrack_landing.

Prints JSON: seconds per seed (generation alone and with the Parquet writes), sensor
samples per second and the on-disk size per seed, in one run, beside pyarrow's default
Parquet settings for comparison.
"""

import json
import tempfile
import time
from pathlib import Path

import pyarrow.parquet as pq

from uavfusion.datasets.store import Store, file_size, table_from_columns
from uavfusion.pipeline.generate import FLOAT32, generate_seed, generate_seeds
from uavfusion.pipeline.truth.simulate import load_truth, simulate_to_store
from uavfusion.pipeline.truth.spec import load_spec
from uavfusion.sensors.config import default_config

SPEC = Path(__file__).resolve().parents[1] / "examples" / "racetrack_landing.toml"


def main():
    with tempfile.TemporaryDirectory() as d:
        store = Store(d)
        traj_id, _ = simulate_to_store(load_spec(SPEC), store)
        truth = load_truth(store, traj_id)
        cfg = default_config()
        generate_seed(truth, traj_id, 0, cfg)  # warm-up
        n_seeds = 5
        t0 = time.perf_counter()
        for s in range(n_seeds):
            tables = generate_seed(truth, traj_id, s, cfg)
        gen = (time.perf_counter() - t0) / n_seeds
        t0 = time.perf_counter()
        generate_seeds(store, traj_id, list(range(n_seeds)), cfg)
        full = (time.perf_counter() - t0) / n_seeds
        size = file_size(store.seed_dir(traj_id, 0))
        t0 = time.perf_counter()
        default_size = 0
        for name, cols in tables.items():
            p = Path(d) / f"default_{name}.parquet"
            pq.write_table(table_from_columns(cols, float32=FLOAT32[name]), p,
                           compression="zstd")
            default_size += p.stat().st_size
        default_write = time.perf_counter() - t0
        samples = sum(len(c["t"]) for c in tables.values())
    print(json.dumps({
        "benchmark": "generate", "spec": SPEC.name, "truth_samples": len(truth["t"]),
        "sensors": cfg.names(),
        "generate_s_per_seed": round(gen, 4),
        "generate_and_write_s_per_seed": round(full, 4),
        "sensor_samples_per_s": round(samples / full),
        "size_mb_per_seed": round(size / 1e6, 2),
        "pyarrow_default_write_s": round(default_write, 4),
        "pyarrow_default_size_mb": round(default_size / 1e6, 2),
        "target": "under 0.2 s per seed including the Parquet write",
        "reference": "gnss-ins-sim: ~0.26 s per extra run at 100 Hz in memory, +1.9 s CSV",
    }, indent=2))


if __name__ == "__main__":
    main()
