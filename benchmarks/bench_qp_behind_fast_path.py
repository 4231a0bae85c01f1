"""The QP behind the NMPC's fast path: HPIPM (the default) against the condensed QP (qrqp).

    python benchmarks/bench_qp_behind_fast_path.py --seeds 0 1 2 3 4 --es nom 1.5 0.5   # about 4 min
    python benchmarks/bench_qp_behind_fast_path.py --seeds 0 1 2 3 4 --es nom 1.5 --qp hpipm   # 40 s

``nmpc-drive+ekf`` on ``csp-f2-f4``, ``tail-out``, ``conditions="field"``, designed on the nominal
model; the plant's strip modulus of both gaps as designed (``nom``) or multiplied (``1.5``,
``0.5``).  Per run and QP back end (``qp_solver=hpipm`` / ``condensed``): the status, the samples
the fast path hands to the QP solver with the wall time of each such sample's whole feedback
(fast path and corrections included) and whether it was solved, the full steps (estimator +
controller) over 1 ms after the first 10 samples, and F3's oscillation after the event.  Wall
clock on a shared machine: read the times with the load average.  Output: JSON lines on stdout.
"""
from __future__ import annotations

import argparse
import json
import time


def run(seed: int, es: str, qp_solver: str) -> dict:
    import numpy as np

    from vibctl.benchmarks.nmpc import _osc, full_step_times
    from vibctl.controllers.nmpc.rti import RTISolver
    from vibctl.model import build_model
    from vibctl.presets import load_preset
    from vibctl.scenarios import get_scenario

    pre = load_preset("csp-f2-f4")
    po = None if es == "nom" else {f"{g.name}.E_s": float(es) * g.E_s for g in pre.gaps}
    rec = []
    orig = RTISolver.feedback

    def timed(self, zh0):
        t0 = time.perf_counter()
        u, ok = orig(self, zh0)
        if not self._lq:
            rec.append((time.perf_counter() - t0, bool(ok)))
        return u, ok

    RTISolver.feedback = timed
    try:
        sc = get_scenario("tail-out")
        t, r = full_step_times(build_model(pre), sc, f"nmpc-drive+ekf:qp_solver={qp_solver}", conditions="field",
                               seed=seed, plant_overrides=po)
    finally:
        RTISolver.feedback = orig
    tq = [a * 1e3 for a, _ in rec]
    return {"qp_solver": qp_solver, "seed": seed, "E_s": es, "status": r.status, "qp_samples": len(rec),
            "qp_unsolved": sum(1 for _, ok in rec if not ok),
            "qp_sample_ms_median": float(np.median(tq)) if tq else 0.0, "qp_sample_ms_max": max(tq, default=0.0),
            "overruns": int((t[10:] > 1e-3).sum()), "step_ms_max": float(t[10:].max() * 1e3),
            "F3_osc_after_Nm": _osc(r, sc)[0]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--es", nargs="+", default=["nom"], help="strip-modulus factors of the plant, or nom")
    ap.add_argument("--qp", nargs="+", default=["ipm", "hpipm", "condensed"], choices=["ipm", "hpipm", "condensed"],
                    help="QP back ends behind the fast path")
    a = ap.parse_args()
    for es in a.es:
        for seed in a.seeds:
            for q in a.qp:
                print(json.dumps(run(seed, es, q)), flush=True)


if __name__ == "__main__":
    main()
