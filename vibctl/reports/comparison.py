"""Self-contained HTML comparison report: a summary first, then captioned tables and plots.

The summary gives per controller the pivot stand's oscillation after the event as a
percentage of the baseline's (``pi`` when it is in the comparison), the damping ratio
of the pivot's closed-loop torsional mode, the torque-trim noise above 30 Hz (pivot and
worst stand, against the 50 kN m budget), the peak shaft torque, the run status and
the conditions.  Beside it, for the mill of the uncertainty box, the box study's figures per
design (share ``ok``, worst ratio and the command of the worst draw), read from the packaged
summary ``vibctl/reports/data/box_results.json`` that ``benchmarks/box_study.py --package-data``
writes: the report never runs the box itself.  Tables and plots use engineering units (MN m,
MPa, Hz) and show, in each window, only the stands and gaps that carry strip there.
"""
from __future__ import annotations

import base64
import html
import io
import json
from importlib import resources
from pathlib import Path

import numpy as np

from vibctl.io import write_text
from vibctl.analysis import signals as sg
from vibctl.analysis.closed_loop import linearize_document, torsional_damping
from vibctl.analysis.metrics import TRIM_NOISE_BUDGET_NM
from vibctl.reports.plots import plot_overlay, plot_spectrum
from vibctl.loop.scenarios import LOOPER_RAMP_S

__all__ = ["write_report", "png_base64", "box_results", "box_table_html"]
BOX_RESULTS = ("data", "box_results.json")  # packaged summary of benchmarks/box_study.py, under vibctl/reports

# (metrics key, column title, format, factor from SI)
TABLE_KEYS = (
    ("shaft_torque_osc_rms_Nm", "osc RMS (MN m)", "{:.4f}", 1e-6),
    ("shaft_torque_peak_Nm", "peak (MN m)", "{:.3f}", 1e-6),
    ("taf", "TAF", "{:.3f}", 1.0),
    ("dominant_freq_hz", "f dom (Hz)", "{:.2f}", 1.0),
    ("damping_ratio_est", "ζ est", "{:.3f}", 1.0),
    ("motor_torque_peak_Nm", "motor peak (MN m)", "{:.3f}", 1e-6),
    ("shaft_torque_est_rms_err_Nm", "est. err RMS (MN m)", "{:.4f}", 1e-6),
    ("torque_trim_hf_rms_Nm", "trim &gt;30 Hz RMS (kN m)", "{:.1f}", 1e-3),
    ("motor_torque_hf_rms_Nm", "motor &gt;30 Hz RMS (kN m)", "{:.1f}", 1e-3),
)
STRIP_SHARE = 0.95  # a stand / gap is shown in a window if it carries strip for (nearly) all of it


def png_base64(fig) -> str:
    """A matplotlib figure as base64 PNG text (for an inline HTML image); the figure is closed."""
    import matplotlib.pyplot as plt  # deferred: matplotlib (~0.5 s) only for figures

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def _fmt(v, f, scale=1.0):
    return "–" if v is None else f.format(v * scale)


TF_HALF_WINDOW_S = 0.5  # s: time-frequency maps span the event +/- this (the whole run without an event)
TF_F_MAX_HZ = 60.0  # Hz: upper edge of the maps (torsional modes 5-60 Hz, docs/targets.md)


def _tf_window(r0) -> tuple[float, float]:
    t_first, t_last = float(r0.t[0]), float(r0.t[-1])
    ev = r0.scenario.event_s
    if ev is None or not t_first < ev < t_last:
        return t_first + 0.2, t_last  # skip the start-up transient like the metrics windows
    return max(t_first, ev - TF_HALF_WINDOW_S), min(t_last, ev + TF_HALF_WINDOW_S)


