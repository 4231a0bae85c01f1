"""Self-contained HTML comparison report (metrics table and embedded plots)."""
from __future__ import annotations

import base64
import html
import io
from pathlib import Path

from .io import write_text

__all__ = ["write_report"]

TABLE_KEYS = (
    ("shaft_torque_osc_rms_Nm", "osc RMS (N m)", "{:.3g}"),
    ("shaft_torque_peak_Nm", "peak (N m)", "{:.4g}"),
    ("taf", "TAF", "{:.3f}"),
    ("dominant_freq_hz", "f dom (Hz)", "{:.2f}"),
    ("damping_ratio_est", "zeta est", "{:.3f}"),
    ("motor_torque_peak_Nm", "motor peak (N m)", "{:.4g}"),
    ("shaft_torque_est_rms_err_Nm", "est. err RMS (N m)", "{:.3g}"),
)


def _png(fig) -> str:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def _fmt(v, f):
    return "–" if v is None else f.format(v)


TF_HALF_WINDOW_S = 0.5  # s: time-frequency maps span the event +/- this (the whole run without an event)
TF_F_MAX_HZ = 60.0  # Hz: upper edge of the maps (torsional modes 5-60 Hz, DESIGN section 5)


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
    import matplotlib.pyplot as plt
    import numpy as np

    from . import signals as sg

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
        if r0.scenario.event_s is not None:
            ax.axvline(r0.scenario.event_s, color="w", ls="--", lw=0.8)
        ax.set_ylabel("f (Hz)")
        ax.set_title(f"{name}: {stand}.{signal} oscillation, pseudo Wigner-Ville", fontsize=8)
    axes[-1, 0].set_xlabel("t (s)")
    fig.colorbar(mesh, ax=axes[:, 0].tolist(), label="(N m)^2/Hz", shrink=0.9)
    return fig


def closed_loop_poles(result) -> tuple[list, str]:
    """Closed-loop modes ``[{"freq_hz", "zeta", "stand"}]`` of a run's controller at the run's trim.

    Linearized at the schedule of the run's first sample; a controller without a linear closed
    loop (e.g. NMPC) returns ``([], reason)``.
    """
    from .analysis import linearize_document

    try:
        doc = linearize_document(result.model, result.scenario.name, result.controller.split("+")[0], result.dt)
    except Exception as err:  # noqa: BLE001 - the report must not fail on one design
        return [], f"{type(err).__name__}: {err}"
    return [m for m in doc["modes"] if 0.5 <= m["freq_hz"] <= 100.0], ""


