"""The NMPC designs' linear loop with the estimator and the field delays
(:func:`vibctl.analysis.closed_loop.nmpc_output_feedback_loop`): its assembly, and the damping
of F3's torsional mode against the response of the nonlinear plant to a load-torque impulse.

The nonlinear response is the difference of two field runs in ``steady`` with the same seed (the
same sensor noise and roll-gap excitation), one started with F3's roll speed stepped by
``DW_RAD_S`` (a load-torque impulse of ``J_L * DW_RAD_S``): what remains is the loop's answer to
the impulse, plus the second-order terms of the plant's and the controller's nonlinearity.
"""
from __future__ import annotations

import numpy as np
import pytest

from vibctl.analysis import signals as sg
from vibctl.analysis.closed_loop import (linearize_document, nmpc_closed_loop, nmpc_output_feedback_loop,
                                         nmpc_torsional_mode, operating_point, torsional_damping)
from vibctl.controllers.lqr_design import active_states
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate
from vibctl.plant.linearize import linearize
from vibctl.plant.model import build_model
from vibctl.plant.presets import load_preset
from vibctl.registry import make_controller

# nmpc-drive+ekf before its estimator was retuned for the disk margin (docs/controllers.md)
EARLIER_NMPC = "nmpc-drive+ekf:ekf.actuator=1e-4,ekf.torque_reading_scale=1,ekf.load_rw_gain=3,weights.input_rate=1;6e4"
DW_RAD_S = 0.2  # F3 roll-speed step: ~15 kN m of shaft torque swing, 2x the noise's
DUR_S = 0.6  # s: the F3 mode of nmpc-tension+ekf (20 Hz, zeta 0.09) decays to 1/e in 0.09 s


@pytest.fixture(scope="module")
def mill():
    m = build_model(load_preset("csp-f2-f4"))
    return m, operating_point(m, "steady")


def _impulse_responses(m, tr, spec):
    """F3 shaft torque answering the roll-speed step: nonlinear (difference of two seeded field
    runs) and the linear loop's (the same initial state, the estimator at the trim)."""
    sc = get_scenario("steady")
    runs = []
    for dw in (0.0, DW_RAD_S):
        x0 = np.asarray(tr.x, float).copy()
        x0[m.index("F3.omega_L")] += dw
        ctrl, est = make_controller(spec)
        r = simulate(m, sc, ctrl, est, dt=1e-3, duration=DUR_S, seed=0, conditions="field", x0=x0)
        assert r.status == "ok"
        runs.append(r)
    y_nl = runs[1]["F3.shaft_torque"] - runs[0]["F3.shaft_torque"]
    loop = nmpc_output_feedback_loop(spec, m, tr, conditions="field")
    idx = [int(i) for i in active_states(m, tr.p)]
    lin = linearize(m, tr)
    c = lin.C[list(lin.output_names).index("F3.shaft_torque"), idx]
    s = np.zeros(loop.A.shape[0])
    s[idx.index(m.index("F3.omega_L"))] = DW_RAD_S
    y_lin = np.empty(y_nl.size)
    for k in range(y_nl.size):
        y_lin[k] = c @ s[:len(idx)]
        s = loop.A @ s
    return y_nl, y_lin


def test_ideal_loop_holds_the_state_feedback_poles(mill):
    """Without delays the estimator's error is autonomous (separation): every pole of the NMPC's
    state-feedback loop with the same gain is a pole of the output-feedback loop. Both are built
    from one gain and one ZOH; the eigenvalues agree to rounding (1e-7 on |z| ~ 1)."""
    m, tr = mill
    ctrl, _ = make_controller("nmpc-drive+ekf")
    Acl, _, _ = nmpc_closed_loop(ctrl, m, tr, estimator=True)
    sf = np.linalg.eigvals(Acl)
    of = np.linalg.eigvals(nmpc_output_feedback_loop("nmpc-drive+ekf", m, tr, conditions="ideal").A)
    sf = sf[np.abs(sf) > 1e-6]  # the held tooth-line states (z = 0) of the state-feedback loop
    assert max(np.min(np.abs(of - z)) for z in sf) < 1e-7


def test_tension_design_zeta_matches_nonlinear_decay(mill):
    """nmpc-tension+ekf with the loopers and speed trims (``registry.NMPC_TENSION_FORMER``; the
    linearization does not yet take the tension model's tooth lines, whose observer reads the pivot's
    entry of every stand's disturbance estimate): F3's mode (~20 Hz, zeta ~0.09, almost all of the response's energy) against
    the free decay of the nonlinear response. The decay estimator reads the linear loop's own response
    within 0.005 of the mode (one mode dominates); the nonlinear response reads 0.008 below it
    (measured; the QP prepared every 3rd sample at the moving state, the noise's cross terms):
    tolerance 0.025, a quarter of the mode's zeta."""
    from vibctl.registry import NMPC_TENSION_FORMER

    m, tr = mill
    mode, share = nmpc_torsional_mode(NMPC_TENSION_FORMER, m, tr, conditions="field")
    assert mode is not None and share > 0.9 and 15.0 < mode.freq_hz < 25.0
    y_nl, y_lin = _impulse_responses(m, tr, NMPC_TENSION_FORMER)
    est_lin = sg.free_decay_damping(y_lin, 1000.0)
    est_nl = sg.free_decay_damping(y_nl, 1000.0)
    assert abs(est_lin.zeta - mode.zeta) < 0.005, (est_lin, mode.zeta)
    assert abs(est_nl.zeta - mode.zeta) < 0.025, (est_nl, mode.zeta)
    assert abs(est_nl.freq_hz - mode.freq_hz) < 1.0
    assert torsional_damping(m, NMPC_TENSION_FORMER, "steady", conditions="field").zeta == pytest.approx(mode.zeta)


