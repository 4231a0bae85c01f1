"""A Monte Carlo study of ``lqr-drive+ekf`` under field conditions: its rate on local Dask workers and
where a case's time goes.

Runs, through the public sweep path (:func:`vibctl.studies.sweep.run_study`, the same as)

    vibctl sweep --preset csp-f2-f4 --scenario tail-out --controllers lqr-drive+ekf --conditions field
        --draw F3.K=uniform:0.85:1.15 --draw F3.J_L=uniform:0.85:1.15 --draw F3.C=uniform:0.85:1.15
        --draw F2-F3.E_s=uniform:0.85:1.15 --draw F3-F4.E_s=uniform:0.85:1.15
        --draw F3.mu_b=uniform:0.85:1.15 --draws N --workers 2 [--loop compiled] --out DIR

and reports its wall time and cases per second (``summary.json``'s ``wall_s`` and ``cases_per_s``,
and the command's whole wall time with the cluster's start-up and the result files), what each
worker compiled after its first case (native libraries and compiled-loop seconds), the median case
on a worker, the Dask overhead per case (worker-seconds per case not spent in a case) and the load
average.  Then it profiles ``--profile-cases`` of the same cases in this process (cProfile, after one
case that loads and builds what a worker's first case does) and splits a case's time into: the
plant's build, the trim and run set-up, the design (controller and estimator made and reset, and the
designs at new strip configurations during the run), the loop, the record (outputs, events), the
metrics and the row.  The profiler slows the per-sample Python most: the split's fractions are the
profiled run's, the rate is the study's own.

    python benchmarks/bench_monte_carlo.py [--cases 10000] [--workers 2] [--loop auto|per_sample|compiled]
        [--profile-cases 8] [--out DIR] [--json OUT.json]
"""
from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

NAMES = ("F3.K", "F3.J_L", "F3.C", "F2-F3.E_s", "F3-F4.E_s", "F3.mu_b")
PRESET, SCENARIO, CONTROLLER = "csp-f2-f4", "tail-out", "lqr-drive+ekf"


def _spec(n: int, loop: str):
    from vibctl.studies.sweep import StudySpec, parse_draw

    return StudySpec(PRESET, SCENARIO, [CONTROLLER], draws=[parse_draw(f"{n_}=uniform:0.85:1.15") for n_ in NAMES],
                     n_draws=n, conditions="field", loop=loop)


def command(n: int, workers: int, loop: str, out: str) -> str:
    """The ``vibctl sweep`` command of the study."""
    draws = " ".join(f"--draw {n_}=uniform:0.85:1.15" for n_ in NAMES)
    lp = f" --loop {loop}" if loop != "auto" else ""
    return (f"vibctl sweep --preset {PRESET} --scenario {SCENARIO} --controllers {CONTROLLER} --conditions field "
            f"{draws} --draws {n} --workers {workers}{lp} --out {out}")


def study(n: int, workers: int, loop: str, out: Path) -> dict:
    """The study on a LocalCluster of ``workers``: its summary and the command's figures."""
    import pandas as pd

    from vibctl.studies.sweep import run_study

    load0 = os.getloadavg()
    t0 = time.perf_counter()
    res = run_study(_spec(n, loop), out, workers=workers, progress=False)
    total = time.perf_counter() - t0
    s = res.summary
    df = pd.read_parquet(out / "results.parquet")
    case_s = df["case_wall_s"].to_numpy(float)
    per_worker = df.groupby("worker_pid", observed=True)["case_wall_s"].agg(["count", "sum"])
    wall = float(s["wall_s"])
    return {
        "cases": int(s["computed"]), "failed": int(s["failed"]), "status": df["status"].astype(str).value_counts().to_dict(),
        "wall_s": wall, "cases_per_s": s["cases_per_s"], "command_wall_s": total, "startup_s": float(s["startup_s"]),
        "files_s": total - float(s["startup_s"]) - wall,  # table, parquet, csv, summary, report after the last case
        "batch_size": s.get("batch_size"), "worker_compiles": s.get("worker_compiles"),
        "builds_after_first_case": s.get("builds_after_first_case"),
        "compile_s_after_first_case": None if not s.get("worker_compiles") else
        float(sum(f["compile_s_after"] for f in s["worker_compiles"])),
        "case_s_median": float(np.median(case_s)), "case_s_mean": float(np.mean(case_s)),
        "case_cpu_s_median": float(df["case_cpu_s"].median()),
        "case_cpu_s_mean": float(df["case_cpu_s"].mean()),
        # what the workers would do on free cores: one case per CPU-second of a case on each (a bound
        # from the cases' own CPU time; on a loaded machine the wall rate is below it)
        "cpu_bound_cases_per_s": float(workers / df["case_cpu_s"].mean()),
        "sim_wall_s_median": float(df["sim_wall_s"].median()),
        # worker-seconds per case that no case used: Dask's task handling, results, idle ends
        "dask_overhead_s_per_case": float((workers * wall - case_s.sum()) / max(len(case_s), 1)),
        "cases_per_worker": per_worker["count"].astype(int).tolist(),
        "load_average_before": load0, "load_average_after": os.getloadavg(),
        "parallelism": s.get("parallelism"),
    }


