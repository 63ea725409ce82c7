"""Rerun recordings of fusion runs and of generations: a thin, columnar layer.

Every entity is sent with ``send_columns`` (one call per entity and run, not a ``log``
call per row), so recording every filter step costs little.  Entities (world in NED,
``ViewCoordinates.RIGHT_HAND_Z_DOWN``):

==============================  ==================================================
``world/truth/path``            the truth trajectory (static line strip)
``world/truth/pose``            truth pose at every filter step (Transform3D)
``world/est/pose``              estimated pose at every step
``world/est/path``              the estimated trajectory (static line strip)
``world/est/cov``               3-sigma position ellipsoid at every step
``world/reference/path``        an imported log's onboard estimate (static)
``world/gps``                   GPS fixes the filter received (points)
``world/particles``             PF cloud as arrows, colour and size from the weights
``errors/pos_{n,e,d}``          series [error, +3 sigma, -3 sigma] (Fig. 6)
``errors/gps_{n,e,d}``          raw GPS error at the fixes
``context/gyr``                 gyro rates [x, y, z] (Fig. 6 context)
``bias/{gyr,acc}_bias_{x,y,z}`` series [estimate, +3 sigma, -3 sigma, truth] (Fig. 7, 8)
``nis/<sensor>``, ``nees``      consistency
``events``                      outages, gate rejections, divergence (TextLog)
==============================  ==================================================

Timelines: ``sim_time`` (seconds, the shared clock) and ``step`` (filter step index).
With ``--live``, the EKF runs in 5 s chunks and every chunk's steps go to the viewer (and
the file) as soon as they are computed; other filters send theirs at the end of the run.
"""

import os
import socket
import uuid
from pathlib import Path

import numpy as np

from uavfusion.filters.base import AIDING
from uavfusion.frames import UavfusionError


def _rr():
    import rerun as rr

    return rr


