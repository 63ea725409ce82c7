"""Benchmark: import throughput (MB/s) of every log of the set (PX4 ULog through pyulog with
its topic filter, ArduPilot DataFlash and MAVLink telemetry through pymavlink with one type
list), the EKF's fuse time on each imported log (seconds, and per 10 minutes of flight), the
reference's estimator and the GPS latency used, and pyulog's parse with and without the
topic filter, in one run.  Prints JSON.
"""

import contextlib
import io
import json
import tempfile
import time
from pathlib import Path

from uavfusion.datasets.store import Store
from uavfusion.frames import UavfusionError
from uavfusion.pipeline.fusion import run_fusion
from uavfusion.pipeline.importer import import_log

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "realdata"
LOGS = sorted({*(REAL / "px4").glob("*.ulg"), *(ROOT / "tests" / "data").glob("*.ulg"),
               *(REAL / "ardupilot").glob("*.[bB][iI][nN]"), *(REAL / "ardupilot").glob("*.tlog")},
              key=lambda p: p.name)


def main():
    from pyulog import ULog

    from uavfusion.datasets.ulog import TOPICS

    rows, seen, warm = [], set(), False
    with tempfile.TemporaryDirectory() as d:
        for p in LOGS:
            if p.name in seen:
                continue
            seen.add(p.name)
            mb = p.stat().st_size / 1e6
            t0 = time.perf_counter()
            with contextlib.redirect_stdout(io.StringIO()):
                traj_id, log = import_log(p, Store(d), allow_partial=True)
            t_imp = time.perf_counter() - t0
            row = {"log": p.name, "format": log.format, "mb": round(mb, 2),
                   "import_s": round(t_imp, 3), "import_mb_per_s": round(mb / t_imp, 1),
                   "samples": {k: len(v["t"]) for k, v in log.tables.items()},
                   "problems": len(log.problems)}
            if p.suffix == ".ulg":
                with contextlib.redirect_stdout(io.StringIO()):
                    t0 = time.perf_counter()
                    ULog(str(p), message_name_filter_list=TOPICS)
                    row["pyulog_filtered_s"] = round(time.perf_counter() - t0, 3)
                    t0 = time.perf_counter()
                    ULog(str(p))
                    row["pyulog_all_topics_s"] = round(time.perf_counter() - t0, 3)
            row["estimator"] = log.meta.get("estimator")
            row["gps_latency_s"] = log.meta["gps_latency"]["latency_s"]
            imu = log.tables.get("imu", {}).get("t", [])
            flight_s = float(imu[-1] - imu[0]) if len(imu) > 1 else 0.0
            try:
                for _ in range(1 if warm else 2):  # the first fuse compiles the kernels
                    t0 = time.perf_counter()
                    with contextlib.redirect_stdout(io.StringIO()):
                        run_fusion(Store(d), traj_id, 0, {"type": "ekf"}, write=False)
                    fuse_s = time.perf_counter() - t0
                    if not warm:
                        row["ekf_first_fuse_s"] = round(fuse_s, 3)
                    warm = True
                row["ekf_fuse_s"] = round(fuse_s, 3)
                if flight_s > 0:
                    row["import_plus_fuse_s_per_10_min"] = round(
                        (t_imp + fuse_s) * 600.0 / flight_s, 2)
            except UavfusionError as exc:  # not enough to fuse (no GPS, no IMU, ...)
                row["ekf_fuse_s"] = None
                row["fuse_error"] = str(exc)
            row["flight_s"] = round(flight_s, 1)
            rows.append(row)
    print(json.dumps({"benchmark": "import", "logs": rows}, indent=2))


if __name__ == "__main__":
    main()
