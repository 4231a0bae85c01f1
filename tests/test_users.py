"""A user's own mill: preset and scenario files, controller settings, closed loops, reports, and a
command line that answers every mistake with one line and exit status 2."""
from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import control
import numpy as np
import pytest

from vibctl.cli import main
from vibctl.plant.params import ParameterError

ROOT = Path(__file__).resolve().parents[1]


def _cli(args, capsys):
    rc = main([str(a) for a in args])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _one_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


# --- presets --------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["csp-f3", "csp-f2-f4"])
def test_preset_show_round_trips_to_the_same_modes(name, tmp_path, capsys):
    from vibctl.plant.linearize import linearize, modes
    from vibctl.plant.model import build_model
    from vibctl.plant.presets import load_preset
    from vibctl.plant.trim import trim

    rc, out, _ = _cli(["preset", "show", name, "--json"], capsys)
    assert rc == 0
    path = tmp_path / "mine.json"
    path.write_text(out)
    a, b = load_preset(name), load_preset(path)
    assert a == b  # every parameter identical (JSON floats round-trip exactly)

    def freqs(mill):
        m = build_model(mill)
        lin = linearize(m, trim(m))
        return np.array([(x.freq_hz, x.zeta) for x in modes(lin.A, lin.state_names, 0.1, 500.0)])

    # the same numbers, not just close: the same parameters give the same trim and eigenvalues
    np.testing.assert_array_equal(freqs(a), freqs(b))
    rc, out2, _ = _cli(["linearize", "--preset", path, "--json"], capsys)
    rc0, out0, _ = _cli(["linearize", "--preset", name, "--json"], capsys)
    assert rc == rc0 == 0 and json.loads(out2)["modes"] == json.loads(out0)["modes"]


def test_toml_preset(tmp_path):
    from vibctl.plant.presets import load_preset

    p = tmp_path / "one.toml"
    p.write_text('name = "one"\npaper_mode = true\n[[stands]]\nname = "S1"\nJ_L = 900.0\nT_B0 = 1e5\nT_F0 = 1e5\n'
                 'omega_r = 5.0\n')
    m = load_preset(p)
    assert m.name == "one" and m.stand("S1").J_L == 900.0 and m.paper_mode


@pytest.mark.parametrize("doc, words", [
    ("{not json", ["mill.json", "not valid JSON"]),
    ('{"stands": [{"name": "A", "Kx": 1}]}', ["mill.json", "stands[0] (A)", "'Kx'", "did you mean 'K'"]),
    ('{"stands": [{"name": "A", "K": "1e7"}]}', ["mill.json", "stands[0] (A).K", "number"]),
    ('{"stands": [{"name": "A", "K": -1}]}', ["mill.json", "A.K", "range"]),
    ('{"standz": []}', ["mill.json", "'standz'", "did you mean 'stands'"]),
    ('{"stands": [{"name": "A", "h": 0.004, "H": 0.006}, {"name": "B", "H": 0.005, "h": 0.003}], "gaps": '
     '[{"upstream": "A", "downstream": "B"}], "pivot": "A"}', ["mill.json", "A.h", "B.H"]),
])
def test_bad_preset_file_is_one_line_naming_file_and_field(doc, words, tmp_path, capsys):
    p = tmp_path / "mill.json"
    p.write_text(doc)
    rc, _, err = _cli(["linearize", "--preset", p], capsys)
    line = _one_line(err)
    assert rc == 2 and all(w in line for w in words), line


def test_schema_page_is_generated_from_the_parameter_table():
    from vibctl.plant.params import PARAMETER_SPEC
    from vibctl.plant.presets import schema_markdown

    page = (ROOT / "docs" / "own-mill.md").read_text()
    table = schema_markdown()
    assert table in page, "docs/own-mill.md: regenerate the table with vibctl.plant.presets.schema_markdown()"
    for name, (lo, hi, unit, _) in PARAMETER_SPEC.items():
        assert f"`{name}`" in table
    # every field that may be null in a file has its meaning documented
    from vibctl.plant import params, presets

    assert set(presets._OPTIONAL) == set(params._OPTIONAL)


# --- scenarios ------------------------------------------------------------------------------------