def _cum(st: pstats.Stats, file_end: str, func: str, callers_in: tuple = ()) -> float:
    """Cumulative seconds of the functions ``func`` of files ending ``file_end`` (only the calls from
    callers whose file ends with one of ``callers_in``, when given)."""
    total = 0.0
    for (fn, _line, name), (_cc, _nc, _tt, ct, callers) in st.stats.items():
        if name != func or not fn.endswith(file_end):
            continue
        if not callers_in:
            total += ct
        else:
            total += sum(v[3] for (cf, _l, _n), v in callers.items() if cf.endswith(callers_in))
    return total


def _cum_from(st: pstats.Stats, file_part: str, func: str, caller_func: str) -> float:
    """Cumulative seconds of ``func`` in files containing ``file_part``, from callers named ``caller_func``."""
    total = 0.0
    for (fn, _line, name), (_cc, _nc, _tt, _ct, callers) in st.stats.items():
        if name == func and file_part in fn:
            total += sum(v[3] for (_cf, _l, cn), v in callers.items() if cn == caller_func)
    return total


def split(n: int, loop: str, k: int) -> dict:
    """The time split of ``k`` cases (of the study's draws) profiled in this process, after one unprofiled."""
    from vibctl.studies.sweep import build_cases, run_case

    cases = build_cases(_spec(max(n, k + 1), loop))[:k + 1]
    first = run_case(cases[0])  # loads and builds what a worker's first case does
    if first["status"] == "error":
        raise SystemExit(f"the first case failed: {first['error']}")
    pr = cProfile.Profile()
    t0 = time.perf_counter()
    pr.enable()
    rows = [run_case(c) for c in cases[1:]]
    pr.disable()
    wall = time.perf_counter() - t0
    st = pstats.Stats(pr)
    sim = "vibctl/loop/simulate.py"
    loop_s = _cum(st, sim, "_run_samples") + _cum(st, "vibctl/loop/compiled.py", "run_compiled")
    # designs during the run: a new strip configuration's trim and design (the LQR's gain scheduling)
    design_in_loop = _cum_from(st, "vibctl/controllers/", "design_at", "_reschedule") + \
        _cum_from(st, "vibctl/plant/trim.py", "solve_trim", "_reschedule")
    est_reset_in_loop = _cum_from(st, "vibctl/estimation/", "reset", "run_compiled") + \
        _cum_from(st, "vibctl/estimation/", "reset", "_run_samples")
    ctrl_reset = _cum_from(st, "vibctl/controllers/", "reset", "simulate")
    make = _cum(st, "vibctl/registry.py", "make_controller")
    plant = _cum(st, sim, "plant_model")
    simulate_s = _cum(st, sim, "run", callers_in=("vibctl/studies/runner.py",))  # simulate's BLAS wrapper
    run_case_s = _cum(st, "vibctl/studies/runner.py", "run_case")
    metrics = _cum(st, "vibctl/analysis/metrics.py", "compute_metrics")
    row = _cum(st, "vibctl/studies/runner.py", "_flatten")
    setup = simulate_s - plant - ctrl_reset - loop_s
    # simulate's time after the loop is the record; before it, set-up: split them by the set-up's parts
    setup_parts = sum(_cum_from(st, p, f, "simulate") for p, f in (
        ("vibctl/loop/conditions.py", "__init__"), ("vibctl/loop/sensors.py", "__init__"),
        ("vibctl/loop/faults.py", "__init__"), ("vibctl/loop/scenarios.py", "schedule"),
        ("vibctl/loop/scenarios.py", "times"), (sim, "check_run_args"), (sim, "setup_torque_steps"),
        ("vibctl/loop/faults.py", "break_strip"), ("vibctl/loop/compiled.py", "unsupported")))
    record = setup - setup_parts
    parts = {
        "plant_build_s": plant,
        "trim_and_setup_s": setup_parts,
        "design_s": make + ctrl_reset + design_in_loop + est_reset_in_loop,
        "loop_s": loop_s - design_in_loop - est_reset_in_loop,
        "record_s": record,
        "metrics_s": metrics,
        "row_s": row,
    }
    parts["other_s"] = run_case_s - sum(parts.values())
    per = {key: v / k for key, v in parts.items()}
    return {"profiled_cases": k, "profiled_wall_s_per_case": wall / k, "per_case_s": per,
            "fraction": {key: v / max(run_case_s, 1e-12) for key, v in parts.items()},
            "statuses": [r["status"] for r in rows]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", type=int, default=10000, help="Monte Carlo draws (cases; default 10000)")
    ap.add_argument("--workers", type=int, default=2, help="LocalCluster processes (default 2)")
    ap.add_argument("--loop", choices=("auto", "per_sample", "compiled"), default="auto", help="the cases' sample loop")
    ap.add_argument("--profile-cases", type=int, default=8, help="cases profiled in this process for the split (0: none)")
    ap.add_argument("--out", default=None, help="the study's folder (default: a temporary one, removed)")
    ap.add_argument("--json", default=None, metavar="FILE", help="write the figures as JSON")
    a = ap.parse_args(argv)
    if a.cases < 1 or a.workers < 1 or a.profile_cases < 0:
        ap.error("--cases and --workers must be >= 1, --profile-cases >= 0")
    tmp = None
    out = Path(a.out) if a.out else Path(tmp := tempfile.mkdtemp(prefix="vibctl-mc-"))
    try:
        res = {"command": command(a.cases, a.workers, a.loop, str(out)), "loop": a.loop, "cpu_count": os.cpu_count()}
        res["study"] = study(a.cases, a.workers, a.loop, out)
        if a.profile_cases:
            res["split"] = split(a.cases, a.loop, a.profile_cases)
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
    s = res["study"]
    print(res["command"])
    print(f"{s['cases']} cases ({s['failed']} failed; {s['status']}) in {s['wall_s']:.1f} s on {a.workers} workers: "
          f"{s['cases_per_s']:.3f} cases/s (command {s['command_wall_s']:.1f} s: start-up {s['startup_s']:.1f} s, "
          f"files {s['files_s']:.1f} s); batch {s['batch_size']} cases per task")
    print(f"median case {s['case_s_median']:.3f} s (cpu {s['case_cpu_s_median']:.3f} s, loop {s['sim_wall_s_median']:.3f} s); "
          f"cases per CPU-second of the workers' cases x {a.workers}: {s['cpu_bound_cases_per_s']:.3f} cases/s; "
          f"Dask overhead {s['dask_overhead_s_per_case'] * 1e3:.1f} ms per case; parallelism {s['parallelism']:.2f}")
    for f in s["worker_compiles"] or []:
        print(f"worker {f['pid']}: {f['cases']} cases; first case {f['builds_first']} libraries, "
              f"{f['compile_s_first']:.2f} s loop build; after it {f['builds_after']} libraries, "
              f"{f['compile_s_after']:.2f} s loop build")
    print(f"load average before {s['load_average_before']}, after {s['load_average_after']}")
    if "split" in res:
        sp = res["split"]
        print(f"split of {sp['profiled_cases']} profiled cases ({sp['profiled_wall_s_per_case']:.3f} s each under the profiler):")
        for key, v in sp["per_case_s"].items():
            print(f"  {key[:-2]:18s} {v * 1e3:8.1f} ms  {sp['fraction'][key] * 100:5.1f} %")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=2, default=float) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
