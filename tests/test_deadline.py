"""The NMPC's per-sample budget: operation counts, forced deadline misses in Python and in the exported C.

Every miss below is forced by a setting (a zero budget, or a flop rate that leaves room for one
interior-point iteration), never by timing: the operation budget is counted from the compiled
functions' algorithms, so the same samples miss on every machine.
"""
from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from vibctl.controllers.nmpc import NMPCDrive, RuntimeSettings
from vibctl.controllers.nmpc.budget import SampleBudget, operation_count
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate
from vibctl.native.build import have_compiler
from vibctl.plant.params import ParameterError
from vibctl.registry import make_controller

needs_cc = pytest.mark.skipif(not have_compiler(), reason="no C compiler: the export cannot be compiled")


def test_operation_count_of_sx_mx_conditionals_and_maps():
    """Counted from the algorithm: sin, times 2 and plus x[0] on 3 entries are 9 operations; an MX
    function calling it twice is 18 plus its own 3 additions; a conditional costs its costlier
    branch (or its cheaper one with ``branch="min"``); a map of 5 evaluations 5 times one."""
    x = ca.SX.sym("x", 3)
    f = ca.Function("f", [x], [ca.sin(x) * 2 + x[0]])
    assert operation_count(f) == 9
    X = ca.MX.sym("X", 3)
    g = ca.Function("g", [X], [f(f(X)) + X])
    assert operation_count(g) == 2 * 9 + 3
    ident = ca.Function("ident", [x], [x])
    sw = ca.Function.if_else("sw", f, ident)
    c = ca.MX.sym("c")
    h = ca.Function("h", [c, X], [sw(c, X)[0]])
    assert operation_count(h) == 9 and operation_count(h, "min") == 0
    assert operation_count(f.map(5)) == 45
    with pytest.raises(ValueError):
        operation_count(f, "mean")


def test_budget_bounds():
    """The interior-point iterations that fit after the fixed part (prediction, two preparations, the
    fast feedback and every correction), at most the design's limit; none where the room is gone; no
    budget keeps the design's limit."""
    b = SampleBudget(limit=1000.0, predict=10, prep=100, fast=50, ric=60, qp_base=40, qp_iter=100, qp_iter_max=50)
    assert b.fixed == 10 + 200 + 50
    assert b.qp_iterations == (1000 - 260 - 40) // 100 == 7
    assert b.qp_reserve == 40 + 700
    assert SampleBudget(**{**b.__dict__, "limit": 200.0}).qp_iterations == 0
    assert SampleBudget(**{**b.__dict__, "limit": None}).qp_iterations == 50
    # every correction is in the fixed part: the interior point gets what is left of their worst case
    b2 = SampleBudget(**{**b.__dict__, "max_corrections": 2})
    assert b2.fixed == 260 + 2 * (60 + 50) and b2.qp_iterations == (1000 - 480 - 40) // 100 == 4


def test_deadline_settings_are_checked():
    for bad, msg in ((dict(deadline=-0.1), r"deadline=-0.1 .*\[0, 10\]"), (dict(deadline_clock="cpu"), "deadline_clock"),
                     (dict(flop_rate=0.0), r"flop_rate=0.0 .*\(0, inf\)")):
        with pytest.raises(ParameterError, match=msg):
            RuntimeSettings(**bad)
    assert RuntimeSettings().deadline == 0.8 and RuntimeSettings().deadline_clock == "flops"


class _Spy:
    """The controller, recording per sample whether the budget missed and the fallback it computed."""

    def __init__(self, inner):
        self.inner, self.name, self.speed_loop = inner, inner.name, True
        self.missed, self.fallback = [], []
        fb = inner._fallback

        def recorded(zh, theta):
            u = fb(zh, theta)
            self.fallback[-1] = np.array(u, float)
            return u

        inner._fallback = recorded  # the controller's own fallback, recorded (not replaced)

    def reset(self, ctx):
        self.inner.reset(ctx)

    def __call__(self, obs):
        n = self.inner.deadline_misses
        self.fallback.append(None)
        u = self.inner(obs)
        self.missed.append(self.inner.deadline_misses > n)
        return u

    def stats(self):
        return self.inner.stats()


def test_zero_budget_gives_the_fallback_and_counts_the_misses(mill_model):
    """``deadline=0``: the fast path's first feedback only.  On csp-f2-f4's impact (a constrained
    transient: the default design needs active-set corrections there, but no deadline miss), every
    sample whose fast path fails is a miss and gets the fallback command (shifted plan, then the LQR
    law), and the run stays finite."""
    sc = get_scenario("impact")
    ctrl, est = make_controller("nmpc-drive+ekf")
    r0 = simulate(mill_model, sc, ctrl, estimator=est, conditions="field", seed=0, duration=0.7)
    st0 = r0.solver
    assert st0["deadline_misses"] == 0 and st0["qp_corrections"] > 0 and st0["fallbacks"] == 0
    # bite.on=0: the NMPC object itself, whose fallback the spy records (no head in flight on impact)
    ctrl, est = make_controller("nmpc-drive+ekf:deadline=0,bite.on=0")
    spy = _Spy(ctrl)
    r = simulate(mill_model, sc, spy, estimator=est, conditions="field", seed=0, duration=0.7)
    st = r.solver
    missed = np.array(spy.missed)
    assert st["deadline_misses"] == missed.sum() > 0
    assert st["fallbacks"] == st["deadline_misses"]  # every miss is a fallback sample, and only they
    assert all((f is not None) == m for f, m in zip(spy.fallback, missed))
    assert st["qp_corrections"] == 0 and st["deadline_qp_iterations"] == 0
    assert r.status == "solver_fallback" and np.all(np.isfinite(r["F3.torque_trim"]))


