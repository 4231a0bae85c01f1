"""Physics checks of the plant (docs/model.md): published data, modes, trim, tension findings."""
import numpy as np
import pytest

from vibctl.controllers import NoControl, SpeedPI
from vibctl.plant.linearize import linearize, torsional_mode
from vibctl.analysis.metrics import compute_metrics
from vibctl.plant.model import build_model
from vibctl.plant.presets import load_preset, preset_names
from vibctl.plant.rolling import solve_pass
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate
from vibctl.plant.trim import trim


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


def test_mill_modes_calibrated_to_field(mill_model, f3_model):
    lin = linearize(mill_model, trim(mill_model))
    f3 = torsional_mode(lin, "F3")
    f2 = torsional_mode(lin, "F2")
    # E_s per gap is calibrated to the measured dominant torque frequencies F3 ~20 Hz, F2 ~17 Hz:
    # the calibration hits them to 0.5 Hz (the records give whole hertz)
    assert f3.freq_hz == pytest.approx(20.0, abs=0.5)
    assert f2.freq_hz == pytest.approx(17.0, abs=0.5)
    # the strip spans add little damping at these moduli: F3's mill mode keeps the one-stand paper
    # mode's damping (falling friction included) within 0.02, and both stay lightly damped (< 0.1)
    zeta_paper = torsional_mode(linearize(f3_model, trim(f3_model)), "F3").zeta
    assert abs(f3.zeta - zeta_paper) < 0.02
    assert 0.0 < f2.zeta < 0.1 and 0.0 < f3.zeta < 0.1


# Table 1 of the paper (docs/model.md, 'Table 1 and the set-up model'): force kN, torque per spindle kN m, power kW,
# rolling velocity m/s
TABLE1 = {"F2": (29503.0, 1663.7, 6069.0, 1.45), "F3": (25165.0, 861.8, 6567.0, 2.87),
          "F4": (16080.0, 296.8, 5241.0, 4.81)}


@pytest.fixture(scope="module")
def mill_trim(mill_model):
    from vibctl.analysis.closed_loop import linearize_document

    return linearize_document(mill_model)["trim"]["stands"]


@pytest.mark.parametrize("stand", ["F2", "F3", "F4"])
def test_table1_per_stand(mill_trim, stand):
    P_kN, T_kNm, W_kW, v = TABLE1[stand]
    st = mill_trim[stand]
    # rolling velocity = roll peripheral speed R w_L: within 5 % (F3 is the pivot, F2/F4 follow by
    # mass flow with the model's forward slips, which is why they are not exact)
    assert st["rolling_velocity_m_s"] == pytest.approx(v, rel=0.05)
    # force within 10 % of Table 1 (the target); the set-up adaptation coefficient is calibrated on it,
    # so it holds to 1 % (the coefficient is rounded to three digits)
    assert st["rolling_force_N"] == pytest.approx(P_kN * 1e3, rel=0.01)
    assert st["rolling_force_N"] == pytest.approx(st["force_adapt"] * st["rolling_force_raw_N"], rel=1e-9)
    # Table 1's torque reads per spindle (two driven work rolls): the model's one lumped shaft carries
    # twice it. F3 keeps the published torque law (not adapted): within 5 %; F2/F4 within 1 %
    assert st["shaft_torque_Nm"] == pytest.approx(2 * T_kNm * 1e3, rel=0.05 if stand == "F3" else 0.01)
    # power = torque x speed: torque within 5 % and speed within 5 % give power within 10 %
    assert st["rolling_power_W"] == pytest.approx(2 * W_kW * 1e3, rel=0.10)


def test_table1_torque_ratios_and_raw_forces(mill_trim):
    T = {s: mill_trim[s]["shaft_torque_Nm"] for s in TABLE1}
    # torque ratios within 20 % of Table 1's 1.93 and 0.34 (the target)
    assert T["F2"] / T["F3"] == pytest.approx(1663.7 / 861.8, rel=0.20)
    assert T["F4"] / T["F3"] == pytest.approx(296.8 / 861.8, rel=0.20)
    raw = {s: mill_trim[s]["rolling_force_raw_N"] / (TABLE1[s][0] * 1e3) for s in TABLE1}
    # the raw formula: F3 within 10 % of the measurement (a physics check, no adaptation needed);
    # F2 far low (its 109 MPa back tension: K_q ~ 0.57, the published ~0.6x at the new speed
    # ~0.66x) and F4 high (~1.1-1.2x): the reason the set-up model adapts per stand
    assert raw["F3"] == pytest.approx(1.0, abs=0.10)
    assert 0.55 < raw["F2"] < 0.75
    assert 1.05 < raw["F4"] < 1.30
    # F2's roll speed against Table 1's 0.588 rev/s: within 5 %
    assert mill_trim["F2"]["omega_L_rad_s"] / (2 * np.pi) == pytest.approx(0.588, rel=0.05)


