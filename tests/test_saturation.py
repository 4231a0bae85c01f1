"""Saturation without infeasibility: the NMPC's torque rows by an exact penalty, the LQR's anti-windup.

The QP tests prepare one QP of ``nmpc-drive`` (csp-f2-f4, F3, horizon 15 as ``nmpc-drive+ekf``) at
the trim and solve it with every QP back-end the Python design runs (the fast path, the interior
point, HPIPM, the condensed QP), against the same transcription with hard torque rows.  The
closed-loop tests run the field ``tail-out`` on a plant whose F3 drive delivers less than the
design believes (the fault campaign's two cases).
"""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

from vibctl.controllers.nmpc import NMPCDrive, OCPSettings
from vibctl.controllers.nmpc.ocp import ShootingOCP
from vibctl.controllers.nmpc.rti import SLACK_ACTIVE, RTISolver
from vibctl.loop.contracts import Context, Observation
from vibctl.plant.params import ParameterError
from vibctl.plant.trim import trim

BACKENDS = (("ipm", False), ("ipm", True), ("hpipm", False), ("hpipm", True), ("condensed", True))


@pytest.fixture(scope="module")
def mill_trim(mill_model):
    return trim(mill_model)


def _case(m, tr, margin, d_omega_L):
    """``nmpc-drive`` with ``torque_margin`` at the trim, F3's roll ``d_omega_L`` rad/s fast:
    (controller, scaled augmented state, theta)."""
    c = NMPCDrive(torque_margin=margin, ocp=OCPSettings(horizon=15))
    c.reset(Context(m, tr, 1e-3))
    x = tr.x.copy()
    x[m.index("F3.omega_L")] += d_omega_L
    obs = Observation(t=0.0, x=x, y=np.zeros(0), y_names=(), p=tr.p, d=None)
    return c, c._state(obs).copy(), c.pm.theta(x, tr.p)


def _hard(c) -> ShootingOCP:
    """The same transcription with the torque and torque-rate rows hard (as before the slacks)."""
    pm = dataclasses.replace(c.pm, c_soft=np.zeros(c.pm.c_lb.size, bool), c_limit=None)
    return ShootingOCP(pm, c.ocp.N, c.ocp.dt, soft_l1=c.ocp.soft_l1, soft_l2=c.ocp.soft_l2, codegen=False)


def _solve(c, ocp, zh, theta, qp_solver, fast):
    r = RTISolver(ocp, qp_solver, iter_max=50, fast_path=fast, max_corrections=10)
    r.set_terminal(c.S)
    r.initialize(zh, np.zeros(ocp.nv), theta)
    assert r.prepare(theta, shift=False)
    u, ok = r.feedback(zh)
    if ok:
        r.accept()
    return u, ok, r


def test_limit_rows_are_soft_with_the_exact_penalty(mill_model, mill_trim):
    c, _, _ = _case(mill_model, mill_trim, 0.95, 0.0)
    ocp = c.ocp
    assert ocp.hard.size == 0 and ocp.limit_slack.tolist() == [True, True]
    assert np.all(ocp.slack_l1 == OCPSettings().limit_l1)
    # the fast path can hold each limit row with its slack at zero (upper and lower rows, one input)
    assert sorted(ocp.hard_fix_slack.tolist()) == [0, 0, 1, 1]
    with pytest.raises(ParameterError, match="limit_l1"):
        OCPSettings(limit_l1=0.0)
    with pytest.raises(ParameterError, match="limit_l1"):
        OCPSettings(limit_l1=float("inf"))


