"""The drive-side output-feedback designs against the strip modulus: linear loop and field runs.

csp-f2-f4, ``conditions="field"``.  Per design spec (``--designs``, split as ``--controllers``):

* **linear**: the disk margin at the drives' torque inputs in ``steady`` (``vibctl linearize
  --json``'s ``disk_margin``), and the largest growth rate (1/s, the largest real part of the
  eigenvalues) of the linear field loop (:func:`~vibctl.controllers.lqg_design.output_feedback_loop`,
  the design and its estimator on the nominal model) on plants with one gap's ``E_s`` at x0.5 /
  x0.65 / x1.5, at the first operating point of ``tail-out`` and at its end (F3-F4 alone): positive
  is a loop that diverges on such a strip;
* with ``--runs``: ``tail-out`` with one gap's ``E_s`` x0.5 (seed 3), F3's oscillation after the
  event over ``pi``'s on the same plant, and the run's status;
* with ``--stiff``: the stiff side after the tail-out (F3-F4 alone holds strip), the frequency and
  damping ratio of the linear field loop's 8-14 Hz pair (F3's mode against the strip) on plants with
  F3-F4's ``E_s`` at x1 / x1.25 / x1.5 (docs/output-feedback.md, "A stiff strip").

Run: ``PYTHONPATH=. .venv/bin/python benchmarks/bench_soft_strip.py [--designs a,b] [--runs] [--stiff]``
(about 35 s per design for the linear part, 10 s per design for the runs).  docs/output-feedback.md,
"A soft strip", holds the figures.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from vibctl.analysis.closed_loop import linearize_document, operating_point
from vibctl.analysis.metrics import compute_metrics
from vibctl.controllers.lqg_design import output_feedback_loop
from vibctl.loop.contracts import Context
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate
from vibctl.plant.linearize import linearize
from vibctl.plant.model import build_model
from vibctl.plant.params import apply_overrides
from vibctl.plant.presets import load_preset
from vibctl.plant.trim import trim
from vibctl.registry import make_controller, split_controller_list

DESIGNS = ("lqr-drive+ekf", "lqr-combined+ekf")
GAPS = ("F2-F3", "F3-F4")
FACTORS = (0.5, 0.65, 1.5)  # the box's ends and the soft strip where the earlier design began to fail
STIFF_FACTORS = (1.0, 1.25, 1.5)  # F3-F4's E_s: the nominal strip to the box's stiff end
TAIL_MODE_HZ = (8.0, 14.0)  # the band of F3's mode against the F3-F4 strip after the tail-out
DT = 1e-3


def loop_eigenvalues(model, spec, tr, plant_lin) -> np.ndarray:
    """Nonzero discrete eigenvalues of the linear field loop of ``spec`` designed on ``model`` at
    ``tr``, closed around the plant linearization ``plant_lin``."""
    c, e = make_controller(spec)
    c.reset(Context(model=model, trim=tr, dt=DT, conditions="field", meas_delay_steps=1, comp_delay_steps=1))
    loop = output_feedback_loop(model, c.design, meas_delay_steps=1, comp_delay_steps=1,
                                feedforward_lead=c.feedforward_lead, tuning=e.tuning, plant=plant_lin)
    ev = np.linalg.eigvals(loop.A)
    return ev[np.abs(ev) > 0]  # the delay line's zeros left out


def growth_rate(model, spec, tr, plant_lin) -> float:
    """Largest real part (1/s) of the linear field loop of ``spec`` designed on ``model`` at ``tr``,
    closed around the plant linearization ``plant_lin``."""
    return float(np.max(np.log(np.abs(loop_eigenvalues(model, spec, tr, plant_lin))))) / DT


def stiff_modes(model, spec) -> list:
    """``[(factor, freq_hz, zeta)]``: the least damped pair of the linear field loop in
    :data:`TAIL_MODE_HZ` after the tail-out, the plant with F3-F4's ``E_s`` x each of
    :data:`STIFF_FACTORS`."""
    sc = get_scenario("tail-out")
    tr = operating_point(model, "tail-out", at=sc.t_start + sc.duration)
    out = []
    for f in STIFF_FACTORS:
        pm = build_model(apply_overrides(model.mill, {"F3-F4.E_s": f * model.mill.gap("F3-F4").E_s}))
        s = np.log(loop_eigenvalues(model, spec, tr, linearize(pm, trim(pm, tr.p)))) / DT
        f_hz = s.imag / (2 * np.pi)
        band = s[(f_hz > TAIL_MODE_HZ[0]) & (f_hz < TAIL_MODE_HZ[1])]
        if band.size == 0:
            out.append((f, float("nan"), float("nan")))
            continue
        z = -band.real / np.abs(band)
        k = int(np.argmin(z))
        out.append((f, float(band[k].imag / (2 * np.pi)), float(z[k])))
    return out


def soft_plants(model):
    """``[(label, plant model)]``: one gap's ``E_s`` at each of :data:`FACTORS`."""
    mill = model.mill
    return [(f"{g}.E_s x{f:g}", build_model(apply_overrides(mill, {f"{g}.E_s": f * mill.gap(g).E_s})))
            for g in GAPS for f in FACTORS]


