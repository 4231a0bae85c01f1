"""The roll-gap torque of a stalling or reversing roll (vibctl.plant.model: ``turning_sign``,
``STALL_SPEED``) and the stalled stand whose strip tears (``torque_limit:F3@3.9=0.15``)."""
import numpy as np
import pytest

from vibctl.loop.envelope import ROLL_REVERSED_FRACTION
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import STATUS_SEVERITY, simulate
from vibctl.plant.model import STALL_SPEED, turning_sign
from vibctl.plant.trim import trim
from vibctl.registry import make_controller

STALL = "torque_limit:F3@3.9=0.15"  # F3 held at 15 % of its torque limit while F4 pulls: the strip tears


def test_turning_sign_is_an_odd_smooth_step_exact_beyond_the_stall_speed():
    w = np.array([-3.0, -STALL_SPEED, -0.1, 0.0, 0.1, STALL_SPEED, 0.7, 7.45])
    g = np.array([float(turning_sign(x)) for x in w])
    # exactly +-1 from the stall speed on (the forward law is then taken as it is), 0 at standstill
    assert g[0] == -1.0 and g[1] == -1.0 and g[3] == 0.0 and g[5] == 1.0 and g[6] == 1.0 and g[7] == 1.0
    assert g[2] == -g[4] and 0 < g[4] < 1
    # continuously differentiable: central differences across the joins at +-STALL_SPEED and at 0 agree
    # with the analytic slope (0 at the joins, 1.5 / STALL_SPEED at 0) to 1e-5: h = 1e-6 rad/s, and the
    # one-sided curvature at a join (-3 / STALL_SPEED^2) leaves 0.75 h / STALL_SPEED^2 = 3e-6 there
    h = 1e-6
    for x0, slope in ((STALL_SPEED, 0.0), (-STALL_SPEED, 0.0), (0.0, 1.5 / STALL_SPEED)):
        d = (float(turning_sign(x0 + h)) - float(turning_sign(x0 - h))) / (2 * h)
        assert d == pytest.approx(slope, abs=1e-5)


def _load_torque_at(model, tr, stand, w_L):
    """``(load torque, tension torque (T_B - T_F) R, P R mu)`` of ``stand`` at the trim with its roll at
    ``w_L`` (rad/s), excitation off (no ripple)."""
    x = tr.x.copy()
    x[model.index(f"{stand}.omega_L")] = w_L
    p = tr.p.copy()
    p[model.schedule_index("excitation")] = 0.0
    y = np.asarray(model.y(x, np.zeros(model.nu), p, 0.0)).ravel()
    o = lambda n: float(y[model.output_index(f"{stand}.{n}")])  # noqa: E731
    s = model.mill.stand(stand)
    T_tens = (o("back_tension") * s.B * s.H - o("front_tension") * s.B * s.h) * s.R
    return o("load_torque"), T_tens, o("rolling_force") * s.R * o("friction")


def test_deformation_torque_opposes_the_roll_whichever_way_it_turns(mill_model):
    m, tr = mill_model, trim(mill_model)
    s = m.mill.stand("F3")
    P = float(np.asarray(m.y(tr.x, np.zeros(m.nu), tr.p, 0.0)).ravel()[m.output_index("F3.rolling_force")])
    for w in (STALL_SPEED, 1.0, 7.45, 20.0):
        T_L, T_tens, PRmu = _load_torque_at(m, tr, "F3", w)
        # forward: the published law P R a exp(-b R w + c) + (T_B - T_F) R (1e-12: one formula, rounding)
        assert PRmu == pytest.approx(P * s.R * s.mu_a * np.exp(-s.mu_b * s.R * w + s.mu_c), rel=1e-12)
        assert T_L == pytest.approx(PRmu + T_tens, rel=1e-12)
    for w in (-STALL_SPEED, -2.0, -7.45):
        T_L, T_tens, PRmu = _load_torque_at(m, tr, "F3", w)
        # a reversed roll: the friction law at the speed's magnitude, and the deformation torque turned
        # with the roll (it opposes the motion; 1e-12: rounding)
        assert PRmu == pytest.approx(_load_torque_at(m, tr, "F3", -w)[2], rel=1e-12)
        assert T_L - T_tens == pytest.approx(-PRmu, rel=1e-12)
    # at standstill no deformation torque, only the tensions' (1e-9 of P R mu: the subtraction's rounding)
    T_L, T_tens, PRmu = _load_torque_at(m, tr, "F3", 0.0)
    assert abs(T_L - T_tens) < 1e-9 * PRmu


def test_forward_rolling_slope_from_the_stall_speed_on(mill_model):
    # the roll equation's slope d(dw_L/dt)/dw_L just above STALL_SPEED is the forward law's: the reversing
    # branch adds nothing to the Jacobian there (the design models' linearizations, the EKF's)
    import casadi as ca

    m, tr = mill_model, trim(mill_model)
    assert m.mill.strain_rate == "setpoint"  # the rolling force does not depend on w_L (else one more term)
    s, iw = m.mill.stand("F3"), m.index("F3.omega_L")
    x = tr.x.copy()
    x[iw] = 1.001 * STALL_SPEED
    p = tr.p.copy()
    p[m.schedule_index("excitation")] = 0.0
    xs = ca.SX.sym("x", m.nx)
    J = ca.Function("J", [xs], [ca.jacobian(m.f(xs, np.zeros(m.nu), p, 0.0), xs)])
    slope = float(J(x)[iw, iw])
    _, _, PRmu = _load_torque_at(m, tr, "F3", x[iw])
    # J_L dw/dt = T_ML - T_L - C_L w: the spindle damping's slope -C (1 + 3 gamma dw^2), the falling
    # friction's +b R P R mu, the roll bearing's -C_L (1e-9: sums of terms of 1e7, rounding)
    dw = x[m.index("F3.omega_M")] / s.gear_ratio - x[iw]
    want = (-s.C * (1 + 3 * s.gamma * dw**2) + s.mu_b * s.R * PRmu - s.C_L) / s.J_L
    assert slope == pytest.approx(want, rel=1e-9)


