"""Tension-based damping through the neighbouring drives: the trade-off, the authority, a limited F3.

csp-f2-f4 under ``conditions="field"`` (seed 0 unless ``--seeds``), ``lqr-tension+ekf`` (the
neighbours' motor-torque trims among the tension-channel inputs, docs/tension-channel.md):

1. **Trade-off.** The weight factor of the other stands' drive terms
   (``weights.other_factor``) moves from 0 (F3 alone in the cost) to 20, the other weights the
   shipped :data:`~vibctl.controllers.lqr_design.NEIGHBOUR_WEIGHTS`; per point F3's
   shaft-torque oscillation after tail-out as a ratio to ``pi``'s, the neighbours' largest
   ratio to their ``pi`` level over the windows where they roll (F4: ``all``, ``before``,
   ``after``; F2: ``before``) and, from ``steady``, the neighbours' torque-trim noise
   (``torque_trim_hf_rms_Nm``).  The loopers-and-speed-trims design and, with ``--nmpc``,
   ``nmpc-tension+ekf:neighbour_torque=1`` (the pivot's tooth lines predicted, at a few neighbour
   weights, and one point with the disturbance held over the horizon) and the shipped
   ``nmpc-tension+ekf`` at a few neighbour weights are drawn beside.  Writes the plot
   ``--png`` (default ``docs/tension-neighbours.png``).
2. **Authority per channel.** Per tension-channel input the rate at which it moves F3's
   torsional mode at its limit (:func:`vibctl.analysis.modal.modal_controllability`,
   :func:`~vibctl.analysis.modal.authority_rows`), nominal and after tail-out.
3. **F3's own drive at its limit.** ``tail-out`` with F3's motor torque limit scaled from the
   start of the run to 0.5 (2 MN m) and 0.47 (1.88 MN m: the peak of the motor torque F3 needs
   under ``pi`` after tail-out, so no headroom above it) for ``pi``, ``lqr-drive+ekf`` and
   ``lqr-tension+ekf``.
4. **Tensions through the tail-out.** Per design (``pi``, the tension designs with and without
   their tail brake, the drive-side designs) each gap's tension RMS about its set point in every
   window of ``tail-out`` where the gap holds strip, ``before`` split at the tail's arrival in F2's
   roll gap, and F2's roll speed there; plot of F2-F3's tension and F2's roll speed through the
   transit (``--tail-png``, default ``docs/tension-tail-out.png``).
5. **Foresight.** ``pi`` under ideal conditions with F2's set-up load-torque feedforward advanced
   by 0-30 ms (the true schedule read ahead): what knowing the tail before it arrives would do.

Run: ``PYTHONPATH=. .venv/bin/python benchmarks/bench_tension_neighbours.py [--nmpc] [--tensions] [--png PATH]``
(about 2 min; ``--nmpc`` adds about 3 min, 8 min on a busy machine; ``--tensions``: parts 4 and 5
only, about 2 min); prints markdown tables.
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from vibctl.analysis.metrics import compute_metrics
from vibctl.analysis.modal import authority_rows, modal_controllability
from vibctl.controllers.lqr_design import tension_inputs
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate
from vibctl.plant.model import build_model
from vibctl.plant.presets import load_preset
from vibctl.plant.trim import trim
from vibctl.registry import make_controller

SHIPPED = "lqr-tension+ekf"
OLD = "lqr-tension+ekf:neighbour_torque=0,input_filter_hz=none,ekf.load_rw_gain=5,band=0.1"
SHIPPED_WEIGHTS = "weights.tension=100,weights.target_factor=3"  # with other_factor 1.3: NEIGHBOUR_WEIGHTS
FACTORS = (0.0, 0.5, 1.0, 1.3, 2.0, 3.0, 6.0, 20.0)
# nmpc-tension+ekf through the neighbours' drives: with the pivot's tooth lines predicted
# (tooth_lines, line_lead), the EKF's load gain of lqr-tension+ekf and an input-rate weight, at a
# few neighbour weights; and, for comparison, the disturbance held over the horizon
# (the shipped default's other settings reset: these are the points measured before it)
FORMER = ("line_sigma=300,weights.neighbour_roll_speed=0,weights.looper_angle=1,ekf.actuator=1e-4,"
          "ekf.torque_reading_scale=1,tail_brake=none")
NMPC_LINES = ("nmpc-tension+ekf:neighbour_torque=1,tooth_lines=1,line_lead=10,ekf.load_rw_gain=1.5,"
              f"weights.input_rate=2.5,weights.shaft_torque=4,{FORMER}")
NMPC_NEIGHBOUR = (1.0, 2.0, 2.5, 4.0)
NMPC_HELD = ("nmpc-tension+ekf:neighbour_torque=1,tooth_lines=0,ekf.load_rw_gain=5,weights.input_rate=1,"
             f"weights.shaft_torque=4,weights.neighbour_shaft_torque=1,{FORMER}")
NMPC = tuple(f"{NMPC_LINES},weights.neighbour_shaft_torque={b:g}" for b in NMPC_NEIGHBOUR) + (NMPC_HELD,)
# the shipped nmpc-tension+ekf (its neighbours' roll speeds in the cost, a slower line observer, the
# EKF's input-side motor-torque noise) at a few neighbour shaft-torque weights (shipped: 1.2)
NMPC_SHIPPED = "nmpc-tension+ekf"
NMPC_NEW_NEIGHBOUR = (0.9, 1.2, 1.6, 2.2)
NMPC_NEW = tuple(f"{NMPC_SHIPPED}:weights.neighbour_shaft_torque={b:g}" for b in NMPC_NEW_NEIGHBOUR)
FAULTS = ("torque_limit:F3@3.8=0.5", "torque_limit:F3@3.8=0.47")
# the tensions per window: pi, the tension designs (shipped, and without the tail brake) and the
# drive-side designs
TENSION_RUNS = ("pi", SHIPPED, f"{SHIPPED}:tail_brake=none,band=0.1", NMPC_SHIPPED, f"{NMPC_SHIPPED}:tail_brake=none",
                "lqr-drive+ekf", "lqr-combined+ekf", "nmpc-drive+ekf")
TAIL_S, TRANSIT_S = 4.78, 0.105  # the tail leaves F2 at 4.78 s after its transit of F2's roll gap
# where a stand rolls in tail-out: F2 loses its strip at the event
ROLLING = {"F2": ("before",), "F4": ("all", "before", "after")}


def windows(model, spec, scenario, seed, faults=()):
    c, e = make_controller(spec)
    r = simulate(model, get_scenario(scenario), c, estimator=e, seed=seed, conditions="field", faults=faults)
    return r.status, compute_metrics(r)["windows"]


def osc(w, window, stand):
    return w[window][stand]["shaft_torque_osc_rms_Nm"]


def point(model, spec, pi, seed):
    """Figures of one design: F3's ratio after tail-out, the neighbours' worst ratio, trim noise."""
    st_t, wt = windows(model, spec, "tail-out", seed)
    st_s, ws = windows(model, spec, "steady", seed)
    f3 = osc(wt, "after", "F3") / osc(pi["tail-out"], "after", "F3")
    nb = {s: max(osc(wt, w, s) / osc(pi["tail-out"], w, s) for w in ws_) for s, ws_ in ROLLING.items()}
    hf = {s: (ws["all"][s]["torque_trim_hf_rms_Nm"] or 0.0) for s in ROLLING}
    pct = max(100 * osc(wt, w, s) / abs(wt[w][s]["shaft_torque_mean_Nm"]) for s, ws_ in ROLLING.items() for w in ws_)
    ten = wt["after"]["F3-F4"]["tension_dev_rms_Pa"] / wt["after"]["F3-F4"]["tension_mean_Pa"]
    return {"spec": spec, "F3": f3, "nb": nb, "hf": hf, "pct": pct, "ten": ten, "status": f"{st_t}/{st_s}"}


def trade_off(model, seed, nmpc):
    pi = {sc: windows(model, "pi", sc, seed)[1] for sc in ("tail-out", "steady")}
    # a weights.FIELD setting starts from LQRWeights(): the shipped NEIGHBOUR_WEIGHTS spelled out
    rows = [point(model, f"{SHIPPED}:{SHIPPED_WEIGHTS},weights.other_factor={f:g}", pi, seed) for f in FACTORS]
    ref = [point(model, OLD, pi, seed), point(model, SHIPPED, pi, seed)]
    extra = [point(model, s, pi, seed) for s in NMPC + NMPC_NEW] if nmpc else []
    return rows, ref, extra


def _row(p, label):
    return (f"| {label} | {p['F3']:.3f} | {p['nb']['F4']:.2f} | {p['nb']['F2']:.2f} | {p['pct']:.1f} % | "
            f"{100 * p['ten']:.1f} % | {p['hf']['F2'] / 1e3:.1f} / {p['hf']['F4'] / 1e3:.1f} | {p['status']} |")


def trade_off_table(rows, ref, extra) -> str:
    out = ["| design | F3 after tail-out / pi | F4 worst window / pi | F2 before / pi | neighbours' osc, % of mean "
           "shaft torque (worst) | F3-F4 tension RMS dev after | trim HF RMS in steady, F2 / F4 (kN m) | status |",
           "|---|---|---|---|---|---|---|---|"]
    out += [_row(p, f"`other_factor={p['spec'].rsplit('=', 1)[1]}`") for p in rows]
    out += [_row(ref[0], "loopers and speed trims (`neighbour_torque=0`)"), _row(ref[1], f"`{SHIPPED}` (shipped)")]
    for p in extra:
        if p["spec"].startswith(NMPC_SHIPPED + ":weights."):
            w = p["spec"].rsplit("=", 1)[1]
            label = f"`{NMPC_SHIPPED}`" + (" (shipped)" if float(w) == 1.2 else f", `neighbour_shaft_torque={w}`")
        elif p["spec"].startswith(NMPC_LINES):
            label = f"nmpc, tooth lines, `neighbour_shaft_torque={p['spec'].rsplit('=', 1)[1]}`"
        else:
            label = "nmpc, disturbance held, `shaft_torque=4,neighbour_shaft_torque=1`"
        out.append(_row(p, label))
    return "\n".join(out)


def plot(rows, ref, extra, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    nb = [max(p["nb"].values()) for p in rows]
    ax.plot(nb, [p["F3"] for p in rows], "o-", label="lqr-tension+ekf, other_factor 0 ... 20")
    for p, x in zip(rows, nb):
        ax.annotate(p["spec"].rsplit("=", 1)[1], (x, p["F3"]), textcoords="offset points", xytext=(4, 4), fontsize=7)
    ax.plot([max(ref[0]["nb"].values())], [ref[0]["F3"]], "s", label="loopers and speed trims")
    ax.plot([max(ref[1]["nb"].values())], [ref[1]["F3"]], "*", ms=12, label="shipped")
    lines = [p for p in extra if p["spec"].startswith(NMPC_LINES)]
    new = [p for p in extra if p["spec"].startswith(NMPC_SHIPPED + ":weights.")]
    held = [p for p in extra if p not in lines and p not in new]

    def weight_curve(points, marker, label):
        """One curve over the neighbour weight, each point labelled with its weight."""
        if not points:
            return
        nb = [max(p["nb"].values()) for p in points]
        ax.plot(nb, [p["F3"] for p in points], marker, label=label)
        for p, x in zip(points, nb):
            ax.annotate(p["spec"].rsplit("=", 1)[1], (x, p["F3"]), textcoords="offset points", xytext=(4, -10),
                        fontsize=7)

    weight_curve(lines, "^-", "nmpc-tension+ekf, tooth lines, neighbour weight 1 ... 4")
    weight_curve(new, "D-", "nmpc-tension+ekf (shipped: 1.2), neighbour weight 0.9 ... 2.2")
    if held:
        ax.plot([max(p["nb"].values()) for p in held], [p["F3"] for p in held], "v",
                label="nmpc-tension+ekf, disturbance held")
    ax.axhline(0.5, ls="--", lw=0.8, color="k")
    ax.axhline(0.45, ls=":", lw=0.8, color="k")
    ax.axvline(3.0, ls="--", lw=0.8, color="k")
    ax.set_xscale("log")
    ax.set_xticks([1, 1.5, 2, 3, 4, 6])
    ax.xaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.set_xlabel("neighbours' oscillation / pi (worst stand and window)")
    ax.set_ylabel("F3 oscillation after tail-out / pi")
    ax.set_title("csp-f2-f4 tail-out, field conditions")
    ax.grid(True, which="both", lw=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def authority(model) -> str:
    inputs = tension_inputs(model, neighbour_torque=True)
    sc = get_scenario("tail-out")
    points = [("nominal", trim(model)), ("after tail-out", trim(model, sc.schedule(model, [sc.event_s + 0.5])[:, 0]))]
    head = "| point | F3 mode | " + " | ".join(f"`{n}`" for n in inputs) + " |"
    out = ["Rate at which each tension-channel input, at its limit, moves F3's torsional mode "
           "(F3 shaft-torque amplitude, N m/s; in brackets: relative to the F3-F4 looper)", "", head,
           "|---|---|" + "---|" * len(inputs)]
    for label, tr in points:
        rows = authority_rows(modal_controllability(model, tr, inputs=inputs, stand="F3"), model, tr)
        f3 = max({r["mode_freq_hz"]: r for r in rows}.values(), key=lambda r: r["twist_participation"])
        mine = {r["channel"]: r["shaft_torque_rate_at_limit_Nm_s"] for r in rows if r["mode_freq_hz"] == f3["mode_freq_hz"]}
        ref = mine.get("F3-F4.looper_torque", math.nan)
        cells = [f"{mine[n]:.2g}" + (f" ({mine[n] / ref:.2g}x)" if ref > 0 and mine[n] > 0 else "") for n in inputs]
        out.append(f"| {label} | {f3['mode_freq_hz']:.2f} Hz | " + " | ".join(cells) + " |")
    return "\n".join(out)


def limited_f3(model, seed) -> str:
    out = [f"`tail-out` with F3's motor torque limit scaled (`torque_limit:F3`), field conditions, seed {seed}:", "",
           "| fault | design | status | F3 osc after (N m) | ratio to pi (same fault) | F4 / pi | F3 motor torque after "
           "(N m) |", "|---|---|---|---|---|---|---|"]
    for fault in FAULTS:
        runs = {}
        for spec in ("pi", "lqr-drive+ekf", SHIPPED, NMPC_SHIPPED):
            c, e = make_controller(spec)
            r = simulate(model, get_scenario("tail-out"), c, estimator=e, seed=seed, conditions="field", faults=(fault,))
            runs[spec] = (r, compute_metrics(r)["windows"])
        pw = runs["pi"][1]
        for spec, (r, w) in runs.items():
            T = r["F3.motor_torque"][r.t >= get_scenario("tail-out").event_s]
            out.append(f"| `{fault}` | `{spec}` | {r.status} | {osc(w, 'after', 'F3'):.4g} | "
                       f"{osc(w, 'after', 'F3') / osc(pw, 'after', 'F3'):.3f} | "
                       f"{osc(w, 'after', 'F4') / osc(pw, 'after', 'F4'):.2f} | {T.min():.3g} .. {T.max():.3g} |")
    return "\n".join(out)


def _dev(r, gap, a, b):
    """RMS of ``gap``'s tension about its set point over ``a <= t < b`` where the gap holds strip, / set point."""
    g = r.model.mill.gap(gap)
    P = get_scenario("tail-out").schedule(r.model, r.t + 1e-9)
    # the samples t0 <= t < t1 as vibctl.analysis.metrics takes them (to 1e-9 s: the sample at the event
    # belongs to the window after it), the strip's presence read alike
    sel = (r.t >= a - 1e-9) & (r.t < b - 1e-9) & (P[r.model.schedule_index(f"{gap}.present")] > 0.5)
    return float(np.sqrt(np.mean((r[f"{gap}.tension"][sel] - g.sigma_ref) ** 2)) / g.sigma_ref)