def plot_time_frequency(results: dict, stand: str, signal: str = "shaft_torque"):
    """Smoothed pseudo Wigner-Ville maps of ``stand``'s oscillation, one row per run, common colour scale.

    The oscillation is the signal minus its 5 Hz trend (as in the metrics); the maps span the
    scenario's event +/- 0.5 s, so a controller's suppression after the event is visible at a glance.
    """
    import matplotlib.pyplot as plt  # deferred: matplotlib (~0.5 s) only for figures

    r0 = next(iter(results.values()))
    a, b = _tf_window(r0)
    maps = []
    for name, r in results.items():
        fs = 1.0 / r.dt
        x = r[f"{stand}.{signal}"]
        sel = (r.t >= a) & (r.t < b)
        if sel.sum() < 64:  # e.g. a run that ended early
            continue
        osc = x - sg.trend(x, fs)
        ts, f, W = sg.pseudo_wigner_ville(osc[sel], fs, n_freq=256, time_window_s=0.05, decimate=5)
        keep = f <= TF_F_MAX_HZ
        maps.append((name, ts + r.t[sel][0], f[keep], np.maximum(W[:, keep], 0.0)))
    if not maps:
        return None
    fig, axes = plt.subplots(len(maps), 1, figsize=(9, 1.9 * len(maps) + 0.6), sharex=True, squeeze=False)
    vmax = max((float(W.max()) for *_, W in maps), default=1.0) or 1.0
    for ax, (name, ts, f, W) in zip(axes[:, 0], maps):
        mesh = ax.pcolormesh(ts, f, W.T, shading="auto", vmin=0.0, vmax=vmax)
        for te, _ in r0.scenario.event_labels(r0.model):
            ax.axvline(te, color="w", ls="--", lw=0.8)
        ax.set_ylabel("f (Hz)")
        ax.set_title(f"{name}", fontsize=9)
    axes[-1, 0].set_xlabel("t (s)")
    fig.colorbar(mesh, ax=axes[:, 0].tolist(), label="(N m)²/Hz", shrink=0.9)
    return fig


def closed_loop_poles(result) -> tuple[list, str]:
    """Closed-loop modes ``[{"freq_hz", "zeta", "stand"}]`` of a run's controller at the run's trim.

    Linearized at the schedule of the run's first sample; a controller without a linear closed
    loop (e.g. NMPC) returns ``([], reason)``.
    """
    try:
        doc = linearize_document(result.model, result.scenario, result.controller, result.dt)
    except Exception as err:  # noqa: BLE001 - the report must not fail on one design
        return [], f"{type(err).__name__}: {err}"
    return [m for m in doc["modes"] if 0.5 <= m["freq_hz"] <= 100.0], ""


def pivot_torsional_mode(result, at: float | None = None):
    """The pivot stand's torsional mode (5-60 Hz, largest twist participation; for an
    ``nmpc-*+ekf`` design the pole carrying most of the shaft torque's response, possibly a real
    pole: an overdamped mode with ``zeta`` 1 and ``eigenvalue.imag == 0``) of the run's controller
    at the operating point of scenario time ``at`` (default: the run's initial trim).

    Returns
    -------
    vibctl.plant.linearize.Mode or None
        ``None`` without a linear closed loop or without a mode in the band.
    """
    try:
        return torsional_damping(getattr(result, "design_model", None) or result.model, result.controller,
                                 result.scenario, at=at, dt=result.dt, conditions=getattr(result, "conditions", "ideal"))
    except Exception:  # noqa: BLE001 - e.g. NMPC: no linear closed loop
        return None


def pivot_torsional_zeta(result, at: float | None = None) -> float | None:
    """Damping ratio of :func:`pivot_torsional_mode`; ``None`` without a linear closed loop."""
    m = pivot_torsional_mode(result, at)
    return None if m is None else float(m.zeta)


def _zeta_html(row) -> str:
    """The summary's ζ cell: the damping ratio, or the real pole (overdamped) with its frequency |s| / 2π."""
    if row.get("zeta_real_pole"):
        return f"overdamped (real pole, {row['zeta_freq_hz']:.1f} Hz)"
    return _fmt(row.get("zeta"), "{:.3f}")


def _others_html(row) -> str:
    """The summary's other-stands cell: the worst stand and its oscillation over the baseline's."""
    if row.get("others_worst_stand") is None:
        return "–"
    return f"{html.escape(row['others_worst_stand'])} ×{row['others_worst_ratio']:.2f}"


