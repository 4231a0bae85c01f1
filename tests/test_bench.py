"""Smoke test of the simulation benchmark (figures present, finite, positive) and of the suite file.

No timing thresholds: wall times depend on the machine and its load; the targets are
checked by ``vibctl bench`` itself (``targets`` in bench.json), not here.
"""
import json
import math

import pytest

import vibctl.bench as bench

FIGURES = (
    "sim_open_loop_realtime_factor",
    "sim_open_loop_integration_realtime_factor",
    "sim_pi_realtime_factor",
    "sim_first_call_s",
    "solve_ivp_speedup",
    "solve_ivp_speedup_compiled_rhs",
    "solve_ivp_error",
    "vibctl_sim_error",
    "solve_ivp_rtol",
    "sim_lqr_10s_wall_s",
    "sim_linear_law_10s_wall_s_compiled_step",
)


@pytest.fixture(scope="module")
def quick():
    return bench.bench_simulation(quick=True)


def test_quick_figures_exist_finite_positive(quick):
    for k in FIGURES:
        v = quick[k]
        assert isinstance(v, float) and math.isfinite(v) and v > 0, (k, v)
    for k in bench.TARGETS:
        assert quick["targets"][k]["value"] == quick[k]
        assert isinstance(quick["targets"][k]["met"], bool)
    assert set(bench.TARGETS) <= set(quick["notes"])


def test_quick_figures_are_consistent(quick):
    # equal accuracy: the chosen solve_ivp tolerance is at least as accurate as the vibctl run
    assert quick["solve_ivp_error"] <= quick["vibctl_sim_error"]
    iv = quick["details"]["solve_ivp"]
    assert iv["replay_diff"] == 0.0  # the full-state replay is the simulator's own path
    assert iv["reference_check"] < 1e-3 * quick["vibctl_sim_error"]  # the reference is converged
    # the measurement helpers integrate the same closed loops as simulate()
    lq = quick["details"]["lqr"]
    assert lq["status"] == "ok"
    assert lq["compiled_law_max_state_diff"] < 1e-9


def test_run_benchmarks_merges_and_writes_atomically(quick, tmp_path, monkeypatch):
    # the simulation figures are those of the fixture (no second run); the other suite does not exist
    result = dict(quick)
    monkeypatch.setattr(bench, "bench_simulation", lambda quick=False: result)
    monkeypatch.setattr(bench, "SUITES", (("simulation", "vibctl.bench", "bench_simulation"),
                                          ("nmpc", "vibctl.no_such_bench_module", "bench_nmpc")))
    doc = bench.run_benchmarks(tmp_path / "out", quick=True)
    on_disk = json.loads((tmp_path / "out" / "bench.json").read_text())
    assert on_disk == doc
    assert on_disk["sim_lqr_10s_wall_s"] == pytest.approx(quick["sim_lqr_10s_wall_s"])
    assert "missing" in on_disk["suites"]["nmpc"]
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["bench.json"]  # no temporary left behind


@pytest.mark.slow  # two cluster start-ups and 12 closed loops (~25 s on a quiet machine): run with -m slow
def test_sweep_scaling_quick_form():
    # the quick form of benchmarks/bench_sweep.py: figures present; no timing threshold (machine load)
    from vibctl.bench_sweep import bench_sweep

    r = bench_sweep(quick=True)
    assert r["sweep_cases"] == 6
    for k in ("sweep_speedup_2_workers", "sweep_wall_s_1_worker", "sweep_wall_s_2_workers", "sweep_case_s_median"):
        assert math.isfinite(r[k]) and r[k] > 0, (k, r[k])
    assert r["details"]["results_identical"]  # the engine does not change the physics
    assert r["targets"]["sweep_speedup_2_workers"]["value"] == r["sweep_speedup_2_workers"]
    # two workers really ran cases at the same time (case-seconds per wall second above one worker's)
    assert r["sweep_parallelism_2_workers"] > 1.2, r["sweep_parallelism_2_workers"]
