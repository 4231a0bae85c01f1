"""Where a field run's time goes, part by part, on this tree against another source tree, alternated.

The compiled loop reports its own parts in ``r.solver`` (``loop_setup_s``, ``loop_inputs_s``,
``loop_chunks_s``, ``loop_detect_s``, ``loop_record_s``, ``loop_decide_s``; the split loop
``loop_controller_s`` in place of inputs and decide).  This benchmark runs
``simulate(model, scenario, controller, estimator, conditions="field")`` with a controller made fresh
from the registry for each run, in one process per tree and round (one run first: libraries loaded,
designs made), ``--repeats`` timed runs per process; a round's figure per part is the median of its
runs.  The rounds alternate which tree goes first.  Reported per part: each tree's median over the
rounds and the median of the rounds' differences (paired: both trees of a round saw about the same
load).  ``outside`` is the run's time less the loop's parts (simulate's set-up before the loop, the
outputs and the result after it), ``python`` the run's time less the chunk calls.  ``--clock cpu``
reads the thread's CPU time instead of the wall clock (``time.perf_counter`` replaced by
``time.thread_time`` in the timed processes): a time the process was not running is left out, which
on a shared machine makes the figures steadier.  Running the other tree against itself shows what
the machine's noise is.

    python benchmarks/bench_loop_parts.py --other TREE [--controller lqr-drive+ekf] [--rounds 8]
        [--repeats 10] [--clock wall|cpu] [--json OUT.json]
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
from pathlib import Path

from other_tree import FIELD_RUN, finish, run_snippet

HERE = Path(__file__).resolve().parent.parent

_SNIPPET = r"""
import sys, time
if sys.argv[5] == "cpu":
    time.perf_counter = time.thread_time  # every timer of the run reads the thread's CPU time
""" + FIELD_RUN + r"""
once()
rows = []
for _ in range(repeats):
    w, r = once()
    d = {k[5:-2]: v for k, v in r.solver.items() if k.startswith("loop_") and k.endswith("_s")}
    d["run"] = w
    d["outside"] = w - sum(v for k, v in d.items() if k != "run")
    d["python"] = w - d.get("chunks", 0.0) - d.get("build", 0.0)
    rows.append(d)
print(json.dumps({k: statistics.median(r[k] for r in rows) for k in rows[0]} | {"loop": r.solver.get("loop_chunk")}))
"""


def _one(tree: Path, a, clock: str) -> dict:
    return run_snippet(tree, _SNIPPET, (a.preset, a.scenario, a.controller, a.repeats, clock), a.controller)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--other", required=True, help="the other source tree (e.g. a worktree of main)")
    ap.add_argument("--controller", default="lqr-drive+ekf")
    ap.add_argument("--preset", default="csp-f2-f4")
    ap.add_argument("--scenario", default="tail-out")
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--clock", default="wall", help="wall (the wall clock) or cpu (the thread's CPU time)")
    ap.add_argument("--json", default=None, metavar="OUT.json")
    a = ap.parse_args(argv)
    other = Path(a.other).resolve()
    if not (other / "vibctl" / "__init__.py").is_file():
        print(f"--other: {other} holds no vibctl package; give a source tree (e.g. a git worktree)", file=sys.stderr)
        return 2
    if a.rounds < 1 or a.repeats < 1:
        print("--rounds and --repeats: at least 1", file=sys.stderr)
        return 2
    if a.clock not in ("wall", "cpu"):
        print(f"--clock={a.clock!r}; valid: wall, cpu", file=sys.stderr)
        return 2
    load0 = os.getloadavg()
    res = {"other": [], "this": []}
    for i in range(a.rounds):
        order = (("other", other), ("this", HERE)) if i % 2 == 0 else (("this", HERE), ("other", other))
        for tag, tree in order:
            res[tag].append(_one(tree, a, a.clock))
    parts = [k for k in res["other"][0] if k != "loop"]
    out = {"controller": a.controller, "preset": a.preset, "scenario": a.scenario, "clock": a.clock,
           "rounds": a.rounds, "repeats": a.repeats, "other": str(other), "parts_ms": {}}
    print(f"{a.controller} ({a.preset} {a.scenario} field, {res['this'][-1]['loop']} chunk): {a.rounds} rounds x "
          f"{a.repeats} runs, {a.clock} clock, ms")
    print(f"{'part':10s} {'other':>9s} {'this':>9s} {'paired this - other':>20s}")
    for k in parts:
        o = statistics.median(r.get(k, 0.0) for r in res["other"])
        t = statistics.median(r.get(k, 0.0) for r in res["this"])
        d = statistics.median(r2.get(k, 0.0) - r1.get(k, 0.0) for r1, r2 in zip(res["other"], res["this"]))
        out["parts_ms"][k] = {"other": 1e3 * o, "this": 1e3 * t, "paired_difference": 1e3 * d}
        print(f"{k:10s} {1e3 * o:9.3f} {1e3 * t:9.3f} {1e3 * d:+20.3f}")
    return finish(out, load0, a.json)


if __name__ == "__main__":
    raise SystemExit(main())
