"""Drive-train plant options: the three-inertia train (``J_S``, ``K_S``, ``C_S``) and the second-order
torque loop (``torque_loop_hz``, ``torque_loop_zeta``): their linear modes and step response against
independent computations, their range checks, the default off, the design model's states in the plant."""
import math

import numpy as np
import pytest
import scipy.linalg

from vibctl.plant.linearize import linearize, modes
from vibctl.plant.model import DRIVE_TRAIN_STATES, build_model
from vibctl.plant.params import ParameterError, StandParams, apply_overrides, parse_overrides
from vibctl.plant.presets import load_preset
from vibctl.plant.trim import trim
from cli_errors import cli_error

# a stand whose torsional dynamics are the bare chain: no viscous terms, load torque independent of the
# roll speed (mu_b = 0; the one-stand published model's force does not follow the speed), speed loop open
BARE = {"F3.C": 0.0, "F3.C_M": 0.0, "F3.C_L": 0.0, "F3.mu_b": 0.0, "F3.gear_ratio": 2.0}


def _open_loop_trim(model):
    p = model.nominal_schedule.copy()
    p[model.schedule_index("speed_loop")] = 0.0
    return trim(model, p)


def test_three_inertia_modes_are_the_chain_eigenvalues():
    J_S, K_S = 1500.0, 2.0e8
    m = build_model(apply_overrides(load_preset("csp-f3"), {**BARE, "F3.J_S": J_S, "F3.K_S": K_S}))
    tr = _open_loop_trim(m)
    assert tr.residual < 1e-8
    s = m.mill.stand("F3")
    n = s.gear_ratio
    # independent chain on the spindle side of the gear: motor J_M n^2 -K_S- J_S -K_t- J_L, the spindle's
    # tangent stiffness K (1 - tw^2 / 2) at the trim's spindle twist (total twist minus the motor-side one)
    tw = tr.x[m.index("F3.twist")] - tr.x[m.index("F3.motor_twist")]
    K_t = s.K * (1 - tw**2 / 2)
    M = np.diag([s.J_M * n**2, J_S, s.J_L])
    Kc = np.array([[K_S, -K_S, 0.0], [-K_S, K_S + K_t, -K_t], [0.0, -K_t, K_t]])
    w2 = scipy.linalg.eigh(Kc, M, eigvals_only=True)
    f_chain = np.sqrt(w2[1:]) / (2 * math.pi)
    ms = modes(linearize(m, tr).A, m.state_names, 1.0, 2000.0)
    f_model = np.array([md.freq_hz for md in ms])
    assert f_model.shape == (2,)
    # both are eigenvalues of the same undamped chain computed two ways: agreement to rounding of the
    # eigen-solvers (1e-9), far below the 1e-3 a mis-referred inertia or stiffness would shift them
    assert f_model == pytest.approx(f_chain, rel=1e-9)
    assert max(md.zeta for md in ms) < 1e-9  # nothing damps the bare chain
    # the second mode is carried by the motor-side shaft: its twist takes part, the first mode's spindle
    assert f_model[1] > 3 * f_model[0]


def test_three_inertia_with_a_vanishing_intermediate_inertia_is_the_two_inertia_train():
    base = apply_overrides(load_preset("csp-f2-f4"), {})
    m2 = build_model(base)
    m3 = build_model(apply_overrides(base, {"F3.J_S": 1.0, "F3.K_S": 1e11}))
    l2, l3 = linearize(m2, trim(m2)), linearize(m3, trim(m3))
    f2 = max(modes(l2.A, l2.state_names, 5, 60, stands=l2.stands), key=lambda md: md.twist_participation["F3"])
    f3 = max(modes(l3.A, l3.state_names, 5, 60, stands=l3.stands), key=lambda md: md.twist_participation["F3"])
    # J_S = 1 kg m^2 (1e-4 of the train) and a shaft 1e4 x the spindle's stiffness shift F3's mode by
    # ~1e-4 relative; 1e-3 leaves room for that and fails on any error in the coupling
    assert f3.freq_hz == pytest.approx(f2.freq_hz, rel=1e-3)
    assert f3.zeta == pytest.approx(f2.zeta, rel=2e-2)