def test_user_scenario_equals_shipped_one_and_names_the_mill(mill_model, tmp_path):
    from vibctl.loop.scenarios import get_scenario, load_scenario

    p = tmp_path / "bite.json"
    p.write_text(json.dumps({"name": "my-bite", "t_start": 0.64, "duration": 2.0,
                             "events": [{"kind": "bite", "t": 1.64, "stand": "F4"}]}))
    mine, shipped = load_scenario(p), get_scenario("bite")
    t = shipped.times(1e-3)
    np.testing.assert_array_equal(mine.schedule(mill_model, t), shipped.schedule(mill_model, t))
    assert mine.windows(2.64) == shipped.windows(2.64)
    assert get_scenario("tail-out").describe(mill_model) == "tail-out at F2 at 4.78 s"


def test_threading_scenario_fills_the_mill_stand_by_stand(mill_model):
    from vibctl.loop.scenarios import Event, Scenario

    sc = Scenario("thread", "", t_start=0.0, duration=2.0, events=(
        Event("bite", 0.5, stand="F3"), Event("bite", 1.0, stand="F4"), Event("speed_change", 1.5, size=-0.1)))
    m = mill_model
    P = sc.schedule(m, np.array([0.2, 0.7, 1.2, 1.99]))
    load = {s: P[m.schedule_index(f"{s}.load")] for s in m.stands}
    np.testing.assert_array_equal(load["F2"], [1, 1, 1, 1])
    np.testing.assert_array_equal(load["F3"], [0, 1, 1, 1])
    np.testing.assert_array_equal(load["F4"], [0, 0, 1, 1])
    np.testing.assert_array_equal(P[m.schedule_index("F2-F3.present")], [0, 1, 1, 1])
    np.testing.assert_array_equal(P[m.schedule_index("F3-F4.present")], [0, 0, 1, 1])
    # mill speed change: every stand's set point, ramped over 0.5 s (0.49 s in at t = 1.99)
    w = P[m.schedule_index("F3.omega_ref")]
    assert w[2] == m.nominal_schedule[m.schedule_index("F3.omega_ref")]
    assert w[3] / w[2] == pytest.approx(1 - 0.1 * 0.49 / 0.5)
    assert sc.event_s == 0.5


@pytest.mark.parametrize("doc, words", [
    ({"t_start": 0, "duration": 1, "events": [{"kind": "bang", "t": 0.5}]}, ["sc.json", "events[0]", "kind"]),
    ({"t_start": 0, "duration": 1, "events": [{"kind": "bite", "t": 0.5, "when": 1}]}, ["sc.json", "events[0].when"]),
    ({"t_start": 0, "duration": 1, "colour": 1}, ["sc.json", "colour"]),
    ({"duration": 1}, ["sc.json", "t_start"]),
    # a stand the preset does not have: found when the scenario meets the mill, before the run
    ({"t_start": 0, "duration": 1, "events": [{"kind": "bite", "t": 0.5, "stand": "F9"}]}, ["F9", "F2, F3, F4"]),
])
def test_bad_scenario_file_is_one_line(doc, words, tmp_path, capsys):
    p = tmp_path / "sc.json"
    p.write_text(json.dumps(doc))
    rc, _, err = _cli(["simulate", "--preset", "csp-f2-f4", "--scenario", p, "--out", tmp_path / "o"], capsys)
    line = _one_line(err)
    assert rc == 2 and all(w in line for w in words), line
    assert not (tmp_path / "o").exists()


# --- controller settings ---------------------------------------------------------------------------


def test_controller_settings_reach_the_objects():
    from vibctl.registry import make_controller

    c, e = make_controller("lqr-drive+ekf:q=0.3,feedforward=0,weights.input=2,ekf.load_rw_gain=7,stands=F3")
    assert (c.q, c.feedforward, c.weights.input, c.stands) == (0.3, False, 2.0, ("F3",))
    from vibctl.registry import LQR_EKF_OPTIONS

    assert c.feedforward_lead == LQR_EKF_OPTIONS["feedforward_lead"]  # the output-feedback default stays
    assert e.tuning.load_rw_gain == 7.0
    c, _ = make_controller("nmpc-drive:horizon=12,weights.shaft_torque=2")
    assert c.ocp_settings.horizon == 12 and c.ocp_settings.weights["shaft_torque"][0] == 2.0


