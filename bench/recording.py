"""Benchmark: the EKF over the 10-minute racetrack_landing with and without recording every
step to an .rrd, in the same run (best of 3 each): the wall-time ratio and the file size.
Prints JSON.
"""

import json
import tempfile
import time
from pathlib import Path

from uavfusion.datasets.store import Store
from uavfusion.pipeline.fusion import run_fusion
from uavfusion.pipeline.generate import generate_seeds
from uavfusion.pipeline.recording import make_recorder
from uavfusion.pipeline.truth.simulate import simulate_to_store
from uavfusion.pipeline.truth.spec import load_spec
from uavfusion.sensors.config import default_config

SPEC = Path(__file__).resolve().parents[1] / "examples" / "racetrack_landing.toml"


def main():
    with tempfile.TemporaryDirectory() as d:
        store = Store(d)
        traj_id, _ = simulate_to_store(load_spec(SPEC), store)
        generate_seeds(store, traj_id, [0], default_config())
        rrd = Path(d) / "run.rrd"
        run_fusion(store, traj_id, 0, {"type": "ekf"}, recorder=make_recorder(store, path=rrd))
        plain, recorded = [], []
        for _ in range(3):
            t0 = time.perf_counter()
            res = run_fusion(store, traj_id, 0, {"type": "ekf"})
            plain.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            run_fusion(store, traj_id, 0, {"type": "ekf"}, recorder=make_recorder(store,
                                                                                    path=rrd))
            recorded.append(time.perf_counter() - t0)
        out = {"benchmark": "recording", "spec": SPEC.name, "steps": res.steps,
               "fuse_s": round(min(plain), 3), "fuse_with_rrd_s": round(min(recorded), 3),
               "ratio": round(min(recorded) / min(plain), 3),
               "recording_us_per_step": round(1e6 * (min(recorded) - min(plain)) / res.steps,
                                              2),
               "rrd_mb": round(rrd.stat().st_size / 1e6, 1),
               "target": "recording adds at most 25 % (ratio <= 1.25)",
               "reference": "call-by-call logging ~380 us a step"}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
