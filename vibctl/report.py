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


def write_report(out_dir, results: dict, metrics: dict) -> Path:
    """Write ``out_dir/report.html`` comparing ``results`` (name -> SimResult)."""
    from .plotting import plot_overlay, plot_spectrum

    out_dir = Path(out_dir)
    r0 = next(iter(results.values()))
    stands = r0.model.stands
    parts = [f"<h1>vibctl comparison: {html.escape(r0.preset)} / {html.escape(r0.scenario.name)}</h1>",
             f"<p>{html.escape(r0.scenario.description)}. Windows: "
             + ", ".join(f"{k} [{a:.2f}, {b:.2f}) s" for k, (a, b) in r0.scenario.windows(float(r0.t[-1]) + r0.dt).items())
             + "</p>"]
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
    doc = "<!doctype html><html><head><meta charset='utf-8'><title>vibctl report</title></head><body>" + \
        "\n".join(parts) + "</body></html>"
    path = out_dir / "report.html"
    write_text(path, doc)
    return path
