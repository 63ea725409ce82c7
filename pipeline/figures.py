"""Figures of an experiment (matplotlib, PNG) and its ``index.html`` report.

The paper's kinds: the 3D trajectory (Fig. 2), the baro generation steps (Fig. 4), position
error against raw GPS error with the gyro rate as context (Fig. 6), bias estimates against
the truth with 3-sigma bands (Fig. 7, and Fig. 8 for a second filter of the same kind), the
ensemble RMSE against time, the NEES against its bounds, and a Stanford diagram.
"""

import html

import numpy as np
import polars as pl

from uavfusion.datasets.store import read_columns
from uavfusion.filters.base import AIDING


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path):
    from uavfusion.datasets.store import is_remote, write_atomic

    fig.tight_layout()
    if is_remote(path):  # an object store: a local file, uploaded
        write_atomic(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    else:
        fig.savefig(path, dpi=110)
    _plt().close(fig)
    return path.name


def make_figures(exp, store, traj_id, filter_ids, lf, ens, exp_dir):
    plt = _plt()
    from scipy import stats

    d = exp_dir / "figures"
    d.mkdir(parents=True, exist_ok=True)
    out = {}
    truth_path = store.scoring_path(traj_id)
    truth = read_columns(truth_path)
    seed = exp.seeds[0]

    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    ax.plot(truth["pos_e"], truth["pos_n"], -truth["pos_d"], lw=1.2, label="truth")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_zlabel("up (m)")
    ax.set_title(f"{traj_id}")
    out["trajectory_3d"] = "figures/" + _save(fig, d / "trajectory_3d.png")

    bp = store.measurement_path(traj_id, seed, "baro")
    if bp.is_file() and store.is_log(traj_id):
        # an imported log: the measurement beside the simulator's truth or the reference
        b = read_columns(bp, ["t", "alt"])
        fig, ax = plt.subplots(figsize=(8, 4))
        ax.plot(truth["t"], truth["alt"], "k-", lw=2, label="simulator truth" if
                truth_path == store.truth_path(traj_id) else "onboard estimate")
        ax.plot(b["t"], b["alt"], ".", ms=2, label="baro measurement")
        ax.set_xlabel("t (s)")
        ax.set_ylabel("altitude (m)")
        ax.legend(fontsize=8)
        out["baro_generation"] = "figures/" + _save(fig, d / "baro_generation.png")
    elif bp.is_file():
        from uavfusion.sensors.baro import isa_altitude

        b = read_columns(bp)
        biased = isa_altitude(b["pressure"])
        k = slice(0, min(len(b["t"]), int(np.searchsorted(b["t"], 120.0)) + 1))
        fig, ax = plt.subplots(figsize=(8, 4))
        ax.plot(truth["t"][k], truth["alt"][k], "k-", lw=2, label="ideal altitude")
        ax.plot(b["t"][k], biased[k] - b["bias"][k], ".", ms=2, label="with noise")
        ax.plot(b["t"][k], biased[k], ".", ms=2, label="with noise and bias")
        ax.plot(b["t"][k], b["alt"][k], "s", ms=2, label="quantized (measurement)")
        ax.set_xlabel("t (s)")
        ax.set_ylabel("altitude (m)")
        ax.set_title(f"baro generation, seed {seed} (paper Fig. 4)")
        ax.legend(fontsize=8)
        out["baro_generation"] = "figures/" + _save(fig, d / "baro_generation.png")

    names = lf.collect_schema().names()
    want = ["filter_name", "t", "e_h", "gyr_bias_z", "gyr_bias_z_std", "true_gyr_bias_z",
            "gyr_bias_x", "gyr_bias_x_std", "true_gyr_bias_x"]
    first = lf.filter(pl.col("seed") == seed).select([c for c in want if c in names]).collect()
    gp = store.measurement_path(traj_id, seed, "gps")
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True,
                                  gridspec_kw={"height_ratios": [3, 1]})
    if gp.is_file():
        g = read_columns(gp, ["t", "pos_n", "pos_e"])
        step = max(1, int(round(0.2 / np.median(np.diff(g["t"])))))
        j = np.searchsorted(truth["t"], g["t"][::step])
        j = np.clip(j, 0, len(truth["t"]) - 1)
        ax.plot(g["t"][::step], np.hypot(g["pos_n"][::step] - truth["pos_n"][j],
                                         g["pos_e"][::step] - truth["pos_e"][j]), ".", ms=2,
                color="0.6", label="raw GPS (5 Hz)")
    for name, _ in filter_ids:
        r = first.filter(pl.col("filter_name") == name).sort("t")
        ax.plot(r["t"], r["e_h"], lw=1, label=name)
    ax.set_ylabel("horizontal error (m)")
    ax.legend(fontsize=8)
    ax.set_title(f"position error vs raw GPS error, seed {seed} (paper Fig. 6)")
    ax2.plot(truth["t"], np.degrees(truth["gyr_z"]) if "gyr_z" in truth else truth["t"] * 0,
             "k-", lw=0.8)
    ax2.set_ylabel("gyro z (deg/s)")
    ax2.set_xlabel("t (s)")
    out["error_vs_gps"] = "figures/" + _save(fig, d / "error_vs_gps.png")

    if "gyr_bias_z" in first.columns:
        fig_no = 7
        for name, _ in filter_ids:
            r = first.filter(pl.col("filter_name") == name).sort("t")
            if r.height == 0 or r["gyr_bias_z"].is_null().all() or r["gyr_bias_z"].is_nan().all():
                continue
            fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
            for ax, a in zip(axes, "xz", strict=True):
                est = np.degrees(r[f"gyr_bias_{a}"].to_numpy()) * 3600
                sd = np.degrees(r[f"gyr_bias_{a}_std"].to_numpy()) * 3600
                ax.fill_between(r["t"].to_numpy(), est - 3 * sd, est + 3 * sd, alpha=0.3,
                                label="estimate +- 3 sigma")
                ax.plot(r["t"], est, lw=1, label="estimate")
                if f"true_gyr_bias_{a}" in r.columns:  # simulated flights know the truth
                    ax.plot(r["t"], np.degrees(r[f"true_gyr_bias_{a}"].to_numpy()) * 3600,
                            "k--", lw=1, label="true bias")
                ax.set_ylabel(f"gyro bias {a} (deg/h)")
                lo, hi = np.percentile(est, [2, 98])
                pad = max(hi - lo, 1.0)
                ax.set_ylim(lo - pad, hi + pad)
            axes[0].legend(fontsize=8)
            axes[0].set_title(f"{name}: gyro bias estimate, seed {seed} (paper Fig. {fig_no})")
            axes[1].set_xlabel("t (s)")
            out[f"gyro_bias_{name}"] = "figures/" + _save(fig, d / f"gyro_bias_{name}.png")
            fig_no = 8

    fig, ax = plt.subplots(figsize=(9, 4))
    for name, _ in filter_ids:
        r = ens.filter(pl.col("filter_name") == name).sort("t")
        ax.plot(r["t"], r["rmse_h"], lw=1, label=name)
        ax.fill_between(r["t"].to_numpy(), r["e_h_p05"].to_numpy(), r["e_h_p95"].to_numpy(),
                        alpha=0.15)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("horizontal RMSE (m)")
    ax.set_title(f"ensemble RMSE over {len(exp.seeds)} seeds (bands: 5-95 %)")
    ax.legend(fontsize=8)
    out["ensemble_rmse"] = "figures/" + _save(fig, d / "ensemble_rmse.png")

    fig, ax = plt.subplots(figsize=(9, 4))
    for name, fid in filter_ids:
        r = ens.filter(pl.col("filter_name") == name).sort("t")
        if r.height == 0:
            continue
        from uavfusion.datasets.store import read_metadata

        dof = read_metadata(store.estimates_path(traj_id, seed, fid)).get("nees_dof", 9)
        n = int(r["runs"].max())
        lo, hi = stats.chi2.ppf([0.025, 0.975], n * dof) / n
        line, = ax.semilogy(r["t"], r["anees"], lw=1, label=f"{name} (dof {dof})")
        ax.axhspan(lo, hi, color=line.get_color(), alpha=0.1)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("average NEES")
    ax.set_title("NEES against its 95 % chi-square bounds (shaded)")
    ax.legend(fontsize=8)
    out["nees"] = "figures/" + _save(fig, d / "nees.png")

    ev = exp.evaluation
    out["stanford"] = "figures/" + stanford_figure(lf, ev, d / "stanford.png")
    return out


