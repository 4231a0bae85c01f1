"""A sweep of drawn plants: plant code compiled once per mill structure against once per plant.

Runs the 6-draw Monte Carlo sweep

    vibctl sweep --preset csp-f2-f4 --scenario tail-out --controllers lqr-drive+ekf --conditions field
        --draw F3.K=uniform:0.85:1.15 --draw F3.J_L=uniform:0.85:1.15 --draws 6 --workers 1

side by side on the same machine: once with each plant's own compiled functions
(``VIBCTL_PER_PLANT_CODE=1``, the former path: C compiled for every drawn plant) and once with the
structure's functions (the default: compiled once, the plant's numbers an input).  Both start from
the same native cache, which holds the design's libraries (the EKF's, the controller's: built by a
nominal run beforehand) and no plant library of the structure path; a third run repeats the
structure path on its now warm cache.  Reported: wall time of each sweep (as the sweep reports it),
per case, the median case, the libraries each built, the ratios per-plant / structure, and whether
the rows agree.

    python benchmarks/bench_compile_once.py [--draws 6] [--json OUT.json]
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _sweep_args(draws: int, out: Path) -> list[str]:
    return ["sweep", "--preset", "csp-f2-f4", "--scenario", "tail-out", "--controllers", "lqr-drive+ekf",
            "--conditions", "field", "--draw", "F3.K=uniform:0.85:1.15", "--draw", "F3.J_L=uniform:0.85:1.15",
            "--draws", str(draws), "--workers", "1", "--out", str(out)]


def _vibctl(args: list[str], cache: Path, per_plant: bool) -> tuple[float, str]:
    env = {**os.environ, "VIBCTL_CACHE": str(cache), "PYTHONPATH": str(ROOT)}
    env.pop("VIBCTL_NO_CODEGEN", None)
    env["VIBCTL_PER_PLANT_CODE"] = "1" if per_plant else ""
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "vibctl", *args], env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"vibctl {' '.join(args[:1])} failed: {r.stderr.strip().splitlines()[-1:]}")
    return wall, r.stdout + r.stderr


def _libraries(cache: Path) -> set[str]:
    return {p.name for p in cache.glob("*.so")}


def _one(name: str, cache: Path, out: Path, draws: int, per_plant: bool) -> dict:
    before = _libraries(cache)
    wall, text = _vibctl(_sweep_args(draws, out), cache, per_plant)
    m = re.search(r"in ([0-9.]+) s on", text)
    import pandas as pd

    rows = pd.read_parquet(out / "results.parquet")
    sweep_s = float(m.group(1)) if m else float("nan")
    return {"path": name, "process_wall_s": round(wall, 2), "sweep_s": sweep_s,
            "per_case_s": round(sweep_s / draws, 3),
            "case_wall_s_median": round(float(np.median(rows["case_wall_s"])), 3),
            "libraries_built": len(_libraries(cache) - before), "rows": rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=6, help="drawn plants (default 6)")
    ap.add_argument("--json", help="also write the figures to this JSON file")
    a = ap.parse_args(argv)
    if not 1 <= a.draws <= 200:
        print(f"--draws={a.draws}: valid 1 to 200", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        base = tmp / "cache-design"
        # the design's libraries (EKF, controller) and the nominal plant's, as a user's cache holds them
        _vibctl(["simulate", "--preset", "csp-f2-f4", "--scenario", "tail-out", "--controller", "lqr-drive+ekf",
                 "--conditions", "field", "--duration", "0.05", "--out", str(tmp / "warm")], base, per_plant=True)
        shutil.copytree(base, tmp / "cache-per-plant")
        shutil.copytree(base, tmp / "cache-structure")
        per = _one("per-plant", tmp / "cache-per-plant", tmp / "s-per", a.draws, per_plant=True)
        struct = _one("structure", tmp / "cache-structure", tmp / "s-struct", a.draws, per_plant=False)
        warm = _one("structure, warm cache", tmp / "cache-structure", tmp / "s-warm", a.draws, per_plant=False)
    metric_cols = [c for c in per["rows"].columns if c.endswith(("_rms_Nm", "_Pa", "_rel", "_Nm", "_s_settle"))
                   and per["rows"][c].dtype.kind == "f"]
    diff = 0.0
    for c in metric_cols:
        x, y = struct["rows"][c].to_numpy(float), per["rows"][c].to_numpy(float)
        ok = np.isfinite(y)
        if ok.any():
            diff = max(diff, float(np.max(np.abs(x[ok] - y[ok]) / np.maximum(np.abs(y[ok]), 1e-300))))
    figures = {
        "command": "vibctl " + " ".join(_sweep_args(a.draws, Path("OUT"))),
        "runs": [{k: v for k, v in r.items() if k != "rows"} for r in (per, struct, warm)],
        "ratio_per_case_per_plant_over_structure": round(per["per_case_s"] / struct["per_case_s"], 2),
        "ratio_per_case_per_plant_over_structure_warm": round(per["per_case_s"] / warm["per_case_s"], 2),
        "ratio_case_median_per_plant_over_structure": round(per["case_wall_s_median"] / struct["case_wall_s_median"], 2),
        "rows_max_rel_diff": diff,
        "metrics_compared": len(metric_cols),
    }
    text = json.dumps(figures, indent=2)
    print(text)
    if a.json:
        Path(a.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
