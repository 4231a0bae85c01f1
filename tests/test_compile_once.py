"""The plant's native code is compiled once per mill structure, not once per plant.

A study's plants (drawn, varied) differ only in numbers; the simulator's plant functions take those
numbers as an input (vibctl.native.lifting), so 20 drawn plants compile nothing after the first,
and each computes what its own per-plant build computes.
"""
import json
import os
import subprocess
import sys

import casadi as ca
import numpy as np
import pytest

from vibctl.native.build import have_compiler
from vibctl.native.lifting import lift, lifted_function

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Run in a fresh process: an empty cache folder and nothing compiled in memory yet, so every library
# the run needs is built (and counted) by it.  -O0: the builds are quick; both paths use the same flags.
SCRIPT = r"""
import json, os, sys
import numpy as np
from vibctl.native.build import build_count
from vibctl.studies.sweep import StudySpec, build_cases, parse_draw, run_case
from vibctl.plant.model import build_model
from vibctl.plant.presets import load_preset
from vibctl.loop.simulate import simulate
from vibctl.loop.scenarios import get_scenario
from vibctl.registry import make_controller

conditions, controller = sys.argv[1], sys.argv[2]
spec = StudySpec("csp-f2-f4", "tail-out", [controller], conditions=conditions, duration=0.3, seed=5,
                 draws=[parse_draw("F3.K=uniform:0.85:1.15"), parse_draw("F3.J_L=uniform:0.85:1.15"),
                        parse_draw("F2-F3.E_s=uniform:0.8:1.2")], n_draws=20)
cases = build_cases(spec)
builds, statuses = [], []
for case in cases:  # the sweep's worker function, case after case on one worker
    b0 = build_count()
    row = run_case(case)
    builds.append(build_count() - b0)
    statuses.append(row["status"])
# three of the plants again, each with its own compiled functions (the per-plant build)
model = build_model(load_preset(cases[0].preset))  # the design model (nominal: --draw varies the plant only)
worst, exact, per_plant_builds = 0.0, True, []
for case in cases[:3]:
    runs = []
    for per in ("", "1"):
        os.environ["VIBCTL_PER_PLANT_CODE"] = per
        ctrl, est = make_controller(case.controller)
        b0 = build_count()
        runs.append(simulate(model, get_scenario(case.scenario), ctrl, est, duration=case.duration, seed=case.seed,
                             conditions=case.conditions, plant_overrides=dict(case.plant_overrides)))
        if per:
            per_plant_builds.append(build_count() - b0)
    a, b = runs
    for k, v in b.signals.items():
        x, y = np.asarray(a.signals[k], float), np.asarray(v, float)
        exact &= bool(np.array_equal(x, y))
        worst = max(worst, float(np.max(np.abs(x - y)) / max(np.max(np.abs(y)), 1e-300)))
print(json.dumps({"builds": builds, "statuses": statuses, "worst": worst, "exact": exact,
                  "per_plant_builds": per_plant_builds,
                  "n_plants": len({c.plant_overrides for c in cases})}))
"""


def _run(tmp_path, conditions, controller):
    env = {**os.environ, "VIBCTL_CACHE": str(tmp_path / "cache"), "VIBCTL_CFLAGS": "-O0", "PYTHONPATH": ROOT}
    env.pop("VIBCTL_NO_CODEGEN", None)
    env.pop("VIBCTL_PER_PLANT_CODE", None)
    r = subprocess.run([sys.executable, "-c", SCRIPT, conditions, controller], env=env, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not have_compiler(), reason="needs a C compiler")
@pytest.mark.parametrize("conditions,controller", [("ideal", "pi"), ("field", "pi")])
def test_twenty_plants_compile_once(tmp_path, conditions, controller):
    out = _run(tmp_path, conditions, controller)
    assert out["n_plants"] == 20  # twenty different plants (three drawn parameters)
    assert all(s != "error" for s in out["statuses"]), out["statuses"]
    # the first case compiles the plant's functions of the structure; the 19 other plants reuse them
    assert out["builds"][0] >= 1
    assert out["builds"][1:] == [0] * 19, out["builds"]
    # the former path, forced for three of the plants, compiles for each of them (what the above saves)
    assert all(n >= 1 for n in out["per_plant_builds"]), out["per_plant_builds"]
    # the structure's code with a plant's numbers performs the plant's own operations in the same order:
    # equal to the per-plant build; 1e-9 relative is the bound the study's results are held to
    assert out["worst"] <= 1e-9, out["worst"]
    assert out["exact"]


def test_lift_numbers_and_signature():
    x = ca.SX.sym("x", 2)
    f = ca.Function("g", [x], [ca.vertcat(2.5 * x[0] + ca.sin(x[1]) / 7.25, x[0] ** 0.15)])
    h = ca.Function("g", [x], [ca.vertcat(3.5 * x[0] + ca.sin(x[1]) / 1.75, x[0] ** 0.25)])
    lf, lh = lift(f), lift(h)
    assert lf.signature == lh.signature  # the same operations, other numbers
    assert lf.constants.tolist() != lh.constants.tolist()
    g = lifted_function(lf)
    assert g is lifted_function(lh)  # one function for both
    v = np.array([0.7, -1.3])
    # the numbers as an input reproduce each original bit for bit (the same operations in the same order)
    assert np.array_equal(np.asarray(g(v, lh.constants)).ravel(), np.asarray(h(v)).ravel())
    assert np.array_equal(np.asarray(g(v, lf.constants)).ravel(), np.asarray(f(v)).ravel())
    # another operation is another signature
    k = ca.Function("g", [x], [ca.vertcat(2.5 * x[0] - ca.sin(x[1]) / 7.25, x[0] ** 0.15)])
    assert lift(k).signature != lf.signature
