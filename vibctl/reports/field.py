"""Self-contained HTML report of the field analysis of a record (``vibctl analyze``): a summary
first (detected events, measured and model torsional modes), then the window tables, the time
histories, the spectra and the Wigner-Ville and spectrogram maps of the torque channels.
"""
from __future__ import annotations

import html
from pathlib import Path

import numpy as np

from vibctl.analysis import signals as sg
from vibctl.analysis.metrics import TREND_CUTOFF_HZ
from vibctl.io import write_text
from vibctl.reports.comparison import png_base64

__all__ = ["write_field_report", "plot_histories", "plot_spectra", "plot_maps", "pyplot", "REPORT_CSS"]

MAP_HALF_WINDOW_S = 0.5  # s: the maps span the first event +/- this (the whole record without an event)
MAP_F_MAX_HZ = 60.0  # Hz: upper edge of the maps (the torsional band)
REPORT_CSS = """body{font-family:sans-serif;max-width:1250px;margin:1em auto;color:#222}
table{border-collapse:collapse;margin:0.4em 0 1em 0}td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}
th{background:#eee}td:first-child,th:first-child{text-align:left}
figure{margin:0.5em 0 1.5em 0}figcaption{font-size:0.9em;color:#444;max-width:1000px}"""


def pyplot():
    """matplotlib.pyplot on the Agg back-end, loaded on first use."""
    import matplotlib  # deferred: matplotlib (~0.5 s) only for figures

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt  # deferred: matplotlib (~0.5 s) only for figures

    return plt


def _fmt(v, f="{:.3g}", scale=1.0):
    return "–" if v is None else f.format(v * scale)


def _channels(analysis) -> list[str]:
    return list(analysis.document["channels"].get("all", {}))


def _x(analysis, ch):
    x = np.asarray(analysis.record[ch], float)
    ok = np.isfinite(x)
    if not ok.all() and ok.any():
        i = np.arange(x.size)
        x = np.interp(i, i[ok], x[ok])
    return x


def plot_histories(analysis):
    """The torque channels per stand (MN m) against time, the detected events as dashed lines."""
    plt = pyplot()
    rec = analysis.record
    stands = list(analysis.document["modes"])
    fig, axes = plt.subplots(len(stands), 1, figsize=(9, 2.1 * len(stands) + 0.5), sharex=True, squeeze=False)
    for ax, s in zip(axes[:, 0], stands):
        for ch in _channels(analysis):
            if ch.startswith(s + "."):
                ax.plot(rec.t, 1e-6 * _x(analysis, ch), lw=0.7, label=ch.partition(".")[2])
        for e in analysis.events:
            ax.axvline(e["t"], color="k", ls="--", lw=0.7)
        ax.set_ylabel(f"{s} (MN m)")
        ax.legend(fontsize=8, loc="upper right")
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("t (s)")
    fig.tight_layout()
    return fig


