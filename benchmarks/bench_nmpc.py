"""NMPC step times against do-mpc, horizon scaling, QP back ends, closed-loop ratios (see vibctl.bench.nmpc).

    python benchmarks/bench_nmpc.py [--quick]    # figures as JSON on stdout
"""
from __future__ import annotations

import argparse
import json
import sys

from vibctl.bench.nmpc import bench_nmpc
from vibctl.io import to_jsonable


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="short runs, one repeat (< 60 s; indicative figures)")
    a = ap.parse_args(argv)
    json.dump(to_jsonable(bench_nmpc(quick=a.quick)), sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
