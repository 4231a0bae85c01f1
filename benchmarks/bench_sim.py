"""Simulation speed and accuracy figures of vibctl (see benchmarks/README.md).

    python benchmarks/bench_sim.py [--quick] [--json]     # simulation figures only, printed
    python benchmarks/bench_sim.py --out DIR [--quick]    # every suite -> DIR/bench.json (= vibctl bench)
"""
from __future__ import annotations

import argparse
import json
import math
import sys

from vibctl.bench import run_benchmarks
from vibctl.bench.simulation import TARGETS, bench_simulation
from vibctl.io import to_jsonable


def _fmt(v) -> str:
    if isinstance(v, float) and math.isfinite(v):
        return f"{v:.4g}"
    return str(v)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="1 s runs, one repeat (a smoke run, not the figures)")
    ap.add_argument("--out", help="run every suite and write DIR/bench.json")
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    a = ap.parse_args(argv)
    res = run_benchmarks(a.out, quick=a.quick) if a.out else to_jsonable(bench_simulation(quick=a.quick))
    if a.json:
        print(json.dumps(res, indent=2))
        return 0
    for k, v in res.items():
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            tgt = TARGETS.get(k)
            mark = "" if tgt is None else f"   target {tgt[0]} {tgt[1]:g}: {'met' if res['targets'][k]['met'] else 'NOT met'}"
            print(f"{k:45s} {_fmt(v):>12s}{mark}")
    for name, suite in res.get("suites", {}).items():
        for key in ("missing", "error"):
            if key in suite:
                print(f"suite {name}: {key}: {suite[key]}")
    if a.out:
        print(f"-> {a.out}/bench.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
