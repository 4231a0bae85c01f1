"""The benchmark suite that ``vibctl bench`` runs (docs/targets.md, "Speed"), and its runner.

Every figure is measured side by side in one process, on the same work for both sides of a
ratio, and reported as the median over repeated runs (of the per-run median or p99 for step
times), never the best run.  One module per subject: :mod:`~vibctl.bench.simulation`
(simulator against ``solve_ivp``, open- and closed-loop real-time factors),
:mod:`~vibctl.bench.nmpc` (NMPC step times, the do-mpc and IPOPT comparisons on one
window and one OCP), :mod:`~vibctl.bench.dompc` (that OCP built in do-mpc),
:mod:`~vibctl.bench.ekf` (EKF step time against a plain filterpy EKF) and
:mod:`~vibctl.bench.ratios` (the quick same-process speed ratios the test suite
asserts) and :mod:`~vibctl.bench.sweep` (a sweep on 1 and on 2 Dask workers).  :func:`run_benchmarks` merges the suites into ``OUT/bench.json``; the keys and what
each assumes are listed in ``benchmarks/README.md``.

Examples
--------
>>> from vibctl.bench import SUITES
>>> [name for name, _, _ in SUITES]
['simulation', 'nmpc', 'ekf', 'ratios', 'sweep']
"""
from __future__ import annotations

import importlib
import inspect
import os
import platform
import time
from pathlib import Path

import casadi as ca
import numpy as np
import scipy

from vibctl.native.build import have_compiler
from vibctl.io import to_jsonable, write_json
from vibctl.progress import progress

__all__ = ["run_benchmarks", "SUITES", "machine"]

SUITES = (("simulation", "vibctl.bench.simulation", "bench_simulation"),
          ("nmpc", "vibctl.bench.nmpc", "bench_nmpc"),
          ("ekf", "vibctl.bench.ekf", "bench_ekf"),
          ("ratios", "vibctl.bench.ratios", "speed_ratios"),
          ("sweep", "vibctl.bench.sweep", "bench_sweep"))


def machine() -> dict:
    """CPU, versions, code generation and load average of the machine the figures come from.

    Returns
    -------
    dict
        ``python``, ``platform``, ``cpu``, ``cpus``, ``casadi``, ``numpy``, ``scipy``,
        ``codegen`` (compiled CasADi code in use) and ``load_average_1_5_15min``.
    """
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {"python": platform.python_version(), "platform": platform.platform(), "cpu": cpu,
            "cpus": os.cpu_count(), "casadi": ca.__version__, "numpy": np.__version__, "scipy": scipy.__version__,
            "codegen": bool(have_compiler() and not os.environ.get("VIBCTL_NO_CODEGEN")),
            "load_average_1_5_15min": [round(v, 2) for v in os.getloadavg()] if hasattr(os, "getloadavg") else None}


def _run_suite(module: str, func: str, quick: bool) -> dict:
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name and (module == e.name or module.startswith(e.name + ".")):
            return {"missing": f"{module} (module not written yet)"}
        return {"error": f"importing {module}: {type(e).__name__}: {e}"}
    fn = getattr(mod, func, None)
    if fn is None:
        return {"missing": f"{module}.{func}"}
    try:
        kw = {"quick": quick} if "quick" in inspect.signature(fn).parameters else {}
        res = fn(**kw)
    except Exception as e:  # noqa: BLE001 - one failing suite must not lose the others' figures
        return {"error": f"{module}.{func}: {type(e).__name__}: {e}"}
    return dict(res) if isinstance(res, dict) else {"error": f"{module}.{func} returned {type(res).__name__}"}


def run_benchmarks(out_dir, quick: bool = False, suites=SUITES, quiet: bool = False) -> dict:
    """Run every benchmark suite and write ``out_dir/bench.json`` atomically.

    The scalar figures of all suites sit at the top level of the document
    (``sim_open_loop_realtime_factor``, ``nmpc_drive_step_ms_median``, ...); each
    suite's full answer is under ``suites`` (``{"missing": ...}`` for a suite whose
    module does not exist, ``{"error": ...}`` for one that raised).

    Parameters
    ----------
    out_dir : folder (created if needed).
    quick : short runs in every suite that supports it (figures indicative only).
    suites : ``(name, module, function)`` triples to run (default :data:`SUITES`).
    quiet : no progress on stderr (it is shown only on a terminal anyway).

    Returns
    -------
    dict : the document written.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    answers = {name: _run_suite(module, func, quick)
               for name, module, func in progress(suites, desc="bench", quiet=quiet, label=lambda s: s[0])}
    doc: dict = {}
    for res in answers.values():
        for k, v in res.items():
            if isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and k not in doc:
                doc[k] = v
    targets = {}
    for res in answers.values():
        targets.update(res.get("targets", {}) if isinstance(res.get("targets"), dict) else {})
    doc.update({
        "targets": targets,
        "suites": answers,
        "quick": quick,
        "machine": machine(),
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "total_wall_s": time.perf_counter() - t0,
    })
    doc = to_jsonable(doc)
    write_json(out_dir / "bench.json", doc)  # temporary file in out_dir, then rename
    return doc
