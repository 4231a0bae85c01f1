"""The linear closed-loop damping of one design over a grid of 10^4 plants: batched against plant by plant.

The design (``lqr-drive+ekf`` under field conditions by default: the output-feedback loop with the
estimator and both one-sample delays) is made once on csp-f2-f4; the plants draw six parameters
uniformly in 0.85..1.15 of the preset's values (``F3.K``, ``F3.J_L``, ``F3.C``, ``F2-F3.E_s``,
``F3-F4.E_s``, ``F3.mu_b``).  In the same run:

* the batched path (:func:`vibctl.analysis.closed_loop.damping_grid`): every plant trimmed by the
  mapped Newton iteration, linearized by one mapped Jacobian call, its loop stacked and the
  eigenvalues computed batched; wall time for all ``--plants``, from the design model built;
* the per-plant path (``method="per-plant"``: each plant built, trimmed, linearized and analysed by
  the single-plant functions) on the first ``--subset`` of the same plants; its wall time per plant
  scaled to the grid is the loop's time for it.

Reported: both wall times (and the grid's process CPU time, all threads), the per-plant ratio, the largest differences of zeta and frequency on the
subset, the smallest zeta of the grid and its plant, and the machine's load average.

    python benchmarks/bench_linear_grid.py [--plants 10000] [--subset 40] [--threads 2]
        [--controller lqr-drive+ekf] [--conditions field] [--json OUT.json]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

NAMES = ("F3.K", "F3.J_L", "F3.C", "F2-F3.E_s", "F3-F4.E_s", "F3.mu_b")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plants", type=int, default=10_000)
    ap.add_argument("--subset", type=int, default=40)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--controller", default="lqr-drive+ekf")
    ap.add_argument("--conditions", default="field", choices=("ideal", "field"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, metavar="OUT.json")
    a = ap.parse_args(argv)
    from vibctl.analysis.closed_loop import damping_grid
    from vibctl.plant.model import build_model
    from vibctl.plant.presets import load_preset

    model = build_model(load_preset("csp-f2-f4"))
    mill = model.mill
    nominal = [mill.stand("F3").K, mill.stand("F3").J_L, mill.stand("F3").C, mill.gap("F2-F3").E_s,
               mill.gap("F3-F4").E_s, mill.stand("F3").mu_b]
    rng = np.random.default_rng(a.seed)
    F = rng.uniform(0.85, 1.15, (a.plants, len(NAMES)))
    plants = {n: v * F[:, j] for j, (n, v) in enumerate(zip(NAMES, nominal))}
    sub = {n: v[:a.subset] for n, v in plants.items()}
    kw = dict(conditions=a.conditions)

    t0, c0 = time.perf_counter(), time.process_time()
    g = damping_grid(model, a.controller, plants, threads=a.threads, **kw)
    grid_s, grid_cpu_s = time.perf_counter() - t0, time.process_time() - c0
    t0 = time.perf_counter()
    r = damping_grid(model, a.controller, sub, method="per-plant", **kw)
    loop_s = time.perf_counter() - t0
    per_plant_s = loop_s / a.subset
    ok = np.array(g.status[:a.subset]) == "ok"
    w = int(np.nanargmin(g.zeta))
    out = {
        "controller": a.controller, "conditions": a.conditions, "preset": "csp-f2-f4", "plants": a.plants,
        "drawn": list(NAMES), "threads": a.threads,
        "grid_wall_s": grid_s, "grid_process_cpu_s": grid_cpu_s, "grid_per_plant_ms": 1e3 * grid_s / a.plants,
        "subset": a.subset, "per_plant_loop_wall_s": loop_s, "per_plant_loop_s_per_plant": per_plant_s,
        "per_plant_loop_scaled_to_grid_s": per_plant_s * a.plants,
        "speedup_per_plant": per_plant_s * a.plants / grid_s,
        "subset_status_agree": list(g.status[:a.subset]) == list(r.status),
        "subset_max_abs_dzeta": float(np.max(np.abs(g.zeta[:a.subset][ok] - r.zeta[ok]))) if ok.any() else None,
        "subset_max_rel_dfreq": float(np.max(np.abs(g.freq_hz[:a.subset][ok] / r.freq_hz[ok] - 1))) if ok.any() else None,
        "zeta_min": float(g.zeta[w]), "zeta_min_plant": {n: float(plants[n][w] / v) for n, v in zip(NAMES, nominal)},
        "zeta_median": float(np.nanmedian(g.zeta)), "unstable": int((~g.stable).sum()),
        "not_ok": int(sum(s != "ok" for s in g.status)), "trim_fallbacks": g.trim_fallbacks,
        "load_average": list(os.getloadavg()),
    }
    text = json.dumps(out, indent=1)
    print(text)
    if a.json:
        Path(a.json).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
