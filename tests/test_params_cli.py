"""Parameters, overrides and the command line: bad input is one line and exit status 2."""
import json
import subprocess
import sys

import numpy as np
import pytest

from vibctl.cli import main
from vibctl.plant.params import ParameterError, apply_overrides
from vibctl.plant.presets import load_preset


def test_overrides_reach_stands_gaps_and_loopers():
    m = load_preset("csp-f2-f4", {"F3.K": "1.0e7", "E_s": 1.2e11, "F2-F3.theta_ref": 0.4, "strain_rate": "instantaneous"})
    assert m.stand("F3").K == 1.0e7 and m.stand("F2").K == 1.1e7
    assert all(g.E_s == 1.2e11 for g in m.gaps)
    assert m.gap("F2-F3").looper.theta_ref == 0.4
    assert m.strain_rate == "instantaneous"
    m2 = apply_overrides(m, {"K": 9e6})
    assert all(s.K == 9e6 for s in m2.stands)


@pytest.mark.parametrize("over, word", [
    ({"F3.K": -1}, "F3.K"), ({"F3.J_M": "abc"}, "F3.J_M"), ({"F3.h": 0.02}, "F3.h"),
    ({"F9.K": 1}, "F9"), ({"nope": 1}, "nope"), ({"F3.kappa": float("nan")}, "F3.kappa"),
    ({"strain_rate": "fast"}, "strain_rate"), ({"pivot": "F7"}, "pivot"),
])
def test_bad_parameters_name_themselves(over, word):
    with pytest.raises(ParameterError, match=word.replace(".", r"\.")):
        load_preset("csp-f2-f4", over)


def _cli(args, capsys):
    rc = main(args)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


@pytest.mark.parametrize("args, word", [
    (["simulate", "--preset", "nope", "--scenario", "steady", "--out", "X"], "preset"),
    (["simulate", "--preset", "csp-f3", "--scenario", "nope", "--out", "X"], "scenario"),
    (["simulate", "--preset", "csp-f3", "--scenario", "steady", "--controller", "zz", "--out", "X"], "controller"),
    (["simulate", "--preset", "csp-f3", "--scenario", "steady", "--duration", "-1", "--out", "X"], "duration"),
    (["simulate", "--preset", "csp-f3", "--scenario", "steady", "--duration", "nan", "--out", "X"], "duration"),
    (["simulate", "--preset", "csp-f3", "--scenario", "steady", "--set", "F3.K=-5", "--out", "X"], "F3.K"),
    (["simulate", "--preset", "csp-f3", "--scenario", "steady", "--set", "K", "--out", "X"], "NAME=VALUE"),
    (["simulate", "--preset", "csp-f2-f4", "--scenario", "paper-fig4", "--out", "X"], "paper-fig4"),
    (["compare", "--preset", "csp-f3", "--scenario", "steady", "--controllers", "pi,zz", "--out", "X"], "zz"),
    (["linearize", "--preset", "csp-f3", "--set", "F3.T_B0=1e12"], "T_B0"),
    (["linearize", "--preset", "csp-f3", "--strip-grade", "S235"], "strip grade 'S235'"),
    (["simulate", "--preset", "csp-f3", "--scenario", "steady", "--strip-grade", "X70", "--out", "X"], "SPHC"),
    (["linearize", "--preset", "csp-f3", "--set", "JL=1000"], "did you mean J_L"),
    (["linearize", "--preset", "csp-f2-f4", "--set", "F3.J_l=1000"], "did you mean J_L"),
    (["simulate", "--preset", "csp-f3", "--scenario", "steady", "--seed", "-1", "--out", "X"], "seed"),
    (["simulate", "--preset", "csp-f2-f4", "--scenario", "steady", "--set", "F2-F3.R1=6", "--out", "X"], "F2-F3.R1"),
    (["simulate", "--preset", "csp-f2-f4", "--scenario", "steady", "--set", "F3-F4.sigma_ref=9e8", "--out", "X"],
     "deformation resistance"),
])
def test_cli_bad_input_one_line_status_2(args, word, capsys, tmp_path):
    args = [str(tmp_path / "o") if a == "X" else a for a in args]
    rc, out, err = _cli(args, capsys)
    assert rc == 2
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and word in lines[0] and "Traceback" not in err
    assert not (tmp_path / "o").exists()  # nothing written for rejected input