def test_stalled_stand_ends_finite_with_a_named_status(mill_model):
    # field, tail-out, F3 held at 15 % of its torque from 3.9 s: F4 pulls the F3-F4 span past its strength
    # (the strip tears, ~4.02 s), F2 pushes the F2-F3 span slack, and F3's roll stalls.  Before the torque
    # law turned with the roll it ran backwards and away to a non-finite state (~5.5 s)
    ctrl, est = make_controller("lqr-tension+ekf")
    r = simulate(mill_model, get_scenario("tail-out"), ctrl, estimator=est, conditions="field", faults=[STALL])
    assert r.t[-1] == pytest.approx(5.78, abs=1e-9)  # the whole run: no sample cut for a non-finite state
    assert all(np.all(np.isfinite(v)) for v in r.signals.values())
    assert r.status != "non_finite_state" and r.status in STATUS_SEVERITY
    tears = [e for e in r.events if e["event"] == "strip_break" and e.get("cause") == "strip_tear"]
    assert [e["gap"] for e in tears] == ["F3-F4"]
    w = r["F3.omega_L"]
    w_set = w[0]
    # the path: F3's roll is driven into the stall zone of the torque law (measured down to 0.065 rad/s,
    # STALL_SPEED 0.5) and stays there (measured 0.098 rad/s at the end) ...
    assert w.min() < STALL_SPEED and w[-1] < STALL_SPEED
    # ... without turning backwards: above the reversal check's -2 % of its set speed
    assert w.min() > -ROLL_REVERSED_FRACTION * w_set
    # no runaway: every roll within 4x its set speed (measured: F2's, emptied at the tail-out with its
    # spindle unwinding, peaks at 3.0x; F3 and F4 stay below 1.1x)
    for s in mill_model.stands:
        v = r[f"{s}.omega_L"]
        assert np.max(np.abs(v)) < 4 * abs(v[0]), s


def test_setup_torque_from_a_scenario_file_and_only_with_the_speed_loops_open(f3_model, tmp_path):
    # a scenario file's setup_torque reaches the run; with the speed loops closed (pi) it adds nothing
    import json

    from vibctl.controllers import NoControl, SpeedPI
    from vibctl.loop.scenarios import load_scenario
    from vibctl.loop.simulate import setup_torque_steps

    doc = {"name": "no-front", "t_start": 0.0, "duration": 1.0, "setup_torque": True,
           "events": [{"kind": "tension", "t": 0.5, "stand": "exit", "size": 0.0}]}
    (tmp_path / "nf.json").write_text(json.dumps(doc))
    sc = load_scenario(tmp_path / "nf.json")
    assert sc.setup_torque is True
    t = sc.times(1e-3)
    P = sc.schedule(f3_model, t)
    tr = trim(f3_model, P[:, 0])
    assert setup_torque_steps(f3_model, f3_model, sc, SpeedPI(), P, tr.x) is None
    U = setup_torque_steps(f3_model, f3_model, sc, NoControl(), P, tr.x)
    dT = U[f3_model.input_index("F3.torque_trim")]
    # zero before the switch; after it the front tension's torque T_F0 R plus its K_q share of P R mu
    # (measured 292 kN m in csp-f3: more than T_F0 R = 146 kN m alone, less than 3x it)
    s = f3_model.mill.stand("F3")
    assert np.all(dT[t < 0.5] == 0.0)
    assert s.T_F0 * s.R < dT[-1] < 3 * s.T_F0 * s.R and np.ptp(dT[t > 0.5]) == 0.0


@pytest.mark.filterwarnings("ignore::UserWarning")  # cut before the no_front switch: its window absent
def test_setup_torque_is_the_same_record_on_either_loop(f3_model):
    # the set-up torque steps go in with the command (like an injection): the compiled loop and the
    # per-sample loop give one record, to 1e-9 of each signal's size (the pins' tolerance: rounding)
    from vibctl.controllers import NoControl

    sc = get_scenario("paper-fig4")
    a = simulate(f3_model, sc, NoControl(), duration=2.5)
    b = simulate(f3_model, sc, NoControl(), duration=2.5, loop="per_sample")
    assert a.solver["loop"] == "compiled" and b.solver["loop"] == "per_sample"
    assert np.ptp(a["F3.torque_trim"]) > 4e4  # the no_back step (45 kN m) is in the run
    for n, v in a.signals.items():
        scale = max(float(np.nanmax(np.abs(v))), 1e-30)
        assert np.allclose(v, b.signals[n], rtol=1e-9, atol=1e-9 * scale), n