def test_paper_mode_keeps_the_published_roll_speed(f3_model):
    assert trim(f3_model).output("F3.omega_L") == pytest.approx(2 * np.pi * 0.8, rel=1e-9)


def test_strip_grades():
    from vibctl.plant.params import GRADES, get_grade
    from vibctl.plant.params import ParameterError

    F3 = load_preset("csp-f2-f4").stand("F3")
    spah = solve_pass(F3, 60.24e6, 60.15e6, F3.omega_r, grade="SPA-H")
    sphc = solve_pass(F3, 60.24e6, 60.15e6, F3.omega_r, grade="SPHC")
    # SPHC against an independent evaluation of Misaka's plain-carbon law (C 0.05 %, x 1.15 plane strain)
    # at the F3 pass: the fitted coefficients agree within 2 % (fit residual 1.4 % over the range)
    Tk, C = F3.T_entry_C + 273.15, 0.05
    e_t = np.log(1.0 / (1.0 - spah.eps))
    misaka = 1.15 * 9.80665e6 * np.exp(0.126 - 1.75 * C + 0.594 * C**2 + (2851 + 2968 * C - 1120 * C**2) / Tk) \
        * e_t**0.21 * spah.eps_dot**0.13
    assert sphc.K_d == pytest.approx(misaka, rel=0.02)
    # the harder SPA-H raises the load markedly (paper's Fig. 5): K_d is 1.35x SPHC's, and the same
    # tension stresses subtract from both (K_d - 0.7 q_b - 0.3 q_f), so the force ratio is ~1.5
    assert spah.K_d / sphc.K_d == pytest.approx(1.35, abs=0.03)
    assert 1.35 < spah.P / sphc.P < 1.7
    assert set(GRADES) >= {"SPA-H", "SPHC"}
    with pytest.raises(ParameterError, match="strip grade 'X'"):
        get_grade("X")
    with pytest.raises(ParameterError, match="SPHC"):
        load_preset("csp-f2-f4", {"strip_grade": "S235"})
    m = build_model(load_preset("csp-f2-f4", {"strip_grade": "SPHC"}))
    tr = trim(m)
    assert tr.output("F3.rolling_force") < 0.85 * 25.165e6


def test_none_is_the_constant_published_motor_torque(f3_model):
    # under none (ripple xi = 0) the motor torque is the trim's constant: a paper-fig4 without the
    # per-case set-up torque switches both tensions and the motor torque must not move at all; round-off only
    import dataclasses

    m = build_model(load_preset("csp-f3", {"xi": 0.0}))
    constant = dataclasses.replace(get_scenario("paper-fig4"), setup_torque=False)
    r = simulate(m, constant, NoControl())
    T = r["F3.motor_torque"]
    assert np.ptp(T) < 1e-6 * T[0]
    assert T[0] == pytest.approx(r.trim.output("F3.shaft_torque") + 1e4 * r.trim.output("F3.omega_M"), rel=1e-6)
    # the basic automation (pi) does switch a feedforward with strip presence: named, and nonzero
    r = simulate(build_model(load_preset("csp-f2-f4")), get_scenario("tail-out"), SpeedPI())
    ff = r["F2.setup_feedforward"]
    assert ff[0] == pytest.approx(r.trim.output("F2.load_torque"), rel=0.01) and ff[-1] == 0.0


def test_paper_fig4_runs_each_tension_case_at_its_operating_point():
    # paper-fig4 (setup_torque): under none the constant motor torque of each tension case is that case's
    # set-up torque, so F3 keeps rolling forward at its set speed.  With one torque for all three cases the
    # open loop decelerates (no back tension: +45 kN m of load) and stalls (no front tension: +292 kN m)
    from vibctl.loop.automation import load_feedforward

    m = build_model(load_preset("csp-f3", {"xi": 0.0}))
    sc = get_scenario("paper-fig4")
    r = simulate(m, sc, NoControl())
    assert r.status == "ok"
    T, t, w = r["F3.motor_torque"], r.t, r["F3.omega_L"]
    w_r = m.mill.stand("F3").omega_r
    ff = load_feedforward(m, sc.schedule(m, t), r.trim.x, automation_on=True)[0]
    for name, a, b in sc.phases:
        k = (t > a + 0.05) & (t < b)  # after the drive's 3 ms torque lag has settled the step
        # constant within a case (round-off only), at the trim torque plus the case's set-up torque change
        assert np.ptp(T[k]) < 1e-6 * T[0], name
        assert T[k].mean() == pytest.approx(T[0] + ff[k].mean() - ff[0], rel=1e-6), name
        # the mean roll speed stays at its set point: 2 % covers the mean shift of the +-30 % tooth-excited
        # speed oscillation on the falling friction law (measured within 0.9 %)
        assert w[k & (t > a + 0.2)].mean() == pytest.approx(w_r, rel=0.02), name
    # the published kappa excites a +-30 % roll-speed oscillation; it never comes near a stall
    assert w.min() > 0.4 * w_r  # measured 0.61
    assert T[t > 4.05].mean() > T[t < 2].mean() + 2.5e5  # no front tension: +292 kN m of set-up torque


