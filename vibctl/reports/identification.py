"""Self-contained HTML report of an identification (``vibctl identify``): the parameter table
(preset, fitted, standard error, 95 % interval, determined or why not), the correlations, the fit
per channel, the measured channels against the fitted and the preset model's simulations, the
spectra of the residuals, and the measured frequency response from an injected torque trim beside the
preset and the identified model's.
"""
from __future__ import annotations

import html
from pathlib import Path

import numpy as np

from vibctl.io import write_text
from vibctl.reports.comparison import png_base64
from vibctl.reports.field import REPORT_CSS, pyplot

__all__ = ["write_identification_report", "plot_channels", "plot_residual_spectra", "plot_frf"]


def _scale(ch: str) -> tuple[float, str]:
    sig = ch.partition(".")[2]
    return {"omega_M": (1.0, "rad/s"), "motor_torque": (1e-6, "MN m"), "shaft_torque": (1e-6, "MN m"),
            "tension": (1e-6, "MPa"), "looper_angle": (57.29577951308232, "deg")}.get(sig, (1.0, ""))


def _channel_panels(ident, source: str, row_height_in: float):
    """One panel per fitted channel of record ``source``: ``(fig, axes, t, panels)``, ``panels`` a list
    of ``(axes, channel, measured, (fitted, preset, delay_samples))``."""
    sims = ident.simulated[source]["channels"]
    rec = ident.simulated[source]["record"]
    fig, axes = pyplot().subplots(len(sims), 1, figsize=(9, row_height_in * len(sims) + 0.6), sharex=True,
                                  squeeze=False)
    panels = [(ax, ch, np.asarray(rec[ch], float), sims[ch]) for ax, ch in zip(axes[:, 0], sims)]
    return fig, axes, np.asarray(rec.t), panels


def plot_channels(ident, source: str):
    """Measured channels of one record against the fitted and the preset model's simulations."""
    fig, axes, t, panels = _channel_panels(ident, source, 1.7)
    for ax, ch, y, (fitted, preset, d) in panels:
        k, unit = _scale(ch)
        ax.plot(t, y * k, color="0.6", lw=0.6, label="measured")
        ax.plot(t[d:], preset[d:] * k, color="tab:orange", lw=0.8, label="preset model")
        ax.plot(t[d:], fitted[d:] * k, color="tab:blue", lw=0.8, label="identified model")
        ax.set_ylabel(f"{ch}\n{unit}", fontsize=8)
    axes[0, 0].legend(fontsize=7, loc="upper right", ncol=3)
    axes[-1, 0].set_xlabel("t (s)")
    fig.tight_layout()
    return fig


def plot_residual_spectra(ident, source: str):
    """Amplitude spectra of the residuals (measured minus simulated), fitted and preset model, per channel."""
    fig, axes, _, panels = _channel_panels(ident, source, 1.6)
    dt = ident.simulated[source]["record"].dt  # s
    for ax, ch, y, (fitted, preset, d) in panels:
        k, unit = _scale(ch)
        for sim, color, label in ((preset, "tab:orange", "preset model"), (fitted, "tab:blue", "identified model")):
            r = (y - sim)[d:]
            r = np.where(np.isfinite(r), r, 0.0)
            r = r - r.mean()
            n = r.size
            w = np.hanning(n)
            A = 2.0 * np.abs(np.fft.rfft(r * w)) / np.sum(w)
            f = np.fft.rfftfreq(n, dt)
            ax.semilogy(f, A * k + 1e-30, color=color, lw=0.7, label=label)
        ax.set_xlim(0, min(100.0, 0.5 / dt))
        ax.set_ylabel(f"{ch}\n{unit}", fontsize=8)
    axes[0, 0].legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("f (Hz)")
    fig.tight_layout()
    return fig