@pytest.mark.parametrize("spec, words", [
    ("lqr-drive:qq=1", ["'qq'", "valid:", "q,", "feedforward_lead"]),
    ("lqr-drive:q=-1", ["q=-1"]),
    ("lqr-drive:q", ["KEY=VALUE"]),
    ("nmpc-drive:horizon=2.5", ["horizon", "integer"]),
    ("pi:q=1", ["'q'", "valid:"]),
])
def test_bad_controller_settings_list_valid_keys(spec, words, capsys, tmp_path):
    rc, _, err = _cli(["simulate", "--preset", "csp-f3", "--scenario", "steady", "--controller", spec,
                       "--out", tmp_path / "o"], capsys)
    line = _one_line(err)
    assert rc == 2 and all(w in line for w in words), line


def test_every_controller_setting_is_documented_in_its_class_docstring():
    from vibctl.registry import _BASE, controller_class, controller_settings

    for name in _BASE:
        cls = controller_class(name)
        doc = cls.__doc__
        assert doc and len(doc) > 40, name  # a real docstring, not None (concatenation is not a docstring)
        if name in ("none", "pi"):
            continue
        assert "Parameters\n" in doc and "----------" in doc, name
        import re

        # "**kw : other parameters as :class:`NMPCDrive`": the forwarded keys are documented there
        for ref in re.findall(r"\*\*kw : other parameters as :class:`(\w+)`", doc):
            # the class named in the design's module or in its package (vibctl.controllers.nmpc)
            mod, pkg = sys.modules[cls.__module__], sys.modules[cls.__module__.rsplit(".", 1)[0]]
            doc += getattr(mod, ref, None).__doc__ if hasattr(mod, ref) else getattr(pkg, ref).__doc__
        for key in controller_settings(name):
            top = key.split(".")[0]
            assert top in doc, f"{cls.__name__} docstring does not document {top!r}"


def test_help_lists_names_defaults_and_examples(capsys):
    rc, out, _ = _cli(["--help"], capsys)
    assert rc == 0 and "lqr-drive+ekf" in out and "tail-out" in out and "csp-f2-f4" in out and "examples:" in out
    rc, out, _ = _cli(["simulate", "--help"], capsys)
    assert rc == 0 and "default: pi" in out
    rc, out, _ = _cli(["controllers", "lqr-drive"], capsys)
    assert rc == 0 and "lqr-drive:q=1.0" in out
    r = subprocess.run([sys.executable, "-m", "vibctl", "--version"], capture_output=True, text=True)
    from vibctl import __version__

    assert r.returncode == 0 and r.stdout.strip() == f"vibctl {__version__}"


# --- linearization and closed loops --------------------------------------------------------------


def _wobble_scenario(f_hz, amp, stand="F3"):
    from vibctl.loop.scenarios import Scenario

    @dataclasses.dataclass(frozen=True)
    class Wobble(Scenario):
        def schedule(self, model, t):
            P = super().schedule(model, t)
            t = np.atleast_1d(np.asarray(t, float))
            P[model.schedule_index(f"{stand}.force_factor")] = 1.0 + amp * np.sin(2 * np.pi * f_hz * t)
            return P

    return Wobble("wobble", "", t_start=0.0, duration=3.0, excitation=0.0)


@pytest.mark.parametrize("controller", ["pi", "lqr-drive"])
def test_closed_loop_bode_matches_the_nonlinear_plant(controller, f3_model):
    """|F3 shaft torque / rolling force| of the closed loop against a nonlinear simulation.

    Independent computation: the nonlinear plant is driven by a 0.5 % sinusoidal rolling-force
    modulation (small enough to stay linear) and the shaft-torque amplitude is fitted after 1.5 s.
    Measured ratios 0.9987-0.9999 (pi: the continuous model against the sampled simulation;
    lqr-drive: the discrete loop, 1e-6); 1 % allows for the simulator's RK4 substeps.
    """
    from vibctl.analysis.closed_loop import closed_loop
    from vibctl.registry import make_controller
    from vibctl.loop.simulate import simulate

    cl = closed_loop(f3_model, controller, inputs=["F3.rolling_force_dist"], outputs=["F3.shaft_torque"])
    assert cl.input_labels == ["F3:rolling_force_dist"] and cl.output_labels == ["F3:shaft_torque"]
    assert cl.name == f"csp-f3 {controller} closed loop"
    assert "F3.omega_M" in cl.state_labels  # states keep the vibctl names
    # the ':' labels are what python-control's interconnect can address as "system.signal"
    k = control.ss([], [], [], [[2.0]], dt=cl.dt, inputs=["y"], outputs=["z"], name="k")
    ic = control.interconnect([cl, k], connections=[["k.y", f"{cl.name}.F3:shaft_torque"]],
                              inplist=["F3:rolling_force_dist"], outlist=["k.z"])
    w = [2 * np.pi * 17.0]
    assert abs(np.squeeze(ic.frequency_response(w).complex)) == pytest.approx(
        2.0 * abs(np.squeeze(cl.frequency_response(w).complex)), rel=1e-12)
    for f in (8.0, 17.0, 30.0):
        ctrl, _ = make_controller(controller)
        r = simulate(f3_model, _wobble_scenario(f, 0.005), ctrl)
        sel = r.t > 1.5
        X = np.column_stack([np.sin(2 * np.pi * f * r.t[sel]), np.cos(2 * np.pi * f * r.t[sel]), np.ones(sel.sum())])
        c = np.linalg.lstsq(X, r["F3.shaft_torque"][sel], rcond=None)[0]
        amp = np.hypot(c[0], c[1])
        gain = abs(complex(np.squeeze(cl.frequency_response([2 * np.pi * f]).complex)))
        assert amp == pytest.approx(gain * 0.005 * r.trim.output("F3.rolling_force"), rel=0.01), f


