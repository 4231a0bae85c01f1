"""Physics checks of the plant (DESIGN section 2-3): published data, modes, trim, tension findings."""
import numpy as np
import pytest

from vibctl.controllers import NoControl, SpeedPI
from vibctl.linearize import linearize, torsional_mode
from vibctl.metrics import compute_metrics
from vibctl.model import build_model
from vibctl.presets import load_preset, preset_names, preset_notes
from vibctl.rolling import solve_pass
from vibctl.scenarios import get_scenario
from vibctl.simulate import simulate
from vibctl.trim import trim


def test_f3_rolling_force_against_measurement():
    # measured F3 pass: mean rolling force 25 165 kN; the model must be within 10 %
    mill = load_preset("csp-f2-f4")
    F3 = mill.stand("F3")
    ps = solve_pass(F3, 60.24e6, 60.15e6, F3.omega_r)
    assert abs(ps.P - 25.165e6) / 25.165e6 < 0.10
    # the Hitchcock arc against the measured 46.7 mm (E_R chosen for it): within 2 %
    assert abs(ps.l_c - 46.7e-3) / 46.7e-3 < 0.02
    # flattening lengthens the arc over the rigid sqrt(R dh)
    assert ps.l_c > ps.l_c_rigid


def test_neighbour_contact_arcs_against_measurement():
    # measured contact arcs F2 74.9 mm, F4 26.1 mm (inputs only, not fitted): within 5 %
    mill = build_model(load_preset("csp-f2-f4"))
    assert abs(mill.passes["F2"].l_c - 74.9e-3) / 74.9e-3 < 0.05
    assert abs(mill.passes["F4"].l_c - 26.1e-3) / 26.1e-3 < 0.05


def test_back_tension_raises_force_through_Kq():
    # K_q = 1 - (0.7 q_b + 0.3 q_f)/K_d: dropping 60 MPa of back tension at K_d ~ 252 MPa
    # raises P by 0.7*60/(252-0.7*60-0.3*60) ~ 22 % with the arc frozen; the Hitchcock fixed point
    # lengthens the arc with the force by a further ~1.5 %, so ~23.5 %
    F3 = load_preset("csp-f2-f4").stand("F3")
    p_both = solve_pass(F3, 60.24e6, 60.15e6, F3.omega_r).P
    p_noback = solve_pass(F3, 0.0, 60.15e6, F3.omega_r).P
    assert p_noback / p_both == pytest.approx(1.235, abs=0.015)


def test_one_stand_mode_and_trim(f3_model):
    tr = trim(f3_model)
    assert tr.residual < 1e-9
    # trim motor torque ~1.8e6 N m, consistent with the published T_M0 = 2e6 (within 10 %)
    assert tr.output("F3.motor_torque") == pytest.approx(1.8e6, rel=0.1)
    lin = linearize(f3_model, tr)
    m = torsional_mode(lin, "F3")
    # undamped two-inertia frequency sqrt(K (J_M+J_L)/(J_M J_L)) = 17.37 Hz, softened by Duffing at the twist
    assert m.freq_hz == pytest.approx(17.3, abs=0.15)
    # damping with the falling-friction slope: survey computes 0.074 at P = 25.2 MN; ours has P = 24.1 MN
    assert m.zeta == pytest.approx(0.075, abs=0.01)


def test_mill_modes_calibrated_to_field(mill_model):
    lin = linearize(mill_model, trim(mill_model))
    f3 = torsional_mode(lin, "F3")
    f2 = torsional_mode(lin, "F2")
    assert 17.0 <= f3.freq_hz <= 23.0  # field: F3 torque ~20 Hz
    assert 14.0 <= f2.freq_hz <= 20.0  # field: F2 torque ~17 Hz
    assert f3.zeta > 0  # stable under the PI baseline


def test_elastic_strip_modulus_stiffens_the_coupled_mode():
    # with the elastic 1.2e11 Pa the strip spans are stiff springs: F3's coupled mode near 35 Hz
    m = build_model(load_preset("csp-f2-f4", {"E_s": 1.2e11}))
    # (the stiff strip also lifts the looper-tension mode to ~5 Hz, into the 5-60 Hz band: look above it)
    f3 = torsional_mode(linearize(m, trim(m)), "F3", band_hz=(10.0, 60.0))
    assert 30.0 <= f3.freq_hz <= 40.0


@pytest.mark.parametrize("preset", ["csp-f3", "csp-f2-f4", "csp-f1-f6"])
@pytest.mark.parametrize("ctrl", [NoControl, SpeedPI])
def test_stays_at_trim_without_excitation(preset, ctrl):
    m = build_model(load_preset(preset))
    sc = get_scenario("impact")  # excitation off; stop before the force step at 0.5 s
    r = simulate(m, sc, ctrl(), duration=0.45)
    for s in m.stands:
        T = r[f"{s}.shaft_torque"]
        # RK4 of an exact equilibrium: drift only from round-off, far below 1 N m out of MN m
        assert np.max(np.abs(T - r.trim.output(f"{s}.shaft_torque"))) < 1e-6 * abs(r.trim.output(f"{s}.shaft_torque")) + 1.0
    for g in m.gaps:
        assert np.max(np.abs(r[f"{g}.tension"] - r.trim.output(f"{g}.tension"))) < 1.0  # Pa


def test_paper_fig4_published_tension_findings(f3_model):
    r = simulate(f3_model, get_scenario("paper-fig4"), SpeedPI())
    w = compute_metrics(r)["windows"]
    both, noback, nofront = (w[k]["F3"] for k in ("both", "no_back", "no_front"))
    # without front tension the mean shaft torque rises (T_F R no longer unloads the roll)
    assert nofront["shaft_torque_mean_Nm"] > 1.1 * both["shaft_torque_mean_Nm"]
    # without back tension the rolling force rises (K_q), ~22 %
    P = r["F3.rolling_force"]
    t = r.t
    p_both = P[(t > 0.5) & (t < 2)].mean()
    p_noback = P[(t > 2.5) & (t < 4)].mean()
    assert p_noback / p_both == pytest.approx(1.22, abs=0.03)


def test_tail_out_grows_and_bite_shrinks_f3_oscillation(mill_model):
    # field records: tail leaves F2 -> F3 torque vibration grows; F4 bites -> F3 vibration falls
    tail = compute_metrics(simulate(mill_model, get_scenario("tail-out"), SpeedPI()))["windows"]
    assert tail["after"]["F3"]["shaft_torque_osc_rms_Nm"] > 1.1 * tail["before"]["F3"]["shaft_torque_osc_rms_Nm"]
    assert tail["after"]["F2-F3"]["tension_mean_Pa"] < 0.6 * tail["before"]["F2-F3"]["tension_mean_Pa"]
    bite = compute_metrics(simulate(mill_model, get_scenario("bite"), SpeedPI()))["windows"]
    assert bite["after"]["F3"]["shaft_torque_osc_rms_Nm"] < bite["before"]["F3"]["shaft_torque_osc_rms_Nm"]


def test_presets_document_assumptions():
    for name in preset_names():
        notes = preset_notes(name)
        assert len(notes) >= 5, name
        assert all(isinstance(v, str) and len(v) > 20 for v in notes.values())