def test_qp_with_infeasible_hard_rows_is_solved_with_the_slack(mill_model, mill_trim):
    """The design's torque limit below what the trim needs: ``torque_margin`` 0.3 makes the limit
    0.3 x 4 MN m = 1.2 MN m while the trim's motor torque is 1.83 MN m and the trim's first move,
    from ``u_prev = 0``, is bounded by its rate to ``du_max`` = 120 kN m -- no input meets the
    torque row at stage 0.  With hard rows the QP back-ends report the
    QP unsolved (the controller fell back on it); with the soft rows each solves it, finite, the
    trim's first move on its rate bound downward (from ``u_prev = 0``: the least violation, the L1
    penalty outweighs every tracking cost) and the torque row's slack at stage 0 the violation
    that leaves, ``(T_trim - du_max) / T_lim - 1`` (measured 0.42899, 1e-12 apart between
    back-ends; 1e-3 allows the speed PI's motion over the sample)."""
    m, tr = mill_model, mill_trim
    c, zh, theta = _case(m, tr, 0.3, 0.0)
    u_max, du_max = c.pm.u_ub[0], c._du_max[0]
    T_lim = 0.3 * m.mill.stand("F3").T_M_max
    T_trim = float(tr.outputs["F3.motor_torque"])
    assert T_trim - du_max > 1.2 * T_lim  # no first move (rate-bounded from u_prev = 0) reaches the limit
    hard = _hard(c)
    for qp_solver in ("ipm", "hpipm"):
        _, ok, _ = _solve(c, hard, zh, theta, qp_solver, False)
        assert not ok  # the hard QP is infeasible
    for qp_solver, fast in BACKENDS:
        u, ok, r = _solve(c, c.ocp, zh, theta, qp_solver, fast)
        assert ok and np.all(np.isfinite(u)) and np.all(np.isfinite(r.w)), (qp_solver, fast)
        assert abs(u[0] + du_max) <= 1e-6 * u_max, (qp_solver, fast, u)
        assert r.slack_active(limits=True)
        s0 = r._S[0, 0]  # stage 0, the torque row's slack
        assert abs(s0 - ((T_trim - du_max) / T_lim - 1.0)) < 1e-3, (qp_solver, fast, s0)


@pytest.mark.parametrize("margin, d_omega_L, active", [(0.95, 0.1, False), (0.48, 1.0, True)])
def test_soft_and_hard_qps_give_the_same_first_move(mill_model, mill_trim, margin, d_omega_L, active):
    """Where the hard QP is feasible the exact penalty gives its solution.  Limits inactive (F3's
    roll 0.1 rad/s fast, default margin: the first move on its rate bound, the torque row at most 0.66),
    and active (margin 0.48, roll 1 rad/s fast: the torque row at its limit on 13 of 15 stages).
    Tolerance: 1e-6 of the trim range, the acceptance of a QP solution (the interior point's KKT
    tolerance is 1e-8 on scaled residuals; measured: at most 3e-8 N m apart, 1e-13 of the range);
    the soft QP's slacks stay below SLACK_ACTIVE (measured 1e-15)."""
    c, zh, theta = _case(mill_model, mill_trim, margin, d_omega_L)
    span = c.pm.u_ub[0] - c.pm.u_lb[0]
    u_hard, ok, rh = _solve(c, _hard(c), zh, theta, "hpipm", False)
    assert ok
    Z, U = rh.ocp.unpack(rh.w)
    rows = np.array([float(c.pm.constraint(Z[k], U[k], theta)[0]) for k in range(rh.ocp.N)])
    if active:
        assert np.sum(rows > 1 - 1e-6) >= 10  # the torque limit holds the hard solution
    else:
        assert rows.max() < 0.9
    assert abs(u_hard[0]) > 0.02 * span  # a non-trivial first move (measured 85 kN m and 380 kN m)
    for qp_solver, fast in BACKENDS:
        u, ok, r = _solve(c, c.ocp, zh, theta, qp_solver, fast)
        assert ok, (qp_solver, fast)
        assert abs(u[0] - u_hard[0]) <= 1e-6 * span, (qp_solver, fast, u, u_hard)
        assert not r.slack_active(limits=True)


def _campaign():
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import fault_campaign

    return fault_campaign


def _run(mill_model, controller, plant_overrides=None, faults=()):
    from vibctl.analysis.metrics import compute_metrics
    from vibctl.loop.scenarios import get_scenario
    from vibctl.loop.simulate import simulate
    from vibctl.registry import make_controller

    c, e = make_controller(controller)
    r = simulate(mill_model, get_scenario("tail-out"), c, e, conditions="field", seed=0,
                 plant_overrides=dict(plant_overrides or {}), faults=faults)
    m = compute_metrics(r)
    return m["windows"]["after"]["F3"]["shaft_torque_osc_rms_Nm"], c.stats(), m["status"]


def _saturation_case():
    fc = _campaign()
    return {"F3.T_M_max": fc.SATURATION_MARGIN * fc._trim_motor_torque()}


# nmpc-drive+ekf before its estimator was retuned for the disk margin (docs/controllers.md): its EKF
# trusts the torque reading, so it sees the saturated drive and the QP meets the limit rows
EARLIER_NMPC = "ekf.actuator=1e-4,ekf.torque_reading_scale=1,ekf.load_rw_gain=3,weights.input_rate=1;6e4"