def test_load_torque_disturbance_and_dc_gain(f3_model):
    """A constant extra load torque under the speed PI: the integral restores the speed, so the
    shaft carries the whole extra torque in steady state (DC gain 1)."""
    import control

    from vibctl.analysis.closed_loop import closed_loop

    cl = closed_loop(f3_model, "pi", inputs="F3.load_torque_dist", outputs=["F3.shaft_torque", "F3.omega_L"])
    g = control.dcgain(cl)
    assert g[0] == pytest.approx(1.0, rel=1e-6) and abs(g[1]) < 1e-9


def test_linearize_at_a_scenario_time(capsys):
    rc, out, _ = _cli(["linearize", "--preset", "csp-f2-f4", "--scenario", "tail-out", "--at", "5.0", "--json"], capsys)
    d = json.loads(out)
    assert rc == 0 and d["at_s"] == 5.0
    # after the tail has left F2: F2 rolls nothing and F3 has lost its back tension
    assert d["trim"]["stands"]["F2"]["rolling_force_N"] == 0.0
    assert d["trim"]["gaps"]["F2-F3"]["tension_Pa"] == pytest.approx(0.0, abs=1.0)
    assert "F3.load_torque_dist" in d["disturbances"]
    rc, _, err = _cli(["linearize", "--preset", "csp-f2-f4", "--scenario", "tail-out", "--at", "9"], capsys)
    assert rc == 2 and "[3.78, 5.78]" in _one_line(err)


# --- report ---------------------------------------------------------------------------------------


def test_report_opens_with_the_summary_and_renders(tmp_path, capsys):
    import shutil

    out = tmp_path / "cmp"
    rc, _, _ = _cli(["compare", "--preset", "csp-f2-f4", "--scenario", "tail-out", "--controllers",
                     "pi,lqr-drive", "--duration", "1.6", "--out", out], capsys)
    assert rc == 0
    html = (out / "report.html").read_text()
    body = html.split("<body>", 1)[1]
    # the summary is the first section, before any table of windows and any figure
    assert body.index("<h2 id='summary'>Summary</h2>") < body.index("<h2>Window") < body.index("<figure>")
    assert body.index("Summary") < body.index("<img")
    assert "tail-out at F2 at 4.78 s" in body and "% of pi" in body
    assert body.count("<figure>") == body.count("<figcaption>") > 5
    after = body.split("<h2>Window after", 1)[1].split("<h2>", 1)[0]
    assert "<td>F2</td>" not in after and "F2-F3</td>" not in after  # empty after the tail-out
    assert "(MN m)" in body and "(MPa)" in body
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium:
        png = tmp_path / "r.png"
        subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu", f"--screenshot={png}",
                        "--window-size=1400,3000", (out / "report.html").as_uri()], capture_output=True, timeout=120)
        assert png.stat().st_size > 50_000  # a rendered page with tables and plots, not a blank one


# --- crashes become one line ----------------------------------------------------------------------