def tensions(model, seed, png) -> str:
    """Per design the gaps' tension RMS about the set point in every window of ``tail-out`` (where the
    gap holds strip), ``before`` split at the tail's arrival in F2's roll gap; plot of F2-F3 there."""
    sc = get_scenario("tail-out")
    win = sc.windows(sc.t_start + sc.duration)
    t_in = TAIL_S - TRANSIT_S
    out = [f"`tail-out`, field conditions, seed {seed}: RMS of each gap's tension about its set point, per cent "
           "of the set point, over the samples of the window where the gap holds strip (F2-F3 holds none "
           f"after {TAIL_S} s); `before` split at the tail's arrival in F2's roll gap ({t_in:.3f} s):", "",
           "| design | status | F2-F3 `all` | F2-F3 `before` | ... before the transit | ... in the transit "
           "| F3-F4 `all` | F3-F4 `before` | F3-F4 `after` | F2's roll speed in the transit, max / before |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    runs = {}
    for spec in TENSION_RUNS:
        c, e = make_controller(spec)
        r = simulate(model, sc, c, estimator=e, seed=seed, conditions="field")
        runs[spec] = r
        w0 = np.mean(r["F2.omega_L"][(r.t >= 4.5) & (r.t < t_in)])
        w1 = np.max(r["F2.omega_L"][(r.t >= t_in) & (r.t < TAIL_S)])
        cells = [_dev(r, "F2-F3", *win["all"]), _dev(r, "F2-F3", *win["before"]), _dev(r, "F2-F3", win["before"][0], t_in),
                 _dev(r, "F2-F3", t_in, TAIL_S)] + [_dev(r, "F3-F4", *win[k]) for k in ("all", "before", "after")]
        out.append(f"| `{spec}` | {r.status} | " + " | ".join(f"{100 * x:.1f} %" for x in cells) + f" | x{w1 / w0:.2f} |")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(6.4, 5.6), sharex=True)
    for spec, r in runs.items():
        sel = (r.t >= 4.55) & (r.t < 4.85)
        ls = "--" if "tail_brake=none" in spec else "-"
        ax.plot(r.t[sel], r["F2-F3.tension"][sel] / 1e6, ls, lw=1, label=spec.replace(",band=0.1", ""))
        ax2.plot(r.t[sel], r["F2.omega_L"][sel], ls, lw=1)
    for a_ in (ax, ax2):
        a_.axvspan(t_in, TAIL_S, color="0.9")
        a_.axvline(TAIL_S, color="k", lw=0.8)
        a_.grid(True, lw=0.3)
    ax.set_ylabel("F2-F3 tension (MPa)")
    ax2.set_ylabel("F2 roll speed (rad/s)")
    ax2.set_xlabel("t (s); grey: the tail's transit of F2's roll gap")
    ax.set_title("csp-f2-f4 tail-out, field conditions, seed 0")
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return "\n".join(out)


