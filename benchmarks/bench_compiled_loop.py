"""The compiled closed loop against the per-sample loop: wall time per run, in the same process.

Cases (``csp-f2-f4``, ``tail-out`` or ``steady`` at their default length, seed 0), each run on ``loop="per_sample"`` and
``loop="auto"`` in interleaved rounds (so a change of machine load scales both sides):

* ``field lqr-drive+ekf``: the target case, the default sensors (encoder counts quantized in the
  filter's feedback), on ``loop="auto"``, which takes the compiled loop (the event detection in
  Python between chunks; the per-sample LQR evaluates the same CasADi sample, the records agree bit
  for bit);
* ``field lqr-drive+ekf, encoder_counts=0``: the same without the count quantization;
* ``field pi``: the baseline's sample is Python's bit for bit, counts quantized, ``auto``;
* ``ideal lqr-drive+ekf`` with the filter on its one-call sample (``MillEKF(native=True)``, the
  field default): compiled;
* ``ideal lqr-drive``: compiled (state feedback);
* the same two on ``steady`` (no strip event: no gain switch, whose redesign in Python both loops
  pay on ``tail-out``): the compiled chunks' own speed.

Reported per case: the loop each side used, the median wall time of the run (``simulate`` from
call to return: set-up, loop, outputs; and ``wall_time_s``: the loop alone), their ratios, the
largest difference of any signal relative to its range, and the first run's extra time (building
the chunk functions: ``compile_s``; no C is compiled by the compiled loop itself, it calls the
per-sample loop's native plant and filter code).

    python benchmarks/bench_compiled_loop.py [--repeats 3] [--json OUT.json]

Measured (2 cores shared, load average 13.4-13.8, 3 repeats; run times, per-sample / auto):
field tail-out lqr-drive+ekf with the default sensors 2.438 / 0.949 s = 2.6x (loops 2.251 / 0.771 s;
before the per-sample LQR called the compiled sample, auto ran this case per sample: 2.506 s at
load 4), encoder_counts=0 2.319 / 0.871 s = 2.7x, pi 1.004 / 0.341 s = 2.9x; ideal tail-out
lqr-drive+ekf (native filter) 0.984 / 0.544 s = 1.8x, lqr-drive 1.080 / 0.457 s = 2.4x (each with
two gain switches whose redesign both loops run in Python); steady lqr-drive+ekf 0.988 / 0.349 s
= 2.8x, lqr-drive 0.522 / 0.193 s = 2.7x.  The largest signal difference is 0 in every case (before,
with the gain law summed by numpy per sample: 2.4e-2 with the counts, a count crossed; 2.1e-13
without).  Building the chunk functions: 0.06 s (pi) to 0.3-0.6 s (lqr-drive+ekf: four designs) a
run's first time, nothing after.  The compiled loop's floor is the native plant step and filter
sample it calls; of a field lqr-drive+ekf run's compiled loop the redesigns at the gain switches
take ~0.1 s (Python, in both loops).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np


def _case(model, scenario, name, conditions, native, loop, sensors=None):
    from vibctl.loop.simulate import simulate
    from vibctl.registry import make_controller

    ctrl, est = make_controller(name)
    if est is not None and native is not None:
        est.native = native
    t0 = time.perf_counter()
    r = simulate(model, scenario, ctrl, est, conditions=conditions, loop=loop, sensors=sensors)
    return r, time.perf_counter() - t0


def _worst(a, b) -> float:
    return max(float(np.max(np.abs(v - b.signals[k]))) / (float(np.ptp(v)) or 1.0) for k, v in a.signals.items())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", default=None, metavar="OUT.json")
    a = ap.parse_args(argv)
    if a.repeats < 1:
        print("bench_compiled_loop: --repeats must be an integer >= 1", file=sys.stderr)
        return 2
    from vibctl.loop.compiled import compile_seconds
    from vibctl.loop.scenarios import get_scenario
    from vibctl.plant.model import build_model
    from vibctl.plant.presets import load_preset

    model = build_model(load_preset("csp-f2-f4"))
    no_counts = {"encoder_counts": 0}
    # (label, controller, conditions, native filter, scenario, sensors, the loop against the per-sample one)
    cases = [("field lqr-drive+ekf", "lqr-drive+ekf", "field", None, "tail-out", None, "auto"),
             ("field lqr-drive+ekf, encoder_counts=0", "lqr-drive+ekf", "field", None, "tail-out", no_counts, "auto"),
             ("field pi", "pi", "field", None, "tail-out", None, "auto"),
             ("ideal lqr-drive+ekf (native filter)", "lqr-drive+ekf", "ideal", True, "tail-out", None, "auto"),
             ("ideal lqr-drive", "lqr-drive", "ideal", None, "tail-out", None, "auto"),
             ("steady ideal lqr-drive+ekf (native)", "lqr-drive+ekf", "ideal", True, "steady", None, "auto"),
             ("steady ideal lqr-drive", "lqr-drive", "ideal", None, "steady", None, "auto")]
    out = {"preset": "csp-f2-f4", "repeats": a.repeats, "load_average": os.getloadavg(),
           "cases": {}}
    for label, name, cond, native, scen, sens, fast in cases:
        sc = get_scenario(scen)
        c0 = compile_seconds()
        first, t_first = _case(model, sc, name, cond, native, fast, sens)  # builds what the compiled loop needs
        build_s = compile_seconds() - c0
        per, comp = [], []
        for _ in range(a.repeats):
            per.append(_case(model, sc, name, cond, native, "per_sample", sens))
            comp.append(_case(model, sc, name, cond, native, fast, sens))
        rp, rc = per[0][0], comp[0][0]
        med = lambda runs, i: float(np.median([(w if i else r.wall_time_s) for r, w in runs]))  # noqa: E731
        row = {"loop_per_sample": rp.solver["loop"], "loop_auto": rc.solver["loop"], "loop_asked": fast,
               "loop_reason": rc.solver.get("loop_reason"),
               "run_s_per_sample": med(per, 1), "run_s_auto": med(comp, 1),
               "loop_s_per_sample": med(per, 0), "loop_s_auto": med(comp, 0),
               "first_run_s": t_first, "compile_s": build_s, "worst_signal_difference": _worst(rp, rc),
               "status": [rp.status, rc.status]}
        row["ratio_run"] = row["run_s_per_sample"] / row["run_s_auto"]
        row["ratio_loop"] = row["loop_s_per_sample"] / row["loop_s_auto"]
        out["cases"][label] = row
        print(f"{label:38s} loop {row['loop_per_sample']}/{row['loop_auto']:10s} run {row['run_s_per_sample']:.3f} s"
              f" / {row['run_s_auto']:.3f} s = {row['ratio_run']:.1f}x  loop {row['loop_s_per_sample']:.3f} s / "
              f"{row['loop_s_auto']:.3f} s = {row['ratio_loop']:.1f}x  build {build_s:.2f} s  "
              f"diff {row['worst_signal_difference']:.1e}" + (f"  ({row['loop_reason']})" if row["loop_reason"] else ""),
              flush=True)
    print(f"load average {out['load_average']}")
    if a.json:
        from vibctl.io import write_atomic

        text = json.dumps(out, indent=2).encode()
        write_atomic(a.json, lambda fh: fh.write(text))
    return 0


if __name__ == "__main__":
    sys.exit(main())
