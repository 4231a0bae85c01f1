"""The grey-box fit (``vibctl identify``): the parametric model, the accuracy on a plant the fit does
not know, the parameters the data do not determine, its files and its refusals."""
from __future__ import annotations

import json
import time

import numpy as np
import pytest

from cli_errors import cli_error
from vibctl.identification import design_experiment
from vibctl.identification.fit import identify
from vibctl.loop.scenarios import Scenario, get_scenario
from vibctl.loop.simulate import simulate
from vibctl.plant.linearize import linearize, torsional_mode
from vibctl.plant.model import build_model, parametric_model
from vibctl.plant.params import ParameterError, apply_overrides
from vibctl.plant.presets import load_preset
from vibctl.plant.trim import trim
from vibctl.records import Record, simulated_record, write_record
from vibctl.registry import make_controller

FIT = ["F3.K", "F3.J_L", "F3.C"]
FACTORS = {"F3.K": 0.88, "F3.J_L": 1.07, "F3.C": 1.6}


@pytest.fixture(scope="module")
def truth(mill_model):
    f3 = mill_model.mill.stand("F3")
    return {n: FACTORS[n] * getattr(f3, n.split(".")[1]) for n in FIT}


@pytest.fixture(scope="module")
def excited(mill_model, truth, tmp_path_factory):
    """A 2 s PRBS on F3's torque trim in steady rolling, 5 % of the rated torque, on a plant that differs
    from the preset (F3.K x0.88, F3.J_L x1.07, F3.C x1.6), pi under field conditions, default sensors."""
    f3 = mill_model.mill.stand("F3")
    ex = design_experiment(mill_model, "F3", signal="prbs", amplitude_Nm=0.05 * f3.T_M0, band_Hz=(5, 60),
                           duration_s=2.0)
    ctrl, _ = make_controller("pi")
    run = simulate(mill_model, ex.scenario(), ctrl, conditions="field", plant_overrides=truth, seed=0)
    assert run.status == "ok"
    path = tmp_path_factory.mktemp("records") / "exc.parquet"
    write_record(path, simulated_record(run))
    return path


@pytest.fixture(scope="module")
def fitted(mill_model, excited):
    t0 = time.process_time()  # one core's time: the fit runs on one thread
    res = identify(mill_model, [excited], FIT)
    return res, time.process_time() - t0