class _Foresight:
    """``pi`` (ideal conditions) with F2's set-up load-torque feedforward advanced by ``lead_s``: what
    knowing the tail ``lead_s`` ahead would do (the true schedule read ahead; no sensor has it)."""

    def __init__(self, model, lead_s):
        from vibctl.loop.automation import load_feedforward
        self.inner, _ = make_controller("pi")
        self.name, self.speed_loop, self.lead_s = "pi", True, lead_s
        self._sc, self._m, self._ff = get_scenario("tail-out"), model, load_feedforward
        self._x = trim(model).x
        self._i = model.input_index("F2.torque_trim")

    def reset(self, ctx):
        self.inner.reset(ctx)

    def __call__(self, obs):
        u = np.array(self.inner(obs), dtype=float)
        p = self._sc.schedule(self._m, [obs.t, obs.t + self.lead_s])
        ff = self._ff(self._m, p, self._x)[0]
        u[self._i] += ff[1] - ff[0]
        return u


def foresight(model) -> str:
    """F2-F3's tension in ``before`` (ideal conditions) with F2's feedforward advanced by a lead."""
    sc = get_scenario("tail-out")
    win = sc.windows(sc.t_start + sc.duration)["before"]
    out = ["`pi`, ideal conditions (true schedule, no delays), F2's set-up load-torque feedforward advanced by a "
           "lead (the tail known that long before it reaches F2's roll gap): F2-F3 tension RMS about its set point "
           "in `before`", "", "| lead (ms) | status | F2-F3 `before` | in the transit |", "|---|---|---|---|"]
    for lead in (0.0, 0.005, 0.010, 0.020, 0.030):
        r = simulate(model, sc, _Foresight(model, lead), conditions="ideal", loop="per_sample")
        out.append(f"| {1e3 * lead:g} | {r.status} | {100 * _dev(r, 'F2-F3', *win):.1f} % | "
                   f"{100 * _dev(r, 'F2-F3', TAIL_S - TRANSIT_S, TAIL_S):.1f} % |")
    return "\n".join(out)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--nmpc", action="store_true", help="also nmpc-tension+ekf:neighbour_torque=1 at a few weights")
    ap.add_argument("--png", default=str(Path(__file__).resolve().parents[1] / "docs" / "tension-neighbours.png"))
    ap.add_argument("--tail-png", default=str(Path(__file__).resolve().parents[1] / "docs" / "tension-tail-out.png"))
    ap.add_argument("--tensions", action="store_true", help="only the tensions per window and their plot")
    a = ap.parse_args(argv)
    model = build_model(load_preset("csp-f2-f4"))
    print(tensions(model, a.seed, a.tail_png), "\n", flush=True)
    print(foresight(model), "\n", flush=True)
    if a.tensions:
        return None
    print(authority(model), "\n", flush=True)
    rows, ref, extra = trade_off(model, a.seed, a.nmpc)
    print(trade_off_table(rows, ref, extra), "\n", flush=True)
    plot(rows, ref, extra, a.png)
    print(limited_f3(model, a.seed))


if __name__ == "__main__":
    main()
