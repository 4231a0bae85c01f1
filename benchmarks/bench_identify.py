"""The grey-box fit's accuracy on plants it does not know (long: the test suite runs seed 0 as slow).

csp-f2-f4, a plant with F3.K x0.88, F3.J_L x1.07, F3.C x1.6; a 2 s PRBS of 5 % of F3's rated
torque in 5-60 Hz on F3's torque trim (``design_experiment``) in ``steady``, ``pi`` under field
conditions with the default sensor model, the record from ``simulated_record``; ``identify`` of
F3.K, F3.J_L, F3.C from the preset's values.  Per seed: each estimate's error and relative standard
error, whether the true value is inside the 95 % interval, F3's torsional frequency and damping of
the identified and the true plant's linearization, and the fit's wall and CPU time.
``--passive`` fits the same plant's steady record without the injection.  ``--design``: per seed, also
``lqr-drive+ekf`` (field conditions) designed on the true values, on the identified preset and on the
preset's own values, each run with its own ``pi`` baseline through ``tail-out`` on the true plant: F3's
shaft-torque oscillation RMS after the tail-out as a ratio to ``pi``'s (the design's accuracy).

Run: ``PYTHONPATH=. .venv/bin/python benchmarks/bench_identify.py [--seeds 0,1,2,3] [--passive] [--design]``;
prints one line per parameter and a JSON summary.
"""
from __future__ import annotations

import argparse
import json
import time

from vibctl.analysis.metrics import compute_metrics
from vibctl.identification import design_experiment
from vibctl.identification.fit import identify
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate
from vibctl.plant.linearize import linearize, torsional_mode
from vibctl.plant.model import build_model
from vibctl.plant.params import apply_overrides
from vibctl.plant.presets import load_preset
from vibctl.plant.trim import trim
from vibctl.records import simulated_record
from vibctl.registry import make_controller

FACTORS = {"F3.K": 0.88, "F3.J_L": 1.07, "F3.C": 1.6}


def _mode(mill):
    m = build_model(mill)
    md = torsional_mode(linearize(m, trim(m)), "F3")
    return float(md.freq_hz), float(md.zeta)


def _ratio_to_pi(design_mill, truth: dict, seed: int) -> float:
    """``lqr-drive+ekf`` designed on ``design_mill``, run through ``tail-out`` on the true plant
    (``truth``), field conditions: F3's oscillation RMS after the tail-out over ``pi``'s."""
    m = build_model(design_mill)
    rms = {}
    for name in ("pi", "lqr-drive+ekf"):
        ctrl, est = make_controller(name)
        r = simulate(m, get_scenario("tail-out"), ctrl, estimator=est, conditions="field", plant_overrides=truth,
                     seed=seed)
        rms[name] = compute_metrics(r)["windows"]["after"]["F3"]["shaft_torque_osc_rms_Nm"]
    return rms["lqr-drive+ekf"] / rms["pi"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2,3")
    ap.add_argument("--passive", action="store_true", help="no injection: the steady record alone")
    ap.add_argument("--design", action="store_true", help="also the lqr-drive+ekf design's ratio to pi")
    a = ap.parse_args(argv)
    mill = load_preset("csp-f2-f4")
    model = build_model(mill)
    f3 = mill.stand("F3")
    truth = {n: k * getattr(f3, n.split(".")[1]) for n, k in FACTORS.items()}
    f_true, z_true = _mode(apply_overrides(mill, truth))
    out = []
    for seed in (int(s) for s in a.seeds.split(",")):
        if a.passive:
            sc = get_scenario("steady")
        else:
            sc = design_experiment(model, "F3", signal="prbs", amplitude_Nm=0.05 * f3.T_M0, band_Hz=(5, 60),
                                   duration_s=2.0, seed=seed).scenario()
        ctrl, _ = make_controller("pi")
        rec = simulated_record(simulate(model, sc, ctrl, conditions="field", plant_overrides=truth, seed=seed))
        t_wall, t_cpu = time.perf_counter(), time.process_time()
        res = identify(model, rec, list(FACTORS))
        wall, cpu = time.perf_counter() - t_wall, time.process_time() - t_cpu
        f_id, z_id = _mode(res.preset())
        row = {"seed": seed, "wall_s": wall, "cpu_s": cpu, "iterations": res.iterations,
               "f_identified_Hz": f_id, "f_true_Hz": f_true, "f_error": f_id / f_true - 1,
               "zeta_identified": z_id, "zeta_true": z_true, "parameters": {}}
        ci = res.intervals95
        for i, n in enumerate(res.names):
            row["parameters"][n] = {"error": res.estimate[i] / truth[n] - 1,
                                    "relative_std_error": float(res.relative_std_errors[i]),
                                    "inside_ci95": bool(ci[i, 0] <= truth[n] <= ci[i, 1]),
                                    "determined": res.determined[n] is None}
            p = row["parameters"][n]
            print(f"seed {seed} {n:7s} error {100 * p['error']:+.3f} % (se {100 * p['relative_std_error']:.3f} %) "
                  f"inside 95 %: {p['inside_ci95']}")
        print(f"seed {seed} F3 mode {f_id:.4f} Hz against {f_true:.4f} Hz ({100 * row['f_error']:+.3f} %), zeta "
              f"{z_id:.4f} against {z_true:.4f}; fit {wall:.1f} s wall, {cpu:.1f} s CPU, {res.iterations} iterations")
        if a.design:
            row["design_ratio_to_pi"] = {k: _ratio_to_pi(dm, truth, seed) for k, dm in
                                         (("true", apply_overrides(mill, truth)), ("identified", res.preset()),
                                          ("preset", mill))}
            d = row["design_ratio_to_pi"]
            print(f"seed {seed} lqr-drive+ekf / pi after the tail-out, designed on the true values {d['true']:.4f}, "
                  f"the identified preset {d['identified']:.4f} ({100 * (d['identified'] / d['true'] - 1):+.2f} %), "
                  f"the preset {d['preset']:.4f} ({100 * (d['preset'] / d['true'] - 1):+.2f} %)")
        out.append(row)
    print(json.dumps({"passive": a.passive, "runs": out}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
