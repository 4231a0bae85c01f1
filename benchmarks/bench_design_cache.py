"""What the design cache saves a study's second case: one field run twice in one process.

Usage: ``python benchmarks/bench_design_cache.py [--rounds 3] [--loop auto|compiled] [--json]``

One warm-up run (native code loaded), then ``--rounds`` pairs in the same process: a run with
empty caches (:data:`vibctl.controllers.design_cache.DESIGNS` and ``TRIMS`` cleared: every
design and trim computed, as a study's first case) and the same run again (every one found).
Prints per pair the run's wall time, the time inside the designs and trims of the gain
scheduling and the design model's trims (``LQRController.design_at``, ``result_cache.cached_trim``), the calls of the
designer, and whether every signal of the two runs is equal; then the medians and the ratio
(empty / filled) of the whole run and of the design time.  The case is the field ``tail-out``
of ``lqr-drive+ekf`` on ``csp-f2-f4`` (2 s of mill time).
"""

import argparse
import json
import statistics
import time

import numpy as np

from vibctl.controllers import design_cache, lqr
from vibctl.plant import result_cache
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate
from vibctl.plant.model import build_model
from vibctl.plant.presets import load_preset
from vibctl.registry import make_controller


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--loop", default="auto", choices=("auto", "compiled", "per_sample"))
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if a.rounds < 1:
        ap.error(f"--rounds={a.rounds} out of range; valid integer [1, inf)")
    model = build_model(load_preset("csp-f2-f4"))
    sc = get_scenario("tail-out")
    spent = {"design_s": 0.0, "designs": 0}
    design_at, trim_fn, design = lqr.LQRController.design_at, result_cache.cached_trim, lqr.LQRDrive._design

    def timed(fn):
        def call(*args, **kw):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kw)
            finally:
                spent["design_s"] += time.perf_counter() - t0
        return call

    def counted(self, *args):
        spent["designs"] += 1
        return design(self, *args)

    lqr.LQRController.design_at = timed(design_at)
    design_cache.cached_trim = result_cache.cached_trim = timed(trim_fn)  # the controller's and the loop's
    lqr.LQRDrive._design = counted

    def run():
        spent.update(design_s=0.0, designs=0)
        c, e = make_controller("lqr-drive+ekf")
        t0 = time.perf_counter()
        r = simulate(model, sc, c, estimator=e, conditions="field", loop=a.loop)
        return r, time.perf_counter() - t0, dict(spent)

    try:
        r0, _, _ = run()  # warm-up: native code compiled or loaded
        rows = []
        for _ in range(a.rounds):
            design_cache.DESIGNS.clear()
            design_cache.TRIMS.clear()
            ra, wa, sa = run()
            rb, wb, sb = run()
            same = ra.signals.keys() == rb.signals.keys() and all(
                np.array_equal(ra.signals[k], rb.signals[k], equal_nan=True) for k in ra.signals)
            rows.append({"empty_wall_s": wa, "filled_wall_s": wb, "empty_design_s": sa["design_s"],
                         "filled_design_s": sb["design_s"], "empty_designs": sa["designs"],
                         "filled_designs": sb["designs"], "identical": bool(same)})
    finally:
        lqr.LQRController.design_at, lqr.LQRDrive._design = design_at, design
        design_cache.cached_trim = result_cache.cached_trim = trim_fn
    med = {k: statistics.median(r[k] for r in rows) for k in rows[0] if k.endswith("_s")}
    out = {"loop": r0.solver.get("loop"), "redesigns": r0.solver.get("redesigns"), "rounds": rows,
           "median": med, "run_ratio": med["empty_wall_s"] / med["filled_wall_s"],
           "design_ratio": med["empty_design_s"] / max(med["filled_design_s"], 1e-9),
           "saved_s": med["empty_wall_s"] - med["filled_wall_s"]}
    if a.json:
        print(json.dumps(out, indent=1))
        return
    print(f"loop {out['loop']}, {out['redesigns']} redesigns per run")
    for r in rows:
        print(f"  empty {r['empty_wall_s']:.3f} s (designs {r['empty_design_s'] * 1e3:.1f} ms, "
              f"{r['empty_designs']} computed) | filled {r['filled_wall_s']:.3f} s "
              f"(designs {r['filled_design_s'] * 1e3:.2f} ms, "
              f"{r['filled_designs']} computed) | identical {r['identical']}")
    print(f"median: run {med['empty_wall_s']:.3f} -> {med['filled_wall_s']:.3f} s (x{out['run_ratio']:.3f}, "
          f"{out['saved_s'] * 1e3:.0f} ms saved); designs {med['empty_design_s'] * 1e3:.1f} -> "
          f"{med['filled_design_s'] * 1e3:.2f} ms (x{out['design_ratio']:.0f})")


if __name__ == "__main__":
    main()