def test_out_onto_a_file_fails_before_any_work(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    t0 = time.perf_counter()
    rc, _, err = _cli(["compare", "--preset", "csp-f3", "--scenario", "steady", "--controllers", "pi",
                       "--out", f / "sub"], capsys)
    assert rc == 2 and str(f) in _one_line(err)
    rc, _, err = _cli(["simulate", "--preset", "csp-f3", "--scenario", "steady", "--out", f], capsys)
    assert rc == 2 and str(f) in _one_line(err) and f.read_text() == "x"
    assert time.perf_counter() - t0 < 10  # no simulation ran


def test_short_duration_and_duplicates_are_one_line(tmp_path, capsys):
    rc, _, err = _cli(["simulate", "--preset", "csp-f3", "--scenario", "steady", "--duration", "1e-4",
                       "--out", tmp_path / "o"], capsys)
    assert rc == 2 and "shorter than one sample" in _one_line(err)
    rc, _, err = _cli(["compare", "--preset", "csp-f3", "--scenario", "steady", "--controllers", "pi,lqr-drive,pi",
                       "--out", tmp_path / "o"], capsys)
    assert rc == 2 and "pi given twice" in _one_line(err)
    assert not (tmp_path / "o").exists()


def test_a_folder_never_mixes_runs(tmp_path, capsys):
    out = tmp_path / "o"
    assert _cli(["compare", "--preset", "csp-f3", "--scenario", "steady", "--controllers", "pi,none",
                 "--duration", "0.4", "--out", out], capsys)[0] == 0
    assert (out / "none" / "timeseries.csv").exists()
    assert _cli(["compare", "--preset", "csp-f3", "--scenario", "impact", "--controllers", "pi",
                 "--duration", "0.4", "--out", out], capsys)[0] == 0
    assert not (out / "none").exists()  # the first run's files left with it
    assert json.loads((out / "metrics.json").read_text())["scenario"] == "impact"
    assert json.loads((out / "pi" / "metrics.json").read_text())["scenario"] == "impact"
    assert not list(out.glob(".staging-*"))


def test_divergence_on_the_first_step_writes_files_with_a_status(f3_model, tmp_path):
    from vibctl.cli import _write_run
    from vibctl.registry import make_controller
    from vibctl.reports.comparison import write_report
    from vibctl.loop.scenarios import get_scenario
    from vibctl.loop.simulate import simulate
    from vibctl.plant.trim import trim

    x0 = trim(f3_model).x.copy()
    x0[f3_model.index("F3.omega_M")] = 1e200  # overflows in the first step
    ctrl, _ = make_controller("lqr-drive")
    r = simulate(f3_model, get_scenario("steady"), ctrl, x0=x0, duration=0.3)
    assert r.status == "non_finite_state" and r.t.size == 1
    m = _write_run(r, tmp_path / "lqr-drive")
    write_report(tmp_path, {"lqr-drive": r}, {"lqr-drive": m})
    assert json.loads((tmp_path / "lqr-drive" / "metrics.json").read_text())["status"] == "non_finite_state"
    assert (tmp_path / "report.html").exists()


@pytest.mark.parametrize("call, word", [
    (lambda: __import__("vibctl.plant.model", fromlist=["build_model"]).build_model("csp-f3"), "load_preset"),
    (lambda: __import__("vibctl.plant.params", fromlist=["StandParams"]).StandParams("F3", K="1e7"), "F3.K"),
])
def test_api_type_errors_name_what_is_expected(call, word):
    with pytest.raises(TypeError, match=word):
        call()


def test_wrong_x0_and_scenario_types(f3_model):
    from vibctl.controllers import SpeedPI
    from vibctl.loop.scenarios import get_scenario
    from vibctl.loop.simulate import simulate

    with pytest.raises(ParameterError, match=r"x0 has shape \(3,\); expected \(5,\)"):
        simulate(f3_model, get_scenario("steady"), SpeedPI(), x0=[1, 2, 3])
    with pytest.raises(TypeError, match="Scenario"):
        simulate(f3_model, "steady", SpeedPI())
    with pytest.raises(TypeError, match="duration must be a number"):
        simulate(f3_model, get_scenario("steady"), SpeedPI(), duration="1")


def test_ctrl_c_is_one_line_and_130(tmp_path):
    p = subprocess.Popen([sys.executable, "-m", "vibctl", "compare", "--preset", "csp-f2-f4", "--scenario",
                          "tail-out", "--controllers", "lqr-drive,lqr-tension", "--out", str(tmp_path / "o")],
                         stderr=subprocess.PIPE, text=True)
    # interrupt inside the run: the staging folder appears once main() has checked --out, before any
    # design or simulation (polling, not a fixed sleep, so a loaded machine cannot interrupt the imports)
    deadline = time.monotonic() + 120.0
    while not list((tmp_path / "o").glob(".staging-*")) and time.monotonic() < deadline and p.poll() is None:
        time.sleep(0.05)
    time.sleep(0.5)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130 and _one_line(err) == "vibctl: interrupted"
    assert not (tmp_path / "o" / "metrics.json").exists()


def test_unwritable_and_corrupt_cache(tmp_path):
    code = ("import casadi as ca\nfrom vibctl.native.build import compiled\nx = ca.SX.sym('x')\n"
            "g = compiled(ca.Function('cache_probe', [x], [x ** 3]))\nprint(float(g(2.0)), type(g).__name__)\n")
    blocker = tmp_path / "file"
    blocker.write_text("")
    env = dict(os.environ, VIBCTL_CACHE=str(blocker / "cache"))  # cannot be created: an error naming it
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert r.returncode != 0 and "ParameterError: VIBCTL_CACHE=" in r.stderr and "cannot be created" in r.stderr
    cache = tmp_path / "cache"
    env["VIBCTL_CACHE"] = str(cache)
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.startswith("8.0"), r.stderr
    lib = next(cache.glob("cache_probe_*.so"))
    size = lib.stat().st_size
    with open(lib, "r+b") as fh:  # truncated: loading it would kill the process with SIGBUS
        fh.truncate(size // 3)
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.startswith("8.0"), r.stderr
    assert lib.stat().st_size == size  # rebuilt


# --- time series as Parquet -----------------------------------------------------------------------


def test_parquet_timeseries_with_signal_selection(tmp_path, capsys):
    import pandas as pd

    out = tmp_path / "pq"
    rc, _, _ = _cli(["simulate", "--preset", "csp-f2-f4", "--scenario", "steady", "--duration", "0.3",
                     "--format", "parquet", "--signals", "F3.*,*.tension", "--no-plots", "--out", out], capsys)
    assert rc == 0
    df = pd.read_parquet(out / "timeseries.parquet")
    assert list(df.columns)[:2] == ["t", "F3.shaft_torque"] and "F2-F3.tension" in df.columns
    assert not any(c.startswith("F2.") for c in df.columns) and len(df) == 301
    # full float64 precision: the metrics' window mean is recomputed from the file to 1e-12
    m = json.loads((out / "metrics.json").read_text())["windows"]["all"]["F3"]["shaft_torque_mean_Nm"]
    sel = (df["t"] >= 0.2 - 1e-9) & (df["t"] < 0.301 - 1e-9)
    assert df.loc[sel, "F3.shaft_torque"].mean() == pytest.approx(m, rel=1e-12)


# --- the "Your own mill" walkthrough --------------------------------------------------------------


def test_own_mill_walkthrough_runs(tmp_path, monkeypatch, capsys):
    import re
    import shlex

    import matplotlib.pyplot as plt

    page = (ROOT / "docs" / "own-mill.md").read_text()
    monkeypatch.chdir(tmp_path)
    files = re.findall(r"Save as `([\w.\-]+)`:\n\n```(?:json|toml)\n(.*?)```", page, flags=re.S)
    assert {f for f, _ in files} == {"two_stand.json", "s2_bite.json"}
    for name, text in files:
        (tmp_path / name).write_text(text)
    commands = [ln[2:] for block in re.findall(r"```console\n(.*?)```", page, flags=re.S)
                for ln in block.splitlines() if ln.startswith("$ ")]
    assert len(commands) >= 5
    for cmd in commands:
        argv = shlex.split(cmd)
        assert argv[0] == "vibctl"
        redirect = argv.index(">") if ">" in argv else None
        target = argv[redirect + 1] if redirect is not None else None
        argv = argv[1:redirect] if redirect is not None else argv[1:]
        rc, out, err = _cli(argv, capsys)
        assert rc == 0, f"{cmd}: {err}"
        if target:
            Path(target).write_text(out)
    # the comparison says what the page promises: the design damps S1 after the bite, more with q=3
    doc = json.loads((tmp_path / "out" / "two_stand" / "metrics.json").read_text())["controllers"]
    osc = {c: m["windows"]["after"]["S1"]["shaft_torque_osc_rms_Nm"] for c, m in doc.items()}
    assert osc["lqr-drive:q=3"] < osc["lqr-drive"] < 0.5 * osc["pi"]  # measured 0.19 / 0.25 of pi
    report = (tmp_path / "out" / "two_stand" / "report.html").read_text()
    assert "head bite at S2 at 0.60 s" in report
    ns: dict = {"__name__": "docs_page"}
    for i, code in enumerate(re.findall(r"```python\n(.*?)```", page, flags=re.S)):
        exec(compile(code, f"docs/own-mill.md[block {i}]", "exec"), ns)
    assert ns["cl"].input_labels == ["S1:load_torque_dist"]
    plt.close("all")


def test_progress_only_on_a_terminal():
    import io

    from vibctl.progress import progress

    class TTY(io.StringIO):
        def isatty(self):
            return True

    quiet, tty = io.StringIO(), TTY()
    assert list(progress(["pi", "lqr-drive"], desc="compare", stream=quiet)) == ["pi", "lqr-drive"]
    assert quiet.getvalue() == ""  # not a terminal: silent
    assert list(progress(["pi", "lqr-drive"], desc="compare", stream=tty)) == ["pi", "lqr-drive"]
    assert "compare" in tty.getvalue() and "lqr-drive" in tty.getvalue()
    tty2 = TTY()
    list(progress(["pi"], desc="compare", stream=tty2, quiet=True))
    assert tty2.getvalue() == ""


def test_simulate_rejects_a_controller_name(f3_model):
    from vibctl.loop.scenarios import get_scenario
    from vibctl.loop.simulate import simulate

    with pytest.raises(TypeError, match="make_controller"):
        simulate(f3_model, get_scenario("steady"), "pi")


def test_output_feedback_closed_loop_matches_the_design_tools(f3_model):
    """The lqr-drive+ekf loop from closed_loop against lqg_design.load_disturbance_gain (its own
    disturbance injection and frequency sweep of the same loop): equal to rounding (1e-9)."""
    from vibctl.analysis.closed_loop import closed_loop
    from vibctl.loop.contracts import Context
    from vibctl.controllers.lqg_design import load_disturbance_gain, output_feedback_loop
    from vibctl.registry import make_controller
    from vibctl.plant.trim import trim

    cl = closed_loop(f3_model, "lqr-drive+ekf", inputs=["F3.load_torque_dist"], outputs=["F3.shaft_torque"])
    f = np.array([8.0, 17.3, 30.0])
    mine = np.abs(np.squeeze(cl.frequency_response(2 * np.pi * f).complex))
    c, e = make_controller("lqr-drive+ekf")
    c.reset(Context(model=f3_model, trim=trim(f3_model), dt=1e-3, conditions="ideal", meas_delay_steps=0,
                    comp_delay_steps=0))
    loop = output_feedback_loop(f3_model, c.design, meas_delay_steps=0, comp_delay_steps=0,
                                feedforward_lead=c.feedforward_lead, tuning=e.tuning)
    np.testing.assert_allclose(mine, load_disturbance_gain(loop, f3_model, f, stand="F3"), rtol=1e-9)


def test_sweep_takes_the_same_controller_lists(tmp_path, capsys):
    # NAME:KEY=VALUE,... lists as in compare; a duplicate or an unknown key stops before any case runs
    base = ["sweep", "--preset", "csp-f3", "--scenario", "impact", "--vary", "F3.K=0.9:1.1:2", "--out", tmp_path / "s"]
    rc, _, err = _cli(base + ["--controllers", "pi,lqr-drive:q=2,weights.input=2,pi"], capsys)
    assert rc == 2 and "pi given twice" in _one_line(err)
    rc, _, err = _cli(base + ["--controllers", "pi,lqr-drive:q=2,qq=1"], capsys)
    assert rc == 2 and "unknown setting 'qq'" in _one_line(err)


def test_field_rejects_state_feedback_before_any_run(tmp_path, capsys):
    t0 = time.perf_counter()
    rc, _, err = _cli(["compare", "--preset", "csp-f2-f4", "--scenario", "tail-out", "--controllers",
                       "pi,lqr-drive:q=2", "--conditions", "field", "--out", tmp_path / "o"], capsys)
    assert rc == 2 and "use lqr-drive+ekf:q=2" in _one_line(err)
    assert time.perf_counter() - t0 < 10 and not (tmp_path / "o").exists()  # pi did not run first
