"""Sweep scaling: the same sweep on 1 and 2 Dask workers in one run (see vibctl/bench/sweep.py).

    python benchmarks/bench_sweep.py [--quick] [--json]
"""
from __future__ import annotations

import argparse
import json

from vibctl.bench.sweep import bench_sweep
from vibctl.io import to_jsonable


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="3 points, 1.4 s runs (smoke run, not the figure)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    res = to_jsonable(bench_sweep(quick=a.quick))
    if a.json:
        print(json.dumps(res, indent=2))
        return 0
    for k, v in res.items():
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            print(f"{k:32s} {v:10.4g}")
    t = res["targets"]["sweep_speedup_2_workers"]
    print(f"target {t['target']}: {'met' if t['met'] else 'NOT met'}; load average "
          f"{res['details']['load_average_1_5_15min']}; identical results: {res['details']['results_identical']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
