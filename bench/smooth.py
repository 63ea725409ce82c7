"""Benchmark: the cost of RTS smoothing a run against the filter's own time, on the
10-minute racetrack_landing (IMU 100 Hz, GPS 5 Hz, baro 10 Hz), seed 0, BLAS pinned to one
thread.  For each filter: the filter's seconds without and with the smoother's records,
the smoothing seconds, the records' size, and the RMSE before and after.  Prints JSON.
``--filters ekf,ukf,kf`` picks the filters (default ekf,kf: the UKF's own run takes ~40 s).
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from uavfusion.datasets.store import Store
from uavfusion.filters.smoother import smooth
from uavfusion.pipeline.fusion import load_streams, load_trajectory, make_filter
from uavfusion.pipeline.generate import generate_seeds, rng_for
from uavfusion.pipeline.truth.simulate import simulate_to_store
from uavfusion.pipeline.truth.spec import load_spec
from uavfusion.sensors.config import default_config

SPEC = Path(__file__).resolve().parents[1] / "examples" / "racetrack_landing.toml"


def _nbytes(obj):
    if isinstance(obj, np.ndarray):
        return obj.nbytes
    if isinstance(obj, dict):
        return sum(_nbytes(v) for v in obj.values())
    if isinstance(obj, list | tuple):
        return sum(_nbytes(v) for v in obj)
    return 0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--filters", default="ekf,kf")
    args = ap.parse_args()
    from uavfusion.pipeline.fusion import estimates_table, run_metrics

    with tempfile.TemporaryDirectory() as d, threadpool_limits(1):
        store = Store(d)
        traj_id, _ = simulate_to_store(load_spec(SPEC), store)
        generate_seeds(store, traj_id, [0], default_config())
        traj = load_trajectory(store, traj_id)
        out = {"benchmark": "smooth", "spec": SPEC.name, "filters": {}}
        for kind in args.filters.split(","):
            cfg, cls = make_filter({"type": kind})
            streams, assumed, tables = load_streams(store, traj, 0, cfg.sensors)
            row = {}
            for record in (False, True, True):  # the first with records also compiles
                flt = cls(cfg, assumed, rng_for(traj_id, 0, "filter", kind))
                flt.record_smoother = record
                t0 = time.perf_counter()
                res = flt.run(streams)
                row["filter_s_records" if record else "filter_s"] = round(
                    time.perf_counter() - t0, 3)
            smooth(res)  # compile
            t0 = time.perf_counter()
            s = smooth(res)
            row["smooth_s"] = round(time.perf_counter() - t0, 3)
            row["steps"] = len(res.t)
            row["records_MB"] = round(_nbytes(res.extras["smoother"]) / 1e6, 1)
            row["smooth_us_per_step"] = round(1e6 * row["smooth_s"] / len(res.t), 2)
            row["smooth_over_filter"] = round(row["smooth_s"] / row["filter_s"], 2)
            for name, o in (("filter", res), ("smoothed", s)):
                cols, dof = estimates_table(o, traj, tables["imu"])
                m = run_metrics(cols, tables["gps"], traj.truth, dof)
                row[f"{name}_rmse"] = {k: round(m[k], 4) for k in (
                    "rmse_pos_h", "rmse_pos_d", "rmse_vel_3d", "rmse_yaw_deg", "mean_nees")
                    if k in m}
            out["filters"][kind] = row
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