def linear_figures(model, spec, plants) -> dict:
    """Disk margin in ``steady`` and the worst growth rate over ``plants`` and both tail-out points."""
    dm = linearize_document(model, "steady", spec, conditions="field")["disk_margin"]
    sc = get_scenario("tail-out")
    worst = (-np.inf, None)
    for at in (None, sc.t_start + sc.duration):
        tr = operating_point(model, "tail-out", at=at)
        for label, pm in plants:
            g = growth_rate(model, spec, tr, linearize(pm, trim(pm, tr.p)))
            if g > worst[0]:
                worst = (g, f"{label}, {'first' if at is None else 'last'} tail-out point")
    return {"disk_margin": dm["alpha"], "disk_margin_hz": dm["freq_hz"], "growth_per_s": worst[0], "worst": worst[1]}


def soft_runs(model, spec, seed: int = 3) -> dict:
    """``{gap: (status, ratio to pi)}``: tail-out with the gap's ``E_s`` x0.5."""
    out = {}
    for g in GAPS:
        po = {f"{g}.E_s": 0.5 * model.mill.gap(g).E_s}
        osc = {}
        for name in ("pi", spec):
            c, e = make_controller(name)
            r = simulate(model, get_scenario("tail-out"), c, estimator=e, seed=seed, conditions="field",
                         plant_overrides=po)
            osc[name] = (r.status, compute_metrics(r)["windows"]["after"]["F3"]["shaft_torque_osc_rms_Nm"])
        out[g] = (osc[spec][0], osc[spec][1] / osc["pi"][1])
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--designs", default=",".join(DESIGNS))
    ap.add_argument("--runs", action="store_true", help="also the field runs with one gap's E_s x0.5")
    ap.add_argument("--stiff", action="store_true",
                    help="also F3's mode against a stiff F3-F4 strip after the tail-out (linear)")
    a = ap.parse_args(argv)
    model = build_model(load_preset("csp-f2-f4"))
    plants = soft_plants(model)
    for spec in split_controller_list(a.designs):
        f = linear_figures(model, spec, plants)
        line = (f"{spec}: disk margin {f['disk_margin']:.3f} at {f['disk_margin_hz']:.1f} Hz; "
                f"largest growth {f['growth_per_s']:+.2f} /s ({f['worst']})")
        if a.runs:
            line += "; E_s x0.5: " + ", ".join(f"{g} {st} {ratio:.3f}" for g, (st, ratio) in soft_runs(model, spec).items())
        if a.stiff:
            line += "; after tail-out, F3-F4 " + ", ".join(f"E_s x{f:g} {hz:.1f} Hz / zeta {z:.3f}"
                                                        for f, hz, z in stiff_modes(model, spec))
        print(line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
