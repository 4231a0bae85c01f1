"""Speed claims as ratios measured in one process, and the benchmark document.

Both sides of each ratio run in the same process on the same work, interleaved in short
rounds where they are short, so machine load scales both and the ratios can be asserted;
absolute times cannot (the machine is shared) and are reported by ``vibctl bench`` only.
Each margin below is stated against the value measured on the loaded 2-core development
machine (the per-round spread is in ``details``).
"""
import json
import math

import numpy as np
import pytest

from vibctl.bench import run_benchmarks
from vibctl.bench.ratios import interleaved_ratio, speed_ratios
from vibctl.bench.simulation import bench_simulation

# timing ratios / clusters of worker processes: run alone, after the parallel part of `make test`
pytestmark = pytest.mark.serial


@pytest.fixture(scope="module")
def ratios():
    return speed_ratios(rounds=7, quick=False)


def test_the_ratio_method_recovers_a_known_ratio():
    """Calibration: ``slow`` does exactly 4 times ``fast``'s work, so the ratio must be about 4."""
    a = np.random.default_rng(0).standard_normal((80, 80))

    def fast():
        np.linalg.solve(a, a)

    def slow():
        for _ in range(4):
            np.linalg.solve(a, a)

    r = interleaved_ratio(slow, fast, 20, 80, 7)["ratio"]
    # loop overhead is < 1 % of a solve; 2.8-5.7 is +-40 %, the worst round-to-round spread seen
    # under load (the median of 7 rounds is much tighter), so a wrong bookkeeping (1, 16, 0.25) fails
    assert 2.8 <= r <= 5.7


def test_compiled_plant_step_faster_than_the_casadi_virtual_machine(ratios):
    # csp-f2-f4 step, both on bound buffers: measured 5.9x (rounds 4.9-7.4); 3x is below every round
    assert ratios["codegen_step_speedup"] >= 3.0
    assert ratios["details"]["codegen"]  # the figure is about compiled code: a compiler must be there


def test_buffered_call_faster_than_function_call(ratios):
    # the same compiled step: measured 11x (rounds 7.8-21), from ~45 us of numpy<->DM conversions
    assert ratios["buffered_call_speedup"] >= 5.0


def test_real_time_iteration_faster_than_converged_ipopt_on_the_same_window(ratios):
    # same OCP, same 50 samples around impact's force step: measured 124x (0.069 ms vs 8.5 ms);
    # 40x leaves a factor 3 for a load burst on one side of a window run (median of 3 runs)
    assert ratios["rti_vs_ipopt_step_speedup"] >= 40.0


@pytest.fixture(scope="module")
def sim():
    return bench_simulation(quick=True)


def test_solve_ivp_slower_at_equal_accuracy(sim):
    # docs/targets.md: >= 20x against solve_ivp on the Python-called right-hand side at the same
    # accuracy; measured 93-100x in the quick form (1 s), 25-141x in full runs depending on load
    assert sim["solve_ivp_speedup"] >= 20.0
    # against the compiled right-hand side solve_ivp needs fewer evaluations than fixed-step RK4:
    # measured 7.6-9.2x; the simulator must stay ahead of solve_ivp's strongest set-up
    assert sim["solve_ivp_speedup_compiled_rhs"] >= 1.5


def test_simulator_accuracy_is_that_of_rk4_at_its_step(sim):
    # 4 RK4 substeps per 1 ms sample on csp-f2-f4 against DOP853 at rtol 1e-13: max scaled error
    # measured 1.62e-6 (deterministic: same code, same inputs); 1.5x bounds it, and the reference
    # itself must be converged far below that (rtol 1e-12 vs 1e-13)
    assert sim["vibctl_sim_error"] <= 2.5e-6
    assert sim["details"]["solve_ivp"]["reference_check"] <= 1e-3 * sim["vibctl_sim_error"]


def test_run_benchmarks_writes_one_document_atomically(tmp_path):
    suites = (("ratios", "vibctl.bench.ratios", "speed_ratios"),
              ("nothing", "vibctl.bench.no_such_suite", "bench"),
              ("no-function", "vibctl.bench.ratios", "no_such_function"))
    doc = run_benchmarks(tmp_path / "out", quick=True, suites=suites)
    on_disk = json.loads((tmp_path / "out" / "bench.json").read_text())
    assert on_disk == doc
    # the suite's scalar figures are lifted to the top level, its full answer kept under suites
    assert doc["codegen_step_speedup"] == doc["suites"]["ratios"]["codegen_step_speedup"]
    assert math.isfinite(doc["codegen_step_speedup"]) and "details" not in doc
    assert "missing" in doc["suites"]["nothing"] and "missing" in doc["suites"]["no-function"]
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["bench.json"]  # no temporary left behind


@pytest.mark.slow
def test_same_window_same_ocp_against_do_mpc():
    """RTI and vibctl's converged IPOPT against do-mpc on the same 60 samples and OCP (slow: do-mpc builds
    and compiles its collocation NLP, about 1 min)."""
    pytest.importorskip("do_mpc")
    from vibctl.bench.nmpc import window_comparison

    w = window_comparison(quick=True, repeats=3)
    # docs/targets.md: >= 20x faster than do-mpc's defaults; measured 300-970x on the loaded machine
    assert w["nmpc_vs_dompc_speedup"] >= 20.0
    # the same OCP: RTI and IPOPT agree (measured 0.2 N m of a 1 MN m input range)
    assert w["rti_vs_ipopt_max_input_dev_Nm"] <= 1e-4 * w["dompc_input_range_Nm"]


@pytest.mark.slow  # two cluster start-ups and 12 closed loops (~25 s on a quiet machine): run with -m slow
def test_sweep_scaling_quick_form():
    # the quick form of benchmarks/bench_sweep.py: figures present; no timing threshold (machine load)
    from vibctl.bench.sweep import bench_sweep

    r = bench_sweep(quick=True)
    assert r["sweep_cases"] == 6
    for k in ("sweep_speedup_2_workers", "sweep_wall_s_1_worker", "sweep_wall_s_2_workers", "sweep_case_s_median"):
        assert math.isfinite(r[k]) and r[k] > 0, (k, r[k])
    assert r["details"]["results_identical"]  # the engine does not change the physics
    # two workers really ran cases at the same time (case-seconds per wall second above one worker's)
    assert r["sweep_parallelism_2_workers"] > 1.2, r["sweep_parallelism_2_workers"]


def test_full_step_times_on_the_cpu_clock():
    """``full_step_times(clock="cpu")`` times each call by the simulating thread's CPU time (the
    steadier figure of ``benchmarks/bench_nmpc_step.py --clock cpu``); an unknown clock is refused."""
    import time

    from vibctl.bench.nmpc import full_step_times
    from vibctl.loop.scenarios import get_scenario
    from vibctl.plant.model import build_model
    from vibctl.plant.presets import load_preset

    model, sc = build_model(load_preset("csp-f3")), get_scenario("impact")
    t0 = time.perf_counter()
    st, r = full_step_times(model, sc, "pi", clock="cpu", duration=0.05, loop="per_sample")  # (a call per sample)
    wall = time.perf_counter() - t0
    assert st.size == r.t.size - 1 and np.all(st >= 0.0)
    # one thread's CPU time cannot exceed the wall time it ran in: the run's holds every call
    assert st.sum() <= wall
    with pytest.raises(ValueError, match="clock='sundial'"):
        full_step_times(model, sc, "pi", clock="sundial", duration=0.05)
