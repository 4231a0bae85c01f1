"""The QP behind the NMPC's fast path: the interior point (the default), HPIPM and the condensed QP.

    python benchmarks/bench_qp_behind_fast_path.py --seeds 0 1 2 3 4 --es nom 1.5 0.5   # about 5 min
    python benchmarks/bench_qp_behind_fast_path.py --seeds 0 1 2 3 4 --es nom 1.5 --qp ipm hpipm   # 1 min
    python benchmarks/bench_qp_behind_fast_path.py --seeds 0 1 2 3 4 --es nom 1.5 0.5 --alone   # 2 min

``nmpc-drive+ekf`` on ``csp-f2-f4``, ``tail-out``, ``conditions="field"``, designed on the nominal
model; the plant's strip modulus of both gaps as designed (``nom``) or multiplied (``1.5``,
``0.5``).  Per run and QP back end (``qp_solver=hpipm`` / ``condensed``): the status, the samples
the fast path hands to the QP solver with the wall time of each such sample's whole feedback
(fast path and corrections included) and whether it was solved, the full steps (estimator +
controller) over 1 ms after the first 10 samples, and F3's oscillation after the event.  Wall
clock on a shared machine: read the times with the load average.  Output: JSON lines on stdout.

``--alone``: the QPs themselves, side by side on the same data.  The default design runs; every
QP the fast path hands on is kept (the prepared data and the state) and, after the run, solved
by the interior point (``qp_solver=ipm``: its compiled function) and by HPIPM (the design's
settings: 1e-8 in ``speed_abs``, mu0 1e3, on the QP without the exogenous states, the reduction
included in both), alternately, 5 times each; per run the medians over the QPs of each QP's
fastest solve, the largest, the iterations and the largest difference of the first inputs where
both solved the QP.
"""
from __future__ import annotations

import argparse
import json
import time


def run(seed: int, es: str, qp_solver: str) -> dict:
    import numpy as np

    from vibctl.bench.nmpc import _osc, full_step_times
    from vibctl.controllers.nmpc.rti import RTISolver
    from vibctl.plant.model import build_model
    from vibctl.plant.presets import load_preset
    from vibctl.loop.scenarios import get_scenario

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


def alone(seed: int, es: str, repeats: int = 5) -> dict:
    import numpy as np

    from vibctl.bench.nmpc import full_step_times
    from vibctl.controllers.nmpc.rti import RTISolver, qp_output_solved
    from vibctl.plant.model import build_model
    from vibctl.plant.presets import load_preset
    from vibctl.loop.scenarios import get_scenario

    pre = load_preset("csp-f2-f4")
    po = None if es == "nom" else {f"{g.name}.E_s": float(es) * g.E_s for g in pre.gaps}
    qps, solver = [], []
    orig = RTISolver.feedback

    def kept(self, zh0):
        data = self.data.copy()
        u, ok = orig(self, zh0)
        if not self._lq:
            qps.append((data, zh0.copy()))
            solver[:] = [self]
        return u, ok

    RTISolver.feedback = kept
    try:
        full_step_times(build_model(pre), get_scenario("tail-out"), "nmpc-drive+ekf", conditions="field", seed=seed,
                        plant_overrides=po)
    finally:
        RTISolver.feedback = orig
    if not qps:
        return {"seed": seed, "E_s": es, "qps": 0}
    ipm = solver[0]
    ocp, nu = ipm.ocp, ipm.ocp.pm.nu
    hp = RTISolver(ocp, "hpipm", hpipm_mode="speed_abs", iter_max=50, tol=1e-8, hpipm_mu0=1e3)
    f = ipm._ipm
    t_i, t_h, it_i, it_h, du, bad_i, bad_h = [], [], [], [], [], 0, 0
    for data, zh0 in qps:
        ipm.data[:] = data
        hp.data[:] = data
        dx0 = zh0 - hp.wbar[:ocp.nzh]
        f.inputs[1][:] = zh0
        ti, th = [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            f.run()
            ti.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            hp.qp.load()
            st = hp.qp.solve(dx0)
            th.append(time.perf_counter() - t0)
        out = f.outputs[0]
        ok_i = qp_output_solved(out, nu)
        bad_i += not ok_i
        bad_h += st != 0
        t_i.append(min(ti) * 1e6)
        t_h.append(min(th) * 1e6)
        it_i.append(int(out[nu + 1]))
        it_h.append(int(hp.qp.iterations))
        if ok_i and st == 0:  # the first inputs compared where both solved the QP
            u_h = ocp.Du * (hp.wbar[ipm._iu] + hp.qp.u0()[:nu])
            du.append(float(np.abs(out[:nu] - u_h).max()))
    return {"seed": seed, "E_s": es, "qps": len(qps), "ipm_unsolved": bad_i, "hpipm_unsolved": bad_h,
            "ipm_us_median": float(np.median(t_i)), "ipm_us_max": max(t_i),
            "hpipm_us_median": float(np.median(t_h)), "hpipm_us_max": max(t_h),
            "ipm_iterations_median": float(np.median(it_i)), "ipm_iterations_max": max(it_i),
            "hpipm_iterations_median": float(np.median(it_h)), "hpipm_iterations_max": max(it_h),
            "max_abs_diff_u0_Nm": max(du, default=0.0)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--es", nargs="+", default=["nom"], help="strip-modulus factors of the plant, or nom")
    ap.add_argument("--qp", nargs="+", default=["ipm", "hpipm", "condensed"], choices=["ipm", "hpipm", "condensed"],
                    help="QP back ends behind the fast path")
    ap.add_argument("--alone", action="store_true", help="the QPs alone: the interior point and HPIPM on the same data")
    a = ap.parse_args()
    for es in a.es:
        for seed in a.seeds:
            if a.alone:
                print(json.dumps(alone(seed, es)), flush=True)
                continue
            for q in a.qp:
                print(json.dumps(run(seed, es, q)), flush=True)


if __name__ == "__main__":
    main()
