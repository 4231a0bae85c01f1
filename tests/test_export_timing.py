"""The export check's step times: each sample's least over whole passes of the closed-loop run.

A sample's time in one pass is its code's time plus what the machine did to it there; the passes
run the same samples (the same seed, deterministic C), so the least over them keeps the code's time
and drops an interruption that did not recur (docs/export.md, "The check").
"""
from __future__ import annotations

import numpy as np
import pytest

from vibctl.export import check_export, export_controller, load
from vibctl.export.check import least_over_passes
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate
from vibctl.native.build import have_compiler
from vibctl.plant.params import ParameterError

# timing ratios / clusters of worker processes: run alone, after the parallel part of `make test`
pytestmark = pytest.mark.serial

needs_cc = pytest.mark.skipif(not have_compiler(), reason="no C compiler (gcc or $CC) on this machine")


def test_the_least_over_passes_drops_an_interruption_of_one_pass():
    """Three passes of 1000 samples whose code takes 80-180 us (sample 700 the slowest, 180 us in
    every pass); each pass has 5 other samples preempted for 2-9 ms, none of them twice.  The least
    is the code's time to the last bit (the figures are the inputs' own values, no arithmetic on
    them), the first pass's max is an interruption's, and of the 15 samples over the 800 us budget in
    one pass none is over it in every pass; a sample slow in every pass (700 at 900 us) is the code's."""
    rng = np.random.default_rng(1)
    code_us = rng.uniform(80.0, 120.0, 1000)
    code_us[700] = 180.0
    passes = np.tile(code_us, (3, 1))
    hit = rng.permutation(np.delete(np.arange(1000), 700))[:15].reshape(3, 5)
    for p in range(3):
        passes[p, hit[p]] += rng.uniform(2000.0, 9000.0, 5)
    d = least_over_passes(passes * 1e3, 800.0)
    assert d["c_step_us_max"] == 180.0 and d["c_step_us_max_at"] == 700
    assert d["c_step_us_median"] == float(np.median(code_us))
    assert d["c_step_us_max_raw"] == float(passes[0].max()) > 2000.0
    assert d["c_over_budget_samples_raw"] == 5
    assert d["c_over_budget_samples_some_passes"] == 15 and d["c_over_budget_samples_every_pass"] == 0
    passes[:, 700] = 900.0  # the code's own: over the budget in every pass
    d = least_over_passes(passes * 1e3, 800.0)
    assert d["c_step_us_max"] == 900.0 and d["c_over_budget_samples_every_pass"] == 1


def test_timing_passes_out_of_range_is_one_line_before_any_work(f3_model, tmp_path):
    for bad in (0, 21, 2.5, True):
        with pytest.raises(ParameterError, match=r"timing_passes=.*valid an integer in \[1, 20\]"):
            check_export(tmp_path / "none", f3_model, timing_passes=bad)  # no export folder: not reached


class _Schedules:
    """The exported C with the schedule of every sample recorded."""

    speed_loop = True
    measurement_only = True

    def __init__(self, c):
        self.c, self.name, self.p = c, c.name, []

    def reset(self, ctx):
        self.c.reset(ctx)
        self.p = []

    def __call__(self, obs):
        self.p.append(np.array(obs.p, dtype=float))
        return self.c(obs)

    def stats(self):
        return self.c.stats()


@needs_cc
def test_nmpc_check_times_passes_of_the_same_run(f3_model, tmp_path):
    """``nmpc-drive+ekf``, csp-f3 field tail-out, the first 1.1 s (the tail leaves F3 at 1.0 s), two timing passes.  The C is
    deterministic, so both passes ran the same samples (statuses and counters equal: both used); the
    reported max is no larger than either pass's own (the least per sample), the slowest sample is
    named with its times and counters, so is the heaviest by counted operations (a schedule change:
    the feedback prepares again), and the preparations within the feedback are one per sample
    whose schedule differs from the last sample's (bit for bit: the design's reprepare_tol is 0) and
    the first."""
    export_controller(f3_model, "nmpc-drive+ekf", tmp_path, scenario="tail-out", conditions="field")
    doc = check_export(tmp_path, f3_model, scenario="tail-out", seed=0, conditions="field", duration=1.1,
                       rounding_floor=False, tuned_timing=False, timing_passes=2)
    assert doc["c_timing_passes"] == 2 and doc["c_timing_passes_used"] == 2
    assert doc["c_budget_us"] == pytest.approx(800.0, rel=1e-12)  # deadline 0.8 of the 1 ms sample
    assert doc["c_step_us_max"] <= min(doc["c_step_us_max_raw_passes"])
    assert doc["c_step_us_max_raw"] == doc["c_step_us_max_raw_passes"][0]
    assert doc["c_step_us_median"] <= doc["c_step_us_p999"] <= doc["c_step_us_max"]
    slow = doc["c_step_slowest"]
    assert slow["step_us"] == doc["c_step_us_max"] == min(slow["step_us_passes"])
    assert 0.0 < slow["t_s"] and slow["counters"].get("fast_path", 0) + slow["counters"].get("qp_solves", 0) == 1
    ops = slow["operations"]
    assert ops is None or ops["total"] == sum(v for k, v in ops.items() if k != "total") \
        >= doc["flops_per_sample"]["fast_path_sample"]
    # the heaviest sample by counted operations: on csp-f3 no sample corrects its active set, so it is
    # one of the schedule's changes, whose feedback prepares the QP again (two preparations)
    heavy = doc["c_step_heaviest"]
    assert heavy["counters"].get("feedback_preparations", 0) == 1 and heavy["counters"].get("corrections", 0) == 0
    assert heavy["operations"]["preparations"] == 2 * doc["flops_per_sample"]["preparation"]
    assert ops is None or heavy["operations"]["total"] >= ops["total"]
    assert heavy["step_us"] == min(heavy["step_us_passes"]) <= doc["c_step_us_max"]
    n = doc["samples"] - 1  # the first call left out
    assert doc["c_over_budget_samples_some_passes"] + doc["c_over_budget_samples_every_pass"] <= n
    # the counter of preparations within the feedback, against the schedules the C was handed
    rec = _Schedules(load(tmp_path))
    simulate(f3_model, get_scenario("tail-out"), rec, seed=0, conditions="field", duration=1.1)
    P = np.array(rec.p)
    changed = 1 + int((P[1:] != P[:-1]).any(axis=1).sum())
    assert changed > 1  # the tail leaving a stand moves the schedule within the run
    assert rec.c.counters()["feedback_preparations"] == doc["c_counters"]["feedback_preparations"] == changed
