"""Pin closed-loop runs: save every signal of a few runs, or check a later version against them.

A refactoring of the simulator must not change what it computes.  Before the change::

    python benchmarks/pin_runs.py --save pins.npz

and after it, on the same machine::

    python benchmarks/pin_runs.py --check pins.npz

The check prints, per run, the largest relative difference of any signal (scaled by the signal's
largest magnitude) and fails above ``--rtol`` (default 1e-9).  The runs cover ideal and field
conditions, state and output feedback, the NMPC, a sensor fault and an actuator fault.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

RUNS = {
    "ideal-lqr-drive": dict(controller="lqr-drive", conditions="ideal", faults=()),
    "field-pi": dict(controller="pi", conditions="field", faults=()),
    "field-lqr-drive-ekf-spike": dict(controller="lqr-drive+ekf", conditions="field",
                                      faults=("spike:F3.omega_M@4.5=1000",)),
    "field-nmpc-drive-ekf-lag": dict(controller="nmpc-drive+ekf", conditions="field",
                                     faults=("lag:F3@4.2=2",)),
    "field-lqr-tension-ekf-bias": dict(controller="lqr-tension+ekf", conditions="field",
                                       faults=("bias:F3.motor_torque@4.3=2e4",)),
}


def run_all() -> dict:
    import vibctl.registry as registry
    from vibctl.plant.model import build_model
    from vibctl.plant.presets import load_preset
    from vibctl.loop.scenarios import get_scenario
    from vibctl.loop.simulate import simulate

    model = build_model(load_preset("csp-f2-f4"))
    out = {}
    for name, spec in RUNS.items():
        ctrl, est = registry.make_controller(spec["controller"])
        r = simulate(model, get_scenario("tail-out"), ctrl, estimator=est, conditions=spec["conditions"],
                     seed=0, duration=1.5, faults=spec["faults"])
        out[f"{name}/t"] = r.t
        out[f"{name}/status"] = np.array(r.status)
        for k, v in r.signals.items():
            out[f"{name}/{k}"] = np.asarray(v)
        print(f"{name}: status {r.status}, {len(r.t)} samples", flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--save", metavar="FILE")
    g.add_argument("--check", metavar="FILE")
    ap.add_argument("--rtol", type=float, default=1e-9)
    a = ap.parse_args(argv)
    now = run_all()
    if a.save:
        np.savez_compressed(a.save, **now)
        return 0
    ref = dict(np.load(a.check))
    worst, bad = 0.0, []
    for k in sorted(set(ref) | set(now)):
        if k not in ref or k not in now:
            bad.append(f"{k}: only in {'the pin' if k in ref else 'this run'}")
            continue
        x, y = ref[k], now[k]
        if x.dtype.kind in "US":
            if str(x) != str(y):
                bad.append(f"{k}: {x} -> {y}")
            continue
        if x.shape != y.shape:
            bad.append(f"{k}: shape {x.shape} -> {y.shape}")
            continue
        scale = max(float(np.nanmax(np.abs(x))) if x.size else 0.0, 1e-300)
        same_nan = np.array_equal(np.isnan(x), np.isnan(y))
        d = float(np.nanmax(np.abs(x - y))) / scale if x.size else 0.0
        worst = max(worst, d)
        if d > a.rtol or not same_nan:
            bad.append(f"{k}: relative difference {d:.3g}")
    print(f"largest relative difference: {worst:.3g} (rtol {a.rtol:g})")
    for b in bad:
        print("  " + b)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