def plot_spectra(analysis):
    """Welch PSD of each torque channel's oscillation (window ``all``), model modes as dotted lines."""
    plt = pyplot()
    rec = analysis.record
    fs = 1.0 / rec.dt
    a, b = analysis.windows["all"]
    sel = (rec.t >= a - 1e-9) & (rec.t < b - 1e-9)
    fig, ax = plt.subplots(figsize=(9, 3.8))
    for ch in _channels(analysis):
        x = _x(analysis, ch)[sel]
        f, p = sg.welch_psd(x - sg.trend(x, fs, TREND_CUTOFF_HZ), fs)
        keep = (f > 0) & (f <= 100.0)
        ax.semilogy(f[keep], p[keep], lw=0.8, label=ch)
    for s, m in analysis.modes.items():
        ax.axvline(m["freq_hz"], color="0.4", ls=":", lw=0.9)
        ax.text(m["freq_hz"], ax.get_ylim()[1], f" {s}", fontsize=7, va="top", color="0.3")
    ax.set_xlabel("f (Hz)")
    ax.set_ylabel("PSD ((N m)²/Hz)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    return fig


def _map_span(analysis):
    t = analysis.record.t
    a, b = analysis.windows["all"]
    if analysis.events:
        te = analysis.document["events"][0]["t"]
        return max(a, te - MAP_HALF_WINDOW_S), min(b, te + MAP_HALF_WINDOW_S)
    return a, min(b, float(t[-1]))


def plot_maps(analysis, kind: str = "wigner-ville"):
    """One row per torque channel: the smoothed pseudo Wigner-Ville (``kind="wigner-ville"``) or
    spectrogram (``kind="spectrogram"``) map of its oscillation about the 5 Hz trend, 0-60 Hz."""
    plt = pyplot()
    rec = analysis.record
    fs = 1.0 / rec.dt
    a, b = _map_span(analysis)
    sel = (rec.t >= a) & (rec.t < b)
    maps = []
    for ch in _channels(analysis):
        x = _x(analysis, ch)
        osc = (x - sg.trend(x, fs, TREND_CUTOFF_HZ))[sel]
        if osc.size < 64:
            continue
        if kind == "wigner-ville":
            ts, f, W = sg.pseudo_wigner_ville(osc, fs, n_freq=256, time_window_s=min(0.05, 0.4 * osc.size / fs),
                                              decimate=max(1, osc.size // 400))
        else:
            ts, f, W = sg.spectrogram(osc, fs, window_s=min(0.2, osc.size / fs), overlap=0.9)
        keep = f <= MAP_F_MAX_HZ
        maps.append((ch, ts + rec.t[sel][0], f[keep], np.maximum(W[:, keep], 0.0)))
    if not maps:
        return None
    fig, axes = plt.subplots(len(maps), 1, figsize=(9, 1.6 * len(maps) + 0.6), sharex=True, squeeze=False)
    for ax, (ch, ts, f, W) in zip(axes[:, 0], maps):
        mesh = ax.pcolormesh(ts, f, W.T, shading="auto", vmin=0.0, vmax=float(W.max()) or 1.0)
        for e in analysis.events:
            ax.axvline(e["t"], color="w", ls="--", lw=0.8)
        ax.set_ylabel("f (Hz)")
        ax.set_title(ch, fontsize=9)
        fig.colorbar(mesh, ax=ax, label="(N m)²/Hz", shrink=0.9)
    axes[-1, 0].set_xlabel("t (s)")
    return fig


def write_field_report(out_dir, analysis) -> Path:
    """Write ``out_dir/report.html`` of a :class:`~vibctl.analysis.field.FieldAnalysis`; returns its path."""
    out_dir = Path(out_dir)
    d = analysis.document
    n_fig = [0]

    def figure(fig, caption):
        if fig is None:
            return f"<p>{html.escape(caption)}: the record is too short for it.</p>"
        n_fig[0] += 1
        return (f'<figure><img src="data:image/png;base64,{png_base64(fig)}" alt="{html.escape(caption)}"/>'
                f"<figcaption>Figure {n_fig[0]}. {html.escape(caption)}</figcaption></figure>")

    name = html.escape(d["record"] or "record")
    parts = [f"<h1>vibctl field analysis: {name}</h1>", "<h2 id='summary'>Summary</h2>",
             f"<p>{d['samples']} samples at dt = {d['dt']:.6g} s, {d['span_s'][0]:.4g} .. {d['span_s'][1]:.4g} s"
             + (f"; preset {html.escape(str(d['preset']))}" if d.get("preset") else "")
             + (f"; simulated: {html.escape(str(d['scenario']))} / {html.escape(str(d['controller']))} "
                f"({html.escape(str(d['conditions']))})" if d.get("scenario") else "") + ".</p>"]
    if d["detections"]:
        parts.append("<table><tr><th>event</th><th>stand</th><th>t (s)</th><th>ramp (s)</th>"
                     "<th>level before (MN m)</th><th>level after (MN m)</th><th>change</th></tr>")
        for e in d["detections"]:
            parts.append(f"<tr><td>{html.escape(e['event'])}</td><td>{html.escape(e['stand'])}</td>"
                         f"<td>{e['t']:.4f}</td><td>{e['t_ramp'][0]:.3f} .. {e['t_ramp'][1]:.3f}</td>"
                         f"<td>{e['level_before_Nm'] / 1e6:.3f}</td><td>{e['level_after_Nm'] / 1e6:.3f}</td>"
                         f"<td>{_fmt(e['size'], '{:+.1%}')}</td></tr>")
        parts.append("</table>")
    else:
        parts.append("<p>No event detected: the record is analysed as one steady window.</p>")
    parts.append("<table><tr><th>stand</th><th>f measured (Hz)</th><th>f model (Hz)</th><th>difference</th>"
                 "<th>ζ measured</th><th>ζ model</th></tr>")
    for s, m in d["modes"].items():
        parts.append(f"<tr><td>{html.escape(s)}</td><td>{_fmt(m.get('measured_freq_hz'), '{:.2f}')}</td>"
                     f"<td>{_fmt(m.get('model_freq_hz'), '{:.2f}')}</td><td>{_fmt(m.get('freq_diff_pct'), '{:+.1f} %')}"
                     f"</td><td>{_fmt(m.get('measured_zeta'), '{:.3f}')}"
                     + (f" ({html.escape(m['zeta_window'])})" if m.get("zeta_window") else "")
                     + f"</td><td>{_fmt(m.get('model_zeta'), '{:.3f}')}</td></tr>")
    parts.append("</table><p>f measured: the dominant frequency of the window <b>all</b> (Welch peak, 5-100 Hz); "
                 "ζ measured: the first window after an event holding a free decay; model: the torsional mode "
                 "of the preset's linearization at its set point (with <code>--preset</code>).</p>")
    for wname, (a, b) in analysis.windows.items():
        wm = d["windows"][wname]
        parts.append(f"<h2>Window {html.escape(wname)} [{a:.3f}, {b:.3f}) s</h2>")
        if "absent" in wm:
            parts.append(f"<p>Absent: {html.escape(wm['absent'])}.</p>")
            continue
        parts.append("<table><tr><th>channel</th><th>mean (MN m)</th><th>osc RMS (MN m)</th><th>peak (MN m)</th>"
                     "<th>TAF</th><th>f dom (Hz)</th><th>ζ</th><th>method</th><th>log dec</th><th>Hilbert</th>"
                     "<th>half power</th><th>matrix pencil</th><th>why</th></tr>")
        for ch, m in d["channels"][wname].items():
            e = m["estimators"]
            parts.append(
                f"<tr><td>{html.escape(ch)}</td><td>{m['mean'] / 1e6:.3f}</td><td>{m['osc_rms'] / 1e6:.4f}</td>"
                f"<td>{m['peak'] / 1e6:.3f}</td><td>{_fmt(m['taf'], '{:.3f}')}</td>"
                f"<td>{_fmt(m['dominant_freq_hz'], '{:.2f}')}</td><td>{_fmt(m['damping_ratio_est'], '{:.3f}')}</td>"
                f"<td>{html.escape(str(m['damping_method'] or '–'))}</td>"
                + "".join(f"<td>{_fmt(e.get(k), '{:.3f}')}</td>" for k in ("log_decrement", "hilbert", "half_power",
                                                                          "matrix_pencil"))
                + f"<td style='text-align:left'>{html.escape(m['damping_basis'])}</td></tr>")
        parts.append("</table>")
    parts.append("<h2>Time histories</h2>")
    parts.append(figure(plot_histories(analysis), "Torque channels per stand; dashed: the detected events."))
    parts.append("<h2>Spectra</h2>")
    parts.append(figure(plot_spectra(analysis), "Welch PSD of the oscillation about the 5 Hz trend, window all; "
                                                "dotted: the model's torsional modes."))
    parts.append("<h2>Time-frequency maps</h2>")
    parts.append(figure(plot_maps(analysis, "wigner-ville"), "Smoothed pseudo Wigner-Ville distribution of each "
                                                             "torque channel's oscillation around the first event."))
    parts.append(figure(plot_maps(analysis, "spectrogram"), "Spectrogram (0.2 s Hann windows) of the same."))
    doc = ("<!doctype html><html><head><meta charset='utf-8'><title>vibctl field analysis: "
           f"{name}</title><style>{REPORT_CSS}</style></head><body>" + "\n".join(parts) + "</body></html>")
    path = out_dir / "report.html"
    write_text(path, doc)
    return path
