"""NEES of the INS filters around GPS outages on short flights no example uses (JSON).

Three fixed-wing flights (southern mid latitude, high north, near the equator; speeds 30
to 55 m/s; turns both ways), each with a 20 s GPS outage either inside a turn or in straight
flight, the default sensors (consumer IMU 100 Hz, GPS 5 Hz, baro 10 Hz), N seeds each.
Prints per flight and filter the mean NEES (position, velocity, attitude; dof 3 each, and
the total, dof 9) over the phases before, during, just after (20 s) and late after the
outage, the fraction of epochs whose seed-averaged total NEES lies in the 95 % band, the
per-axis attitude z^2 (roll, pitch, yaw) and the horizontal position RMSE.

    python bench/outage_consistency.py [--seeds 8] [--filters ekf,ukf] [--flights a,b,c]
"""

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
from scipy.stats import chi2

from uavfusion.datasets.store import Store
from uavfusion.pipeline.fusion import run_fusion
from uavfusion.pipeline.generate import generate_seeds
from uavfusion.pipeline.truth.simulate import simulate_to_store
from uavfusion.pipeline.truth.spec import spec_from_toml
from uavfusion.sensors.config import Selection, sensors_from_dict

HEAD = """
name = "{name}"
rate_hz = 100
earth = "wgs84"
[start]
lat_deg = {lat}
lon_deg = {lon}
alt_m = {alt}
speed_mps = {v}
heading_deg = {hdg}
"""


def seg(kind, **kw):
    body = "\n".join(f"{k} = {v!r}" if not isinstance(v, str) else f'{k} = "{v}"'
                     for k, v in kw.items())
    return f'[[segment]]\ntype = "{kind}"\n{body}\n'


#: name -> (spec, outage (t0, t1)); outage times chosen from each flight's own timeline
FLIGHTS = {
    # 33 S, 32 m/s, a left 270 deg turn at 35 deg bank from 60 s: the outage inside it
    "south_turn": (HEAD.format(name="south_turn", lat=-33.0, lon=151.0, alt=300.0, v=32.0,
                               hdg=200.0)
                   + seg("straight", duration_s=40) + seg("turn", heading_change_deg=120,
                                                          bank_deg=30)
                   + seg("straight", duration_s=10)
                   + seg("turn", heading_change_deg=-270, bank_deg=35)
                   + seg("straight", duration_s=40) + seg("turn", heading_change_deg=90)
                   + seg("straight", duration_s=30),
                   (72.0, 92.0)),
    # 66 N, 50-55 m/s, turns and a climb, then the outage in a long straight leg
    "north_straight": (HEAD.format(name="north_straight", lat=66.0, lon=25.0, alt=1500.0,
                                   v=50.0, hdg=10.0)
                       + seg("straight", duration_s=30) + seg("turn", heading_change_deg=-200,
                                                              bank_deg=30)
                       + seg("accelerate", to_speed_mps=55.0, duration_s=10)
                       + seg("climb", to_alt_m=1700.0, rate_mps=5.0)
                       + seg("turn", heading_change_deg=150, bank_deg=25)
                       + seg("straight", duration_s=80) + seg("turn", heading_change_deg=-90)
                       + seg("straight", duration_s=30),
                       (175.0, 195.0)),
    # 3 N, 42 m/s, S-turns; the outage starts in straight flight and ends in a turn
    "equator_sturn": (HEAD.format(name="equator_sturn", lat=3.0, lon=-60.0, alt=150.0,
                                  v=42.0, hdg=300.0)
                      + seg("straight", duration_s=30)
                      + seg("turn", heading_change_deg=60, bank_deg=20)
                      + seg("turn", heading_change_deg=-120, bank_deg=20)
                      + seg("straight", duration_s=25)
                      + seg("turn", heading_change_deg=180, bank_deg=40)
                      + seg("straight", duration_s=30) + seg("turn", heading_change_deg=-60)
                      + seg("straight", duration_s=40),
                      (95.0, 115.0)),
}
SENSORS = {"imu": {"preset": "consumer", "rate_hz": 100}, "gps": {"rate_hz": 5},
           "baro": {"rate_hz": 10}}
SKIP_S = 10.0
POST_S = 20.0


