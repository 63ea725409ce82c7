"""Benchmark: the 10-minute racetrack_landing truth flight at 200 Hz and 1000 Hz output.

Prints JSON: wall seconds (best of 3, after one warm-up that compiles the numba kernels),
truth samples per second, and the split between the kinematic profile / inverse dynamics
(numba kernels, at the output samples) and the forward RK4 6DoF integration with the truth
table (numba, midpoint forces interpolated); and the CPU seconds the host stole from this
virtual machine during the run (a run with steal is slower than the code).
"""

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
from machine import Steal

from uavfusion.pipeline.truth import flight
from uavfusion.pipeline.truth.spec import load_spec
from uavfusion.pipeline.truth.trajectory import compile_phases, profile

SPEC = Path(__file__).resolve().parents[1] / "examples" / "racetrack_landing.toml"


def best(fn, repeat=3):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def main():
    base = load_spec(SPEC)
    flight.simulate(dataclasses.replace(base, rate_hz=10))  # compile
    results = []
    with Steal() as steal:
        for rate in (200, 1000):
            spec = dataclasses.replace(base, rate_hz=rate)
            wall, (truth, _, _) = best(lambda spec=spec: flight.simulate(spec))
            phases, g = compile_phases(spec)
            n = len(truth["t"])
            t2 = np.arange(n) / rate  # the profile is evaluated at the output samples
            prof_s, _ = best(lambda s=spec, t2=t2, ph=phases, g=g: profile(s, t2, ph, g))
            results.append({"rate_hz": rate, "samples": n, "flight_s": float(truth["t"][-1]),
                            "wall_s": round(wall, 4), "samples_per_s": round(n / wall),
                            "profile_s": round(prof_s, 4),
                            "integrate_and_table_s": round(wall - prof_s, 4),
                            "x_real_time": round(truth["t"][-1] / wall, 1)})
    print(json.dumps({"benchmark": "truth", "spec": SPEC.name, "results": results,
                      "steal_s": steal.seconds,
                      "target": "1000 Hz flight under 1 s",
                      "reference": "JSBSim c172x at 120 Hz: ~48,000 steps/s here"}, indent=2))


if __name__ == "__main__":
    main()