def blueprint(particles=False):
    """The default layout: the 3D world beside stacked time series."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="/world", name="world (NED)"),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/errors", name="position error and 3 sigma"),
                rrb.TimeSeriesView(origin="/bias", name="bias estimates vs truth"),
                rrb.TimeSeriesView(origin="/nis", name="NIS"),
                rrb.TimeSeriesView(origin="/context", name="gyro rates"),
                rrb.TextLogView(origin="/events", name="events"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


class Recording:
    """One recording (one run) written to a file, a live viewer, or both."""

    def __init__(self, name, *, path=None, live=None, recording_id=None):
        rr = _rr()
        self.rr = rr
        from uavfusion.datasets.store import is_remote

        self.path = (path if is_remote(path) else Path(path)) if path else None
        self.rec = rr.RecordingStream("uavfusion", recording_id=recording_id or str(
            uuid.uuid4()))
        sinks = []
        if self.path and is_remote(self.path):  # an object store: uploaded on close
            import tempfile

            fd, tmp = tempfile.mkstemp(prefix="uavfusion-", suffix=".rrd")
            os.close(fd)
            self.tmp = Path(tmp)
            sinks.append(rr.FileSink(str(self.tmp)))
        elif self.path:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.tmp = self.path.with_name(f".{self.path.name}.tmp")
            sinks.append(rr.FileSink(str(self.tmp)))
        self.live_ok = None
        if live:
            host, _, port = live.rpartition(":")
            self.live_ok = _listening(host or "127.0.0.1", int(port))
            if self.live_ok:
                sinks.append(rr.GrpcSink(f"rerun+http://{host or '127.0.0.1'}:{port}/proxy"))
        if not sinks:
            raise UavfusionError("a recording needs a file or a live viewer")
        self.rec.set_sinks(*sinks, default_blueprint=blueprint())
        self.rec.send_recording_name(name)
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_DOWN, static=True)

    def _idx(self, t, step=None):
        rr = self.rr
        idx = [rr.TimeColumn("sim_time", duration=np.asarray(t, float))]
        if step is not None:
            idx.append(rr.TimeColumn("step", sequence=np.asarray(step, np.int64)))
        return idx

    def scalars(self, entity, t, values, step=None, names=None):
        """One scalar series, or several (``values`` (n, k) with ``names``) in one entity."""
        v = np.asarray(values, float)
        if len(v):
            if names:
                self.rec.log(entity, self.rr.SeriesLines(names=list(names)), static=True)
            self.rec.send_columns(entity, indexes=self._idx(t, step),
                                  columns=self.rr.Scalars.columns(scalars=v))

    def poses(self, entity, t, pos, quat, step=None):
        self.rec.send_columns(entity, indexes=self._idx(t, step),
                              columns=self.rr.Transform3D.columns(translation=pos,
                                                                  quaternion=quat))

    def points(self, entity, t, pos, step=None, radius=0.5, color=(255, 200, 0)):
        n = len(pos)
        if n:
            self.rec.send_columns(entity, indexes=self._idx(t, step),
                                  columns=self.rr.Points3D.columns(
                                      positions=pos, radii=np.full(n, radius, np.float32),
                                      colors=np.tile(np.array(color, np.uint8), (n, 1))))

    def ellipsoids(self, entity, t, centers, half_sizes, quats, step=None):
        self.rec.send_columns(entity, indexes=self._idx(t, step),
                              columns=self.rr.Ellipsoids3D.columns(
                                  centers=centers, half_sizes=half_sizes, quaternions=quats))

    def text(self, entity, t, texts, levels):
        if len(texts):
            self.rec.send_columns(entity, indexes=self._idx(t),
                                  columns=self.rr.TextLog.columns(text=list(texts),
                                                                  level=list(levels)))

    def static(self, entity, archetype):
        self.rec.log(entity, archetype, static=True)

    def close(self):
        """Flush and write the footer, then move the file into place (atomic)."""
        self.rec.flush()
        self.rec.disconnect()
        from uavfusion.datasets.store import is_remote, put_file

        if self.path and is_remote(self.path):
            try:
                put_file(self.tmp, self.path)
            finally:
                self.tmp.unlink(missing_ok=True)
        elif self.path:
            self.tmp.replace(self.path)


def _listening(host, port, timeout=0.5):
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


def cov_ellipsoids(P, k=3.0):
    """k-sigma half sizes (n, 3) and orientations [x, y, z, w] (n, 4) of position covariances
    (n, 3, 3)."""
    from uavfusion.frames.attitude import dcm_to_quat_fast

    w, V = np.linalg.eigh(0.5 * (P + np.transpose(P, (0, 2, 1))))
    det = np.linalg.det(V)
    V[:, :, 2] *= np.sign(det)[:, None]  # a proper rotation
    return k * np.sqrt(np.clip(w, 0.0, None)), dcm_to_quat_fast(V)


def _events(res, streams, sel_rate=5.0, faults=()):
    """Text events: GPS outages (gaps), the gate's detections, exclusions and recoveries
    (:func:`uavfusion.pipeline.detection.detector_events`), injected faults starting and
    ending (``faults``, :func:`~uavfusion.pipeline.detection.injected_faults`), IMU
    segments, GPS resets and divergence."""
    from uavfusion.pipeline.detection import detector_events

    c = res.columns
    times, texts, levels = [], [], []
    gps = streams.gps
    if gps is not None and len(gps["t"]) > 1:
        gaps = np.flatnonzero(np.diff(gps["t"]) > 3.0 / sel_rate)
        for g in gaps:
            times += [gps["t"][g], gps["t"][g + 1]]
            texts += [f"GPS outage starts ({gps['t'][g + 1] - gps['t'][g]:.1f} s)",
                      "GPS outage ends"]
            levels += ["WARN", "INFO"]
    for f in faults:
        for t, what in ((f["start_s"], "starts"), (f["end_s"], "ends")):
            times.append(t)
            texts.append(f"injected fault: {f['sensor']} {f['kind']} {what}")
            levels.append("WARN" if what == "starts" else "INFO")
    level = {"detection": "WARN", "exclusion": "DEBUG", "recovery": "INFO"}
    for e in detector_events(c, None):
        if e["event"] in level:  # resets are logged below
            times.append(e["t"])
            texts.append(e["text"])
            levels.append(level[e["event"]])
    if "segment" in c and len(c["t"]) > 1:
        for i in np.flatnonzero(np.diff(c["segment"]) != 0) + 1:
            times.append(c["t"][i])
            texts.append(f"IMU gap of {c['t'][i] - c['t'][i - 1]:.1f} s: segment "
                         f"{int(c['segment'][i])} starts, the filter re-initialized")
            levels.append("WARN")
    if "gps_reset" in c:
        for i in np.flatnonzero(c["gps_reset"]):
            times.append(c["t"][i])
            texts.append("GPS reset: fixes rejected too long, position and velocity reset "
                         "to the fix")
            levels.append("WARN")
    if res.diverged:
        times.append(c["t"][-1] if len(c["t"]) else 0.0)
        texts.append(res.diverged)
        levels.append("ERROR")
    order = np.argsort(times, kind="stable")
    return np.asarray(times)[order], [texts[i] for i in order], [levels[i] for i in order]


def record_run(rec, res, traj, streams, particles_every=1, faults=()):
    """What is logged once a run is over: paths, GPS fixes, events (with the generation's
    injected ``faults``), the PF cloud."""
    from uavfusion.pipeline.estimation_errors import truth_at

    rr = rec.rr
    c, out = res.columns, res.output
    t = c["t"]
    truth = traj.truth
    label = "reference" if traj.is_reference else "truth"
    if truth is not None:
        tp = np.column_stack([truth["pos_n"], truth["pos_e"], truth["pos_d"]])
        rec.static(f"world/{label}/path", rr.LineStrips3D([tp[:: max(1, len(tp) // 20000)]],
                                                          colors=[[120, 200, 120]]))
    rec.static("world/est/path", rr.LineStrips3D([out.pos_n[:: max(1, len(t) // 20000)]],
                                                 colors=[[80, 160, 255]]))
    gps = streams.gps
    if gps is not None and len(gps["t"]):
        rec.points("world/gps", gps["t"], gps["pos"], radius=0.6, color=(255, 120, 0))
        if truth is not None:
            g, _ = truth_at(truth, gps["t"])
            for i, a in enumerate("ned"):
                rec.scalars(f"errors/gps_{a}", gps["t"], gps["pos"][:, i] - g[f"pos_{a}"])
    et, texts, levels = _events(res, streams, faults=faults)
    rec.text("events", et, texts, levels)
    clouds = out.extras.get("particles")
    if clouds:
        _particles(rec, t, clouds, c, particles_every)


def record_steps(rec, c, out, traj, streams, first_step):
    """The per-step entities of the rows ``c`` (estimates columns) and ``out``."""
    from uavfusion.pipeline.estimation_errors import truth_at

    t = c["t"]
    step = first_step + np.arange(len(t))
    truth = traj.truth
    label = "reference" if traj.is_reference else "truth"
    if truth is not None:
        tq = np.column_stack([truth[k] for k in ("q_x", "q_y", "q_z", "q_w")])
        tr, _ = truth_at(truth, t)
        pos_t = np.column_stack([tr["pos_n"], tr["pos_e"], tr["pos_d"]])
        if np.all(np.isfinite(tq)):
            rec.poses(f"world/{label}/pose", t, pos_t,
                      np.column_stack([tr[k] for k in ("q_x", "q_y", "q_z", "q_w")]), step)
    else:
        pos_t = np.full_like(out.pos_n, np.nan)
    q = out.q_nb if np.all(np.isfinite(out.q_nb)) else np.tile([0, 0, 0, 1.0], (len(t), 1))
    rec.poses("world/est/pose", t, out.pos_n, q, step)
    half, qe = cov_ellipsoids(out.P[:, :3, :3])
    rec.ellipsoids("world/est/cov", t, out.pos_n, half, qe, step)
    for i, a in enumerate("ned"):
        e = out.pos_n[:, i] - pos_t[:, i]
        s = c[f"pos_{a}_std"]
        rec.scalars(f"errors/pos_{a}", t, np.column_stack([e, 3 * s, -3 * s]),
                    names=("error", "+3 sigma", "-3 sigma"))
    if streams.imu is not None:
        k = np.searchsorted(streams.imu["t"], t)
        k = np.clip(k, 0, len(streams.imu["t"]) - 1)
        rec.scalars("context/gyr", t, streams.imu["gyr"][k], names=("gyr_x", "gyr_y", "gyr_z"))
    for q_ in ("gyr_bias", "acc_bias"):
        for a in "xyz":
            name = f"{q_}_{a}"
            if name not in c:
                continue
            cols = [c[name], c[name] + 3 * c[f"{name}_std"], c[name] - 3 * c[f"{name}_std"]]
            names = ["estimate", "+3 sigma", "-3 sigma"]
            if f"true_{name}" in c:
                cols.append(c[f"true_{name}"])
                names.append("truth")
            rec.scalars(f"bias/{name}", t, np.column_stack(cols), names=names)
    for s in AIDING:
        if f"{s}_nis" in c:
            k = np.isfinite(c[f"{s}_nis"])
            rec.scalars(f"nis/{s}", t[k], c[f"{s}_nis"][k])
    rec.scalars("nees", t, np.nan_to_num(c["nees"], nan=0.0))


def _particles(rec, t, clouds, c, every):
    """The PF cloud as arrows along the estimated velocity, sized and coloured by weight."""
    rr = rec.rr
    ks = np.arange(0, len(clouds), max(1, every))
    pos = np.concatenate([clouds[k][0] for k in ks])
    w = np.concatenate([clouds[k][1] for k in ks])
    lengths = np.array([len(clouds[k][1]) for k in ks])
    vel = np.repeat(np.column_stack([c["vel_n"][ks], c["vel_e"][ks], c["vel_d"][ks]]),
                    lengths, axis=0)
    rel = w / np.repeat([clouds[k][1].max() for k in ks], lengths)
    vec = vel / np.maximum(np.linalg.norm(vel, axis=1, keepdims=True), 1e-9) * (
        0.5 + 4.5 * rel[:, None])
    col = np.column_stack([np.full(len(w), 255), 255 * (1 - rel), 255 * (1 - rel),
                           60 + 195 * rel]).astype(np.uint8)
    rec.rec.send_columns(
        "world/particles", indexes=[rr.TimeColumn("sim_time", duration=t[ks]),
                                    rr.TimeColumn("step", sequence=ks)],
        columns=[*rr.Arrows3D.columns(origins=pos, vectors=vec, colors=col,
                                      radii=(0.05 + 0.3 * rel).astype(np.float32)
                                      ).partition(lengths),
                 *rr.AnyValues.columns(weight=w).partition(lengths)])
    # the estimate as a wide arrow
    k = ks
    est = np.column_stack([c["pos_n"][k], c["pos_e"][k], c["pos_d"][k]])
    v = np.column_stack([c["vel_n"][k], c["vel_e"][k], c["vel_d"][k]])
    rec.rec.send_columns("world/est/arrow", indexes=[rr.TimeColumn("sim_time", duration=t[k])],
                         columns=rr.Arrows3D.columns(origins=est, vectors=v / np.maximum(
                             np.linalg.norm(v, axis=1, keepdims=True), 1e-9) * 8.0,
                             radii=np.full(len(k), 0.8, np.float32),
                             colors=np.tile(np.array([30, 90, 255], np.uint8), (len(k), 1))))


def default_rrd_path(store, traj_id, seed, filter_id):
    return (store.root / "recordings" / f"trajectory={traj_id}" / f"seed={seed}"
            / f"filter={filter_id}.rrd")


class Recorder:
    """Records a fusion run for :func:`fusion.run_fusion`.

    ``start`` opens the recording before the filter runs; filters that run in chunks (the
    EKF) hand each finished chunk to ``chunk``, which sends its steps at once, so a live
    viewer follows the run as it happens; ``finish`` sends the rest and closes the file.
    """

    def __init__(self, store, path=None, live=None, particles_every=1):
        self.store, self.path, self.live = store, path, live
        self.particles_every = particles_every
        self.rec, self.steps = None, 0

    def start(self, traj_id, seed, filter_id, traj, streams):
        p = Path(self.path) if self.path else default_rrd_path(self.store, traj_id, seed,
                                                               filter_id)
        self.p, self.traj, self.streams = p, traj, streams
        self.traj_id, self.seed = traj_id, seed
        self.rec = Recording(f"{traj_id} seed {seed} {filter_id}", path=p, live=self.live,
                             recording_id=f"{traj_id}/seed={seed}/{filter_id}")
        if self.live and not self.rec.live_ok:
            import sys

            print(f"uavfusion: no Rerun viewer listening at {self.live}; recording to {p} "
                  "only", file=sys.stderr)

    def chunk(self, cols, out):
        record_steps(self.rec, cols, out, self.traj, self.streams, self.steps)
        self.rec.rec.flush()
        self.steps += len(cols["t"])

    def finish(self, res):
        if self.steps == 0:
            record_steps(self.rec, res.columns, res.output, self.traj, self.streams, 0)
        from uavfusion.pipeline.detection import injected_faults

        faults = [] if self.traj.is_log else injected_faults(self.store, self.traj_id,
                                                             self.seed)
        record_run(self.rec, res, self.traj, self.streams, self.particles_every, faults)
        self.rec.close()
        res.rrd = str(self.p)


def make_recorder(store, *, path=None, live=None, particles_every=1):
    """A :class:`Recorder` for :func:`fusion.run_fusion` (``path`` None: in the store)."""
    return Recorder(store, path, live, particles_every)


def record_dataset(store, traj_id, seed=None, path=None):
    """Truth and one generation's dense measurements in a recording (Fig. 3 and 4)."""
    from uavfusion.datasets.store import read_columns
    from uavfusion.pipeline.fusion import load_trajectory
    from uavfusion.sensors.baro import isa_altitude

    traj = load_trajectory(store, traj_id)
    seeds = store.seeds(traj_id)
    seed = seeds[0] if seed is None and seeds else seed
    p = Path(path) if path else store.root / "recordings" / f"trajectory={traj_id}" / (
        f"seed={seed}" if seed is not None else "truth") / "dataset.rrd"
    rec = Recording(f"{traj_id} seed {seed} dataset", path=p,
                    recording_id=f"{traj_id}/seed={seed}/dataset")
    rr = rec.rr
    tr = traj.truth
    t = tr["t"]
    pos = np.column_stack([tr["pos_n"], tr["pos_e"], tr["pos_d"]])
    rec.static("world/truth/path", rr.LineStrips3D([pos[:: max(1, len(pos) // 20000)]]))
    rec.poses("world/truth/pose", t, pos, np.column_stack([tr[k] for k in ("q_x", "q_y", "q_z",
                                                                             "q_w")]))
    rec.scalars("baro/ideal", t, tr["alt"])
    for a in "xyz":
        rec.scalars(f"truth/gyr_{a}", t, tr[f"gyr_{a}"])
        rec.scalars(f"truth/acc_{a}", t, tr[f"acc_{a}"])
    if seed is not None:
        names = store.sensors(traj_id, seed)
        if "baro" in names:
            b = read_columns(store.measurement_path(traj_id, seed, "baro"))
            biased = isa_altitude(b["pressure"])  # before quantization
            rec.scalars("baro/noisy", b["t"], biased - b["bias"])
            rec.scalars("baro/noisy_biased", b["t"], biased)
            rec.scalars("baro/quantized", b["t"], b["alt"])
        if "imu" in names:
            m = read_columns(store.measurement_path(traj_id, seed, "imu"))
            for a in "xyz":
                rec.scalars(f"imu/gyr_{a}", m["t"], m[f"gyr_{a}"])
                rec.scalars(f"imu/acc_{a}", m["t"], m[f"acc_{a}"])
        if "gps" in names:
            g = read_columns(store.measurement_path(traj_id, seed, "gps"))
            rec.points("world/gps", g["t"], np.column_stack([g["pos_n"], g["pos_e"],
                                                             g["pos_d"]]), radius=0.4)
        if "mag" in names:
            m = read_columns(store.measurement_path(traj_id, seed, "mag"))
            for a in "xyz":
                rec.scalars(f"mag/{a}", m["t"], m[f"mag_{a}"])
        from uavfusion.sensors.config import MODELS

        for s in names:  # any other sensor: its measurement columns as scalars
            if s in ("baro", "imu", "gps", "mag") or s not in MODELS:
                continue
            m = read_columns(store.measurement_path(traj_id, seed, s))
            for c in MODELS[s].columns[1:]:
                if c in m:
                    rec.scalars(f"{s}/{c}", m["t"], m[c])
    rec.close()
    return p