def test_parametric_model_is_build_models_equations(mill_model):
    mill = mill_model.mill
    names = ["F3.K", "F3.J_L", "F3.C", "F3.tau_T", "F3.mu_b", "F2-F3.E_s", "F2-F3.J_lp"]
    pm = parametric_model(mill, names)
    tr = trim(mill_model)
    args = (tr.x, np.zeros(mill_model.nu), tr.p, 0.37)
    # at the preset's values: the same numbers, bit for bit (one equation code, same operations)
    assert np.array_equal(np.asarray(pm.f(*args, pm.nominal)), np.asarray(mill_model.f(*args)))
    assert np.array_equal(np.asarray(pm.y(*args, pm.nominal)), np.asarray(mill_model.y(*args)))
    # elsewhere: the model built from the changed preset (the speed PI follows J_L by the tuning rule in
    # both); to rounding: the symbols are multiplied in another order
    theta = pm.nominal * np.array([0.88, 1.07, 1.6, 1.3, 1.2, 0.8, 1.4])
    other = build_model(apply_overrides(mill, dict(zip(names, theta))))
    a, b = np.asarray(pm.f(*args, theta)).ravel(), np.asarray(other.f(*args)).ravel()
    assert np.allclose(a, b, rtol=1e-12, atol=1e-12 * np.max(np.abs(b)))
    a, b = np.asarray(pm.y(*args, theta)).ravel(), np.asarray(other.y(*args)).ravel()
    assert np.allclose(a, b, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("name, words", [("F3.Kx", "unknown parameter"), ("K", "names no stand"),
                                         ("F3.T_entry_C", "only through"), ("F3.P0", "no value"),
                                         ("F3.backlash_rad", "cannot be fitted"), ("F9.K", "unknown stand")])
def test_parametric_model_refuses(mill_model, name, words):
    with pytest.raises(ParameterError, match=words):
        parametric_model(mill_model.mill, [name])


@pytest.mark.slow  # the 2 s experiment's three-parameter fit: about 10 s of one core, more under load
def test_fit_on_a_plant_it_does_not_know(fitted, truth):
    res, cpu_s = fitted
    est = dict(zip(res.names, res.estimate))
    # the accuracy asked of a 2 s experiment (the fit reaches about 0.1 %: docs/identification.md)
    assert est["F3.K"] == pytest.approx(truth["F3.K"], rel=0.02)
    assert est["F3.J_L"] == pytest.approx(truth["F3.J_L"], rel=0.03)
    assert est["F3.C"] == pytest.approx(truth["F3.C"], rel=0.30)
    ci = res.intervals95
    for i, n in enumerate(res.names):
        assert res.determined[n] is None
        assert ci[i, 0] < truth[n] < ci[i, 1], (n, ci[i], truth[n])
        # a real interval: wider than rounding, narrower than the accuracy asked
        assert 1e-5 < res.relative_std_errors[i] < 0.02
    # three parameters from 2.2 s at 1 kHz within 30 s of one core
    assert cpu_s <= 30.0


@pytest.mark.slow  # the 2 s experiment's three-parameter fit: about 10 s of one core, more under load
def test_identified_torsional_mode(fitted, mill_model, truth):
    res, _ = fitted
    mode = lambda mill: torsional_mode(linearize(m := build_model(mill), trim(m)), "F3")  # noqa: E731
    true, ident, preset = mode(apply_overrides(mill_model.mill, truth)), mode(res.preset()), mode(mill_model.mill)
    assert abs(preset.freq_hz / true.freq_hz - 1) > 0.05  # the preset's mode is far off: the test can fail
    assert ident.freq_hz == pytest.approx(true.freq_hz, rel=0.005)
    assert abs(ident.zeta - true.zeta) < 0.01


@pytest.mark.slow  # the 2 s experiment's three-parameter fit: about 10 s of one core, more under load
def test_files_and_draws(fitted, tmp_path):
    res, _ = fitted
    res.write(tmp_path)
    ident = load_preset(tmp_path / "identified.json")  # the preset loader takes it
    assert ident.stand("F3").K == pytest.approx(res.value("F3.K"), rel=1e-12)
    assert "exc.parquet" in ident.notes["F3.K"] and "standard error" in ident.notes["F3.K"]
    doc = json.loads((tmp_path / "identification.json").read_text())
    p = doc["parameters"]["F3.J_L"]
    assert p["determined"] and p["ci95"][0] < p["estimate"] < p["ci95"][1]
    assert len(doc["correlation"]["matrix"]) == 3 and doc["correlation"]["matrix"][0][0] == pytest.approx(1.0)
    assert set(next(iter(doc["channels"].values()))) >= {"F3.shaft_torque", "F3.omega_M", "F3-F4.tension"}
    assert (tmp_path / "report.html").read_text().count("data:image/png;base64") == 3  # histories, residuals, FRF
    # around the torsional mode (15-24 Hz: the true 18.5 Hz and the preset's 20.0 Hz), where coherent, the
    # measured frequency response lies nearer the identified model's than the preset's
    (frf,) = res.frf.values()
    meas, ch = frf["measured"], "F3.shaft_torque"
    good = (meas.coherence[ch] > 0.7) & (meas.f_Hz >= 15.0) & (meas.f_Hz <= 24.0)
    misfit = {k: float(np.mean(np.abs(np.log(meas.magnitude(ch)[good] / frf[k].magnitude(ch)[good]))))
              for k in ("preset", "identified")}
    assert good.sum() >= 10 and misfit["identified"] < 0.5 * misfit["preset"], misfit
    assert set(doc["frf"][str(next(iter(res.frf)))]) == {"measured", "preset", "identified"}
    draws = res.draws(400, seed=1, as_overrides=True)
    z = np.log([[d[n] for n in res.names] for d in draws])
    # the draws' spread is the covariance's (400 draws: the sample std within 20 % of sigma)
    assert np.allclose(z.std(axis=0), np.sqrt(np.diag(res.covariance)), rtol=0.2)
    assert res.draws(2, seed=3)[0].stand("F3").K != res.mill.stand("F3").K


@pytest.mark.slow  # the 2 s experiment's three-parameter fit: about 10 s of one core, more under load
def test_a_product_is_not_determined(mill_model, excited):
    # the friction law mu = mu_a exp(-mu_b R w + mu_c) sees mu_a and mu_c only as the product mu_a e^mu_c
    res = identify(mill_model, [excited], ["F3.mu_a", "F3.mu_c"], channels=["F3.omega_M", "F3.motor_torque",
                                                                             "F3.shaft_torque"], max_iter=4)
    assert abs(res.correlation[0, 1]) > 0.99
    held = [n for n in res.names if res.determined[n] is not None]
    assert len(held) == 1 and "correlation" in res.determined[held[0]]
    mill = res.preset()
    assert getattr(mill.stand("F3"), held[0].split(".")[1]) == getattr(mill_model.mill.stand("F3"),
                                                                       held[0].split(".")[1])
    assert "not determined" in mill.notes[held[0]]


@pytest.fixture(scope="module")
def k_record(mill_model, tmp_path_factory):
    """A 1.2 s PRBS of 100 kN m on F3's torque trim on a plant whose F3.K is 0.88 times the preset's."""
    ex = design_experiment(mill_model, "F3", signal="prbs", amplitude_Nm=1e5, band_Hz=(5, 60), duration_s=1.0)
    ctrl, _ = make_controller("pi")
    run = simulate(mill_model, ex.scenario(), ctrl, conditions="field", seed=1,
                   plant_overrides={"F3.K": 0.88 * mill_model.mill.stand("F3").K})
    path = tmp_path_factory.mktemp("records") / "k.parquet"
    write_record(path, simulated_record(run))
    return path


def test_fit_one_parameter(mill_model, k_record):
    true_K = 0.88 * mill_model.mill.stand("F3").K
    res = identify(mill_model, k_record, "F3.K", channels=["F3.omega_M", "F3.motor_torque", "F3.shaft_torque"])
    assert res.determined["F3.K"] is None
    # 2 % is what the 2 s experiment is asked for; from 1 s the fit reaches about 0.2 %
    assert res.value("F3.K") == pytest.approx(true_K, rel=0.02)
    lo, hi = res.intervals95[0]
    assert lo < true_K < hi and hi / lo < 1.05
    assert res.channels[str(k_record)]["F3.shaft_torque"]["delay_steps"] == 0  # the gauge is not delayed
    assert res.channels[str(k_record)]["F3.omega_M"]["delay_steps"] == 1  # the field readings' delay (metadata)


def test_identify_refuses_bad_input(capsys, k_record, tmp_path, mill_model):
    excited = k_record
    out = tmp_path / "out"
    base = ["identify", "--preset", "csp-f2-f4", "--records", excited, "--out", out]
    assert "unknown parameter 'Kx'" in cli_error(capsys, *base, "--fit", "F3.Kx")
    assert "F3.foo" in cli_error(capsys, *base, "--fit", "F3.K", "--channels", "F3.foo")
    rec = simulated_record_slice(excited, 150)
    short = tmp_path / "short.parquet"
    write_record(short, rec)
    err = cli_error(capsys, "identify", "--preset", "csp-f2-f4", "--records", short, "--fit", "F3.K", "--out", out)
    assert "too short" in err
    no_auto = tmp_path / "ideal.parquet"
    write_record(no_auto, Record(t=rec.t, signals={k: v for k, v in rec.signals.items()
                                                   if not k.endswith("automation_torque")}, dt=rec.dt))
    err = cli_error(capsys, "identify", "--preset", "csp-f2-f4", "--records", no_auto, "--fit", "F3.K", "--out", out)
    assert "F2.automation_torque" in err
    fast = tmp_path / "fast.parquet"  # a record taken at another speed than the preset's
    full = simulated_record_slice(excited, 10**6)
    write_record(fast, Record(t=full.t, signals={k: v * (1.05 if k.endswith("omega_M") else 1.0)
                                                 for k, v in full.signals.items()}, dt=full.dt, meta=dict(full.meta)))
    err = cli_error(capsys, "identify", "--preset", "csp-f2-f4", "--records", fast, "--fit", "F3.K", "--out", out)
    assert "F2.omega_M starts at" in err and "+5.0 %" in err
    # steady rolling without the roll-gap and motor excitation: nothing in F3's torsional band but noise
    ctrl, _ = make_controller("pi")
    quiet = Scenario("quiet", "steady rolling, no excitation", t_start=0.0, duration=1.5, excitation=0.0)
    run = simulate(mill_model, quiet, ctrl, conditions="field", seed=2)
    path = tmp_path / "quiet.parquet"
    write_record(path, simulated_record(run))
    err = cli_error(capsys, "identify", "--preset", "csp-f2-f4", "--records", path, "--fit", "F3.C", "--out", out)
    assert "not identifiable" in err and "F3's torsional band" in err
    assert not out.exists()  # nothing written


def simulated_record_slice(path, n):
    from vibctl.records import load

    rec = load(path)
    return Record(t=rec.t[:n], signals={k: v[:n] for k, v in rec.signals.items()}, dt=rec.dt, meta=dict(rec.meta))


def test_identify_command(capsys, k_record, tmp_path):
    from vibctl.cli import main

    out = tmp_path / "fit"
    rc = main(["identify", "--preset", "csp-f2-f4", "--records", str(k_record), "--fit", "F3.K", "--channels",
               "F3.omega_M,F3.motor_torque,F3.shaft_torque", "--out", str(out), "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == ["identification.json",
                                                                               "identified.json", "report.html"]
    assert doc == json.loads((out / "identification.json").read_text())
    assert doc["parameters"]["F3.K"]["determined"]
    assert load_preset(out / "identified.json").stand("F3").K == pytest.approx(doc["parameters"]["F3.K"]["value"])


@pytest.mark.slow  # a 2 s tail-out run and a three-parameter fit with the event's time searched: about 20 s
@pytest.mark.xfail(strict=True, reason=(
    "with F2 rolling without back tension through the tail-out (docs/scenarios-metrics.md) the fit of "
    "this record is biased: F3.K 8.75e6 (truth 9.68e6), F3.J_L 982 (1070), F3.C 1.48e4 (1.92e4), their "
    "95 % intervals off the truth; the torsional mode still within 1 %: not analysed yet"))
def test_fit_from_a_passive_tail_out(mill_model, truth):
    ctrl, _ = make_controller("pi")
    sc = get_scenario("tail-out")
    rec = simulated_record(simulate(mill_model, sc, ctrl, conditions="field", plant_overrides=truth, seed=0))
    res = identify(mill_model, rec, FIT)
    (ev,) = next(iter(res.events.values()))
    assert ev["event"] == "tail_out" and ev["stand"] == "F2"
    # the scheduled time: nearer the scenario's than the detected one, and within a sample of it
    assert abs(ev["t"] - 4.78) <= min(abs(ev["t_detected"] - 4.78), 1e-3)
    mode = lambda mill: torsional_mode(linearize(m := build_model(mill), trim(m)), "F3")  # noqa: E731
    f_true, f_id = mode(apply_overrides(mill_model.mill, truth)).freq_hz, mode(res.preset()).freq_hz
    assert f_id == pytest.approx(f_true, rel=0.01)  # the 1 % asked of a passive tail-out record
    ci = res.intervals95
    assert all(ci[i, 0] < truth[n] < ci[i, 1] for i, n in enumerate(res.names))


def test_sweep_draws_from_an_identification(tmp_path, capsys):
    from vibctl.studies.sweep import StudySpec, build_cases, load_draw_from

    est = {"F3.K": 9.7e6, "F3.J_L": 1070.0, "F3.C": 2e4}
    sd = np.array([0.01, 0.02, 3.0])  # of the logarithms; F3.C is not determined
    corr = np.array([[1.0, 0.9, 0.0], [0.9, 1.0, 0.0], [0.0, 0.0, 1.0]])
    cov = corr * np.outer(sd, sd)
    doc = {"parameters": {n: {"estimate": v, "determined": n != "F3.C"} for n, v in est.items()},
           "covariance_log": {"names": list(est), "matrix": cov.tolist()}}
    (tmp_path / "identification.json").write_text(json.dumps(doc))
    jd = load_draw_from(tmp_path)
    assert jd.names == ("F3.K", "F3.J_L")  # the undetermined one stays at the preset's value
    cases = build_cases(StudySpec("csp-f2-f4", "steady", ["pi"], n_draws=400, seed=2, draw_from=jd))
    assert len(cases) == 400
    z = np.log([[dict(c.plant_overrides)[n] for n in jd.names] for c in cases])
    assert all("F3.C" not in dict(c.plant_overrides) for c in cases)
    # 400 draws: the mean within 3 standard errors, the spread within 20 %, the correlation within 0.05
    assert np.all(np.abs(z.mean(axis=0) - np.log([est["F3.K"], est["F3.J_L"]])) < 3 * sd[:2] / 20)
    assert np.allclose(z.std(axis=0), sd[:2], rtol=0.2)
    assert abs(np.corrcoef(z.T)[0, 1] - 0.9) < 0.05
    with pytest.raises(ParameterError, match="--draw-from"):
        load_draw_from(tmp_path / "missing.json")
    out = tmp_path / "sweep"
    err = cli_error(capsys, "sweep", "--preset", "csp-f2-f4", "--scenario", "steady", "--controllers", "pi",
                    "--draw-from", tmp_path / "missing.json", "--draws", "2", "--out", out)
    assert "--draw-from" in err and "missing.json" in err and not out.exists()


@pytest.mark.parametrize("gap, factor, injected", [("F2-F3", 0.8, False), ("F3-F4", 1.25, True)],
                         ids=["F2-F3-passive-steady", "F3-F4-torque-trim-on-F3"])
def test_strip_modulus_from_tension_and_speeds(mill_model, gap, factor, injected):
    # A gap's tension integrates the speed difference of its two stands, scaled by E_s / L: the tension's
    # response to the stands' speed differences reads E_s. Passive steady rolling (the roll-gap and motor
    # lines move the speeds), or a torque trim on F3, which moves both of its gaps' tensions.
    mill = mill_model.mill
    (g,) = [g for i, g in enumerate(mill.gaps) if f"{mill.stands[i].name}-{mill.stands[i + 1].name}" == gap]
    true_E = factor * g.E_s
    name = f"{gap}.E_s"
    if injected:
        f3 = mill.stand("F3")
        sc = design_experiment(mill_model, "F3", signal="prbs", amplitude_Nm=0.05 * f3.T_M0, band_Hz=(5, 60),
                               duration_s=2.0).scenario()
    else:
        sc = get_scenario("steady")
    ctrl, _ = make_controller("pi")
    run = simulate(mill_model, sc, ctrl, conditions="field", plant_overrides={name: true_E}, seed=0)
    up, down = gap.split("-")
    res = identify(mill_model, simulated_record(run), [name],
                   channels=[f"{gap}.tension", f"{up}.omega_M", f"{down}.omega_M"])
    assert res.determined[name] is None
    assert abs(g.E_s / true_E - 1) > 0.15  # the preset's value is outside the accuracy asked: the test can fail
    # the 15 % asked of a gap's modulus; the fit reaches about 0.2 % (docs/identification.md)
    assert res.value(name) == pytest.approx(true_E, rel=0.15)
    lo, hi = res.intervals95[0]
    assert lo < true_E < hi, (lo, true_E, hi)


@pytest.mark.slow  # the fit plus two pairs of tail-out runs, each new design compiled once: 35-90 s
def test_design_on_the_identified_preset(fitted, mill_model, truth):
    from vibctl.analysis.metrics import compute_metrics

    res, _ = fitted
    sc = get_scenario("tail-out")

    def ratio_to_pi(design_mill):
        # the design made on design_mill, run on the true plant (plant_overrides: the true values)
        m = build_model(design_mill)
        rms = {}
        for name in ("pi", "lqr-drive+ekf"):
            ctrl, est = make_controller(name)
            r = simulate(m, sc, ctrl, estimator=est, conditions="field", plant_overrides=truth, seed=0)
            assert r.status == "ok"
            rms[name] = compute_metrics(r)["windows"]["after"]["F3"]["shaft_torque_osc_rms_Nm"]
        return rms["lqr-drive+ekf"] / rms["pi"]

    true_ratio = ratio_to_pi(apply_overrides(mill_model.mill, truth))
    ident_ratio = ratio_to_pi(res.preset())
    # the 10 % asked of the design on the identified preset (measured: within 0.2 % over seeds 0-3; the
    # design on the preset's own values is about 7 % off: docs/identification.md)
    assert ident_ratio == pytest.approx(true_ratio, rel=0.10)
    assert true_ratio < 0.5  # the design damps: its ratio is a real one, not 1 +- noise


def test_a_parquet_records_delay_is_used(mill_model, k_record):
    # a simulated Parquet record names its readings' delay (metadata vibctl.delay_steps): the fit from the file
    # takes it, so it runs as with the delay given (the same iterations, the same estimate) and estimates none
    from vibctl.records import load

    assert load(k_record).meta["vibctl.delay_steps"] == "1"
    chans = ["F3.omega_M", "F3.motor_torque", "F3.shaft_torque"]
    from_file = identify(mill_model, k_record, "F3.K", channels=chans, max_iter=3)
    given = identify(mill_model, k_record, "F3.K", channels=chans, max_iter=3, delay_steps=1)
    assert from_file.iterations == given.iterations
    assert np.array_equal(from_file.estimate, given.estimate)
