"""Plots of runs (matplotlib, headless-safe)."""
from __future__ import annotations

import numpy as np

from vibctl.analysis import signals as sg

__all__ = ["plot_result", "plot_spectrum", "plot_overlay"]

LABELS = {
    "shaft_torque": "shaft torque (MN m)",
    "omega_L": "roll speed (rad/s)",
    "omega_M": "motor speed (rad/s)",
    "motor_torque": "motor torque (MN m)",
    "torque_trim": "torque trim (MN m)",
    "tension": "tension (MPa)",
    "twist": "twist (mrad)",
}
# plotted value = SI value * SCALE (engineering units of LABELS)
SCALE = {"shaft_torque": 1e-6, "motor_torque": 1e-6, "torque_trim": 1e-6, "tension": 1e-6, "twist": 1e3}
LEGEND = dict(fontsize=9, framealpha=0.85)


def _eng(ax):
    """Plain tick labels (no offset / scientific factor hidden at the axis end)."""
    ax.ticklabel_format(axis="y", useOffset=False, style="plain")


def _plt():
    import matplotlib  # deferred: matplotlib (~0.5 s) only for figures

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt  # deferred: matplotlib (~0.5 s) only for figures

    return plt


def plot_result(result, signals=("shaft_torque", "omega_L", "motor_torque"), stands=None, axes=None):
    """One axis per signal (all stands overlaid) plus the gap tensions."""
    plt = _plt()
    stands = stands or result.model.stands
    n = len(signals) + (1 if result.model.gaps else 0)
    if axes is None:
        fig, axes = plt.subplots(n, 1, sharex=True, figsize=(9, 2.2 * n), squeeze=False)
        axes = axes[:, 0]
    fig = axes[0].figure
    for ax, sig in zip(axes, signals):
        for s in stands:
            ax.plot(result.t, SCALE.get(sig, 1.0) * result[f"{s}.{sig}"], lw=0.8, label=s)
        ax.set_ylabel(LABELS.get(sig, sig))
        ax.legend(loc="upper right", **LEGEND)
        ax.grid(alpha=0.3)
        _eng(ax)
    if result.model.gaps:
        ax = axes[len(signals)]
        for g in result.model.gaps:
            ax.plot(result.t, SCALE["tension"] * result[f"{g}.tension"], lw=0.8, label=g)
        ax.set_ylabel(LABELS["tension"])
        ax.legend(loc="upper right", **LEGEND)
        ax.grid(alpha=0.3)
        _eng(ax)
    for te, _ in result.scenario.event_labels(result.model):
        for ax in axes:
            ax.axvline(te, color="k", ls="--", lw=0.7)
    axes[-1].set_xlabel("t (s)")
    fig.suptitle(f"{result.preset} / {result.scenario.name} / {result.controller} ({result.status})")
    fig.tight_layout()
    return fig


def plot_spectrum(results, stand="F3", signal="shaft_torque", window=None, ax=None):
    """Welch PSD of a stand's signal for one or several runs (dict name -> result)."""
    plt = _plt()
    if ax is None:
        fig, ax = plt.subplots(figsize=(7, 3.2))
    for name, r in results.items():
        sel = np.ones_like(r.t, dtype=bool)
        if window is not None:
            sel = (r.t >= window[0]) & (r.t < window[1])
        x = r[f"{stand}.{signal}"][sel]
        if x.size < 256:  # too short for a spectrum (e.g. a run that ended early)
            continue
        f, P = sg.welch_psd(x - sg.trend(x, 1 / r.dt), 1 / r.dt)
        ax.semilogy(f, P, lw=0.9, label=name)
    ax.set_xlim(0, 100)
    ax.set_xlabel("f (Hz)")
    ax.set_ylabel(f"PSD of {stand}.{signal}")
    ax.grid(alpha=0.3)
    if ax.lines:
        ax.legend(**LEGEND)
    ax.figure.tight_layout()
    return ax.figure


def plot_overlay(results, stand, signal, ax=None):
    """The same signal of several runs (dict name -> result) on one axis."""
    plt = _plt()
    if ax is None:
        fig, ax = plt.subplots(figsize=(9, 2.8))
    for name, r in results.items():
        ax.plot(r.t, SCALE.get(signal, 1.0) * r[f"{stand}.{signal}"], lw=0.8, label=name)
    r0 = next(iter(results.values()))
    for te, _ in r0.scenario.event_labels(r0.model):
        ax.axvline(te, color="k", ls="--", lw=0.7)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(f"{stand}: {LABELS.get(signal, signal)}")
    ax.grid(alpha=0.3)
    _eng(ax)
    ax.legend(loc="upper right", **LEGEND)
    ax.figure.tight_layout()
    return ax.figure
