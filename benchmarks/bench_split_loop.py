"""The split loop against the per-sample loop: a controller whose sample needs Python, in the same process.

Case: ``csp-f2-f4`` ``tail-out`` (2 s, 2000 samples), ``conditions="field"``, seed 0, by default
``nmpc-drive+ekf`` (the NMPC's active-set logic has no compiled sample).  Each round runs the case on
``loop="per_sample"`` and on ``loop="auto"`` (the split loop: per sample one compiled call up to the
controller's command and one after it, :mod:`vibctl.loop.split`), alternated, after a warm-up run of
each (code loading, the split functions built).  Reported per loop: the median and the fastest run
(``simulate`` from call to return) and loop (``SimResult.wall_time_s``), the process's CPU time of the
run; the ratios per-sample / split of each; whether the two records are equal bit for bit (the
signals that differ); where the split loop's time went (``solver["loop_<part>_s"]``: set-up, building,
the compiled calls, the event detection, the controller's call, the record) and, from that, the
ratio the loop could reach at most with its controller as it is: the per-sample loop's time over the
controller's own (every other part of a sample free).

    python benchmarks/bench_split_loop.py [--repeats 5] [--controllers nmpc-drive+ekf] [--json OUT.json]

Measured: see benchmarks/README.md (the split loop's section).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
import warnings

import numpy as np

PARTS = ("setup", "build", "chunks", "detect", "controller", "record")  # solver["loop_<part>_s"] of the split loop


def _run(model, sc, name, loop):
    from vibctl.loop.simulate import simulate
    from vibctl.registry import make_controller

    ctrl, est = make_controller(name)
    c0, t0 = time.process_time(), time.perf_counter()
    r = simulate(model, sc, ctrl, est, conditions="field", seed=0, loop=loop)
    return r, time.perf_counter() - t0, time.process_time() - c0


def measure(name: str, repeats: int) -> dict:
    """The case's figures (see the module docstring) for controller ``name``."""
    from vibctl.loop.scenarios import get_scenario
    from vibctl.plant.model import build_model
    from vibctl.plant.presets import load_preset

    warnings.filterwarnings("ignore")  # the scenario's span warnings
    model = build_model(load_preset("csp-f2-f4"))
    sc = get_scenario("tail-out")
    for loop in ("per_sample", "auto"):
        _run(model, sc, name, loop)  # warm-up
    runs = {"per_sample": [], "auto": []}
    for _ in range(repeats):
        for loop in runs:
            runs[loop].append(_run(model, sc, name, loop))
    out = {}
    for loop, rs in runs.items():
        r = rs[0][0]
        out[loop] = {"loop": r.solver["loop"], "chunk": r.solver.get("loop_chunk"),
                     "chunk_reason": r.solver.get("loop_chunk_reason"), "status": r.status,
                     "run_s_median": statistics.median(w for _, w, _ in rs), "run_s_fastest": min(w for _, w, _ in rs),
                     "loop_s_median": statistics.median(x.wall_time_s for x, _, _ in rs),
                     "loop_s_fastest": min(x.wall_time_s for x, _, _ in rs),
                     "cpu_s_median": statistics.median(c for _, _, c in rs)}
    a, b = runs["per_sample"][0][0], runs["auto"][0][0]
    out["signals_differing"] = sorted(k for k, v in a.signals.items()
                                      if not np.array_equal(v, b.signals[k], equal_nan=True))
    out["samples"] = int(a.t.size - 1)
    ps, sp = out["per_sample"], out["auto"]
    for k in ("run_s_median", "run_s_fastest", "loop_s_median", "loop_s_fastest", "cpu_s_median"):
        out[f"ratio_{k}"] = ps[k] / sp[k]
    sp["seconds"] = {p: statistics.median(x.solver.get(f"loop_{p}_s", float("nan")) for x, _, _ in runs["auto"])
                     for p in PARTS}
    out["ratio_bound_loop"] = ps["loop_s_median"] / sp["seconds"]["controller"]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--controllers", default="nmpc-drive+ekf")
    ap.add_argument("--json", default=None, metavar="OUT.json")
    a = ap.parse_args(argv)
    if a.repeats < 1:
        print("bench_split_loop: --repeats must be an integer >= 1", file=sys.stderr)
        return 2
    names = [n.strip() for n in a.controllers.split(",") if n.strip()]
    from vibctl.registry import CONTROLLER_NAMES

    bad = [n for n in names if n not in CONTROLLER_NAMES]
    if bad or not names:
        print(f"bench_split_loop: --controllers {a.controllers!r}: valid names are {', '.join(CONTROLLER_NAMES)}",
              file=sys.stderr)
        return 2
    doc = {"preset": "csp-f2-f4", "scenario": "tail-out", "conditions": "field", "repeats": a.repeats,
           "load_average_start": os.getloadavg(), "cases": {}}
    for name in names:
        m = doc["cases"][name] = measure(name, a.repeats)
        ps, sp = m["per_sample"], m["auto"]
        print(f"{name}: per-sample run {ps['run_s_median']:.3f} s (fastest {ps['run_s_fastest']:.3f}) loop "
              f"{ps['loop_s_median']:.3f} s (fastest {ps['loop_s_fastest']:.3f}) | {sp['loop']}/{sp['chunk']} run "
              f"{sp['run_s_median']:.3f} s (fastest {sp['run_s_fastest']:.3f}) loop {sp['loop_s_median']:.3f} s "
              f"(fastest {sp['loop_s_fastest']:.3f}) | ratio run {m['ratio_run_s_median']:.2f}x (fastest "
              f"{m['ratio_run_s_fastest']:.2f}x) loop {m['ratio_loop_s_median']:.2f}x (fastest "
              f"{m['ratio_loop_s_fastest']:.2f}x) cpu {m['ratio_cpu_s_median']:.2f}x | signals differing: "
              f"{len(m['signals_differing'])}", flush=True)
        print("  split loop's time: " + ", ".join(f"{p} {sp['seconds'][p]:.3f}" for p in PARTS)
              + f" s; at most {m['ratio_bound_loop']:.2f}x with the controller as it is", flush=True)
    doc["load_average_end"] = os.getloadavg()
    print(f"load average {doc['load_average_start']} -> {doc['load_average_end']}")
    if a.json:
        from vibctl.io import write_atomic

        text = json.dumps(doc, indent=2).encode()
        write_atomic(a.json, lambda fh: fh.write(text))
    return 0


if __name__ == "__main__":
    sys.exit(main())