def test_drive_design_is_overdamped_on_the_nonlinear_plant(mill):
    """nmpc-drive+ekf: the largest share of F3's response is an overdamped (real) pole (7.88 Hz,
    56 % measured; 58 % before the robust estimator); the rest of the 5-60 Hz band holds damped
    pairs and the tooth-line model's two lightly damped pairs at small shares, so no single
    decay rate is there to read. What is checked on the nonlinear plant is the loop the figure
    comes from: band-passed (5-60 Hz, the torsional band), the nonlinear response follows the
    linear loop's over the first 0.3 s (correlation 0.894 measured, 0.913 before the robust
    estimator, 0.945 with the earlier noisier tuning; the noise's cross terms are ~1-2 kN m of a
    14 kN m peak, the RTI's QP moves with the state: > 0.85), as the tension design's does (0.992
    measured)."""
    m, tr = mill
    mode, share = nmpc_torsional_mode("nmpc-drive+ekf", m, tr, conditions="field")
    assert mode is not None and mode.zeta == 1.0 and mode.eigenvalue.imag == 0.0 and 0.2 < share < 0.9
    doc = linearize_document(m, "steady", "nmpc-drive+ekf", conditions="field")
    assert doc["loop"].startswith("output feedback") and doc["torsional_mode"]["pole"] == "real"
    assert doc["torsional_mode"]["zeta"] == 1.0 and doc["torsional_mode"]["stand"] == "F3"
    y_nl, y_lin = _impulse_responses(m, tr, "nmpc-drive+ekf")
    assert np.abs(y_nl).max() == pytest.approx(np.abs(y_lin).max(), rel=0.15)  # the first swing (3.4 % measured; 2 % before the robust estimator, 7 % with the earlier tuning)
    b_nl, b_lin = sg.bandpass(y_nl, 1000.0, 5.0, 60.0), sg.bandpass(y_lin, 1000.0, 5.0, 60.0)
    assert np.corrcoef(b_nl[:300], b_lin[:300])[0, 1] > 0.85


def test_nmpc_loop_reports_its_disk_margin_and_input_side_noise_raises_it():
    """linearize_document of nmpc-drive+ekf (csp-f2-f4 tail-out before the event, field) holds the disk
    margin at F3's torque input, taken above 1 Hz (the linear loop's slow 0.12 Hz pair lies outside the
    unit circle and is counted, not checked). The shipped estimator has input-side process noise and
    the reading trusted 100x less (registry.NMPC_EKF_TUNING): about 0.62 near 13 Hz (above 0.5, the
    disk-margin target; 0.87 near 35 Hz before the tension process noise of the uncertainty box, which
    moves the smallest margin down to the speed-tension band, as on the LQR designs' soft-strip
    estimator). The earlier estimator, which trusts its model of the command's effect (the
    setting below), gives about 0.15 near 34 Hz (below 0.3: a phase margin under 17 deg). The bounds
    sit far from both values so the margin's frequency grid does not decide them."""
    m = build_model(load_preset("csp-f2-f4"))
    doc = linearize_document(m, "tail-out", "nmpc-drive+ekf", conditions="field")
    dm = doc["disk_margin"]
    assert dm["inputs"] == ["F3.torque_trim"] and dm["band_hz"][0] == 1.0 and dm["slow_unstable_poles"] == 2
    assert dm["alpha"] > 0.5 and 5.0 < dm["freq_hz"] < 50.0, dm
    earlier = linearize_document(m, "tail-out", EARLIER_NMPC, conditions="field")["disk_margin"]
    assert 0.05 < earlier["alpha"] < 0.3, earlier


def test_tension_design_with_neighbour_lines_builds_its_loop(mill):
    """The shipped nmpc-tension+ekf predicts F3's tooth lines on the pivot's entry of every stand's
    disturbance estimate; its linear loop takes the other entries as estimated. The loop exists and
    its F3 mode sits in the torsional band (15-25 Hz) with positive damping: a wrong entry or a
    dropped disturbance would fail to build (the matrix shapes) or move the mode out of the band."""
    m, tr = mill
    mode, share = nmpc_torsional_mode("nmpc-tension+ekf", m, tr, conditions="field")
    assert mode is not None and 15.0 < mode.freq_hz < 25.0 and mode.zeta > 0.0 and share > 0.5