def test_simulate_writes_complete_files(tmp_path, capsys):
    out = tmp_path / "run"
    rc, _, _ = _cli(["simulate", "--preset", "csp-f2-f4", "--scenario", "tail-out", "--controller", "pi",
                     "--duration", "1.2", "--out", str(out)], capsys)
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "ok" and set(m["windows"]) == {"all", "before", "after"}
    for key in ("shaft_torque_mean_Nm", "shaft_torque_osc_rms_Nm", "shaft_torque_peak_Nm", "taf",
                "dominant_freq_hz", "damping_ratio_est", "motor_torque_peak_Nm"):
        assert key in m["windows"]["after"]["F3"]
    assert set(m["windows"]["all"]["F2-F3"]) == {"tension_mean_Pa", "tension_dev_rms_Pa"}
    for key in ("step_time_ms_median", "step_time_ms_p95", "step_time_ms_max", "failures", "fallbacks"):
        assert key in m["solver"]
    header = (out / "timeseries.csv").read_text().splitlines()[0].split(",")
    for col in ("t", "F3.shaft_torque", "F3.omega_M", "F3.omega_L", "F3.motor_torque", "F3.twist",
                "F2-F3.tension", "F3-F4.tension"):
        assert col in header
    data = np.loadtxt(out / "timeseries.csv", delimiter=",", skiprows=1)
    assert data.shape == (1201, len(header)) and np.all(np.isfinite(data))
    assert (out / "timeseries.png").stat().st_size > 1000
    assert not list(out.glob("*.part"))


def test_linearize_json_document(capsys):
    rc, out, _ = _cli(["linearize", "--preset", "csp-f2-f4", "--json"], capsys)
    assert rc == 0
    d = json.loads(out)
    assert set(d) >= {"preset", "trim", "states", "inputs", "outputs", "A", "B", "C", "D", "modes"}
    assert np.array(d["A"]).shape == (len(d["states"]), len(d["states"]))
    assert np.array(d["B"]).shape == (len(d["states"]), len(d["inputs"]))
    f3s = d["trim"]["stands"]["F3"]
    # Table 1: F3 mean rolling force 25 165 kN (set-up adaptation calibrated on it; 1 % covers rounding
    # of the coefficient), rolling velocity 2.87 m/s (the pivot runs exactly at it)
    assert f3s["rolling_force_N"] == pytest.approx(25.165e6, rel=0.01)
    assert f3s["rolling_velocity_m_s"] == pytest.approx(2.87, rel=1e-6)
    # the raw formula's force is reported beside the adapted one: their ratio is the coefficient
    assert f3s["rolling_force_N"] / f3s["rolling_force_raw_N"] == pytest.approx(f3s["force_adapt"], rel=1e-9)
    assert f3s["rolling_power_W"] == pytest.approx(f3s["shaft_torque_Nm"] * f3s["omega_L_rad_s"], rel=1e-12)
    assert d["trim"]["gaps"]["F2-F3"]["tension_Pa"] == pytest.approx(60.24e6)
    f3 = [m for m in d["modes"] if m["stand"] == "F3" and 5 < m["freq_hz"] < 60]
    assert f3


def test_module_entry_point_runs():
    r = subprocess.run([sys.executable, "-m", "vibctl", "linearize", "--preset", "csp-f3"], capture_output=True, text=True)
    assert r.returncode == 0 and "F3" in r.stdout


def test_run_that_ends_early_still_writes_complete_files(tmp_path, capsys):
    # a strongly negative Van der Pol coefficient makes the shaft damping C(1 + gamma dw^2) a cubic
    # negative damping: the open-loop state escapes in finite time. The run must say so in
    # `status` and still write complete, strict-JSON files.
    out = tmp_path / "nf"
    rc, _, _ = _cli(["compare", "--preset", "csp-f3", "--scenario", "steady", "--controllers", "none",
                     "--set", "F3.gamma=-1000", "--out", str(out)], capsys)
    assert rc == 0
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["controllers"]["none"]["status"] == "non_finite_state"
    data = np.loadtxt(out / "none" / "timeseries.csv", delimiter=",", skiprows=1, ndmin=2)
    assert np.all(np.isfinite(data))
    assert (out / "report.html").exists()


def test_strip_grade_option_changes_the_force(capsys):
    docs = {}
    for grade in ("SPA-H", "SPHC"):
        rc, out, _ = _cli(["linearize", "--preset", "csp-f2-f4", "--strip-grade", grade, "--json"], capsys)
        assert rc == 0
        docs[grade] = json.loads(out)["trim"]
    assert docs["SPHC"]["strip_grade"] == "SPHC"
    # the softer plain low-carbon grade: K_d 1.35x lower at F3, force ~1.5x lower (the same tensions
    # subtract from both); the adaptation coefficients are the stand's, so they stay
    ratio = docs["SPA-H"]["stands"]["F3"]["rolling_force_N"] / docs["SPHC"]["stands"]["F3"]["rolling_force_N"]
    assert 1.35 < ratio < 1.7
    assert docs["SPHC"]["stands"]["F3"]["force_adapt"] == docs["SPA-H"]["stands"]["F3"]["force_adapt"]