@pytest.mark.parametrize("zeta", [0.3, 1.4])
def test_second_order_torque_loop_step_is_the_analytic_one(zeta):
    f_hz, dT = 80.0, 2.0e4
    m = build_model(apply_overrides(load_preset("csp-f3"), {"F3.torque_loop_hz": f_hz, "F3.torque_loop_zeta": zeta}))
    tr = _open_loop_trim(m)
    u = np.zeros(m.nu)
    u[m.input_index("F3.torque_trim")] = dT  # speed loop open: the torque reference steps by dT
    dt = 1e-4
    step = m.step_function(dt, 4)
    x, out = tr.x.copy(), []
    i = m.index("F3.motor_torque")
    for k in range(300):
        x = np.asarray(step(x, u, tr.p, k * dt)).ravel()
        out.append(x[i] - tr.x[i])
    t = dt * np.arange(1, 301)
    w = 2 * math.pi * f_hz
    if zeta < 1:
        wd = w * math.sqrt(1 - zeta**2)
        ref = dT * (1 - np.exp(-zeta * w * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * t)))
    else:
        r1, r2 = -w * (zeta - math.sqrt(zeta**2 - 1)), -w * (zeta + math.sqrt(zeta**2 - 1))
        ref = dT * (1 + (r2 * np.exp(r1 * t) - r1 * np.exp(r2 * t)) / (r1 - r2))
    # RK4 at 25 us substeps on a 500 rad/s pair: error ~ (h w)^4 / 120 ~ 2e-8 of the step; 1e-6 of it
    assert np.max(np.abs(np.array(out) - ref)) < 1e-6 * dT
    if zeta < 1:  # the overshoot a first-order lag never has
        assert max(out) == pytest.approx(dT * (1 + math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))), rel=1e-4)


def test_options_off_leave_the_model_as_it_is():
    assert (StandParams("F3").J_S, StandParams("F3").torque_loop_hz) == (0.0, 0.0)
    m0 = build_model(load_preset("csp-f2-f4"))
    assert not any(n.split(".", 1)[1] in DRIVE_TRAIN_STATES for n in m0.state_names)
    m = build_model(apply_overrides(load_preset("csp-f2-f4"), {"F3.J_S": 0.0, "F3.K_S": 5e8, "F3.torque_loop_hz": 0}))
    assert m.state_names == m0.state_names and m.output_names == m0.output_names
    t0 = trim(m0)
    x = t0.x * (1 + 0.01 * np.sin(np.arange(m0.nx)))  # off the trim: every term of f acts
    a, b = (np.asarray(mm.f(x, t0.u, t0.p, 0.3)).ravel() for mm in (m0, m))
    assert np.array_equal(a, b)  # bit-identical: the same expressions


def test_plant_with_options_holds_the_design_states_first_by_name():
    m0 = build_model(load_preset("csp-f2-f4"))
    m = build_model(apply_overrides(load_preset("csp-f2-f4"), {"F3.J_S": 1000.0, "F3.K_S": 4e8,
                                                               "F4.torque_loop_hz": 150.0}))
    assert m.state_names[:m0.nx] == m0.state_names
    assert m.state_names[m0.nx:] == ("F3.motor_twist", "F3.omega_S", "F4.motor_torque_rate")
    assert np.array_equal(m.states_of(m0), np.arange(m0.nx))
    with pytest.raises(ParameterError, match="design model has a drive-train option"):
        m0.states_of(m)
    tr, t0 = trim(m), trim(m0)
    # steady state: the motor-side shaft carries the spindle's torque, the train's twist is the sum of both
    i = m.index("F3.motor_twist")
    assert tr.x[i] * 4e8 == pytest.approx(tr.output("F3.shaft_torque"), rel=1e-9)
    assert tr.output("F3.motor_shaft_torque") == pytest.approx(tr.output("F3.shaft_torque"), rel=1e-9)
    assert tr.output("F3.shaft_torque") == pytest.approx(t0.output("F3.shaft_torque"), rel=1e-6)


