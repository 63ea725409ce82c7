"""Benchmark: every filter over the 10-minute racetrack_landing (IMU 100 Hz, GPS 5 Hz,
baro 10 Hz), in microseconds per IMU step, beside a bare filterpy ExtendedKalmanFilter loop
of 15 and of 38 states with 5 Hz position updates (the yardstick), all in one run with BLAS
pinned to one thread.  Prints JSON.  ``--seeds N`` also prints accuracy over N seeds.
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from uavfusion.datasets.store import Store
from uavfusion.pipeline.fusion import run_fusion
from uavfusion.pipeline.generate import generate_seeds
from uavfusion.pipeline.truth.simulate import simulate_to_store
from uavfusion.pipeline.truth.spec import load_spec
from uavfusion.sensors.config import default_config

SPEC = Path(__file__).resolve().parents[1] / "examples" / "racetrack_landing.toml"


def filterpy_ekf_loop(n_steps, dim_x, every=20):
    """A bare filterpy EKF: predict every step, a 6-D update every ``every`` steps."""
    from filterpy.kalman import ExtendedKalmanFilter

    ekf = ExtendedKalmanFilter(dim_x=dim_x, dim_z=6)
    F = np.eye(dim_x) + 0.01 * np.eye(dim_x, k=3)
    ekf.F, ekf.Q, ekf.P = F, np.eye(dim_x) * 1e-4, np.eye(dim_x)
    H = np.zeros((6, dim_x))
    H[:, :6] = np.eye(6)
    R = np.eye(6)
    z = np.zeros(6)
    t0 = time.perf_counter()
    for k in range(n_steps):
        ekf.predict()
        if k % every == 0:
            ekf.update(z, HJacobian=lambda x: H, Hx=lambda x: H @ x, R=R)
    return 1e6 * (time.perf_counter() - t0) / n_steps


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=1)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d, threadpool_limits(1):
        store = Store(d)
        traj_id, _ = simulate_to_store(load_spec(SPEC), store)
        seeds = list(range(args.seeds))
        generate_seeds(store, traj_id, seeds, default_config())
        out = {"benchmark": "fusion", "spec": SPEC.name, "filters": {}}
        for kind in ("ekf", "ukf", "pf", "kf"):
            run_fusion(store, traj_id, 0, {"type": kind}, write=False)  # warm-up / compile
            rows = []
            for s in seeds:
                r = run_fusion(store, traj_id, s, {"type": kind}, write=False)
                imu_steps = int(np.sum(np.diff(r.columns["t"]) > 0)) if kind in ("ekf", "ukf") \
                    else int(r.columns["t"][-1] * 100)
                rows.append({"us_per_imu_step": 1e6 * r.seconds / imu_steps,
                             "rmse_pos_h": r.metrics["rmse_pos_h"],
                             "rmse_pos_3d": r.metrics["rmse_pos_3d"],
                             "rmse_gps_h": r.metrics["rmse_gps_h"],
                             "mean_nees": r.metrics["mean_nees"],
                             "nees_dof": r.metrics["nees_dof"]})
            out["filters"][kind] = {k: round(float(np.mean([x[k] for x in rows])), 3)
                                    for k in rows[0]}
        n = 60000
        out["filterpy_ekf_15_states_us_per_step"] = round(filterpy_ekf_loop(n // 4, 15), 1)
        out["filterpy_ekf_38_states_us_per_step"] = round(filterpy_ekf_loop(n // 4, 38), 1)
        out["ratio_ekf_to_filterpy_38"] = round(
            out["filters"]["ekf"]["us_per_imu_step"] / out["filterpy_ekf_38_states_us_per_step"],
            3)
        out["targets_us"] = {"ekf": 50, "ukf": 250, "pf": 400}
        out["reference"] = "pyins INS/GNSS ~2100 us a step (as published)"
        out["seeds"] = args.seeds
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
