"""The Python full step of ``nmpc-drive+ekf`` (EKF update + controller call), alone or against another checkout.

    python benchmarks/bench_nmpc_step.py [--runs 3] [--clock cpu]
    python benchmarks/bench_nmpc_step.py --against /path/to/other/checkout [--rounds 8] [--clock cpu]

The figure is :func:`vibctl.bench.nmpc.full_step_times` on ``csp-f2-f4``, field ``tail-out``,
seed 0, the whole run (2000 samples): the median over the run of each sample's wall time, the
estimator's and the controller's part beside it (``vibctl bench``'s ``nmpc_drive_ekf_step_ms_median``,
docs/targets.md: <= 0.1 ms).  On a shared machine the load moves it by tens of percent between
minutes, so ``--against`` alternates this checkout with another one (each round one process per
checkout, this one second) and reports the medians over the rounds and the median of the rounds'
ratios (this checkout over the other): a figure of the change, not of the machine.  ``--clock cpu``
times each call by the CPU time of the simulating thread (``time.thread_time``) instead of the wall
clock: the time another process holds the core is left out, the caches and the core's sibling
thread still count.
Output: JSON on stdout.
"""
from __future__ import annotations

import argparse
import inspect
import json
import os
import subprocess
import sys
import time
import types
from pathlib import Path

KEYS = ("full_step_ms_median", "estimator_ms_median", "controller_ms_median", "full_step_ms_p10")


def measure(runs: int, clock: str = "wall") -> dict:
    """Medians over ``runs`` runs (after one short warm-up run) of the per-run figures of :data:`KEYS`, ms,
    on ``clock`` (``"wall"`` or ``"cpu"``, :data:`vibctl.bench.nmpc.CLOCKS`)."""
    import warnings

    import numpy as np

    from vibctl.bench.nmpc import full_step_times
    from vibctl.loop.scenarios import get_scenario
    from vibctl.plant.model import build_model
    from vibctl.plant.presets import load_preset

    warnings.simplefilter("ignore")  # (the warm-up run ends before the tail-out: a run-span warning)
    kw = {}
    if clock != "wall":
        if "clock" in inspect.signature(full_step_times).parameters:
            kw["clock"] = clock
        else:  # a checkout from before the clock option (--against): its timer reads the module's time
            import vibctl.bench.nmpc as bench_nmpc

            bench_nmpc.time = types.SimpleNamespace(perf_counter=time.thread_time)
    model, sc = build_model(load_preset("csp-f2-f4")), get_scenario("tail-out")
    full_step_times(model, sc, "nmpc-drive+ekf", split=True, conditions="field", duration=0.2)  # native code loaded
    rows = []
    for _ in range(runs):
        st, _r, (te, tc) = full_step_times(model, sc, "nmpc-drive+ekf", split=True, conditions="field", **kw)
        rows.append((np.median(st), np.median(te), np.median(tc), np.percentile(st, 10)))
    med = np.median(np.asarray(rows) * 1e3, axis=0)
    return {k: float(v) for k, v in zip(KEYS, med)} | {"runs": runs, "clock": clock,
                                                       "load_average_1min": os.getloadavg()[0]}


def _run_in(checkout: Path, runs: int, clock: str) -> dict:
    env = dict(os.environ, PYTHONPATH=str(checkout))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--runs", str(runs), "--clock", clock]
    out = subprocess.run(cmd, cwd=checkout, env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def against(other: Path, rounds: int, runs: int, clock: str = "wall") -> dict:
    """Alternate ``other`` and this checkout for ``rounds`` rounds; medians and the median paired ratio.

    ``other``'s process runs this script's measurement (the same ``--clock``), with ``other`` first on
    the module path."""
    import numpy as np

    here = Path(__file__).resolve().parents[1]
    pairs = [(_run_in(other, runs, clock), _run_in(here, runs, clock)) for _ in range(rounds)]
    out = {"this": str(here), "other": str(other), "rounds": rounds, "runs_per_round": runs, "clock": clock}
    for k in KEYS:
        a, b = np.array([p[0][k] for p in pairs]), np.array([p[1][k] for p in pairs])
        out[k] = {"other": float(np.median(a)), "this": float(np.median(b)), "ratio_this_to_other": float(np.median(b / a))}
    out["load_average_1min"] = [p[1]["load_average_1min"] for p in pairs]
    out["details"] = pairs
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3, help="runs per process (default 3)")
    ap.add_argument("--against", type=Path, help="another checkout of vibctl to alternate with")
    ap.add_argument("--rounds", type=int, default=8, help="rounds with --against (default 8)")
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                    help="time each call by the wall clock (default) or the thread's CPU time")
    a = ap.parse_args(argv)
    if a.runs < 1 or a.rounds < 1:
        ap.error(f"--runs and --rounds must be integers >= 1; got --runs {a.runs}, --rounds {a.rounds}")
    if a.against is not None and not (a.against / "vibctl" / "__init__.py").is_file():
        ap.error(f"--against {a.against}: not a vibctl checkout (no vibctl/__init__.py)")
    if a.against is None:
        doc = measure(a.runs, a.clock)
    else:
        doc = against(a.against.resolve(), a.rounds, a.runs, a.clock)
    json.dump(doc, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