#: where each region's count is printed, as fractions of (alert limit, top of the axes)
_REGION_TEXT = {"nominal": (0.2, 0.88), "MI": (0.75, 0.25), "HMI": (1.5, 0.5),
                "unavailable": (0.5, 1.6), "unavailable, MI": (1.6, 1.3)}


def stanford_figure(lf, ev, path):
    """Stanford diagrams, one panel per filter (a second row against the fault-aware HPL
    when the runs have it): the 2-D histogram of (horizontal error, HPL) on a log colour
    scale, the regions (nominal, MI, HMI, unavailable, unavailable and MI) bounded by the
    diagonal and the alert limit, each labelled with its count of scored epochs.  Returns
    the file name."""
    from matplotlib.colors import LogNorm

    from uavfusion.pipeline.scoring import protection_levels, stanford_regions

    plt = _plt()
    names = lf.collect_schema().names()
    cols = ["filter_name", "e_h", "hpl"] + (["hpl_fd"] if "hpl_fd" in names else [])
    s = protection_levels(lf, ev).select(cols).collect()  # the counts' HPL
    filters = sorted(s["filter_name"].unique().to_list())
    rows = [("hpl", "HPL (fault-free)")] + (
        [("hpl_fd", "HPL + undetected GPS bias")] if "hpl_fd" in cols else [])
    al = ev.alert_limit_h_m
    fig, axes = plt.subplots(len(rows), len(filters), squeeze=False,
                             figsize=(4.6 * len(filters), 4.2 * len(rows)))
    for j, name in enumerate(filters):
        r = s.filter(pl.col("filter_name") == name)
        e = r["e_h"].to_numpy()
        for i, (col, label) in enumerate(rows):
            ax = axes[i][j]
            p = r[col].to_numpy()
            fin = np.isfinite(p) & np.isfinite(e)
            top = 2.0 * al
            if fin.any():
                *_, im = ax.hist2d(np.clip(e[fin], 0, top), np.clip(p[fin], 0, top),
                                   bins=100, range=[[0, top], [0, top]], cmin=1,
                                   cmap="viridis", norm=LogNorm())
                fig.colorbar(im, ax=ax, label="epochs")
            ax.plot([0, top], [0, top], "k-", lw=1)
            ax.axvline(al, color="r", lw=1)
            ax.axhline(al, color="r", lw=1)
            counts = stanford_regions(e, np.where(np.isnan(p), np.nan, p), al)
            for region, n in counts.items():
                x, y = _REGION_TEXT[region]
                ax.text(x * al, y * al, f"{region}\n{n}", ha="center", va="center",
                        fontsize=8, color="darkred" if "MI" in region else "black",
                        bbox={"facecolor": "white", "alpha": 0.7, "lw": 0})
            ax.set_xlim(0, top)
            ax.set_ylim(0, top)
            ax.set_xlabel("horizontal position error (m)")
            ax.set_ylabel(f"{label} (m)")
            ax.set_title(f"{name} (AL {al:g} m)" + ("" if np.all(np.isfinite(p)) else
                                                    ": no gate, level infinite"),
                         fontsize=9)
    fig.suptitle("Stanford diagrams (scored epochs; log colour scale; values beyond the axes "
                 "drawn at the edge)", fontsize=9)
    return _save(fig, path)



