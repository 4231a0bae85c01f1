"""The ``report.html`` of a study: summary first, then robustness plots and the worst cases.

* ratio to the baseline (pivot stand's shaft-torque oscillation RMS in the headline window, same
  plant) against each varied parameter, one line per controller (other parameters: worst case);
* pass/fail maps: a case passes when its status is ``ok`` and its ratio is at most the study's
  ``pass_ratio``; one map per controller over the first two varied parameters (the worst over
  the others), or a controller x value strip for a single parameter;
* the worst cases with the ``vibctl simulate`` command that reproduces each.
"""
from __future__ import annotations

import html

import numpy as np

from vibctl.io import write_text
from vibctl.reports.comparison import png_base64

__all__ = ["write_study_report", "plot_ratio", "plot_ratio_by", "plot_pass_fail"]

N_WORST = 10


def _finite(a) -> np.ndarray:
    return np.asarray(a, dtype=float)


def plot_ratio(table, param: str, baseline: str, pass_ratio: float, ax=None):
    """Ratio to ``baseline`` against the factor of ``param``: per controller the worst over the
    other parameters (line) and every case (dots). Returns the figure."""
    import matplotlib.pyplot as plt  # deferred: matplotlib (~0.5 s) only for figures

    fig = None
    if ax is None:
        fig, ax = plt.subplots(figsize=(7.5, 3.6))
    for ctrl, g in table.groupby("controller", sort=False):
        if ctrl == baseline:
            continue
        x, y = _finite(g[param]), _finite(g["ratio"])
        ok = np.isfinite(y)
        pts = ax.plot(x[ok], y[ok], "o", ms=3, alpha=0.45)
        worst = g.groupby(param)["ratio"].max()
        ax.plot(worst.index.to_numpy(float), worst.to_numpy(float), "-", color=pts[0].get_color(), label=ctrl)
        bad = g["status"] != "ok"
        if bad.any():
            yb = np.where(np.isfinite(_finite(g["ratio"][bad])), _finite(g["ratio"][bad]), pass_ratio)
            ax.plot(_finite(g[param][bad]), yb, "x", color=pts[0].get_color(), ms=8, mew=2)
    ax.axhline(pass_ratio, color="k", ls="--", lw=0.8, label=f"pass ratio {pass_ratio:g}")
    ax.axhline(1.0, color="0.5", ls=":", lw=0.8)
    ax.set_xlabel(f"{param} (factor on the nominal value)")
    ax.set_ylabel(f"osc. RMS / {baseline}")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    if fig is not None:
        fig.tight_layout()
    return fig or ax.figure


