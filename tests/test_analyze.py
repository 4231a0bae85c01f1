"""The field analysis of records (``vibctl analyze``) against the simulator's own metrics of the run."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import vibctl
from vibctl.cli import main
from vibctl.records import Record, RecordError, load, write_record

PRESET = "csp-f2-f4"


def _simulate(tmp: Path, scenario: str) -> tuple[Path, dict]:
    """``vibctl simulate --conditions field --record``: the record and the run's metrics.json
    (``compute_metrics`` of the SimResult)."""
    rec = tmp / f"{scenario}.csv"
    args = ["simulate", "--preset", PRESET, "--scenario", scenario, "--controller", "pi", "--conditions", "field",
            "--record", str(rec), "--out", str(tmp / f"sim-{scenario}"), "--no-plots"]
    assert main(args) == 0
    return rec, json.loads((tmp / f"sim-{scenario}" / "metrics.json").read_text())


@pytest.fixture(scope="module")
def tail_out(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("tail")
    rec, sim = _simulate(tmp, "tail-out")
    return rec, sim, vibctl.analyze(rec, preset=PRESET)


@pytest.fixture(scope="module")
def impact(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("impact")
    rec, sim = _simulate(tmp, "impact")
    return rec, sim, vibctl.analyze(rec)


def test_tail_out_found_where_it_happened(tail_out):
    rec, sim, res = tail_out
    dt = load(rec).dt
    ev = res.document["events"][0]
    assert (ev["event"], ev["stand"]) == ("tail_out", "F2")
    assert abs(ev["t"] - 4.78) <= 5 * dt  # the scenario's tail-out
    det = next(e for e in sim["detections"] if e["event"] == "tail_out")  # the drive's detector of the run
    if det["source"] == "tension_load_cell":
        # the drive found the tail from the F2-F3 span gone slack while the strip end was still in
        # F2's roll gap (F2 rolling without back tension: its emptying roll speeds up), so before the
        # end left it, within the end's transit of the gap
        from vibctl.loop.scenarios import gap_transit_s
        from vibctl.plant.model import build_model
        from vibctl.plant.presets import load_preset

        transit = gap_transit_s(build_model(load_preset(PRESET)), "F2")
        assert ev["t"] - transit - 5 * dt <= det["t"] <= ev["t"] + 5 * dt
    else:
        # the drive's detector times the tail from its hot-metal detector, whose lag (drawn in 5-20 ms
        # per event) it back-dates by the nominal 10 ms: off by up to 10 ms more
        assert abs(ev["t"] - det["t"]) <= 5 * dt + 0.010
    assert set(res.document["windows"]) == {"all", "before", "after"}


def test_dominant_frequency_agrees_with_simulator_and_model(tail_out):
    _, sim, res = tail_out
    for w in ("all", "before", "after"):
        f_rec = res.document["windows"][w]["F3"]["dominant_freq_hz"]
        f_sim = sim["windows"][w]["F3"]["dominant_freq_hz"]
        assert abs(f_rec / f_sim - 1) < 0.02, (w, f_rec, f_sim)
    m = res.document["modes"]["F3"]
    assert abs(m["measured_freq_hz"] / m["model_freq_hz"] - 1) < 0.02
    assert abs(m["freq_diff_pct"]) < 2.0
    # a forced window: the simulator leaves the damping out, the analysis says why
    f3 = res.document["windows"]["before"]["F3"]
    assert f3["damping_basis"].startswith("forced")


def test_free_decay_damping_agrees_with_simulator(impact):
    _, sim, res = impact
    ev = res.document["events"][0]
    assert (ev["event"], ev["stand"]) == ("load_step", "F3") and abs(ev["t"] - 0.5) <= 0.01
    after = res.document["windows"]["after"]["F3"]
    z_sim = sim["windows"]["after"]["F3"]["damping_ratio_est"]
    assert after["damping_basis"].startswith("free decay")
    assert after["damping_method"] in ("hilbert", "log_decrement", "matrix-pencil")
    assert abs(after["damping_ratio_est"] - z_sim) < 0.02, (after["damping_ratio_est"], z_sim)
    ch = res.document["channels"]["after"]["F3.shaft_torque"]
    assert set(ch["estimators"]) == {"log_decrement", "hilbert", "estimate", "matrix_pencil", "half_power"}


def test_cli_writes_metrics_and_report(tail_out, tmp_path, capsys):
    rec, sim, _ = tail_out
    out = tmp_path / "an"
    assert main(["analyze", str(rec), "--preset", PRESET, "--out", str(out)]) == 0
    assert "tail_out F2" in capsys.readouterr().out
    doc = json.loads((out / "metrics.json").read_text())
    keys = set(sim["windows"]["after"]["F3"]) & set(doc["windows"]["after"]["F3"])
    assert {"shaft_torque_osc_rms_Nm", "taf", "dominant_freq_hz", "damping_ratio_est", "motor_torque_peak_Nm"} <= keys
    assert set(doc["windows"]["all"]["F2-F3"]) == set(sim["windows"]["all"]["F2-F3"])
    page = (out / "report.html").read_text()
    assert page.index("Summary") < page.index("Time histories") < page.index("Spectra") < page.index("Wigner-Ville")
    assert page.count("data:image/png;base64,") >= 4 and "src=\"http" not in page


def _short(tmp: Path) -> Path:
    t = np.arange(300) * 1e-3
    return write_record(tmp / "short.csv", Record(t=t, signals={"F3.shaft_torque": 1e6 + 0 * t}, dt=1e-3))


def _no_torque(tmp: Path) -> Path:
    t = np.arange(2000) * 1e-3
    return write_record(tmp / "speed.csv", Record(t=t, signals={"F3.omega_M": 7.0 + 0 * t}, dt=1e-3))


@pytest.mark.parametrize("case, word", [("missing", "no such file"), ("channel", "no channel F9.shaft_torque"),
                                        ("short", "too short"), ("torque", "no torque channel")])
def test_bad_input_is_one_line(tail_out, tmp_path, capsys, case, word):
    rec = tail_out[0]
    args = {"missing": [str(tmp_path / "nope.csv")], "channel": [str(rec), "--channels", "F9.shaft_torque"],
            "short": [str(_short(tmp_path))], "torque": [str(_no_torque(tmp_path))]}[case]
    out = tmp_path / "out"
    assert main(["analyze", *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and word in err, err
    assert not out.exists()  # nothing written before the checks
    if case in ("short", "torque"):
        with pytest.raises(RecordError):
            vibctl.analyze(args[0])


def test_head_bite_found(tmp_path):
    rec, sim = _simulate(tmp_path, "bite")
    ev = vibctl.analyze(rec).document["events"][0]
    det = next(e for e in sim["detections"] if e["event"] == "bite")
    assert (ev["event"], ev["stand"]) == ("bite", "F4")
    assert abs(ev["t"] - 1.64) <= 0.005 and abs(ev["t"] - det["t_est"]) <= 0.01
