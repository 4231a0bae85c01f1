"""Identification experiments: the PRBS and multisine sequences, their checks, the scenario injection
and the ``vibctl experiment`` / ``vibctl simulate --experiment`` commands."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from cli_errors import cli_error
from vibctl.cli import main
from vibctl.identification.experiment import (HEADROOM_FRACTION, LOW_EDGE_CYCLES, PRBS_3DB, TWIST_BUDGET,
                                              design_experiment, load_experiment)
from vibctl.loop.scenarios import Injection, get_scenario
from vibctl.loop.simulate import simulate
from vibctl.plant.params import ParameterError
from vibctl.records import load, simulated_record
from vibctl.registry import make_controller

A_NM = 8e4  # 4 % of F3's rated torque T_M0 = 2 MN m (4.4 % of its trim motor torque 1.83 MN m)


@pytest.fixture(scope="module")
def prbs(mill_model):
    return design_experiment(mill_model, "F3", signal="prbs", amplitude_Nm=A_NM, band_Hz=(5, 60), duration_s=2.0)


@pytest.fixture(scope="module")
def msine(mill_model):
    return design_experiment(mill_model, "F3", signal="multisine", amplitude_Nm=A_NM, band_Hz=(5, 60),
                             duration_s=2.0)


def test_prbs_is_a_maximum_length_sequence(prbs):
    k, order = prbs.prbs["clock_samples"], prbs.prbs["order"]
    N = 2 ** order - 1
    assert set(np.unique(prbs.trim_Nm)) == {-A_NM, A_NM}  # binary levels: not filtered for this band
    levels = prbs.trim_Nm[::k][:N] / A_NM
    assert np.array_equal(np.repeat(levels, k), prbs.trim_Nm[:N * k] / A_NM)  # held over whole clock periods
    # an m-sequence: one more +1 than -1 and a two-valued circular autocorrelation (N at 0, -1 elsewhere);
    # integers, so exact
    assert abs(levels.sum()) == 1
    r = np.array([np.dot(levels, np.roll(levels, j)) for j in range(N)])
    assert r[0] == N and np.all(r[1:] == -1)
    # the clock: the band's top at or below the -3 dB frequency of sinc^2, and the longest such clock
    assert PRBS_3DB / (k * prbs.dt) >= 60 > PRBS_3DB / ((k + 1) * prbs.dt)
    assert N * k <= prbs.t.size < (2 * N + 1) * k  # the largest order whose period fits


def test_multisine_lines_schroeder(msine):
    T, n = msine.duration_s, msine.t.size
    X = np.fft.rfft(msine.trim_Nm)
    f = np.fft.rfftfreq(n, msine.dt)
    on = np.isin(np.round(f * T).astype(int), np.round(np.array(msine.lines_Hz) * T).astype(int))
    assert on.sum() == len(msine.lines_Hz) == 111  # 5, 5.5, ..., 60 Hz on the 0.5 Hz grid of 2 s
    # every line has the same amplitude, nothing off the lines (rounding of 2000 cosines: 1e-9 of a line)
    assert np.ptp(np.abs(X[on])) < 1e-9 * np.abs(X[on]).max()
    assert np.abs(X[~on]).max() < 1e-9 * np.abs(X[on]).max()
    assert np.max(np.abs(msine.trim_Nm)) == pytest.approx(A_NM, rel=1e-12)
    # Schroeder phases give a low crest factor: sqrt(2) for one sine, about 1.7-2 for these; random phases ~3.5
    assert msine.document()["crest_factor"] < 2.2


def test_checks_headroom_and_twist(prbs, mill_model):
    c = prbs.checks
    assert c["headroom_Nm"] == pytest.approx(4e6 - c["trim_motor_torque_Nm"])
    assert c["amplitude_limit_headroom_Nm"] == pytest.approx(HEADROOM_FRACTION * c["headroom_Nm"])
    # linear: the limit is where the predicted twist change reaches the budget
    assert c["amplitude_limit_twist_Nm"] * c["predicted_peak_twist_change_rad"] / A_NM == pytest.approx(
        TWIST_BUDGET * c["steady_twist_rad"], rel=1e-9)
    with pytest.raises(ParameterError, match=r"amplitude_Nm=.*valid \[0, "):
        design_experiment(mill_model, "F3", amplitude_Nm=1.1 * c["amplitude_limit_headroom_Nm"], band_Hz=(5, 60))


def test_twist_prediction_against_the_nonlinear_plant(mill_model):
    """The predicted peak twist change is the nonlinear plant's (ideal, pi, the roll-gap excitation off so that
    only the injection moves the spindle) within 10 %: the friction, rolling-force and tension laws are nonlinear
    but the experiment moves the twist by a few percent only; RK4 against the ZOH discretization is far below."""
    exp = design_experiment(mill_model, "F3", signal="prbs", amplitude_Nm=3e5, band_Hz=(10, 40), duration_s=1.0)
    quiet = dataclasses.replace(get_scenario("steady"), excitation=0.0)
    r = simulate(mill_model, exp.scenario(quiet), make_controller("pi")[0])
    twist = r["F3.twist"]
    dev = np.max(np.abs(twist - twist[0]))
    assert dev == pytest.approx(exp.checks["predicted_peak_twist_change_rad"], rel=0.10)


def test_bad_experiments(mill_model):
    cases = [
        (dict(stand="F9"), r"stand='F9' unknown; valid: F2, F3, F4"),
        (dict(signal="sine"), r"signal='sine' unknown; valid: prbs, multisine"),
        (dict(band_Hz=(0, 60)), r"band_Hz=\(0, 60\) out of range; valid 0 < lo < hi < 500 Hz"),
        (dict(band_Hz=(30, 20)), r"band_Hz=\(30, 20\) out of range"),
        (dict(band_Hz=(5, 600)), r"band_Hz=\(5, 600\) out of range"),
        (dict(band_Hz=(1, 60)), rf"duration_s=2 s is too short for the band's low edge 1 Hz; valid duration_s >= "
                                rf"{LOW_EDGE_CYCLES:g} s"),
        (dict(signal="multisine", band_Hz=(20, 20.5)), r"holds 2 line\(s\) of the 0.5 Hz grid"),
        (dict(band_Hz=(5, 10), duration_s=1.0), r"a PRBS needs at least 31"),
        (dict(amplitude_Nm=-1.0), r"amplitude_Nm=-1 N m out of range"),
        (dict(amplitude_Nm=float("nan")), r"amplitude_Nm=nan must be a finite number of N m"),
        (dict(duration_s=0.0), r"duration_s=0 s out of range; valid \(0, 600\] s"),
        (dict(dt=1.0), r"dt=1 s out of range; valid \[1e-4, 0.05\] s"),
        (dict(seed=-1), r"seed=-1 must be an integer"),
    ]
    for kw, pattern in cases:
        args = dict(stand="F3", signal="prbs", amplitude_Nm=A_NM, band_Hz=(5, 60), duration_s=2.0) | kw
        with pytest.raises(ParameterError, match=pattern):
            design_experiment(mill_model, **args)


def test_twist_budget_refused():
    """An amplitude within the headroom but over the twist budget.  F3's motor (12 t m2) is twelve times its
    roll's inertia, so that little of a trim reaches the spindle; with a light motor (1 t m2) a multisine on the
    mode's band swings the spindle by a quarter of its steady twist well within the drive's headroom."""
    from vibctl.plant.model import build_model
    from vibctl.plant.presets import load_preset

    light = build_model(load_preset("csp-f2-f4", {"F3.J_M": 1000.0}))
    kw = dict(signal="multisine", band_Hz=(15, 25), duration_s=1.0)
    ok = design_experiment(light, "F3", amplitude_Nm=1e4, **kw)
    lim = ok.checks["amplitude_limit_twist_Nm"]
    assert lim < ok.checks["amplitude_limit_headroom_Nm"]
    design_experiment(light, "F3", amplitude_Nm=0.95 * lim, **kw)
    with pytest.raises(ParameterError, match=r"over the 25% budget; valid amplitude_Nm <= "):
        design_experiment(light, "F3", amplitude_Nm=1.05 * lim, **kw)


def test_injection_reaches_the_command_sent(mill_model, prbs):
    """The record's torque trim is the controller's (pi: none) plus the injection: at once under ideal
    conditions, one sample later under field conditions (the computation delay)."""
    sc = prbs.scenario()
    t0 = sc.injection.t_start
    assert sc.duration == pytest.approx(2.2) and t0 == pytest.approx(0.2)
    for cond, lag in (("ideal", 0), ("field", 1)):
        r = simulate(mill_model, sc, make_controller("pi")[0], conditions=cond, duration=0.5)
        rec = simulated_record(r)
        want = sc.injection.values_at("F3.torque_trim", rec.t - lag * r.dt)
        assert np.array_equal(rec["F3.torque_trim"], want), cond
        assert np.all(rec["F2.torque_trim"] == 0) and np.any(want != 0)


def test_zero_amplitude_changes_nothing(mill_model):
    """A zero injection: the run equals the plain steady run bit for bit (pi under field conditions and the LQR
    under ideal ones step sample by sample in both runs; the LQR commands a non-zero trim the zero adds to)."""
    exp = design_experiment(mill_model, "F3", signal="multisine", amplitude_Nm=0.0, band_Hz=(20, 60), duration_s=0.3)
    sc = exp.scenario()
    plain = dataclasses.replace(get_scenario("steady"), duration=sc.duration)
    for spec, cond in (("pi", "field"), ("lqr-drive", "ideal")):
        runs = []
        for s in (sc, plain):
            ctrl, est = make_controller(spec)
            runs.append(simulate(mill_model, s, ctrl, estimator=est, conditions=cond, seed=4))
        a, b = runs
        assert a.signals.keys() == b.signals.keys()
        for k in a.signals:
            assert np.array_equal(a.signals[k], b.signals[k]), (spec, k)
        for k in a.readings:
            assert np.array_equal(a.readings[k], b.readings[k], equal_nan=True), (spec, k)
        if spec != "pi":
            assert np.any(a["F3.torque_trim"] != 0)


def test_injection_checks(mill_model):
    with pytest.raises(ParameterError, match="every sequence needs the same length"):
        Injection({"F3.torque_trim": [1.0, 2.0], "F2.torque_trim": [1.0]}, t_start=0.2, dt=1e-3)
    with pytest.raises(ParameterError, match="finite numbers"):
        Injection({"F3.torque_trim": [1.0, np.inf]}, t_start=0.2, dt=1e-3)
    bad = dataclasses.replace(get_scenario("steady"), injection=Injection({"F9.torque_trim": [1.0]}, 0.2, 1e-3))
    with pytest.raises(ParameterError, match="unknown input 'F9.torque_trim'; valid: F2.torque_trim"):
        simulate(mill_model, bad, make_controller("pi")[0])
    coarse = dataclasses.replace(get_scenario("steady"), injection=Injection({"F3.torque_trim": [1.0]}, 0.2, 1e-3))
    with pytest.raises(ParameterError, match=r"the run's dt=0.002 s must divide it"):
        simulate(mill_model, coarse, make_controller("pi")[0], dt=2e-3)
    late = dataclasses.replace(get_scenario("steady"), injection=Injection({"F3.torque_trim": [1.0]}, 5.0, 1e-3))
    with pytest.raises(ParameterError, match=r"injection starting at 5 s is outside the run"):
        simulate(mill_model, late, make_controller("pi")[0])


def test_cli_experiment_and_simulate(tmp_path, capsys, prbs):
    out = tmp_path / "exp"
    rc = main(["experiment", "--preset", "csp-f2-f4", "--stand", "F3", "--signal", "prbs", "--amplitude", str(A_NM),
               "--band", "5:60", "--duration", "2", "--out", str(out)])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "predicted twist change 2.5% of the steady twist" in cap.out
    doc = json.loads((out / "experiment.json").read_text())
    assert doc["signal"] == "prbs" and doc["band_Hz"] == [5.0, 60.0] and doc["checks"]["twist_budget"] == TWIST_BUDGET
    exp = load_experiment(out)
    assert np.array_equal(exp.trim_Nm, prbs.trim_Nm) and exp.dt == prbs.dt  # every digit written
    rec_path = tmp_path / "r.csv"
    rc = main(["simulate", "--preset", "csp-f2-f4", "--experiment", str(out), "--conditions", "field", "--duration",
               "0.4", "--record", str(rec_path), "--plant-set", "F3.K=9.68e6", "--no-plots", "--json", "--out",
               str(tmp_path / "run")])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    m = json.loads(cap.out)
    assert m["scenario"] == "steady+prbs" and float(m["plant_overrides"]["F3.K"]) == 9.68e6
    rec = load(rec_path)
    want = exp.scenario().injection.values_at("F3.torque_trim", rec.t - rec.dt)  # field: one sample of delay
    assert np.allclose(rec["F3.torque_trim"], want, rtol=1e-9, atol=0)  # the record's 10 digits


def test_cli_bad_experiments(tmp_path, capsys):
    base = ["experiment", "--preset", "csp-f2-f4", "--stand", "F3", "--signal", "prbs", "--amplitude", "8e4",
            "--band", "5:60", "--duration", "2", "--out", str(tmp_path / "bad")]

    def with_(opt, value):
        a = list(base)
        a[a.index(opt) + 1] = value
        return a

    assert "--stand 'F9' unknown; valid: F2, F3, F4" in cli_error(capsys, *with_("--stand", "F9"))
    assert "--band 5-60: expected LO:HI in Hz" in cli_error(capsys, *with_("--band", "5-60"))
    assert "--band (5, 600) out of range; valid 0 < lo < hi < 500 Hz" in cli_error(capsys, *with_("--band", "5:600"))
    assert "--amplitude 2e+06 N m out of range; valid [0, " in cli_error(capsys, *with_("--amplitude", "2e6"))
    assert "--duration 0.5 s is too short for the band's low edge 5 Hz; valid --duration >= 0.8 s" in cli_error(
        capsys, *with_("--duration", "0.5"))
    assert "invalid choice: 'sine'" in cli_error(capsys, *with_("--signal", "sine"))
    assert not (tmp_path / "bad").exists()  # refused before any work: no folder
    err = cli_error(capsys, "simulate", "--preset", "csp-f2-f4", "--experiment", str(tmp_path / "none"), "--out",
                    str(tmp_path / "run"))
    assert "no such folder" in err
    assert "give --scenario NAME (or --experiment DIR)" in cli_error(capsys, "simulate", "--preset", "csp-f2-f4",
                                                                     "--out", str(tmp_path / "run"))
    good = tmp_path / "good"
    assert main(with_("--out", str(good))) == 0
    capsys.readouterr()
    err = cli_error(capsys, "simulate", "--preset", "csp-f3", "--experiment", str(good), "--out", str(tmp_path / "run"))
    assert "was designed on preset csp-f2-f4, not csp-f3" in err
    (good / "excitation.csv").write_text("t,F3.torque_trim\n0,1\n0.001,2\n")
    assert "2 finite samples expected 2000" in cli_error(capsys, "simulate", "--preset", "csp-f2-f4", "--experiment",
                                                         str(good), "--out", str(tmp_path / "run"))
    assert not (tmp_path / "run").exists()