def test_emptied_stand_holds_its_threading_speed(mill_model):
    sc = get_scenario("tail-out")
    r = simulate(mill_model, sc, SpeedPI())
    w = r["F2.omega_L"]
    w_ref = mill_model.nominal_schedule[mill_model.schedule_index("F2.omega_ref")]
    assert np.min(w) > 0.0  # never reverses
    # after the unwinding transient (1 s later) the empty drive is back at its threading speed: the
    # speed PI's integral action leaves no offset; 0.5 % covers the decaying 17 Hz ring
    assert np.mean(w[r.t > sc.event_s + 0.7]) == pytest.approx(w_ref, rel=0.005)


def test_tail_out_is_not_a_slack_strip():
    # while the tail crosses F2's roll gap the emptying stand's spindle unwinds and overspeeds the
    # roll: the F2-F3 tension collapses in the last samples before the tail is out (on the six-stand
    # line to zero). That is the strip's end, not a slack strip: the run must stay "ok"
    m = build_model(load_preset("csp-f1-f6"))
    r = simulate(m, get_scenario("tail-out"), SpeedPI())
    assert r.status == "ok" and r.events == []
    assert np.min(r["F2-F3.tension"][r.t < 4.78]) < 0.01 * 60.24e6  # the collapse did happen


def test_parameter_traps():
    from vibctl.plant.params import ParameterError

    m = load_preset("csp-f2-f4", {"B": 1.0})
    # a boundary tension is a stress: changing the width leaves F2's back tension at 109.28 MPa
    assert m.stand("F2").sigma_b0 == pytest.approx(109.28e6)
    # the speed PI follows the inertia by the rule (crossover 8 rad/s, zero 2 rad/s) unless pinned
    F3 = load_preset("csp-f2-f4", {"F3.J_L": 2000.0}).stand("F3")
    assert F3.speed_pi_gains() == pytest.approx((8 * 14000.0, 16 * 14000.0))
    F3 = load_preset("csp-f2-f4", {"F3.J_L": 2000.0, "F3.Kp": 1e5}).stand("F3")
    assert F3.speed_pi_gains() == pytest.approx((1e5, 2e5))
    # a force given for a boundary tension replaces the stress (one of them, never both)
    F2 = load_preset("csp-f2-f4", {"F2.T_B0": 1e6}).stand("F2")
    assert F2.sigma_B0 is None and F2.sigma_b0 == pytest.approx(1e6 / (F2.B * F2.H))
    with pytest.raises(ParameterError, match="did you mean J_L"):
        load_preset("csp-f2-f4", {"JL": 1.0})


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
    # field records: tail leaves F2 -> F3 torque vibration "increases significantly"; F4 bites -> F3
    # vibration "decreased slightly"
    tail = compute_metrics(simulate(mill_model, get_scenario("tail-out"), SpeedPI()))["windows"]
    grow = tail["after"]["F3"]["shaft_torque_osc_rms_Nm"] / tail["before"]["F3"]["shaft_torque_osc_rms_Nm"]
    assert grow > 1.2  # significant: more than 20 % (the model gives ~1.3: the +22 % force via K_q)
    assert tail["after"]["F2-F3"]["tension_mean_Pa"] < 0.6 * tail["before"]["F2-F3"]["tension_mean_Pa"]
    bite = compute_metrics(simulate(mill_model, get_scenario("bite"), SpeedPI()))["windows"]
    fall = bite["after"]["F3"]["shaft_torque_osc_rms_Nm"] / bite["before"]["F3"]["shaft_torque_osc_rms_Nm"]
    assert 0.8 < fall < 1.0  # slightly: down, by less than 20 %
    # dominant frequencies under the PI baseline, steady rolling: F3 ~20 Hz, F2 ~17 Hz (within 1 Hz:
    # the records' resolution, and the forced response sits on the tooth lines 17.8 / 20.2 Hz)
    st = compute_metrics(simulate(mill_model, get_scenario("steady"), SpeedPI()))["windows"]["all"]
    assert st["F3"]["dominant_freq_hz"] == pytest.approx(20.0, abs=1.0)
    assert st["F2"]["dominant_freq_hz"] == pytest.approx(17.0, abs=1.0)


def test_presets_document_assumptions():
    from vibctl.plant.presets import undocumented_values

    for name in preset_names():
        # every value a preset sets is named by a note (or listed in its "published" note)
        assert undocumented_values(name) == [], name