def plot_ratio_by(table, label: str, baseline: str, pass_ratio: float):
    """Ratio to ``baseline`` per value of a categorical column (``faults``, ``scenario``), one marker
    row per controller (crosses: status not ``ok``). Returns the figure."""
    import matplotlib.pyplot as plt  # deferred: matplotlib (~0.5 s) only for figures

    cats = list(dict.fromkeys(table[label].fillna("").replace("", "(none)")))
    fig, ax = plt.subplots(figsize=(9, 0.32 * len(cats) + 1.4))
    lab = table[label].fillna("").replace("", "(none)")
    ctrls = [c for c in dict.fromkeys(table["controller"]) if c != baseline]
    for k, c in enumerate(ctrls):
        g = table[table["controller"] == c]
        y = np.array([cats.index(v) for v in lab[g.index]]) + 0.12 * (k - (len(ctrls) - 1) / 2)
        r = _finite(g["ratio"])
        ok = (g["status"] == "ok").to_numpy()
        pts = ax.plot(r[ok], y[ok], "o", label=c)
        ax.plot(r[~ok], y[~ok], "x", color=pts[0].get_color(), ms=8, mew=2)
    ax.axvline(pass_ratio, color="k", ls="--", lw=0.8)
    ax.axvline(1.0, color="0.5", ls=":", lw=0.8)
    ax.set_yticks(range(len(cats)), cats, fontsize=7)
    ax.set_xscale("log")
    ax.set_xlabel(f"osc. RMS / {baseline} (x: status not ok)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def _passes(g, pass_ratio):
    r = _finite(g["ratio"])
    return (g["status"].to_numpy() == "ok") & np.isfinite(r) & (r <= pass_ratio)


def plot_pass_fail(table, params: list, baseline: str | None, pass_ratio: float):
    """Pass/fail maps per controller over ``params[:2]`` (green pass, red fail, grey error).
    Cells show the ratio (worst over any other parameter). Returns the figure."""
    import matplotlib.pyplot as plt  # deferred: matplotlib (~0.5 s) only for figures
    from matplotlib.colors import ListedColormap  # deferred: matplotlib, as above

    ctrls = [c for c in dict.fromkeys(table["controller"]) if c != baseline]
    cmap = ListedColormap(["#b0b0b0", "#d9534f", "#5cb85c"])
    df = table.copy()
    df["_pass"] = _passes(df, pass_ratio).astype(float)
    df.loc[df["status"] == "error", "_pass"] = -1.0
    if len(params) >= 2:
        px, py = params[0], params[1]
        fig, axes = plt.subplots(1, len(ctrls), figsize=(3.4 * len(ctrls) + 0.6, 3.2), squeeze=False)
        for ax, c in zip(axes[0], ctrls):
            g = df[df["controller"] == c]
            cell = g.groupby([py, px]).agg(p=("_pass", "min"), r=("ratio", "max")).reset_index()
            xs, ys = sorted(g[px].unique()), sorted(g[py].unique())
            M = np.full((len(ys), len(xs)), -1.0)
            R = np.full_like(M, np.nan)
            for _, rr in cell.iterrows():
                i, j = ys.index(rr[py]), xs.index(rr[px])
                M[i, j], R[i, j] = rr["p"], rr["r"]
            ax.imshow(M, cmap=cmap, vmin=-1, vmax=1, origin="lower", aspect="auto")
            for i in range(len(ys)):
                for j in range(len(xs)):
                    ax.text(j, i, "err" if M[i, j] < 0 else f"{R[i, j]:.2f}", ha="center", va="center", fontsize=7)
            ax.set_xticks(range(len(xs)), [f"{v:g}" for v in xs], fontsize=7)
            ax.set_yticks(range(len(ys)), [f"{v:g}" for v in ys], fontsize=7)
            ax.set_xlabel(px)
            ax.set_ylabel(py)
            ax.set_title(c, fontsize=9)
    else:
        px = params[0]
        xs = sorted(df[px].unique())
        fig, ax = plt.subplots(figsize=(max(4.0, 0.7 * len(xs) + 2.5), 0.45 * len(ctrls) + 1.2))
        M = np.full((len(ctrls), len(xs)), -1.0)
        R = np.full_like(M, np.nan)
        for i, c in enumerate(ctrls):
            g = df[df["controller"] == c].groupby(px).agg(p=("_pass", "min"), r=("ratio", "max"))
            for x, rr in g.iterrows():
                M[i, xs.index(x)], R[i, xs.index(x)] = rr["p"], rr["r"]
        ax.imshow(M, cmap=cmap, vmin=-1, vmax=1, aspect="auto")
        for i in range(len(ctrls)):
            for j in range(len(xs)):
                ax.text(j, i, "err" if M[i, j] < 0 else f"{R[i, j]:.2f}", ha="center", va="center", fontsize=7)
        ax.set_xticks(range(len(xs)), [f"{v:g}" for v in xs], fontsize=7)
        ax.set_yticks(range(len(ctrls)), ctrls, fontsize=8)
        ax.set_xlabel(px)
    fig.suptitle(f"pass: status ok and ratio <= {pass_ratio:g} (green); fail (red); error (grey)", fontsize=9)
    fig.tight_layout()
    return fig


def _cell(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return "–" if not np.isfinite(v) else f"{v:.4g}"
    return html.escape(str(v))


def _table_html(df, cols) -> str:
    cols = [c for c in cols if c in df.columns]
    head = "".join(f"<th>{html.escape(c)}</th>" for c in cols)
    body = "".join("<tr>" + "".join(f"<td>{_cell(r[c])}</td>" for c in cols) + "</tr>" for _, r in df.iterrows())
    return f"<table><tr>{head}</tr>{body}</table>"


def write_study_report(path, res) -> None:
    """Write the self-contained HTML report of a :class:`~vibctl.studies.sweep.StudyResult`."""
    df, s = res.table, res.summary
    params = list(s.get("varied", []))
    baseline, pivot, pr = s.get("baseline"), s.get("pivot", "F3"), s.get("pass_ratio", 0.5)
    c0 = res.cases[0]
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>vibctl sweep</title><style>",
        "body{font-family:sans-serif;margin:1.5em;max-width:1300px}table{border-collapse:collapse;font-size:12px}"
        "td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}th{background:#eee}"
        "code{font-size:11px;white-space:pre-wrap}.ok{color:#2a7}.bad{color:#c33}</style></head><body>",
        f"<h1>Robustness sweep: {html.escape(c0.preset)} / {html.escape(', '.join(dict.fromkeys(c.scenario_name for c in res.cases)))}</h1>",
    ]
    n_ok = int((df["status"] == "ok").sum())
    ctrl_rows = []
    for c in s.get("controllers", []):
        g = df[df["controller"] == c]
        r = g["ratio"].astype(float)
        ctrl_rows.append({"controller": c, "cases": len(g), "ok": int((g["status"] == "ok").sum()),
                          "errors": int((g["status"] == "error").sum()),
                          "pass": int(_passes(g, pr).sum()) if baseline and c != baseline else "–",
                          "ratio median": float(r.median()) if r.notna().any() else float("nan"),
                          "ratio worst": float(r.max()) if r.notna().any() else float("nan")})
    import pandas as pd  # deferred: pandas (~0.7 s) only for tables

    parts.append("<h2>Summary</h2>")
    parts.append(
        f"<p>{s['cases']} cases ({s['computed']} computed, {s['cached']} from the case store, "
        f"<span class='{'bad' if s['failed'] else 'ok'}'>{s['failed']} failed</span>); {n_ok} ended <code>ok</code>. "
        f"Conditions <b>{html.escape(c0.conditions)}</b>; varied (plant factors on the nominal value): "
        f"<b>{html.escape(', '.join(params) or 'nothing')}</b>. "
        f"Metric: {html.escape(pivot)} shaft-torque oscillation RMS in the "
        f"{'after' if any(c.startswith('after.') for c in df.columns) else 'all'} window, "
        f"ratio to <b>{html.escape(str(baseline))}</b> on the same plant; pass: status ok and ratio &le; {pr:g}. "
        f"Wall {s['wall_s']:.1f} s on {s['workers']} worker(s) (start-up {s['startup_s']:.1f} s).</p>")
    parts.append(_table_html(pd.DataFrame(ctrl_rows), ["controller", "cases", "ok", "errors", "pass",
                                                       "ratio median", "ratio worst"]))
    labels = [c for c in ("scenario", "faults", "conditions") if c in df and df[c].nunique() > 1]
    if baseline and labels and any(c != baseline for c in s.get("controllers", [])) and df["ratio"].notna().any():
        parts.append("<h2>Ratio to the baseline per " + " and ".join(labels) + "</h2>")
        for lab in labels:
            parts.append(f"<img src='data:image/png;base64,{png_base64(plot_ratio_by(df, lab, baseline, pr))}'>")
    others = [c for c in s.get("controllers", []) if c != baseline]
    if baseline and params and others and df["ratio"].notna().any():
        parts.append("<h2>Ratio to the baseline against each varied parameter</h2>")
        for p in params:
            parts.append(f"<img src='data:image/png;base64,{png_base64(plot_ratio(df, p, baseline, pr))}'>")
        parts.append("<h2>Pass/fail maps</h2>")
        parts.append(f"<img src='data:image/png;base64,{png_base64(plot_pass_fail(df, params, baseline, pr))}'>")
    parts.append("<h2>Worst cases</h2><p>Errors and non-ok status first, then by ratio; each with the command "
                 "that reproduces it.</p>")
    worst = res.worst(N_WORST)
    cols = params + labels + ["controller", "status", "ratio", f"after.{pivot}.{'shaft_torque_osc_rms_Nm'}",
                     "step_time_ms_p99", "error"]
    parts.append(_table_html(worst, cols))
    parts.append("<ul>" + "".join(f"<li><code>{html.escape(c)}</code></li>" for c in worst["command"]) + "</ul>")
    parts.append("<h2>All cases</h2>")
    parts.append(_table_html(df, params + labels + ["controller", "status", "ratio", f"after.{pivot}.shaft_torque_osc_rms_Nm",
                                           f"all.{pivot}.shaft_torque_osc_rms_Nm", f"all.{pivot}.damping_ratio_est",
                                           f"after.{pivot}.damping_ratio_est", "step_time_ms_p99", "case_wall_s"]))
    parts.append("</body></html>")
    write_text(path, "\n".join(parts))