def _fmt(v, spec):
    """``v`` formatted, "-" for a value the summary does not have (None or NaN)."""
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    return format(v, spec)


def _ci(v):
    return "-" if not v else f"[{v[0]:.2f}, {v[1]:.2f}]"


def _rate_cell(f, m):
    ci = f.get(f"{m}_rate_ci95")
    return (f"<td>{f[m]} ({_fmt(f.get(f'{m}_rate'), '.3g')}"
            + (f" [{_fmt(ci[0], '.3g')}, {_fmt(ci[1], '.3g')}]" if ci else "") + ")</td>")


def _faults_section(summary):
    """The report's detection and integrity-against-faults tables (empty without them)."""
    det = summary.get("detection") or []
    rows = []
    for d in det:
        fa = "; ".join(f"{s} {v['rejected']}/{v['updates']} = {_fmt(v['rate'], '.3g')} "
                       f"[{_fmt(v['ci99'][0], '.3g')}, {_fmt(v['ci99'][1], '.3g')}] (99 %)"
                       + ("" if v.get("as_stated", True) else " <b>not as stated</b>")
                       for s, v in d["false_alarms"].items())
        fl = "<br>".join(
            f"{html.escape(k)}: {v['detected']}/{v['injected']} detected (by chance "
            f"{v['detected_by_chance']:.2f})"
            + (f", time to detect mean {v['ttd_mean_s']:.2f} s (median "
               f"{v['ttd_median_s']:.2f}, max {v['ttd_max_s']:.2f})" if v["detected"] else "")
            for k, v in d["faults"].items())
        rows.append(f"<tr><td>{html.escape(d['filter'])}</td><td>{d['gate_prob']:g}</td>"
                    f"<td>{d['false_alarm_stated']:.3g}</td><td>{fa}</td><td>{fl or '-'}"
                    "</td></tr>")
    integ = "".join(
        f"<tr><td>{html.escape(f['filter'])}</td>" + _rate_cell(f, "over_hpl")
        + _rate_cell(f, "mi_h") + _rate_cell(f, "hmi_h")
        + (f"<td>{_fmt(f.get('availability_h_fd'), '.3f')}</td>" + _rate_cell(f, "over_hpl_fd")
           + _rate_cell(f, "mi_h_fd") + _rate_cell(f, "hmi_h_fd")
           if "over_hpl_fd" in f else "<td>-</td>" * 4) + "</tr>"
        for f in summary["filters"] if "over_hpl" in f)
    if not rows and not integ:
        return ""
    ir = summary.get("evaluation", {}).get("integrity_risk")
    return f"""<h2>Faults, detection, integrity</h2><p>The innovation gate as a fault detector:
each update is a false alarm with the stated probability 1 - gate_prob (false alarms counted
outside the injected faults' windows, 95 % Clopper-Pearson intervals); the time to detect is
from a fault's start to the first rejected update while it acts.</p><table><tr><th>filter</th>
<th>gate_prob</th><th>stated false alarm</th><th>false alarms</th><th>injected faults</th></tr>
{''.join(rows)}</table><p>Horizontal integrity per scored epoch (count, rate [95 %
Clopper-Pearson]; the integrity risk is {ir}): against the fault-free HPL and against the
fault-aware one, which adds the GPS bias the gate misses with probability 1e-3 (infinite
without a gate). An error above the level at a rate above the integrity risk is where the
level does not protect.</p><table><tr><th>filter</th><th>error &gt; HPL</th><th>MI</th>
<th>HMI</th><th>availability (fault-aware)</th><th>error &gt; HPL (fault-aware)</th>
<th>MI (fault-aware)</th><th>HMI (fault-aware)</th></tr>{integ}</table>"""


