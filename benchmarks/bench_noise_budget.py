"""Noise budget of the shipped designs: the torque-trim command and the motor torque above 30 Hz.

csp-f2-f4 ``steady`` under ``conditions="field"``, per driven stand (a stand whose torque trim the
design commands) and seed: ``torque_trim_hf_rms_Nm`` and ``motor_torque_hf_rms_Nm`` of the ``all``
window of ``metrics.json`` (``vibctl.analysis.metrics.hf_rms``: the first 0.5 s of the run dropped,
4th-order Butterworth high-pass at 30 Hz, forward-backward), against the 50 kN m budget of the
torque trim.  ``pi`` is the reference (it commands no trim).

Run: ``PYTHONPATH=. .venv/bin/python benchmarks/bench_noise_budget.py [--seeds 0,1,2] [--designs ...]``;
prints one markdown table (kN m; the mean over the seeds, the largest seed in brackets when the
seeds differ) and a JSON record of every figure.
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from vibctl.analysis.metrics import TRIM_NOISE_BUDGET_NM, compute_metrics
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate
from vibctl.plant.model import build_model
from vibctl.plant.presets import load_preset
from vibctl.registry import make_controller, split_controller_list

DESIGNS = ("lqr-drive+ekf", "lqr-combined+ekf", "nmpc-drive+ekf", "lqr-tension+ekf", "nmpc-tension+ekf", "pi")


def measure(model, name, seed):
    """``{stand: (trim_hf, motor_hf, driven)}`` in N m and the run's status."""
    c, e = make_controller(name)
    r = simulate(model, get_scenario("steady"), c, estimator=e, seed=seed, conditions="field")
    w = compute_metrics(r)["windows"]["all"]
    out = {s: (w[s]["torque_trim_hf_rms_Nm"], w[s]["motor_torque_hf_rms_Nm"],
               bool(np.any(r[f"{s}.torque_trim"] != 0.0))) for s in model.stands}
    return out, r.status


def _cell(vals):
    vals = [v / 1e3 for v in vals]
    m = float(np.mean(vals))
    return f"{m:.1f}" if len(vals) == 1 or max(vals) - min(vals) < 0.05 else f"{m:.1f} ({max(vals):.1f})"


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--designs", default=",".join(DESIGNS))
    a = ap.parse_args(argv)
    seeds = [int(s) for s in a.seeds.split(",")]
    model = build_model(load_preset("csp-f2-f4"))
    rec = {}
    for name in split_controller_list(a.designs):
        for seed in seeds:
            figs, status = measure(model, name, seed)
            rec.setdefault(name, {})[seed] = {"status": status, "stands": figs}
            print(name, "seed", seed, status, {s: (round(v[0] or 0), round(v[1] or 0), v[2]) for s, v in figs.items()},
                  file=sys.stderr, flush=True)
    stands = model.stands
    head = ("| design | " + " | ".join(f"{s} trim" for s in stands) + " | " + " | ".join(f"{s} motor" for s in stands)
            + f" | budget {TRIM_NOISE_BUDGET_NM / 1e3:g} kN m | status |")
    print(f"csp-f2-f4 steady, field conditions, seeds {a.seeds}: RMS above 30 Hz in kN m "
          "(mean over seeds, largest seed in brackets; '-' a stand without trim command)")
    print(head)
    print("|" + "---|" * (2 + 2 * len(stands) + 1))
    for name, by_seed in rec.items():
        runs = list(by_seed.values())
        trims, motors, worst = [], [], 0.0
        for s in stands:
            driven = any(r["stands"][s][2] for r in runs)
            tv = [r["stands"][s][0] for r in runs]
            trims.append(_cell(tv) if driven else "-")
            motors.append(_cell([r["stands"][s][1] for r in runs]))
            worst = max([worst] + [v for v in tv if driven])
        ok = "meets" if worst <= TRIM_NOISE_BUDGET_NM else f"exceeds ({worst / 1e3:.0f})"
        status = ",".join(sorted({r["status"] for r in runs}))
        print(f"| `{name}` | " + " | ".join(trims) + " | " + " | ".join(motors) + f" | {ok} | {status} |")
    json.dump(rec, sys.stdout, default=str)
    print()


if __name__ == "__main__":
    main()