@pytest.mark.parametrize("item, text", [
    ("F3.J_S=-1", "F3.J_S=-1.0 is out of range; valid range [0, 1e+07] kg m^2"),
    ("F3.J_S=1000", "F3.K_S=0.0 with F3.J_S=1000 kg m^2"),
    ("F3.torque_loop_hz=1", "F3.torque_loop_hz=1.0 is out of range; valid 0 (first-order lag tau_T) or [5, 5000] Hz"),
    ("F3.torque_loop_zeta=0", "F3.torque_loop_zeta=0.0 is out of range; valid range [0.05, 2]"),
])
def test_bad_option_is_one_line_naming_it_and_its_range(item, text):
    with pytest.raises(ParameterError) as e:
        apply_overrides(load_preset("csp-f2-f4"), parse_overrides([item]))
    assert text in str(e.value) and "\n" not in str(e.value)


def test_linearize_refuses_a_bad_plant_option_in_one_line(capsys):
    err = cli_error(capsys, "linearize", "--preset", "csp-f2-f4", "--plant-set", "F3.torque_loop_hz=1", "--json")
    assert "--plant-set" in err and "F3.torque_loop_hz" in err and "[5, 5000] Hz" in err


def test_design_loop_on_a_plant_with_a_second_shaft_mode_reports_it():
    from vibctl.analysis.closed_loop import linearize_document

    m = build_model(load_preset("csp-f3"))
    po = {"F3.J_S": 1200.0, "F3.J_M": 10800.0, "F3.K_S": 3.5e8, "F3.C_S": 1e3}
    doc = linearize_document(m, "steady", "pi", 1e-3, plant_overrides=po)
    (dm,) = doc["drive_train_modes"]
    assert (dm["stand"], dm["kind"]) == ("F3", "shaft")
    # pi is the plant's own speed loop: the loop's mode is the plant's, inside 60-120 Hz for this train
    assert dm["freq_hz"] == pytest.approx(dm["open_loop_freq_hz"], rel=1e-9) and 60 < dm["freq_hz"] < 120
    assert doc["states"][-2:] == ["F3.motor_twist", "F3.omega_S"]
    fb = linearize_document(m, "steady", "lqr-drive+ekf", 1e-3, plant_overrides=po, conditions="field")
    (dl,) = fb["drive_train_modes"]
    # the design knows nothing of the mode: it stays within a few per cent of the plant's frequency,
    # and a stable loop (zeta > 0) is what the design must not lose
    assert dl["freq_hz"] == pytest.approx(dm["freq_hz"], rel=0.1) and dl["zeta"] > 0
    nominal = linearize_document(m, "steady", "lqr-drive+ekf", 1e-3, conditions="field")
    assert "drive_train_modes" not in nominal
    # the option on the design model itself (--set): the open loop reports the plant's mode as it is
    own = linearize_document(build_model(apply_overrides(load_preset("csp-f3"), po)), "steady")
    (do,) = own["drive_train_modes"]
    assert do["freq_hz"] == pytest.approx(do["open_loop_freq_hz"], rel=1e-12) and own["plant_overrides"] == {}


def test_state_feedback_run_on_a_plant_with_drive_train_states():
    from vibctl.loop.scenarios import get_scenario
    from vibctl.loop.simulate import simulate
    from vibctl.registry import make_controller

    m = build_model(load_preset("csp-f3"))
    c, _ = make_controller("lqr-drive")
    po = {"F3.J_S": 1200.0, "F3.K_S": 3.5e8, "F3.torque_loop_hz": 150.0}
    r = simulate(m, get_scenario("steady"), c, duration=0.3, plant_overrides=po)
    r0 = simulate(m, get_scenario("steady"), c, duration=0.3)
    assert r.status == "ok" and np.all(np.isfinite(r.signals["F3.motor_shaft_torque"]))
    # the design sees the plant's states named as its own (a wrong state would be a torque error of
    # MN m): the published excitation's shaft-torque swing is the nominal plant's within 20 %
    # (the extra mode and the faster torque loop change it by a few per cent)
    swing, swing0 = (np.ptp(x.signals["F3.shaft_torque"]) for x in (r, r0))
    assert swing == pytest.approx(swing0, rel=0.2)
