"""Robustness studies: the same closed-loop case over a grid or random draws, on Dask distributed.

A study is a list of :class:`Case` objects, each a pure function of its inputs (preset, design
overrides, plant overrides, scenario, controller, conditions, faults, sensors, seed, duration,
sample time).  :func:`run_study` ships every case that is not stored yet to a Dask worker
(a :class:`~distributed.LocalCluster` by default, or an existing cluster given by its scheduler
address), where :func:`run_case` builds the design model (cached per worker, so model build and
native-code compilation are paid once per worker and design, not per case), the controller and
estimator, runs :func:`vibctl.loop.simulate.simulate` and returns one flat row of headline metrics.
Several cases go to one Dask task (:func:`~vibctl.studies.runner.batch_size`), a worker keeps the
controllers it made per design model (their designs per operating point), and the study's own
cluster is closed workers first (:func:`~vibctl.studies.runner.close_cluster`).

Nothing is lost: each finished case (a failed one too) is stored atomically as
``DIR/cases/<hash>.json``, keyed by a hash of its inputs, as soon as its result arrives; a rerun
computes only what is missing.  The table of all rows is written as ``DIR/results.parquet`` and
``DIR/results.csv``, the bookkeeping as ``DIR/summary.json`` and the robustness plots as
``DIR/report.html`` (:mod:`vibctl.reports.study`).

Grid factors multiply the plant's value of a parameter (model mismatch: the design stays
nominal); ``vary_design`` factors change the design model as well (an operating-point study).

:func:`linear_study` (``vibctl sweep --linear``) runs no case: per plant of the same grid or draws it
reports the damping of the pivot's torsional mode in each design's linear closed loop, batched in this
process (:func:`vibctl.analysis.closed_loop.damping_grid`).

Its parts: :mod:`~vibctl.studies.spec` (the specification and its parsers),
:mod:`~vibctl.studies.cases` (the cases it expands to), :mod:`~vibctl.studies.runner` (a case on a
Dask worker, the cluster), :mod:`~vibctl.studies.store` (the stored cases, the table, the result
files), :mod:`~vibctl.studies.linear` (the linear mode); their public names are importable from here.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from vibctl.io import to_jsonable
from vibctl.plant.params import ParameterError, parse_overrides
from vibctl.plant.presets import load_preset
from vibctl.progress import progress_bar
from vibctl.registry import split_controller_list
# the parts of a study, their public names also importable from here
from vibctl.studies.cases import Case, build_cases, case_command, code_fingerprint
from vibctl.studies.linear import LINEAR_MAX_PLANTS, linear_study
from vibctl.studies.runner import (HANDSHAKE_TIMEOUT_S, batch_size, check_scheduler, close_cluster,  # noqa: F401
                                   connect_cluster, one_line, run_case, run_cases, worker_figures, worker_setup)
from vibctl.studies.spec import (MAX_CASES, SENSOR_PREFIX, Draw, JointDraw, StudySpec, Vary,  # noqa: F401
                                 load_draw_from, parse_draw, parse_vary)
from vibctl.studies.store import (COUNT_COLUMNS, HEADLINE, StudyResult, case_doc, load_case,  # noqa: F401
                                  store_case, study_table, typed_table, write_outputs)

__all__ = ["Vary", "Draw", "JointDraw", "load_draw_from", "Case", "StudySpec", "parse_vary", "parse_draw",
           "build_cases", "run_case", "run_cases", "run_study", "StudyResult", "case_command", "code_fingerprint", "HEADLINE",
           "COUNT_COLUMNS", "typed_table", "linear_study", "LINEAR_MAX_PLANTS"]

DEFAULT_PASS_RATIO = 0.5  # pass/fail maps: ratio to the baseline at most this (docs/targets.md, mismatch)


def _progress(total: int, initial: int):
    return progress_bar(total, desc="sweep", initial=initial, unit="case")


def run_study(spec: StudySpec | list, out=None, *, workers: int | None = None, scheduler: str | None = None,
              baseline: str | None = None, retry_failed: bool = False, codegen: bool = True,
              pass_ratio: float = DEFAULT_PASS_RATIO, report: bool = True, progress: bool = True,
              client=None) -> StudyResult:
    """Run every case of ``spec`` that is not stored yet, on Dask; collect the table.

    Parameters
    ----------
    spec : StudySpec, or a list of :class:`Case` built by :func:`build_cases`.
    out : folder for ``cases/``, ``results.parquet``, ``results.csv``, ``summary.json`` and
        ``report.html`` (None: nothing stored, every case computed).
    workers : processes of the :class:`~distributed.LocalCluster` (default: the CPU count).
    scheduler : ``tcp://HOST:PORT`` of an existing cluster (``dask scheduler`` / ``dask worker``).
    baseline : controller the ``ratio`` columns divide by, on the same plant (default ``pi`` when it
        is among the controllers; a name not among them is an error).
    retry_failed : recompute stored cases whose status is ``error``.
    codegen : compile CasADi functions to native code on the workers (default). ``False`` runs them
        interpreted: no C compilation per distinct plant (seconds each), per-sample cost of the
        PI/LQR/EKF loops about the same, NMPC steps slower.
    pass_ratio : the ratio to the baseline at most which a case passes (report maps).
    report : write ``report.html``.
    progress : progress bar on stderr when it is a terminal.
    client : an open :class:`distributed.Client` to run on (then ``workers`` and ``scheduler`` are
        not used and the client is left open), e.g. to run several studies on one cluster.

    Returns
    -------
    StudyResult

    Examples
    --------
    >>> spec = StudySpec("csp-f3", "impact", ["pi", "lqr-drive"], vary=[parse_vary("F3.K=0.9:1.1:2")],
    ...                  duration=0.8)
    >>> res = run_study(spec, workers=1, report=False)            # doctest: +SKIP
    >>> res.table[["F3.K", "controller", "status", "ratio"]]       # doctest: +SKIP
    """
    cases = build_cases(spec) if isinstance(spec, StudySpec) else list(spec)
    if not cases:
        raise ParameterError("the study has no cases")
    controllers = list(dict.fromkeys(c.controller for c in cases))
    if baseline is None:
        baseline = "pi" if "pi" in controllers else None
    elif baseline not in controllers:
        raise ParameterError(f"--baseline {baseline}: not among the controllers ({', '.join(controllers)})")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ParameterError(f"--workers {workers!r}: must be an integer >= 1")
    if scheduler:
        check_scheduler(scheduler)
    if not (isinstance(pass_ratio, (int, float)) and pass_ratio > 0):
        raise ParameterError(f"pass_ratio={pass_ratio!r} must be > 0")
    out = Path(out) if out is not None else None
    case_dir = None
    if out is not None:
        try:
            case_dir = out / "cases"
            case_dir.mkdir(parents=True, exist_ok=True)
            probe = case_dir / ".write-probe"
            probe.write_text("")
            probe.unlink()
        except OSError as e:
            raise ParameterError(f"--out {out}: not writable ({one_line(e)})") from None

    rows: dict[str, dict] = {}
    todo: list[Case] = []
    cached = 0
    for c in cases:
        doc = load_case(case_dir / f"{c.key}.json") if case_dir else None
        if doc is not None and not (retry_failed and doc["row"].get("status") == "error"):
            rows[c.key] = doc["row"]
            cached += 1
        else:
            todo.append(c)

    startup = wall = 0.0
    n_workers = 0
    compiles = None
    if todo:
        from distributed import as_completed  # deferred: Dask (~0.5 s) only for a study run

        t_start = time.perf_counter()
        own = client is None
        if own:
            client, cluster, n_workers = connect_cluster(scheduler, workers, codegen)
        else:
            cluster = None
            client.run(worker_setup, codegen)
            n_workers = len(client.scheduler_info()["workers"])
        startup = time.perf_counter() - t_start
        bar = _progress(len(cases), cached) if progress else None
        futs: dict = {}
        try:
            t0 = time.perf_counter()
            size = batch_size(len(todo), n_workers)
            futs = {client.submit(run_cases, todo[i:i + size], key=f"vibctl-cases-{todo[i].key}-{time.monotonic_ns()}",
                                  pure=False): todo[i:i + size] for i in range(0, len(todo), size)}
            for fut in as_completed(futs):
                batch = futs[fut]
                try:
                    got = fut.result()
                except Exception as e:  # noqa: BLE001 - e.g. a worker lost: its cases are failed rows
                    got = [{"status": "error", "error": one_line(e)}] * len(batch)
                for c, row in zip(batch, got):
                    rows[c.key] = row
                    if case_dir is not None:
                        store_case(case_dir, c, row)
                if bar is not None:
                    bar.update(len(batch))
            fut = None  # noqa: F841 - the last result released too
            wall = time.perf_counter() - t0
            try:  # what each worker compiled in its first case and after it
                compiles = sorted(client.run(worker_figures).values(), key=lambda f: f["pid"])
            except Exception:  # noqa: BLE001 - a worker gone by now: the figures are left out
                compiles = None
        finally:
            if bar is not None:
                bar.close()
            futs.clear()  # the results released first: closing a worker then moves nothing to another
            if own:
                close_cluster(client, cluster)

    pivot = load_preset(cases[0].preset).pivot
    df = study_table(cases, rows, baseline, pivot)
    summary = {"cases": len(cases), "computed": len(todo), "cached": cached,
               "failed": int((df["status"] == "error").sum()), "wall_s": wall, "startup_s": startup,
               "workers": n_workers, "baseline": baseline, "pivot": pivot, "pass_ratio": pass_ratio,
               "per_case_s_median": float(np.median([rows[c.key].get("case_wall_s", np.nan) for c in todo]))
               if todo else None,
               "per_case_cpu_s_median": float(np.median([rows[c.key].get("case_cpu_s", np.nan) for c in todo]))
               if todo else None,
               # throughput: cases computed (the cached ones not counted) per wall second
               "cases_per_s": float(len(todo) / wall) if todo and wall > 0 else None,
               # case-seconds per wall second: how many cases ran at once on average
               "parallelism": float(sum(rows[c.key].get("case_wall_s", 0.0) for c in todo) / wall) if wall > 0 else None,
               "batch_size": batch_size(len(todo), n_workers) if todo else None,
               # per worker: native libraries built and compiled-loop seconds in its first case and after it
               "worker_compiles": compiles,
               "builds_after_first_case": None if compiles is None else int(sum(f["builds_after"] for f in compiles)),
               "varied": list(dict.fromkeys(n for c in cases for n, _ in c.factors)),
               "controllers": controllers}
    res = StudyResult(table=df, summary=summary, out=out, cases=cases)
    if out is not None:
        write_outputs(res, report)
    return res


def sweep_command(a) -> int:
    """``vibctl sweep`` (arguments parsed by :mod:`vibctl.cli`): run, print the summary line or JSON."""
    vary = [parse_vary(v) for v in a.vary] + [parse_vary(v, design=True) for v in a.vary_design]
    sets = parse_overrides(a.set)
    if getattr(a, "strip_grade", None):
        sets["strip_grade"] = a.strip_grade
    spec = StudySpec(
        preset=a.preset, scenario=a.scenario, controllers=split_controller_list(a.controllers),
        vary=vary, draws=[parse_draw(d) for d in a.draw], n_draws=a.draws, seed=a.seed,
        draw_from=load_draw_from(a.draw_from) if getattr(a, "draw_from", None) else None,
        conditions=a.conditions, overrides=sets, plant_overrides=parse_overrides(a.plant_set),
        faults=tuple(a.fault), sensors=parse_overrides(a.sensor), duration=a.duration, dt=a.dt,
        loop=getattr(a, "loop", "auto"))
    if a.workers is not None and a.workers < 1:
        raise ParameterError(f"--workers {a.workers}: must be >= 1")
    if getattr(a, "linear", False):
        if a.scheduler:
            raise ParameterError("--scheduler: the linear mode runs in this process (batched); drop --scheduler")
        res = linear_study(spec, a.out, threads=min(a.workers or os.cpu_count() or 1, 64))
        s = res.summary
        if a.json:
            print(json.dumps(to_jsonable(s)))
        else:
            worst = ", ".join(f"{c} zeta_min {v['zeta_min']:.4f}" if v["zeta_min"] is not None else f"{c} no mode"
                              for c, v in s["per_controller"].items())
            print(f"sweep --linear: {s['plants']} plants x {len(s['controllers'])} controller(s) in {s['wall_s']:.2f} s "
                  f"({worst}) -> {Path(a.out) / 'results.parquet'}")
        return 0
    res = run_study(spec, a.out, workers=a.workers, scheduler=a.scheduler, baseline=a.baseline,
                    retry_failed=a.retry_failed, codegen=not a.no_codegen, pass_ratio=a.pass_ratio,
                    progress=not getattr(a, "quiet", False))
    s = res.summary
    if a.json:
        print(json.dumps(to_jsonable(s)))
    else:
        print(f"sweep: {s['cases']} cases ({s['computed']} computed, {s['cached']} cached, {s['failed']} failed) "
              f"in {s['wall_s']:.1f} s on {s['workers']} worker(s) -> {Path(a.out) / 'report.html'}")
    return 0
