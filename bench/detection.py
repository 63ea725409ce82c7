"""Benchmark: the cost of fault detection per filter step.

On the 69 s coordinated turn (IMU 100 Hz, GPS 5 Hz, baro 10 Hz), with a 30 m GPS step for
the detector to act on: each filter's run time per step with its gate on (``gate_prob``
0.9999) and off (1.0), and the cost per step of what the pipeline derives from the run
(:mod:`uavfusion.pipeline.detection`: events, false alarms, time to detect) and of the
fault-aware protection levels (:func:`uavfusion.pipeline.scoring.fault_protection_levels`
on a run's estimates).  Medians of ``--repeat`` runs over ``--seeds`` seeds.  Prints JSON.
"""

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import polars as pl
from threadpoolctl import threadpool_limits

from uavfusion.datasets.store import Store
from uavfusion.pipeline import detection as D
from uavfusion.pipeline.fusion import run_fusion
from uavfusion.pipeline.generate import generate_seeds
from uavfusion.pipeline.scoring import (
    detectable_noncentrality,
    fault_protection_levels,
    protection_levels,
)
from uavfusion.pipeline.truth.simulate import simulate_to_store
from uavfusion.pipeline.truth.spec import load_spec
from uavfusion.sensors.config import sensors_from_dict

SPEC = Path(__file__).resolve().parents[1] / "examples" / "turn.toml"


class _Ev:
    integrity_risk = 1e-7


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    cfg = sensors_from_dict({"imu": {"rate_hz": 100}, "baro": {"rate_hz": 10}, "gps": {
        "rate_hz": 5, "fault": [{"kind": "step", "offset_m": 30.0, "start_s": 30,
                                 "duration_s": 10}]}}, "bench")
    out = {"benchmark": "detection", "spec": SPEC.name, "seeds": args.seeds, "filters": {}}
    with tempfile.TemporaryDirectory() as d, threadpool_limits(1):
        store = Store(d)
        traj_id, _ = simulate_to_store(load_spec(SPEC), store)
        seeds = list(range(args.seeds))
        generate_seeds(store, traj_id, seeds, cfg)
        for kind in ("ekf", "kf"):
            res = {}
            for gate in (0.9999, 1.0):
                run_fusion(store, traj_id, 0, {"type": kind, "gate_prob": gate}, write=False)
                per = []
                for s in seeds:
                    for _ in range(args.repeat):
                        r = run_fusion(store, traj_id, s, {"type": kind, "gate_prob": gate},
                                       write=False)
                        per.append(1e6 * r.seconds / r.steps)
                res[gate] = statistics.median(per)
            cols = r.columns
            faults = D.injected_faults(store, traj_id, seeds[-1])
            t0 = time.perf_counter()
            for _ in range(args.repeat):
                D.detector_events(cols, 0.9999)
                D.false_alarms(cols, faults, 0.9999)
                D.time_to_detect(cols, faults)
            derive = 1e6 * (time.perf_counter() - t0) / args.repeat / len(cols["t"])
            lf = pl.DataFrame({k: v for k, v in cols.items()
                               if k in ("pos_n_std", "pos_e_std", "pos_d_std", "pos_ne_cov")
                               }).lazy()
            lam = detectable_noncentrality(0.9999, 6)
            t0 = time.perf_counter()
            for _ in range(args.repeat):
                fault_protection_levels(protection_levels(lf, _Ev), lam, 2.1, 3.4).collect()
            levels = 1e6 * (time.perf_counter() - t0) / args.repeat / len(cols["t"])
            out["filters"][kind] = {
                "steps": r.steps, "us_per_step_gate_on": round(res[0.9999], 3),
                "us_per_step_gate_off": round(res[1.0], 3),
                "gate_us_per_step": round(res[0.9999] - res[1.0], 3),
                "events_and_ttd_us_per_step": round(derive, 3),
                "fault_levels_us_per_step": round(levels, 4)}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
