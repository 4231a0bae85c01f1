"""Spindle backlash on the plant only: the drive-side ``+ekf`` designs against ``pi`` (long: not part
of the test suite).

csp-f2-f4 ``tail-out`` under ``conditions="field"``, every design on the nominal model (no
backlash), the plant with ``F3.backlash_rad`` (``--stand F2``: ``F2.backlash_rad``) = 0, 1 and 5 mrad: F3's shaft-torque oscillation
after the event of each design as a ratio to ``pi`` on the same plant, the run's status and the smallest |twist| of the stand
with the clearance (below b/2 the spindle has lost contact).

Run: ``PYTHONPATH=. .venv/bin/python benchmarks/bench_backlash.py [--seed 0] [--backlash 0,0.001,0.005]``;
prints one line per run and a JSON summary.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from vibctl.analysis.metrics import compute_metrics
from vibctl.plant.model import build_model
from vibctl.plant.presets import load_preset
from vibctl.registry import make_controller
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate

DESIGNS = ("lqr-drive+ekf", "lqr-combined+ekf", "nmpc-drive+ekf")


def run_one(model, name, backlash, seed, stand="F3"):
    """F3's oscillation after the event (N m), the status and the smallest |twist| of ``stand``."""
    c, e = make_controller(name)
    po = {f"{stand}.backlash_rad": backlash} if backlash > 0 else None
    r = simulate(model, get_scenario("tail-out"), c, estimator=e, seed=seed, conditions="field",
                 plant_overrides=po)
    osc = compute_metrics(r)["windows"]["after"]["F3"]["shaft_torque_osc_rms_Nm"]
    return osc, r.status, float(np.min(np.abs(r.signals[f"{stand}.twist"])))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--backlash", default="0,0.001,0.005", help="plant F3.backlash_rad values in rad")
    ap.add_argument("--designs", default=",".join(DESIGNS))
    ap.add_argument("--stand", default="F3", help="the stand whose spindle has the clearance")
    a = ap.parse_args(argv)
    model = build_model(load_preset("csp-f2-f4"))
    out = []
    for b in (float(v) for v in a.backlash.split(",")):
        t0 = time.perf_counter()
        osc_pi, st_pi, tw_pi = run_one(model, "pi", b, a.seed, a.stand)
        print(f"{a.stand} backlash {b * 1e3:g} mrad  pi: {osc_pi / 1e3:.1f} kN m, {st_pi}, smallest |twist| "
              f"{tw_pi * 1e3:.2f} mrad ({time.perf_counter() - t0:.0f} s)", flush=True)
        out.append({"stand": a.stand, "backlash_rad": b, "controller": "pi", "osc_after_Nm": osc_pi, "ratio": 1.0,
                    "status": st_pi, "min_abs_twist_rad": tw_pi})
        for name in a.designs.split(","):
            t0 = time.perf_counter()
            osc, st, tw = run_one(model, name, b, a.seed, a.stand)
            print(f"{a.stand} backlash {b * 1e3:g} mrad  {name}: {osc / 1e3:.1f} kN m, ratio {osc / osc_pi:.3f}, "
                  f"{st}, smallest |twist| {tw * 1e3:.2f} mrad ({time.perf_counter() - t0:.0f} s)", flush=True)
            out.append({"stand": a.stand, "backlash_rad": b, "controller": name, "osc_after_Nm": osc,
                        "ratio": osc / osc_pi, "status": st, "min_abs_twist_rad": tw})
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