def _ipm_room_for(ctrl_spec: str, iterations: int, model) -> float:
    """The flop rate whose default budget (0.8 of 1 ms) leaves room for ``iterations`` interior-point iterations."""
    ctrl, est = make_controller(ctrl_spec)
    simulate(model, get_scenario("tail-out"), ctrl, estimator=est, conditions="field", seed=0, duration=0.002)
    b = ctrl.rti.budget
    return (b.fixed + b.qp_base + (iterations + 0.5) * b.qp_iter) / 0.8e-3


# the tuning of test_export.py's RATE_BOUND_SETTINGS without corrections: the fast path fails wherever
# the guessed active set changes, so the interior point runs on many samples
QP_SPEC = ("nmpc-drive+ekf:weights.input_rate=1;1.25e5,weights.twist_rate=1;0.01,ekf.load_rw_gain=5,"
           "ekf.actuator=1e-4,ekf.torque_reading_scale=1,qp_corrections=0")


def test_interior_point_cut_by_the_budget(mill_model):
    """A flop rate that leaves one interior-point iteration: every sample handed to the QP needs more
    (measured: 5-11), so each is a miss on the fallback; without the budget none is."""
    rate = _ipm_room_for(QP_SPEC, 1, mill_model)
    sc = get_scenario("tail-out")
    ctrl, est = make_controller(QP_SPEC + ",deadline_clock=off")
    simulate(mill_model, sc, ctrl, estimator=est, conditions="field", seed=0, duration=0.3)
    assert ctrl.rti.n_qp > 0 and ctrl.deadline_misses == 0
    ctrl, est = make_controller(QP_SPEC + f",flop_rate={rate!r}")
    r = simulate(mill_model, sc, ctrl, estimator=est, conditions="field", seed=0, duration=0.3)
    assert ctrl.rti.budget.qp_iterations == 1
    assert r.solver["deadline_misses"] == ctrl.rti.n_qp > 0
    assert r.solver["fallbacks"] == r.solver["deadline_misses"]


def test_default_budget_leaves_the_design_unchanged(mill_model):
    """The default budget (0.8 ms at 2e9 flop/s) misses no sample of the field tail-out run, so the
    run equals the unbudgeted one bit for bit (the budget only counts there)."""
    sc = get_scenario("tail-out")
    out = []
    for spec in ("nmpc-drive+ekf", "nmpc-drive+ekf:deadline_clock=off"):
        ctrl, est = make_controller(spec)
        out.append(simulate(mill_model, sc, ctrl, estimator=est, conditions="field", seed=0, duration=0.3))
    assert out[0].solver["deadline_misses"] == 0
    assert out[0].solver["sample_flops_max"] <= out[0].solver["deadline_flops"]
    np.testing.assert_array_equal(out[0]["F3.torque_trim"], out[1]["F3.torque_trim"])


@needs_cc
@pytest.mark.slow
def test_exported_c_misses_the_same_samples(mill_model, tmp_path):
    """The C generated under a budget with room for one interior-point iteration (its interior point
    generated with that one) misses the same samples as the Python design and commands the same
    fallback: counters equal, commands within 1e-6 of the torque limit (first 0.3 s)."""
    from vibctl.export import check_export, export_controller

    rate = _ipm_room_for(QP_SPEC, 1, mill_model)
    spec = QP_SPEC + f",flop_rate={rate!r}"
    meta = export_controller(mill_model, spec, tmp_path, scenario="tail-out", conditions="field")
    assert meta["nmpc"]["qp_iter_max_c"] == 1 and "deadline_misses" in meta["counters"]
    doc = check_export(tmp_path, mill_model, scenario="tail-out", seed=0, conditions="field", duration=0.3,
                       rounding_floor=False, tuned_timing=False)
    cc = doc["c_counters"]
    assert cc["deadline_misses"] == doc["python_deadline_misses"] > 0
    assert cc["fallbacks"] == doc["python_fallbacks"]
    assert doc["max_abs_diff_u"] <= 1e-6 * doc["torque_limit_Nm"]
    f = doc["flops_per_sample"]
    assert f["worst_case"] <= f["budget"] + f["ekf"] < f["worst_case_without_budget"]


def test_wall_clock_budget_of_zero_misses_every_sample(f3_model):
    """``deadline_clock=wall`` with ``deadline=0``: every sample is past its budget once its feedback
    is computed (any elapsed time exceeds zero), so every sample is a miss on the fallback command."""
    c = NMPCDrive(runtime=RuntimeSettings(deadline_clock="wall", deadline=0.0))
    n = 100
    r = simulate(f3_model, get_scenario("impact"), c, duration=n * 1e-3)
    st = c.stats()
    assert st["deadline_clock"] == "wall" and "deadline_flops" not in st
    assert st["deadline_misses"] == st["fallbacks"] == n
    assert r.status == "solver_fallback" and np.all(np.isfinite(r["F3.torque_trim"]))
