"""The innovation gate as a fault detector: its events, false alarms and time to detect.

Every filter gates each update: an update whose NIS is beyond ``chi2.ppf(gate_prob, dof)``
is rejected (``<sensor>_rejected`` in the estimates, with ``<sensor>_nis``), so on fault-free
data each update is a false alarm with probability ``1 - gate_prob`` (when the NIS is
chi-square distributed: the filter consistent), and ``gate_prob = 1`` disables the
detector.  From these columns and ``gps_reset`` (a filter locked out by its gate resets to a
fix) this module derives, without touching a filter:

- **events** (:func:`detector_events`): ``detection`` (a rejected update after an
  accepted one of that sensor: a fault declared), ``exclusion`` (every rejected update: the
  measurement left out), ``recovery`` (the first accepted update after rejections) and
  ``reset`` (the filter reset to a GPS fix, the recovery of a lock-out);
- **false alarms** (:func:`false_alarms`): rejected updates outside every fault's window
  (``[start, end + FAULT_SETTLE_S)``) against the stated probability, with a Clopper-Pearson
  interval;
- **time to detect** (:func:`time_to_detect`): per injected fault (the generation's
  ``faults`` metadata, :mod:`uavfusion.sensors.faults`) the first rejected update of its
  sensor (any aiding sensor for an IMU fault) while it is active (its start to its end plus
  :data:`DETECT_GRACE_S`); none is a missed detection.  An outage has no update to gate:
  it is detected by its timeout, the first filter step :data:`OUTAGE_TIMEOUT_UPDATES`
  median update intervals after the last fix before it.
"""

import numpy as np

from uavfusion.datasets.store import read_metadata
from uavfusion.filters.base import AIDING, AIDING_DOF

DOFS = AIDING_DOF
#: a rejection this long after a fault ended (s) still detects it; 0: only while it acts (the
#: end of a ramp the filter followed is a step back that the gate rejects, which is no
#: detection of the ramp: racetrack_faults measured it 200.06 s after a 200 s ramp began)
DETECT_GRACE_S = 0.0
#: rejections this long after a fault ended (s) are not counted as false alarms
FAULT_SETTLE_S = 30.0
#: an outage is declared after this many median update intervals without a fix
OUTAGE_TIMEOUT_UPDATES = 2.0


def clopper_pearson(k, n, level=0.95):
    """Exact (Clopper-Pearson) interval ``(lo, hi)`` of a binomial proportion ``k / n``;
    ``(nan, nan)`` for ``n = 0``."""
    from scipy.stats import beta

    if not n:
        return (float("nan"), float("nan"))
    a = 1 - level
    lo = 0.0 if k == 0 else float(beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a / 2, k + 1, n - k))
    return (lo, hi)


def gate_threshold(gate_prob, dof):
    from uavfusion.filters.base import chi2_gate

    return chi2_gate(gate_prob, dof)


def detector_events(cols, gate_prob):
    """The detector's events of one run, in time order.

    Parameters
    ----------
    cols : dict of ndarray (n,)
        Estimates columns: ``t`` and, per fused sensor, ``<s>_nis``, ``<s>_rejected``;
        ``gps_reset`` when the filter has it.
    gate_prob : float or None
        The filter's gate probability (``FilterConfig.gate_prob``; None: not known, the
        texts leave the gate out).

    Returns
    -------
    list of dict
        ``t`` (s), ``sensor``, ``event`` ("detection", "exclusion", "recovery", "reset"),
        ``nis``, ``threshold`` (the gate), ``text`` (one line for a log).
    """
    t = np.asarray(cols["t"], float)
    out = []
    for s in AIDING:
        if f"{s}_nis" not in cols:
            continue
        nis = np.asarray(cols[f"{s}_nis"], float)
        rej = np.asarray(cols[f"{s}_rejected"], bool)
        upd = np.flatnonzero(np.isfinite(nis) | rej)
        thr = np.nan if gate_prob is None else gate_threshold(gate_prob, DOFS[s])
        why = "" if gate_prob is None else (f" > gate {thr:.1f} (false-alarm probability "
                                            f"{1 - gate_prob:.2g} per update)")
        prev = False
        for i in upd:
            r = bool(rej[i])
            if r and not prev:
                out.append(_ev(t[i], s, "detection", nis[i], thr,
                               f"{s} fault detected: NIS {nis[i]:.1f}{why}"))
            if r:
                out.append(_ev(t[i], s, "exclusion", nis[i], thr,
                               f"{s} update excluded (NIS {nis[i]:.1f})"))
            elif prev:
                out.append(_ev(t[i], s, "recovery", nis[i], thr,
                               f"{s} recovered: update accepted (NIS {nis[i]:.1f})"))
            prev = r
    if "gps_reset" in cols:
        for i in np.flatnonzero(np.asarray(cols["gps_reset"], bool)):
            out.append(_ev(t[i], "gps", "reset", np.nan, np.nan,
                           "gps recovery by reset: position and velocity reset to the fix"))
    out.sort(key=lambda e: e["t"])
    return out