def plot_frf(ident, source: str):
    """The measured frequency response (magnitude, coherence shaded) beside the preset model's and the
    identified model's, per output; None without one."""
    d = ident.frf.get(source, {})
    if "measured" not in d:
        return None
    plt = pyplot()
    meas = d["measured"]
    outs = list(meas.outputs)
    fig, axes = plt.subplots(len(outs), 1, figsize=(9, 2.4 * len(outs) + 0.6), sharex=True, squeeze=False)
    for ax, o in zip(axes[:, 0], outs):
        ax.semilogy(meas.f_Hz, meas.magnitude(o), color="0.4", lw=1.0, label="measured (H1)")
        ax.semilogy(d["preset"].f_Hz, d["preset"].magnitude(o), color="tab:orange", lw=0.9, label="preset model")
        ax.semilogy(d["identified"].f_Hz, d["identified"].magnitude(o), color="tab:blue", lw=0.9,
                    label="identified model")
        ax2 = ax.twinx()
        ax2.fill_between(meas.f_Hz, meas.coherence[o], color="0.85", step="mid", zorder=0)
        ax2.set_ylim(0, 1)
        ax2.set_ylabel("coherence", fontsize=7)
        ax.set_zorder(ax2.get_zorder() + 1)
        ax.patch.set_visible(False)
        ax.set_ylabel(f"|{o} / {meas.input}|\n{meas.units[o]}", fontsize=7)
    axes[0, 0].legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("f (Hz)")
    fig.tight_layout()
    return fig


def write_identification_report(out_dir, ident) -> Path:
    """``out_dir/report.html`` of the :class:`~vibctl.identification.fit.Identification` ``ident``."""
    plt = pyplot()
    doc = ident.document()
    e = html.escape
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>identification {e(doc['preset'])}</title>"
             f"<style>{REPORT_CSS}</style></head><body>",
             f"<h1>Identification of {e(doc['preset'])}</h1>",
             f"<p>{e(ident.summary().splitlines()[0])}; records: {e(', '.join(doc['records']))}</p>",
             "<h2>Parameters</h2><table><tr><th>parameter</th><th>preset</th><th>fitted</th><th>std. error</th>"
             "<th>rel.</th><th>95 % interval</th><th>in the identified preset</th></tr>"]
    for n, v in doc["parameters"].items():
        state = "fitted value" if v["determined"] else f"preset value: not determined ({e(v['reason'] or '')})"
        parts.append(f"<tr><td>{e(n)}</td><td>{v['preset']:.6g}</td><td>{v['estimate']:.6g}</td>"
                     f"<td>{v['std_error']:.3g}</td><td>{100 * v['relative_std_error']:.3g} %</td>"
                     f"<td>{v['ci95'][0]:.6g} .. {v['ci95'][1]:.6g}</td><td>{state}</td></tr>")
    parts.append("</table><h2>Correlations</h2><table><tr><th></th>"
                 + "".join(f"<th>{e(n)}</th>" for n in doc["fit"]) + "</tr>")
    for i, n in enumerate(doc["fit"]):
        parts.append(f"<tr><td>{e(n)}</td>" + "".join(f"<td>{c:+.3f}</td>" for c in doc["correlation"]["matrix"][i])
                     + "</tr>")
    parts.append("</table><h2>Fit per channel</h2>")
    for src, chans in doc["channels"].items():
        parts.append(f"<h3>{e(src)}</h3><table><tr><th>channel</th><th>normalised RMS error</th>"
                     "<th>residual RMS</th><th>noise level</th><th>delay (samples)</th></tr>")
        for c, v in chans.items():
            nr = "–" if v["nrmse"] is None else f"{v['nrmse']:.3g}"
            parts.append(f"<tr><td>{e(c)}</td><td>{nr}</td><td>{v['residual_rms']:.3g}</td><td>{v['noise']:.3g}</td>"
                         f"<td>{v['delay_steps']}</td></tr>")
        parts.append("</table>")
        figs = [(plot_channels(ident, src), "Measured channels (grey) against the preset model (orange) and "
                 "the identified model (blue), both driven by the record's commands."),
                (plot_residual_spectra(ident, src), "Amplitude spectra of the residuals, preset and "
                 "identified model: what the identified model leaves should be the sensors' flat noise.")]
        ff = plot_frf(ident, src)
        if ff is not None:
            figs.append((ff, "Frequency response from the injected torque trim: measured (H1, coherence shaded) "
                         "against the preset model's and the identified model's linearization at the trim."))
        elif src in ident.frf:
            parts.append(f"<p>No frequency response: {e(ident.frf[src].get('none', ''))}.</p>")
        for fig, cap in figs:
            parts.append(f"<figure><img src='data:image/png;base64,{png_base64(fig)}'><figcaption>{e(cap)}"
                         "</figcaption></figure>")
            plt.close(fig)
    parts.append("</body></html>")
    path = Path(out_dir) / "report.html"
    write_text(path, "\n".join(parts))
    return path