def test_nmpc_saturated_drive_hardly_falls_back(mill_model):
    """The campaign's saturation case (F3's plant limit 1.05 x its trim motor torque, the design
    believing 4 MN m).  The earlier estimator, trusting the torque reading, shows the QP the drive
    short of its reference: with hard torque rows 1918 of 2000 QPs were infeasible (fallbacks); now
    the limit slacks carry the rows the drive cannot meet (measured: 1153 samples with a limit
    slack, 0 fallbacks).  At most 20 (1 % of the run).  The interior point runs unbounded here
    (``deadline_clock=off``), so that a fallback can only be an infeasible or failed QP.  The
    shipped estimator trusts the reading 100x less and predicts the torque from the command: its
    QP never meets a limit row here (measured: 0 limit slacks, 0 fallbacks, 0 deadline misses
    under the default budget, against 909 of the earlier design) and F3's oscillation after
    tail-out is 52.0 kN m against ``pi``'s 79.9 (46.3 before the box retune of
    ``registry.NMPC_EKF_TUNING``; the earlier design 79.3, ``strip_slack``): below
    ``pi``'s, the campaign's bound being 2x it."""
    osc, st, _ = _run(mill_model, f"nmpc-drive+ekf:deadline_clock=off,{EARLIER_NMPC}", plant_overrides=_saturation_case())
    assert st["fallbacks"] <= 20, st
    assert st["deadline_misses"] == 0, st
    assert st["limit_slack_active"] > 1000  # the limits could not be met on most samples
    assert np.isfinite(osc)
    pi, _, _ = _run(mill_model, "pi", plant_overrides=_saturation_case())
    osc, st, _ = _run(mill_model, "nmpc-drive+ekf", plant_overrides=_saturation_case())
    assert st["fallbacks"] <= 20 and st["deadline_misses"] <= 20, st
    assert osc < pi, (osc, pi)


@pytest.mark.slow
@pytest.mark.parametrize("case", ["saturation", "torque_limit"])
def test_drive_side_designs_on_a_saturating_drive(mill_model, case):
    """Every drive-side design keeps F3's oscillation after tail-out at most 2 x ``pi``'s on the same
    faulted plant, and the NMPC's QPs fail on at most 20 samples (1 % of the run).  ``saturation``:
    the campaign's plant limit at 1.05 x the trim motor torque; ``torque_limit``: the limit halved
    at 5.0 s (``torque_limit:F3@5.0=0.5``).  Measured (N m, pi 79630 in both): saturation
    lqr-drive+ekf 38940, lqr-combined+ekf 37994, nmpc-drive+ekf 52028 (0 fallbacks; 46254 before
    the box retune; the earlier nmpc-drive+ekf 80609, 7 fallbacks); torque_limit 33724, 35496,
    29972 (0 fallbacks; the NMPC's figure before the box retune)."""
    kw = {"plant_overrides": _saturation_case()} if case == "saturation" else {"faults": ("torque_limit:F3@5.0=0.5",)}
    pi, _, _ = _run(mill_model, "pi", **kw)
    for design in ("lqr-drive+ekf", "lqr-combined+ekf", "nmpc-drive+ekf"):
        osc, st, status = _run(mill_model, design, **kw)
        assert osc <= 2.0 * pi, (design, osc, pi, status)
        if design.startswith("nmpc"):  # QPs that failed; the samples over the per-sample budget are counted apart
            assert st["fallbacks"] - st["deadline_misses"] <= 20, st


def test_lqr_input_integrals_hold_while_the_torque_does_not_follow(mill_model):
    """``torque_limit:F3@5.0=0.5``: the drive delivers half its torque from 5.0 s, which the design
    does not know; its readings show the torque short of the current loop's response and the
    integral of F3's trim stops moving in that direction (measured: 51 samples held, before and
    while the DriveLimit holds the limit).  Nominal, no integral is ever held."""
    _, st, _ = _run(mill_model, "lqr-drive+ekf", faults=("torque_limit:F3@5.0=0.5",))
    assert st["integrals_held"] > 10, st
    _, st0, status = _run(mill_model, "lqr-drive+ekf")
    assert st0["integrals_held"] == 0 and status == "ok", st0