def plot_pole_map(results: dict, poles: dict | None = None):
    """Closed-loop poles (s-plane, 0.5-100 Hz) of every run's controller with constant-zeta rays.

    The rays are told apart in the legend (no text on the plot, so nothing overlaps).
    """
    import matplotlib.pyplot as plt  # deferred: matplotlib (~0.5 s) only for figures

    fig, ax = plt.subplots(figsize=(9, 4.6))
    notes = []
    markers = "os^dvD<>ph"  # filled shapes drawn hollow, so overlapping poles stay visible
    for k, (name, r) in enumerate(results.items()):
        pl, why = poles[name] if poles and name in poles else closed_loop_poles(r)
        if not pl:
            notes.append(f"{name}: no linear closed loop ({why})" if why else f"{name}: no modes")
            continue
        w = 2 * np.pi * np.array([m["freq_hz"] for m in pl])
        z = np.clip(np.array([m["zeta"] for m in pl]), -1.0, 1.0)
        ax.scatter(-z * w, w * np.sqrt(1.0 - z**2) / (2 * np.pi), marker=markers[k % len(markers)],
                   facecolors="none", edgecolors=f"C{k % 10}", label=name, s=36)
    styles = {0.05: ":", 0.1: "-.", 0.3: "--", 0.5: "-"}
    for zeta, ls in styles.items():
        y = np.linspace(0.0, 100.0, 2)
        ax.plot(-zeta / np.sqrt(1 - zeta**2) * 2 * np.pi * y, y, color="0.55", lw=0.8, ls=ls, label=f"ζ = {zeta}")
    ax.axvline(0.0, color="k", lw=0.6)
    ax.set_xlabel("Re s (1/s)")
    ax.set_ylabel("Im s / 2π (Hz)")
    ax.set_ylim(0.0, 100.0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=9, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    return fig, notes


def carrying_strip(result, window) -> tuple[list[str], list[str]]:
    """Stands and gaps carrying strip for at least :data:`STRIP_SHARE` of ``window`` (t0, t1) s."""
    m = result.model
    t = result.t[(result.t >= window[0]) & (result.t < window[1])]
    if t.size == 0:
        t = result.t
    P = result.scenario.schedule(m, t)
    # a stand carries strip while any of it is in the roll gap (a strip end crosses it over the transit)
    stands = [s for s in m.stands if np.mean(P[m.schedule_index(f"{s}.load")] > 0.01) >= STRIP_SHARE]
    gaps = [g for g in m.gaps if np.mean(P[m.schedule_index(f"{g}.present")] > 0.5) >= STRIP_SHARE]
    return stands, gaps


class _Figures:
    def __init__(self):
        self.n = 0

    def __call__(self, fig, caption: str) -> str:
        self.n += 1
        return (f'<figure><img src="data:image/png;base64,{png_base64(fig)}" alt="{html.escape(caption)}"/>'
                f"<figcaption>Figure {self.n}. {html.escape(caption)}</figcaption></figure>")


_CSS = """body{font-family:sans-serif;max-width:1250px;margin:1em auto;color:#222}
table{border-collapse:collapse;margin:0.4em 0 1em 0}td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}
th{background:#eee}td:first-child,th:first-child{text-align:left}
figure{margin:0.5em 0 1.5em 0}figcaption{font-size:0.9em;color:#444;max-width:1000px}
.summary{font-size:1.05em}.summary td{padding:4px 10px}"""


def summary_rows(results: dict, metrics: dict) -> tuple[list[dict], str, str, str, float | None]:
    """The summary: per controller ``{"controller", "pct_of_baseline", "others_worst_ratio",
    "others_worst_stand", "zeta", "zeta_real_pole", "zeta_freq_hz", "peak_Nm", "trim_hf_Nm",
    "trim_hf_worst_Nm", "trim_hf_worst_stand", "status", "conditions"}``, with the baseline name,
    the window, the stand (the pivot) and the scenario time of the operating point of ``zeta``
    (None: the initial trim) they refer to.

    ``others_worst_ratio`` is, over the stands other than the pivot, the largest ratio of the
    stand's oscillation (``shaft_torque_osc_rms_Nm`` in the window) to the baseline's on the same
    stand in the same window, ``others_worst_stand`` that stand (both ``None`` with no such stand
    or no baseline figure). ``zeta_real_pole`` tells the pivot's torsional mode is a real pole
    (overdamped: ``zeta`` 1), ``zeta_freq_hz`` is its frequency ``|s| / 2 pi``. ``trim_hf_*`` are
    the torque-trim noise above 30 Hz of the pivot and of the stand where it is largest, in the
    same window."""
    r0 = next(iter(results.values()))
    stand = r0.model.mill.pivot
    first = next(iter(metrics.values()))["windows"]
    window = "after" if "absent" not in first.get("after", {"absent": ""}) else "all"
    base = "pi" if "pi" in metrics else next(iter(metrics))

    def osc(name, s=stand):
        return metrics[name]["windows"].get(window, {}).get(s, {}).get("shaft_torque_osc_rms_Nm")

    b = osc(base)
    others = [s for s in r0.model.stands if s != stand]
    # zeta in the configuration the window is about: after the event, once its ramps are over
    at = None
    if window == "after":
        at = min(r0.scenario.event_s + LOOPER_RAMP_S + 0.05, float(r0.t[-1]))
    rows = []
    for name, m in metrics.items():
        o = osc(name)
        w = m["windows"].get(window, {})
        hf = {s: w[s]["torque_trim_hf_rms_Nm"] for s in r0.model.stands
              if w.get(s, {}).get("torque_trim_hf_rms_Nm") is not None}
        driven = {s: v for s, v in hf.items() if v > 0.0}  # a stand without trim command has exactly 0
        worst = max(driven, key=driven.get) if driven else None
        ratios = {s: osc(name, s) / osc(base, s) for s in others
                  if osc(name, s) is not None and osc(base, s)}  # a baseline of exactly 0 gives no ratio
        other = max(ratios, key=ratios.get) if ratios else None
        mode = pivot_torsional_mode(results[name], at) if name in results else None
        rows.append({"controller": name, "pct_of_baseline": None if (o is None or not b) else 100.0 * o / b,
                     "others_worst_ratio": None if other is None else ratios[other], "others_worst_stand": other,
                     "zeta": None if mode is None else float(mode.zeta),
                     "zeta_real_pole": None if mode is None else bool(mode.eigenvalue.imag == 0.0),
                     "zeta_freq_hz": None if mode is None else float(mode.freq_hz),
                     "peak_Nm": w.get(stand, {}).get("shaft_torque_peak_Nm"),
                     "trim_hf_Nm": hf.get(stand), "trim_hf_worst_Nm": hf.get(worst), "trim_hf_worst_stand": worst,
                     "status": m.get("status", ""), "conditions": m.get("conditions", "ideal")})
    return rows, base, window, stand, at


def box_results() -> dict | None:
    """The packaged box-study summary (``vibctl/reports/data/box_results.json``), ``None`` when absent.

    Written by ``benchmarks/box_study.py --package-data``: ``preset``, ``scenario``,
    ``conditions``, ``pass_ratio``, ``draws``, ``seed``, ``commit``, ``date``, ``command`` and per
    design ``draws``, ``ok_share``, ``ratio_worst``, ``ratio_median``, ``failed_draws`` and
    ``worst`` (``status``, ``ratio``, ``command`` of the worst draw); a design re-run on its own
    (``--merge-package-data``) also its row's ``commit``, ``date`` and ``command``.
    """
    f = resources.files("vibctl.reports").joinpath(*BOX_RESULTS)
    if not f.is_file():
        return None
    return json.loads(f.read_text(encoding="utf-8"))


def box_table_html(controllers, preset: str, box: dict | None = None) -> str:
    """The report's uncertainty-box section: per controller of ``controllers`` in the study,
    draws, share ``ok``, worst and median ratio to ``pi`` and the worst draw with its command.

    ``box`` defaults to :func:`box_results`; empty text when there is none or ``preset`` is not
    the box's mill (the box is drawn around that mill's parameters).
    """
    box = box_results() if box is None else box
    if not box or box.get("preset") != preset:
        return ""
    e = html.escape
    names = [c for c in controllers if c in box["designs"]]
    missing = [c for c in controllers if c not in box["designs"] and c != "pi"]
    out = ["<h2 id='box'>Uncertainty box</h2>",
           f"<p>Monte Carlo over the uncertainty box of {e(box['preset'])} (every entry drawn at once; "
           f"docs/robustness.md), scenario {e(box['scenario'])}, {e(box['conditions'])} conditions: "
           f"<b>{box['draws']} draws</b>, seed {box['seed']}, run on {e(box['date'])} at commit "
           f"{e(box['commit'])} (<code>{e(box['command'])}</code>; this report does not run it). Ratio: "
           f"the pivot's oscillation after the event over <code>pi</code>'s on the same drawn plant; a draw "
           f"fails when the run does not end ok or the ratio exceeds {box['pass_ratio']:g}.</p>"]
    if names:
        out.append("<table><tr><th>controller</th><th>draws</th><th>ok</th><th>worst ratio to pi</th>"
                   "<th>median ratio</th><th>draws failed</th><th>worst draw</th><th>its command</th></tr>")
        for c in names:
            v = box["designs"][c]
            w = v.get("worst")
            wtxt = "–" if w is None else f"{e(w['status'])}, ratio {_fmt(w['ratio'], '{:.3f}')}"
            cmd = "–" if w is None else f"<code>{e(w['command'])}</code>"
            if v.get("commit") and v["commit"] != box["commit"]:  # a design re-run on its own
                wtxt += f" (study at commit {e(v['commit'])}, {e(v.get('date', ''))})"
            out.append(f"<tr><td>{e(c)}</td><td>{v['draws']}</td><td>{100 * v['ok_share']:.1f} %</td>"
                       f"<td>{_fmt(v['ratio_worst'], '{:.3f}')}</td><td>{_fmt(v['ratio_median'], '{:.3f}')}</td>"
                       f"<td>{v['failed_draws']}</td><td>{wtxt}</td><td>{cmd}</td></tr>")
        out.append("</table>")
    if missing:
        out.append(f"<p>Not in the box study: {e(', '.join(missing))}.</p>")
    return "\n".join(out)


def _conditions_html(r) -> str:
    """One paragraph stating the conditions of the runs (information, delays, mismatch, faults)."""
    cond = getattr(r, "conditions", "ideal")
    if cond == "field":
        text = ("Conditions: <b>field</b> (readings only, with the sensor model's noise and "
                f"{r.sensors.delay_steps if r.sensors else 1} sample(s) of measurement delay, 1 sample of computation "
                "delay, strip events detected from measurements, discrete basic automation).")
    else:
        text = "Conditions: <b>ideal</b> (true state and schedule, no delays: a reference, not a field result)."
    if getattr(r, "plant_overrides", None):
        text += " Plant differs from the design model: " + html.escape(
            ", ".join(f"{k}={v}" for k, v in r.plant_overrides.items())) + "."
    if getattr(r, "faults", ()):
        text += " Faults: " + html.escape(", ".join(r.faults)) + "."
    return f"<p>{text}</p>"


def write_report(out_dir, results: dict, metrics: dict) -> Path:
    """Write ``out_dir/report.html`` comparing ``results`` (name -> SimResult).

    Parameters
    ----------
    out_dir : folder of the report.
    results : controller name -> :class:`~vibctl.loop.simulate.SimResult` (same preset and scenario).
    metrics : controller name -> its ``metrics.json`` document.

    Returns
    -------
    Path of the report.
    """
    out_dir = Path(out_dir)
    r0 = next(iter(results.values()))
    model, sc = r0.model, r0.scenario
    t_end = float(r0.t[-1]) + r0.dt
    wins = sc.windows(t_end)
    fig = _Figures()
    events = sc.describe(model)
    rows, base, window, stand, at = summary_rows(results, metrics)
    wa, wb = wins.get(window, (r0.t[0], t_end))
    parts = [f"<h1>vibctl comparison: {html.escape(r0.preset)} / {html.escape(sc.name)}</h1>",
             "<h2 id='summary'>Summary</h2>",
             f"<p>{html.escape(events)}. Stand {html.escape(stand)} (the pivot), window <b>{window}</b> "
             f"[{wa:.2f}, {wb:.2f}) s; oscillation = RMS of the shaft torque about its 5 Hz trend, "
             f"as % of <b>{html.escape(base)}</b>. ζ: damping ratio of {html.escape(stand)}'s closed-loop torsional "
             + ("mode at the initial trim" if at is None else f"mode in the configuration at {at:.2f} s (after the event)")
             + " (linear analysis; – where the design has no linear closed loop or no mode in the band). Trim noise: RMS of the "
             "torque-trim command above 30 Hz in the same window (the first 0.5 s of the run not counted; "
             f"{html.escape(stand)} and the stand where it is largest), against the drives' budget of "
             f"<b>{TRIM_NOISE_BUDGET_NM / 1e3:g} kN m</b>"
             + (" (a limit in steady rolling, where the designs are held to it; with a strip event in the window a "
                "reference: a design above it here is marked, not failed)" if sc.name != "steady" else "")
             + ". Other stands: over the stands other than "
             f"{html.escape(stand)}, the largest ratio of a stand's oscillation to {html.escape(base)}'s on the "
             "same stand in the same window, and that stand (above ×1: worse there than "
             f"{html.escape(base)}; every stand counts, also one without strip in the window and so not in "
             "its table). ζ of a real pole: the mode is overdamped (frequency |s|/2π).</p>",
             "<table class='summary'><tr><th>controller</th><th>oscillation (% of "
             f"{html.escape(base)})</th><th>other stands' oscillation, worst (× their {html.escape(base)} level)</th>"
             f"<th>trim noise {html.escape(stand)} (kN m)</th>"
             "<th>trim noise, worst stand (kN m)</th><th>ζ</th><th>peak shaft torque (MN m)</th><th>status</th>"
             "<th>conditions</th></tr>"]
    for row in rows:
        worst = row["trim_hf_worst_Nm"]
        over = worst is not None and worst > TRIM_NOISE_BUDGET_NM
        worst_txt = "– (no trim command)" if worst is None else (f"{worst / 1e3:.1f} ({html.escape(row['trim_hf_worst_stand'])})"
                                               + ((", over budget" if sc.name == "steady" else ", above the steady budget") if over else ""))
        parts.append(f"<tr><td>{html.escape(row['controller'])}</td><td>{_fmt(row['pct_of_baseline'], '{:.0f} %')}"
                     f"</td><td>{_others_html(row)}</td>"
                     f"<td>{_fmt(row['trim_hf_Nm'], '{:.1f}', 1e-3)}</td><td>{worst_txt}</td>"
                     f"<td>{_zeta_html(row)}</td><td>{_fmt(row['peak_Nm'], '{:.3f}', 1e-6)}</td>"
                     f"<td>{html.escape(str(row['status']))}</td><td>{html.escape(str(row['conditions']))}</td></tr>")
    parts.append("</table>")
    parts.append(_conditions_html(r0))
    box = box_table_html(list(results), r0.preset)
    if box:
        parts.append(box)
    parts.append("<p>Windows: " + ", ".join(f"{k} [{a:.2f}, {b:.2f}) s" for k, (a, b) in wins.items()) + ".</p>")
    for wname, wm in next(iter(metrics.values()))["windows"].items():
        if "absent" in wm:  # the run ends before the window
            parts.append(f"<h2>Window {html.escape(wname)}</h2><p>Absent: {html.escape(wm['absent'])}.</p>")
            continue
        a, b = wins.get(wname, (r0.t[0], t_end))
        stands, gaps = carrying_strip(r0, (a, b))
        empty = [s for s in model.stands if s not in stands] + [g for g in model.gaps if g not in gaps]
        parts.append(f"<h2>Window {html.escape(wname)} [{a:.2f}, {b:.2f}) s</h2>")
        if empty:
            parts.append(f"<p>Without strip in this window (not shown): {html.escape(', '.join(empty))}.</p>")
        parts.append("<table><tr><th>controller</th><th>status</th><th>stand</th>"
                     + "".join(f"<th>{lab}</th>" for _, lab, _, _ in TABLE_KEYS) + "</tr>")
        for cname, m in metrics.items():
            w = m["windows"].get(wname, {})
            for s in stands:
                row = w.get(s, {})
                parts.append(f"<tr><td>{html.escape(cname)}</td><td>{m['status']}</td><td>{s}</td>"
                             + "".join(f"<td>{_fmt(row.get(k), f, sc_)}</td>" for k, _, f, sc_ in TABLE_KEYS) + "</tr>")
        parts.append("</table>")
        if gaps:
            parts.append("<table><tr><th>controller</th><th>gap</th>"
                         "<th>tension mean (MPa)</th><th>tension dev RMS (% of mean)</th></tr>")
            for cname, m in metrics.items():
                for g in gaps:
                    row = m["windows"].get(wname, {}).get(g, {})
                    mean = row.get("tension_mean_Pa")
                    dev = row.get("tension_dev_rms_Pa")
                    pct = None if not mean or dev is None else 100 * dev / mean
                    parts.append(f"<tr><td>{html.escape(cname)}</td><td>{g}</td><td>{_fmt(mean, '{:.2f}', 1e-6)}"
                                 f"</td><td>{_fmt(pct, '{:.1f}')}</td></tr>")
            parts.append("</table>")
    shown, shown_gaps = carrying_strip(r0, (r0.t[0], t_end))
    shown = [s for s in model.stands if s in shown or s in carrying_strip(r0, wins.get("before", (0, 0)))[0]
             or s in carrying_strip(r0, wins.get("after", (0, 0)))[0]]
    parts.append("<h2>Time histories and spectra</h2>")
    ev_txt = f" Dashed lines: {events}." if sc.events else ""
    partly = {w: carrying_strip(r0, wins[w])[0] for w in wins}
    for s in shown:
        without = [w for w in wins if s not in partly[w]]
        part_txt = f" {s} is without strip in window(s) {', '.join(without)}." if without else ""
        for sig, what in (("shaft_torque", "shaft torque"), ("motor_torque", "motor torque"),
                          ("omega_L", "roll speed")):
            parts.append(fig(plot_overlay(results, s, sig), f"{s} {what}, every controller.{ev_txt}{part_txt}"))
        parts.append(fig(plot_spectrum(results, stand=s),
                         f"{s} shaft-torque oscillation spectrum (Welch PSD of the torque minus its 5 Hz trend, "
                         "whole run)."))
    for g in model.gaps:
        if g in shown_gaps or any(g in carrying_strip(r0, wins[w])[1] for w in ("before", "after") if w in wins):
            parts.append(fig(plot_overlay(results, g, "tension"), f"{g} strip tension, every controller.{ev_txt}"))
    a, b = _tf_window(r0)
    pivot = model.mill.pivot
    parts.append(f"<h2>Time-frequency maps of {html.escape(pivot)}</h2>")
    tf = plot_time_frequency(results, pivot)
    if tf is not None:
        parts.append(fig(tf, f"{pivot} shaft-torque oscillation (torque minus its 5 Hz trend), smoothed pseudo "
                             f"Wigner-Ville distribution over [{a:.2f}, {b:.2f}) s, one row per controller, common "
                             f"colour scale.{' White dashed lines: ' + events + '.' if sc.events else ''}"))
    parts.append("<h2>Closed-loop pole maps</h2>")
    pm, notes = plot_pole_map(results)
    parts.append(fig(pm, "Closed-loop poles (0.5-100 Hz) of each design at the run's initial trim; rays of "
                         "constant damping ratio ζ. Hollow markers, so coinciding poles stay visible."))
    if notes:
        parts.append("<ul>" + "".join(f"<li>{html.escape(n)}</li>" for n in notes) + "</ul>")
    doc = ("<!doctype html><html><head><meta charset='utf-8'><title>vibctl report: "
           f"{html.escape(r0.preset)} / {html.escape(sc.name)}</title><style>{_CSS}</style></head><body>"
           + "\n".join(parts) + "</body></html>")
    path = out_dir / "report.html"
    write_text(path, doc)
    return path