def phases(t, outage):
    t0, t1 = outage
    return {"pre": (t >= SKIP_S) & (t < t0), "during": (t >= t0) & (t < t1),
            "post": (t >= t1) & (t < t1 + POST_S), "late": t >= t1 + POST_S,
            "all": t >= SKIP_S}


def summarize(runs, outage):
    """Per-phase means over seeds from the estimates columns of each seed's run."""
    n = len(runs)
    t = runs[0]["t"]
    m = min(len(r["t"]) for r in runs)
    t = t[:m]
    stack = {k: np.array([r[k][:m] for r in runs]) for k in
             ("nees", "nees_pos", "nees_vel", "nees_att")}
    z2 = {}
    for a in ("roll", "pitch", "yaw"):
        z2[a] = np.array([(r[f"err_{a}"][:m] / r[f"{a}_std"][:m]) ** 2 for r in runs])
    lo, hi = chi2.ppf([0.025, 0.975], 9 * n) / n
    anees_t = np.nanmean(stack["nees"], axis=0)
    out = {}
    for ph, sel in phases(t, outage).items():
        if not sel.any():
            continue
        d = {k: round(float(np.nanmean(v[:, sel])), 2) for k, v in stack.items()}
        d.update({f"z2_{a}": round(float(np.nanmedian(np.nanmean(v[:, sel], axis=1))), 2)
                  for a, v in z2.items()})
        d["att_per_seed"] = [round(float(np.nanmean(v[sel])), 1) for v in stack["nees_att"]]
        d["in_band"] = round(float(np.mean((anees_t[sel] > lo) & (anees_t[sel] < hi))), 3)
        eh = np.array([np.hypot(r["err_pos_n"][:m], r["err_pos_e"][:m]) for r in runs])
        d["rmse_h"] = round(float(np.sqrt(np.nanmean(eh[:, sel] ** 2))), 2)
        out[ph] = d
    # the first fix after the outage: its NIS (dof 6) and the NEES of the 2 s after it
    first = []
    for r in runs:
        k = np.flatnonzero((r["t"] >= outage[1]) & np.isfinite(r["gps_nis"]))
        if len(k):
            first.append(float(r["gps_nis"][k[0]]))
    after = (t >= outage[1]) & (t < outage[1] + 2.0)
    out["first_fix"] = {"nis": round(float(np.mean(first)), 2),
                        "nis_max": round(float(np.max(first)), 1),
                        **{k: round(float(np.nanmean(v[:, after])), 2) for k, v in stack.items()}}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--root", type=int, default=4242)
    ap.add_argument("--filters", default="ekf")
    ap.add_argument("--flights", default=",".join(FLIGHTS))
    ap.add_argument("--no-outage", action="store_true", help="the same flights with GPS")
    ap.add_argument("--filter-extra", default="{}", help="JSON merged into each filter table")
    ap.add_argument("--imu-extra", default="{}", help="JSON merged into the [imu] table")
    ap.add_argument("--store", default=None, help="reuse a store (default: a temporary one)")
    args = ap.parse_args(argv)
    seeds = [args.root + i for i in range(args.seeds)]
    tmp = None if args.store else tempfile.TemporaryDirectory()
    store = Store(Path(args.store or tmp.name) / "store")
    sensors = sensors_from_dict({**SENSORS, "imu": {**SENSORS["imu"],
                                                    **json.loads(args.imu_extra)}}, "<bench>")
    res = {}
    for name in args.flights.split(","):
        spec, outage = FLIGHTS[name]
        traj_id, traj = simulate_to_store(spec_from_toml(spec), store)
        generate_seeds(store, traj_id, seeds, sensors, workers=1)
        sel = {"gps": Selection(rate_hz=5.0, outages=() if args.no_outage else (outage,))}
        for f in args.filters.split(","):
            table = {"type": f, **json.loads(args.filter_extra)}
            runs = [run_fusion(store, traj_id, s, table, selection=sel, write=False).columns
                    for s in seeds]
            res[f"{name}/{f}"] = {"outage": outage, **summarize(runs, outage)}
            print(json.dumps({f"{name}/{f}": res[f"{name}/{f}"]}), file=sys.stderr)
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
