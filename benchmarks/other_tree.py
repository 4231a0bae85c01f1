"""Run a benchmark's snippet on another source tree's package: the helper of the side-by-side benchmarks.

``bench_against_release.py`` and ``bench_loop_parts.py`` time the same run on this tree and on another
(a checkout of 0.2, a worktree of an earlier commit), one process per tree and round, so that both
see the same machine load; :func:`run_snippet` is that process.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path


def run_snippet(tree: Path, snippet: str, args, what: str) -> dict:
    """``python -c snippet *args`` with ``tree`` first on the import path, in ``tree``; the JSON object
    its last output line holds.  A failed run ends the benchmark with one line naming ``tree`` and
    ``what`` (and the run's last error line)."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    p = subprocess.run([sys.executable, "-c", snippet, *[str(v) for v in args]], env=env, cwd=str(tree),
                       capture_output=True, text=True, timeout=1800)
    if p.returncode != 0:
        raise SystemExit(f"{tree}: {what}: the run failed: {p.stderr.strip().splitlines()[-1:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def finish(out: dict, load0, json_path) -> int:
    """The side-by-side benchmark's end: the load average before and after into ``out`` and on the
    terminal, ``out`` written as JSON to ``json_path`` (atomically; None: not written); returns 0."""
    load1 = os.getloadavg()
    out["load_average"] = [list(load0), list(load1)]
    print(f"load average {tuple(round(x, 2) for x in load0)} -> {tuple(round(x, 2) for x in load1)}")
    if json_path:
        from vibctl.io import write_atomic

        text = json.dumps(out, indent=2).encode()
        write_atomic(json_path, lambda fh: fh.write(text))
    return 0


#: the head of a side-by-side snippet: ``once()`` is one field run (``simulate(..., conditions="field")``, a
#: controller made fresh from the registry) of ``sys.argv[1:5]`` = preset, scenario, controller, repeats,
#: written against both package layouts (0.2: flat modules; 0.3: vibctl.plant / vibctl.loop)
FIELD_RUN = r"""
import json, statistics, sys, time
try:
    from vibctl.plant.model import build_model
    from vibctl.plant.presets import load_preset
    from vibctl.loop.scenarios import get_scenario
    from vibctl.loop.simulate import simulate
except ImportError:
    from vibctl.model import build_model
    from vibctl.presets import load_preset
    from vibctl.scenarios import get_scenario
    from vibctl.simulate import simulate
from vibctl.registry import make_controller

preset, scenario, name, repeats = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
model, sc = build_model(load_preset(preset)), get_scenario(scenario)

def once():
    c, e = make_controller(name)
    t0 = time.perf_counter()
    r = simulate(model, sc, c, e, conditions="field")
    return time.perf_counter() - t0, r
"""
