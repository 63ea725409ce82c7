"""Benchmark: the 10-minute racetrack_landing truth flight at 200 Hz and 1000 Hz output, and
each truth source's seconds for about 10 minutes of flight at 200 Hz, side by side: fixed-wing
maneuvers, the same flight in wind with turbulence, multirotor maneuvers, a multirotor
waypoint mission (the copter mission flown twice, then a hover to 10 minutes) and, when the
jsbsim package is installed, the JSBSim c172x example with three laps at 120 Hz.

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
from uavfusion.pipeline.truth.spec import CopterStraight, Hover, Wind, load_spec
from uavfusion.pipeline.truth.trajectory import compile_phases, profile

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
SPEC = EXAMPLES / "racetrack_landing.toml"


def sources():
    """(label, spec) of about ten minutes each, at 200 Hz."""
    fw = load_spec(SPEC)
    windy = dataclasses.replace(fw, name="racetrack_windy", wind=Wind(
        speed_mps=10.0, from_deg=0.0, ground_alt_m=0.0, turbulence="moderate"))
    mission = load_spec(EXAMPLES / "copter_mission.toml")
    twice = dataclasses.replace(mission, segments=mission.segments * 2)
    pad = 600.0 - flight.output_times(twice)[-1]
    twice = dataclasses.replace(twice, segments=(*twice.segments, Hover(duration_s=pad)))
    moves = dataclasses.replace(mission, name="copter_maneuvers", wind=None, segments=(
        mission.segments[0], *[s for s in mission.segments[2:] if s.type != "hover"],
        Hover(duration_s=1.0)) * 1)
    n = int(np.ceil(600.0 / flight.output_times(moves)[-1]))
    moves = dataclasses.replace(moves, segments=moves.segments * n)
    moves = dataclasses.replace(moves, segments=(*moves.segments, CopterStraight(duration_s=1)))
    out = [("fixed_wing_maneuvers", fw), ("fixed_wing_wind_turbulence", windy),
           ("multirotor_maneuvers", moves), ("multirotor_waypoint_mission", twice)]
    try:
        import jsbsim  # noqa: F401
    except ImportError:
        return out
    c172 = load_spec(EXAMPLES / "jsbsim_c172.toml")
    segs = tuple(dataclasses.replace(s, laps=3) if s.type == "racetrack" else s
                 for s in c172.segments)
    return [*out, ("jsbsim_c172x", dataclasses.replace(c172, segments=segs))]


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
        side = []
        for label, spec in sources():
            if spec.vehicle.dynamics == "kinematic":
                spec = dataclasses.replace(spec, rate_hz=200)
            flight.simulate(dataclasses.replace(spec, rate_hz=10))  # compile, warm caches
            wall, (truth, _, _) = best(lambda spec=spec: flight.simulate(spec))
            side.append({"source": label, "vehicle": spec.vehicle.type,
                         "dynamics": spec.vehicle.dynamics, "rate_hz": spec.rate_hz,
                         "wind": spec.wind is not None, "flight_s": float(truth["t"][-1]),
                         "samples": len(truth["t"]), "wall_s": round(wall, 4),
                         "s_per_10_min": round(wall * 600.0 / truth["t"][-1], 4)})
    print(json.dumps({"benchmark": "truth", "spec": SPEC.name, "results": results,
                      "sources_200hz": side, "steal_s": steal.seconds,
                      "target": "1000 Hz flight under 1 s",
                      "reference": "JSBSim c172x at 120 Hz: ~48,000 steps/s here"}, indent=2))


if __name__ == "__main__":
    main()
