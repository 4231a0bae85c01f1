"""A field run of this tree against the same run of an earlier release's tree, alternated.

The figures of the compiled loop are ratios to the per-sample loop in the same process
(``bench_compiled_loop.py``, ``bench_split_loop.py``); the per-sample loop itself has become faster
since 0.2, so those ratios understate what a user gains.  This benchmark times the call a user makes,
``simulate(model, scenario, controller, estimator, conditions="field")`` with a controller made fresh
from the registry for each run (as ``vibctl run`` does), on this tree and on another source tree
(for example a checkout of the 0.2 release: ``git worktree add /tmp/v02 ab0ce1c``), in separate
processes, rounds alternated so both see the same load.  Each process makes one run first (native
libraries loaded or compiled into the shared cache, designs made) and then times ``--repeats`` runs;
a round's figure is their median.  Reported per controller: each tree's median over rounds, the
ratio of the medians, the range of the per-round ratios and the load average.

    python benchmarks/bench_against_release.py --release /tmp/v02 [--controllers lqr-drive+ekf,nmpc-drive+ekf]
        [--rounds 3] [--repeats 3] [--json OUT.json]
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from other_tree import FIELD_RUN, finish, run_snippet

HERE = Path(__file__).resolve().parent.parent

# the run (other_tree.FIELD_RUN, both package layouts), then the medians of its repeats
_SNIPPET = FIELD_RUN + r"""
import numpy as np

_, r = once()
times = [once()[0] for _ in range(repeats)]
solver = getattr(r, "solver", {}) or {}
print(json.dumps({"run_s": float(np.median(times)), "runs_s": times, "status": str(getattr(r, "status", "")),
                  "loop": solver.get("loop"), "loop_chunk": solver.get("loop_chunk")}))
"""


def _one(tree: Path, preset: str, scenario: str, name: str, repeats: int) -> dict:
    return run_snippet(tree, _SNIPPET, (preset, scenario, name, repeats), name)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--release", required=True, help="the other source tree (e.g. a checkout of 0.2)")
    ap.add_argument("--controllers", default="lqr-drive+ekf,nmpc-drive+ekf")
    ap.add_argument("--preset", default="csp-f2-f4")
    ap.add_argument("--scenario", default="tail-out")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", default=None, metavar="OUT.json")
    a = ap.parse_args(argv)
    release = Path(a.release).resolve()
    if not (release / "vibctl" / "__init__.py").is_file():
        print(f"--release: {release} holds no vibctl package; give a source tree (e.g. a git worktree)",
              file=sys.stderr)
        return 2
    if a.rounds < 1 or a.repeats < 1:
        print("--rounds and --repeats: at least 1", file=sys.stderr)
        return 2
    load0 = os.getloadavg()
    out = {"preset": a.preset, "scenario": a.scenario, "conditions": "field", "release": str(release),
           "controllers": {}}
    for name in [c.strip() for c in a.controllers.split(",") if c.strip()]:
        this, rel = [], []
        for _ in range(a.rounds):
            rel.append(_one(release, a.preset, a.scenario, name, a.repeats))
            this.append(_one(HERE, a.preset, a.scenario, name, a.repeats))
        import numpy as np

        t_this = float(np.median([x["run_s"] for x in this]))
        t_rel = float(np.median([x["run_s"] for x in rel]))
        ratios = [r_["run_s"] / t_["run_s"] for r_, t_ in zip(rel, this)]
        out["controllers"][name] = {"this_run_s": t_this, "release_run_s": t_rel, "ratio": t_rel / t_this,
                                    "round_ratios": ratios, "this_loop": this[-1]["loop"],
                                    "this_loop_chunk": this[-1]["loop_chunk"], "this_status": this[-1]["status"],
                                    "release_status": rel[-1]["status"]}
        print(f"{name:16s} release {t_rel:.3f} s | this tree {t_this:.3f} s ({this[-1]['loop']}"
              f"{'/' + str(this[-1]['loop_chunk']) if this[-1]['loop_chunk'] else ''}) | "
              f"{t_rel / t_this:.1f}x (rounds {min(ratios):.1f}-{max(ratios):.1f}x) | "
              f"status {rel[-1]['status']} / {this[-1]['status']}", flush=True)
    return finish(out, load0, a.json)


if __name__ == "__main__":
    raise SystemExit(main())
