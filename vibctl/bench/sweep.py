"""Sweep scaling figure: the same sweep on 1 and on 2 Dask workers, in one run (docs/targets.md).

The sweep: preset ``csp-f2-f4``, scenario ``tail-out`` (2 s), controllers ``pi`` and
``lqr-drive``, plant mismatch ``F3.K`` x 0.85..1.15 (design nominal) under ideal conditions;
6 points (quick: 3) x 2 controllers.  Nothing is stored (every case computed both times) and the
workers run the CasADi functions interpreted (``codegen=False``), so no C compilation per distinct
plant is in the figure; the workers import the simulation stack during start-up, which is
reported apart (``startup_s``) as the sweep's ``wall_s`` runs from the first case submitted to
the last result.

``sweep_speedup_2_workers`` = wall on 1 worker / wall on 2 workers (target >= 1.6);
``sweep_case_s_median`` the median wall time of one case on a worker (closed loop, metrics and
controller design; the per-worker model cache keeps model build out of it), ``_2_workers`` the
same in the 2-worker run, ``sweep_case_cpu_s_median`` its CPU time, and
``sweep_parallelism_2_workers`` the case-seconds per wall second of the 2-worker run (2.0: both
workers busy all the time).  On a shared 2-core machine other load takes from the second core
(the per-case wall time then grows with the number of workers): read the figure with the load
average.
"""
from __future__ import annotations

import os

from vibctl.studies.sweep import build_cases, parse_vary, run_study, StudySpec

__all__ = ["bench_sweep", "sweep_spec", "TARGET_SPEEDUP"]

TARGET_SPEEDUP = 1.6


def sweep_spec(quick: bool = False):
    """The benchmark sweep (see the module docstring)."""
    n = 3 if quick else 6
    return StudySpec("csp-f2-f4", "tail-out", ["pi", "lqr-drive"], vary=[parse_vary(f"F3.K=0.85:1.15:{n}")],
                     duration=1.4 if quick else None)  # quick: 0.4 s windows either side of the tail-out


def bench_sweep(quick: bool = False) -> dict:
    """Run the benchmark sweep on 1 and on 2 LocalCluster workers; return the figures.

    Parameters
    ----------
    quick : 3 grid points and 1.4 s runs (a smoke run; the speed-up of so short a sweep is dominated
        by scheduling and is not the figure).

    Returns
    -------
    dict
        ``sweep_speedup_2_workers``, ``sweep_wall_s_1_worker``, ``sweep_wall_s_2_workers``,
        ``sweep_case_s_median``, ``sweep_cases``, ``sweep_startup_s_2_workers``, ``targets``,
        ``details`` (both summaries, load average).
    """
    cases = build_cases(sweep_spec(quick))
    runs = {}
    for n in (1, 2):
        res = run_study(cases, None, workers=n, codegen=False, report=False, progress=False)
        runs[n] = res.summary
        # the same numbers on both engines: a case is a pure function of its inputs
        runs[n]["_osc"] = res.table["after.F3.shaft_torque_osc_rms_Nm"].round(6).tolist()
    identical = runs[1].pop("_osc") == runs[2].pop("_osc")
    speedup = runs[1]["wall_s"] / runs[2]["wall_s"] if runs[2]["wall_s"] > 0 else float("nan")
    return {
        "sweep_speedup_2_workers": speedup,
        "sweep_wall_s_1_worker": runs[1]["wall_s"],
        "sweep_wall_s_2_workers": runs[2]["wall_s"],
        "sweep_case_s_median": runs[1]["per_case_s_median"],
        "sweep_cases": len(cases),
        "sweep_startup_s_2_workers": runs[2]["startup_s"],
        "sweep_case_s_median_2_workers": runs[2]["per_case_s_median"],
        "sweep_case_cpu_s_median": runs[1]["per_case_cpu_s_median"],
        "sweep_parallelism_2_workers": runs[2]["parallelism"],
        "targets": {"sweep_speedup_2_workers": {"target": f">= {TARGET_SPEEDUP:g}", "value": speedup,
                                                "met": bool(speedup >= TARGET_SPEEDUP)}},
        "details": {"summary_1_worker": runs[1], "summary_2_workers": runs[2], "results_identical": identical,
                    "quick": quick, "cpus": os.cpu_count(),
                    "load_average_1_5_15min": list(os.getloadavg()) if hasattr(os, "getloadavg") else None},
    }