def plot_pole_map(results: dict):
    """Closed-loop poles (s-plane, 0.5-100 Hz) of every run's controller with constant-zeta rays."""
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(7, 4.2))
    notes = []
    markers = "os^dvD<>ph"  # filled shapes drawn hollow, so overlapping poles stay visible
    for k, (name, r) in enumerate(results.items()):
        poles, why = closed_loop_poles(r)
        if not poles:
            notes.append(f"{name}: no linear closed loop ({why})" if why else f"{name}: no modes")
            continue
        w = 2 * np.pi * np.array([m["freq_hz"] for m in poles])
        z = np.clip(np.array([m["zeta"] for m in poles]), -1.0, 1.0)
        color = f"C{k % 10}"
        ax.scatter(-z * w, w * np.sqrt(1.0 - z**2) / (2 * np.pi), marker=markers[k % len(markers)],
                   facecolors="none", edgecolors=color, label=name, s=30)
    for zeta in (0.05, 0.1, 0.3, 0.5):
        y = np.linspace(0.0, 100.0, 2)
        ax.plot(-zeta / np.sqrt(1 - zeta**2) * 2 * np.pi * y, y, color="0.7", lw=0.6)
        ax.text(-zeta / np.sqrt(1 - zeta**2) * 2 * np.pi * 60, 60, f"ζ={zeta}", fontsize=7, color="0.4")
    ax.axvline(0.0, color="k", lw=0.6)
    ax.set_xlabel("Re s (1/s)")
    ax.set_ylabel("Im s / 2π (Hz)")
    ax.set_ylim(0.0, 100.0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("closed-loop poles at the initial trim", fontsize=9)
    fig.tight_layout()
    return fig, notes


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
    """Write ``out_dir/report.html`` comparing ``results`` (name -> SimResult)."""
    from .plotting import plot_overlay, plot_spectrum

    out_dir = Path(out_dir)
    r0 = next(iter(results.values()))
    stands = r0.model.stands
    parts = [f"<h1>vibctl comparison: {html.escape(r0.preset)} / {html.escape(r0.scenario.name)}</h1>",
             f"<p>{html.escape(r0.scenario.description)}. Windows: "
             + ", ".join(f"{k} [{a:.2f}, {b:.2f}) s" for k, (a, b) in r0.scenario.windows(float(r0.t[-1]) + r0.dt).items())
             + "</p>", _conditions_html(r0)]
    for wname in next(iter(metrics.values()))["windows"]:
        parts.append(f"<h2>window {html.escape(wname)}</h2><table border=1 cellpadding=3 cellspacing=0>")
        parts.append("<tr><th>controller</th><th>status</th><th>stand</th>"
                     + "".join(f"<th>{lab}</th>" for _, lab, _ in TABLE_KEYS) + "</tr>")
        for cname, m in metrics.items():
            w = m["windows"].get(wname, {})
            for s in stands:
                row = w.get(s, {})
                parts.append(f"<tr><td>{html.escape(cname)}</td><td>{m['status']}</td><td>{s}</td>"
                             + "".join(f"<td>{_fmt(row.get(k), f)}</td>" for k, _, f in TABLE_KEYS) + "</tr>")
        parts.append("</table>")
        gaps = r0.model.gaps
        if gaps:
            parts.append("<table border=1 cellpadding=3 cellspacing=0><tr><th>controller</th><th>gap</th>"
                         "<th>tension mean (MPa)</th><th>tension dev RMS (% of mean)</th></tr>")
            for cname, m in metrics.items():
                for g in gaps:
                    row = m["windows"].get(wname, {}).get(g, {})
                    mean = row.get("tension_mean_Pa")
                    dev = row.get("tension_dev_rms_Pa")
                    pct = None if not mean else 100 * dev / mean
                    parts.append(f"<tr><td>{html.escape(cname)}</td><td>{g}</td><td>{_fmt(None if mean is None else mean / 1e6, '{:.2f}')}"
                                 f"</td><td>{_fmt(pct, '{:.1f}')}</td></tr>")
            parts.append("</table>")
    parts.append("<h2>overlays</h2>")
    for s in stands:
        for sig in ("shaft_torque", "motor_torque", "omega_L"):
            parts.append(f'<img src="data:image/png;base64,{_png(plot_overlay(results, s, sig))}"/>')
        parts.append(f'<img src="data:image/png;base64,{_png(plot_spectrum(results, stand=s))}"/>')
    for g in r0.model.gaps:
        parts.append(f'<img src="data:image/png;base64,{_png(plot_overlay(results, g, "tension"))}"/>')
    a, b = _tf_window(r0)
    pivot = r0.model.mill.pivot
    parts.append(f"<h2>time-frequency maps of {html.escape(pivot)}, [{a:.2f}, {b:.2f}) s</h2>")
    tf = plot_time_frequency(results, pivot)
    if tf is not None:
        parts.append(f'<img src="data:image/png;base64,{_png(tf)}"/>')
    parts.append("<h2>closed-loop pole maps</h2>")
    fig, notes = plot_pole_map(results)
    parts.append(f'<img src="data:image/png;base64,{_png(fig)}"/>')
    if notes:
        parts.append("<ul>" + "".join(f"<li>{html.escape(n)}</li>" for n in notes) + "</ul>")
    doc = "<!doctype html><html><head><meta charset='utf-8'><title>vibctl report</title></head><body>" + \
        "\n".join(parts) + "</body></html>"
    path = out_dir / "report.html"
    write_text(path, doc)
    return path