def _ev(t, sensor, event, nis, thr, text):
    return {"t": float(t), "sensor": sensor, "event": event, "nis": float(nis),
            "threshold": float(thr), "text": text}


def injected_faults(store, traj_id, seed):
    """The faults the generation of one seed holds: ``[{"sensor", "kind", "start_s",
    "end_s", ...}]`` from each measurement file's ``faults`` metadata (empty when none)."""
    out = []
    for s in store.sensors(traj_id, seed):
        meta = read_metadata(store.measurement_path(traj_id, seed, s))
        for f in meta.get("faults", []) or []:
            out.append({"sensor": s, **f})
    return out


def _windows(faults):
    return [(f["start_s"], f["end_s"] + FAULT_SETTLE_S) for f in faults]


def false_alarms(cols, faults, gate_prob):
    """Rejected updates per sensor outside every fault's window: ``{sensor: {"updates",
    "rejected", "rate", "stated", "ci95"}}`` (``stated`` = ``1 - gate_prob``).

    A fault's window runs from its start to :data:`FAULT_SETTLE_S` after its end, and a run
    of consecutive rejections that begins inside it belongs to the fault to its last
    rejection (a filter the fault dragged away rejects good fixes until it resets)."""
    t = np.asarray(cols["t"], float)
    inside = np.zeros(len(t), bool)
    for a, b in _windows(faults):
        inside |= (t >= a) & (t < b)
    out = {}
    for s in AIDING:
        if f"{s}_nis" not in cols:
            continue
        rej = np.asarray(cols[f"{s}_rejected"], bool)
        upd = np.isfinite(np.asarray(cols[f"{s}_nis"], float)) | rej
        clean = ~inside
        idx = np.flatnonzero(upd)
        owned = False
        for i in idx:  # rejection runs begun inside a fault's window are the fault's
            if rej[i]:
                owned = owned or bool(inside[i])
                if owned:
                    clean[i] = False
            else:
                owned = False
        sel = upd & clean
        n, k = int(sel.sum()), int((rej & sel).sum())
        out[s] = {"updates": n, "rejected": k, "rate": k / n if n else float("nan"),
                  "stated": 1.0 - gate_prob, "ci95": list(clopper_pearson(k, n))}
    return out


def time_to_detect(cols, faults):
    """Per injected fault: ``sensor``, ``kind``, ``start_s``, ``end_s``, ``detected``,
    ``t_detect`` and ``ttd_s`` (NaN when missed), ``by`` (the sensor whose gate fired) and
    ``updates``, the gated updates in the fault's window (what a blind gate would also
    "detect" by chance with probability ``1 - gate_prob^updates``)."""
    t = np.asarray(cols["t"], float)
    out = []
    for f in faults:
        if f["kind"] == "outage":
            out.append(_outage(t, cols, f))
            continue
        by = AIDING if f["sensor"] == "imu" else (f["sensor"],)
        best, who, updates = np.inf, "", 0
        window = (t >= f["start_s"]) & (t < f["end_s"] + DETECT_GRACE_S)
        for s in by:
            if f"{s}_rejected" not in cols:
                continue
            rej = np.asarray(cols[f"{s}_rejected"], bool)
            if f"{s}_nis" in cols:
                updates += int(np.sum(np.isfinite(np.asarray(cols[f"{s}_nis"], float))
                                      & window))
            k = np.flatnonzero(rej & window)
            if len(k) and t[k[0]] < best:
                best, who = float(t[k[0]]), s
        det = bool(np.isfinite(best))
        out.append({"sensor": f["sensor"], "kind": f["kind"], "start_s": f["start_s"],
                    "end_s": f["end_s"], "detected": det,
                    "t_detect": best if det else float("nan"),
                    "ttd_s": best - f["start_s"] if det else float("nan"), "by": who,
                    "updates": updates})
    return out


def _outage(t, cols, f):
    s = f["sensor"]
    res = {"sensor": s, "kind": "outage", "start_s": f["start_s"], "end_s": f["end_s"],
           "detected": False, "t_detect": float("nan"), "ttd_s": float("nan"), "by": ""}
    if f"{s}_nis" not in cols:
        return res
    tu = t[np.isfinite(np.asarray(cols[f"{s}_nis"], float))]
    if len(tu) < 3:
        return res
    timeout = OUTAGE_TIMEOUT_UPDATES * float(np.median(np.diff(tu)))
    before = tu[tu < f["start_s"]]
    t_last = before[-1] if len(before) else f["start_s"]
    k = np.flatnonzero((t >= t_last + timeout) & (t < f["end_s"] + DETECT_GRACE_S))
    nxt = tu[tu > t_last]
    if len(k) and (not len(nxt) or nxt[0] > t[k[0]]):
        res.update(detected=True, t_detect=float(t[k[0]]),
                   ttd_s=float(t[k[0]] - f["start_s"]), by=f"{s} timeout")
    return res