def write_report(exp_dir, summary, runs):
    """``index.html``: the tables and the figures together (RMSE: the mean over runs of
    each run's RMSE, and pooled, the square root of the mean of the runs' MSE)."""
    from uavfusion.pipeline.scoring import grid_phrase

    rows = "".join(
        "<tr>" + "".join(f"<td>{html.escape(str(v if not isinstance(v, float) else round(v, 3)))}"
                         "</td>" for v in r) + "</tr>" for r in runs.iter_rows())
    head = "".join(f"<th>{html.escape(c)}</th>" for c in runs.columns)
    resets = any(f.get("resets") is not None for f in summary["filters"])
    filt = "".join(
        f"<tr><td>{html.escape(f['filter'])}</td><td>{f['runs']}</td>"
        f"<td>{_fmt(f['rmse_pos_h'], '.3f')}</td><td>{_fmt(f['rmse_pos_h_pooled'], '.3f')}</td>"
        f"<td>{_fmt(f['rmse_pos_3d'], '.3f')}</td>"
        f"<td>{_fmt(f['rmse_vel_3d'], '.3f')}</td><td>{_fmt(f['availability_h'], '.3f')}</td>"
        f"<td>{f['mi_h'] + f['mi_v']} ({_fmt(f['mi_h_rate'], '.2%')} h)</td>"
        f"<td>{f['hmi_h'] + f['hmi_v']} ({_fmt(f['hmi_h_rate'], '.2%')} h)</td>"
        + (f"<td>{_fmt(f.get('resets'), 'd')}</td>" if resets else "") + "</tr>"
        for f in summary["filters"])
    cons = "".join(
        f"<tr><td>{html.escape(c['filter'])}</td><td>NEES (dof {c['nees_dof']})</td>"
        f"<td>{_fmt(c['anees'], '.2f')}</td><td>{_ci(c.get('nees_mean_ci95'))}</td>"
        f"<td>{_fmt(c.get('nees_epoch_fraction'), '.2f')}</td>"
        f"<td>[{c['nees_low']:.2f}, {c['nees_high']:.2f}]</td>"
        f"<td>{html.escape(str(c.get('nees_verdict', c['nees_consistent'])))}</td></tr>"
        + "".join(
            f"<tr><td></td><td>NIS {s}</td><td>{_fmt(c[f'anis_{s}'], '.2f')}</td>"
            f"<td>{_ci(c.get(f'nis_{s}_mean_ci95'))}</td>"
            f"<td>{_fmt(c.get(f'nis_{s}_epoch_fraction'), '.2f')}</td>"
            f"<td>{_ci(c[f'nis_{s}_bounds'])}</td>"
            f"<td>{html.escape(str(c.get(f'nis_{s}_verdict', '')))}</td></tr>"
            for s in AIDING if f"anis_{s}" in c)
        for c in summary["consistency"])
    tt = "".join(
        f"<tr><td>{html.escape(t['a'])} - {html.escape(t['b'])}</td><td>{t['metric']}</td>"
        f"<td>{t['mean_diff']:+.3f}</td><td>[{_fmt(t['ci95_low'], '+.3f')}, "
        f"{_fmt(t['ci95_high'], '+.3f')}]</td><td>{_fmt(t['p_value'], '.3g')}</td>"
        f"<td>{_fmt(t.get('p_holm'), '.3g')}</td><td>{t['test']}</td></tr>"
        for t in summary["ttests"])
    figs = "".join(f'<figure><img src="{html.escape(p)}" alt="{html.escape(k)}">'
                   f"<figcaption>{html.escape(k)}</figcaption></figure>"
                   for k, p in summary.get("figures", {}).items())
    o = summary.get("onboard")
    onboard = "" if not o else (
        f"<tr><td>onboard (the autopilot's estimate)</td><td></td>"
        f"<td>{_fmt(o['rmse_pos_h'], '.3f')}</td><td></td><td>{_fmt(o['rmse_pos_3d'], '.3f')}"
        f"</td><td>{_fmt(o['rmse_vel_3d'], '.3f')}</td><td></td><td></td><td></td></tr>")
    faults = _faults_section(summary)
    g = summary.get("evaluation", {}).get("score_grid")
    grid = "" if not g else (
        f", {html.escape(grid_phrase(g))}"
        + (f"<br>{html.escape(g['note'])}" if g.get("note") else "") + "".join(
            f"<br>{html.escape(name)}: {html.escape(x['note'])}"
            for name, x in g["filters"].items() if x.get("note")))
    page = f"""<!doctype html><html><head><meta charset="utf-8">
<title>{html.escape(summary['experiment'])}</title>
<style>body{{font-family:sans-serif;margin:2em}}table{{border-collapse:collapse;font-size:12px}}
td,th{{border:1px solid #ccc;padding:2px 6px}}img{{max-width:900px}}</style></head><body>
<h1>{html.escape(summary['experiment'])}</h1>
<p>trajectory {html.escape(summary['trajectory'])}, {len(summary['seeds'])} seeds, errors
{html.escape(summary['versus'])}{grid}</p>
<h2>Filters</h2><p>RMSE: the mean over runs of each run's RMSE; pooled: the square root of
the mean over runs of each run's MSE. MI and HMI: counts, and the horizontal rate per scored
epoch.</p><table><tr><th>filter</th><th>runs</th><th>RMSE h (m)</th><th>pooled h (m)</th>
<th>RMSE 3D (m)</th><th>RMSE vel (m/s)</th><th>availability h</th><th>MI</th><th>HMI</th>
{'<th>GPS resets</th>' if resets else ''}</tr>{filt}{onboard}</table>
<h2>Consistency</h2><p>Mean over runs of the per-run mean, its 95 % t-interval, the fraction
of epochs whose run-average is inside its 95 % chi-square band (0.95 expected), the band
of the mean over all runs and epochs, and the verdict.</p><table><tr><th>filter</th>
<th>statistic</th><th>mean</th><th>t-interval</th><th>epochs in band</th><th>95 % bounds</th>
<th>verdict</th></tr>{cons}</table>
<h2>t-tests</h2><table><tr><th>pair</th><th>metric</th><th>mean diff</th><th>95 % CI</th>
<th>p</th><th>p (Holm)</th><th>test</th></tr>{tt}</table>
{faults}
<h2>Figures</h2>{figs}
<h2>Per run</h2><table><tr>{head}</tr>{rows}</table></body></html>"""
    path = exp_dir / "index.html"
    path.write_text(page)
    return path
