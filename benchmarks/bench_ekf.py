"""EKF step time (and estimation quality) of vibctl's MillEKF against a plain filterpy EKF (see vibctl.bench.ekf).

    python benchmarks/bench_ekf.py [--quick]    # step-time figures as JSON
    python benchmarks/bench_ekf.py --study      # accuracy, convergence, NEES/NIS, LQR+EKF as JSON (~30 s)
"""
from __future__ import annotations

import argparse
import json
import sys

from vibctl.bench.ekf import bench_ekf, ekf_study


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="0.3 s of samples (a smoke run, not the figures)")
    ap.add_argument("--study", action="store_true", help="the estimation-quality figures instead of the timing")
    a = ap.parse_args(argv)
    json.dump(ekf_study() if a.study else bench_ekf(quick=a.quick), sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
