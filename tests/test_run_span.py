"""A run's span: events, windows and phases inside it; output folders that hold one result whole."""
from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import warnings

import pytest

from vibctl.cli import main
from vibctl.io import StagedOutput, remove_stale_staging, write_text
from vibctl.loop.scenarios import SCENARIOS, Event, RunSpanWarning, Scenario, get_scenario
from vibctl.native.build import have_compiler
from vibctl.plant.params import ParameterError

needs_cc = pytest.mark.skipif(not have_compiler(), reason="no C compiler: the export cannot be compiled")


def _one_line_error(capsys, argv, word):
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert len(err.strip().splitlines()) == 1, err
    assert word in err, err
    return err


def _scenario_file(tmp_path, doc):
    p = tmp_path / "sc.json"
    p.write_text(json.dumps(doc))
    return str(p)


# --- A: scenarios and windows against the run ---------------------------------------------------

def _sc(**kw):
    base = dict(name="mine", description="", t_start=1.0, duration=2.0)
    base.update(kw)
    return Scenario(**base)


@pytest.mark.parametrize("t, word", [
    (3.5, "after the end of the run 1 .. 3 s"),
    (0.5, "before the start of the run 1 .. 3 s"),
    (1.0, "at the start of the run 1 .. 3 s"),
    (1.1, "inside the settle time (0.2 s) of the run 1 .. 3 s"),
    (3.0, "after the end of the run 1 .. 3 s"),
])
def test_event_outside_the_run_is_an_error_naming_event_and_span(t, word):
    sc = _sc(events=(Event("load_step", t, size=0.1),))
    with pytest.raises(ParameterError) as e:
        sc.check_span(1e-3)
    msg = str(e.value)
    assert word in msg and f"load_step event at {t:g} s" in msg and "valid event times (1.2, 3) s" in msg
    assert "\n" not in msg


def test_event_s_and_phases_outside_the_run_are_errors():
    with pytest.raises(ParameterError, match=r"event_s=5 s is outside the run 1 \.\. 3 s"):
        _sc(event_s=5.0).check_span(1e-3)
    with pytest.raises(ParameterError, match=r"phase late \[2, 4\] s is outside the run 1 \.\. 3 s"):
        _sc(phases=(("late", 2.0, 4.0),)).check_span(1e-3)
    with pytest.raises(ParameterError, match=r"phase early \[0, 2\] s is outside the run 1 \.\. 3 s"):
        _sc(phases=(("early", 0.0, 2.0),)).check_span(1e-3)
    with pytest.raises(ParameterError, match=r"phase back \[2\.5, 1\.5\] s of scenario mine ends before it starts"):
        _sc(phases=(("back", 2.5, 1.5),)).check_span(1e-3)


def test_a_clock_that_never_advances_is_an_error():
    sc = _sc(t_start=1e300)
    assert sc.t_start + 1e-3 == sc.t_start
    with pytest.raises(ParameterError, match=r"t_start=1e\+300 s: the clock does not advance by dt=0.001 s.*valid "
                                             r"\|t_start\| <= "):
        sc.check_span(1e-3)


def test_a_tail_that_leaves_before_its_head_bites_is_an_error(mill_model):
    sc = _sc(t_start=0.0, events=(Event("bite", 1.5, stand="F4"), Event("tail_out", 1.0, stand="F4")))
    with pytest.raises(ParameterError, match="tail_out event at 1 s: the tail leaves F4 before its head arrives "
                                             r"\(the head bites it at 1.5 s\)"):
        sc.check(mill_model)
    never = _sc(t_start=0.0, events=(Event("bite", 1.5, stand="F3"), Event("tail_out", 1.8, stand="F4")))
    with pytest.raises(ParameterError, match="the tail leaves F4 before its head arrives .the head never bites it"):
        never.check(mill_model)
    ok = _sc(t_start=0.0, events=(Event("bite", 0.5, stand="F4"), Event("tail_out", 1.5, stand="F4")))
    ok.check(mill_model)


def test_shipped_scenarios_fit_their_runs():
    for sc in SCENARIOS.values():
        assert sc.check_span(1e-3) == []


def test_settle_s_zero_allows_a_timing_window_at_an_event():
    win = dataclasses.replace(get_scenario("impact"), t_start=0.47, duration=0.05, settle_s=0.0)
    assert win.check_span(1e-3) == []
    with pytest.raises(ParameterError, match=r"settle_s=3.0 s out of range; valid \[0, duration=2\) s"):
        _sc(settle_s=3.0)


@pytest.mark.parametrize("doc, word", [
    ({"t_start": 0, "duration": 1, "events": [{"kind": "load_step", "t": 1.5, "size": 0.1}]},
     "load_step event at 1.5 s is after the end of the run 0 .. 1 s"),
    ({"t_start": 0, "duration": 1, "events": [{"kind": "load_step", "t": 0.1, "size": 0.1}]},
     "inside the settle time"),
    ({"t_start": 1e300, "duration": 1}, "the clock does not advance"),
    ({"t_start": 0, "duration": 2, "phases": [["a", 1.5, 1.0]]}, "phase a [1.5, 1] s"),
    ({"t_start": 0, "duration": 2, "event_s": -1.0}, "event_s=-1 s is outside the run 0 .. 2 s"),
    ({"t_start": 0, "duration": 2, "events": [{"kind": "bite", "t": 1.5, "stand": "F4"},
                                              {"kind": "tail_out", "t": 1.0, "stand": "F4"}]},
     "the tail leaves F4 before its head arrives"),
])
def test_cli_scenario_outside_its_run_is_one_line_exit_2(doc, word, capsys, tmp_path):
    out = tmp_path / "run"
    _one_line_error(capsys, ["simulate", "--preset", "csp-f2-f4", "--scenario", _scenario_file(tmp_path, doc),
                             "--out", str(out)], word)
    assert not out.exists()


def test_sweep_of_a_scenario_outside_its_run_fails_before_any_case(capsys, tmp_path):
    sc = _scenario_file(tmp_path, {"t_start": 0, "duration": 1, "events": [{"kind": "load_step", "t": 1.5,
                                                                            "size": 0.1}]})
    out = tmp_path / "o"
    _one_line_error(capsys, ["sweep", "--preset", "csp-f3", "--scenario", sc, "--controllers", "pi", "--out",
                             str(out)], "load_step event at 1.5 s is after the end of the run 0 .. 1 s")
    assert not list(out.glob("cases/*.json"))


def test_shipped_scenario_cut_short_warns_and_marks_windows_absent(capsys, tmp_path):
    out = tmp_path / "run"
    rc = main(["simulate", "--preset", "csp-f2-f4", "--scenario", "tail-out", "--duration", "0.3", "--no-plots",
               "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert err.strip().splitlines() == [
        "vibctl: warning: scenario tail-out: the run ends at 4.08 s, before the tail-out at 4.78 s "
        "(windows before, after absent)"]
    w = json.loads((out / "metrics.json").read_text())["windows"]
    reason = "the run ends at 4.08 s, before the tail-out at 4.78 s"
    assert w["before"] == {"absent": reason} and w["after"] == {"absent": reason}
    assert "F3" in w["all"]


def test_bad_input_of_a_run_cut_short_is_the_only_line(capsys, tmp_path):
    _one_line_error(capsys, ["simulate", "--preset", "csp-f2-f4", "--scenario", "tail-out", "--duration", "0.1",
                             "--no-plots", "--fault", "spike:F3.omega_M@3.0=1000", "--out", str(tmp_path / "r")],
                    "outside the run")


def test_compare_cut_short_writes_its_report(capsys, tmp_path):
    out = tmp_path / "cmp"
    rc = main(["compare", "--preset", "csp-f3", "--scenario", "paper-fig4", "--controllers", "pi,lqr-drive",
               "--duration", "2.5", "--quiet", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert len(err.strip().splitlines()) == 1 and "before the boundary-tension switch at 4.00 s" in err, err
    w = json.loads((out / "pi" / "metrics.json").read_text())["windows"]
    assert w["no_front"] == {"absent": "the run ends at 2.50 s, before phase no_front (4.00 .. 6.00 s)"}
    assert "F3" in w["no_back"]  # a phase the run reaches in part keeps its metrics
    html = (out / "report.html").read_text()
    assert "Absent: the run ends at 2.50 s, before phase no_front" in html


def test_simulate_warns_a_run_cut_short(f3_model):
    from vibctl.analysis.metrics import compute_metrics
    from vibctl.controllers import SpeedPI
    from vibctl.loop.simulate import simulate

    with pytest.warns(RunSpanWarning, match="before the rolling-force step at 0.50 s"):
        r = simulate(f3_model, get_scenario("impact"), SpeedPI(), duration=0.3)
    m = compute_metrics(r)
    assert m["windows"]["after"]["absent"].startswith("the run ends at 0.30 s")
    with warnings.catch_warnings():
        warnings.simplefilter("error", RunSpanWarning)
        simulate(f3_model, get_scenario("impact"), SpeedPI(), duration=0.6)  # reaches the event: no warning


def test_study_rows_and_check_of_absent_windows():
    from vibctl.studies.runner import _flatten
    from vibctl.testing import assert_reduction

    metrics = {"status": "ok", "windows": {"all": {"F3": {"shaft_torque_osc_rms_Nm": 1.0}},
                                            "after": {"absent": "the run ends at 0.30 s, before the x"}}}
    row = _flatten(metrics, type("R", (), {"step_times_s": [1e-4], "wall_time_s": 0.1})(), "F3")
    assert row["all.F3.shaft_torque_osc_rms_Nm"] == 1.0 and not any(k.startswith("after.") for k in row)
    with pytest.raises(ParameterError, match="window='after' is absent: the run ends at 0.30 s"), \
            pytest.warns(RunSpanWarning):
        assert_reduction("csp-f3", "impact", "lqr-drive", max_ratio=1.0, duration=0.3, window="after",
                         conditions="ideal")


# --- B: output folders -----------------------------------------------------------------------------

def test_empty_out_and_empty_signals_are_refused(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _one_line_error(capsys, ["simulate", "--preset", "csp-f3", "--scenario", "steady", "--out", ""],
                    "--out is empty")
    _one_line_error(capsys, ["export", "--preset", "csp-f3", "--controller", "lqr-drive", "--out", " "],
                    "--out is empty")
    _one_line_error(capsys, ["simulate", "--preset", "csp-f3", "--scenario", "steady", "--signals", ",",
                             "--out", str(tmp_path / "r")], "--signals selects no signal")
    assert sorted(os.listdir(tmp_path)) == []


def test_export_plant_set_without_check_is_refused(capsys, tmp_path):
    out = tmp_path / "x"
    _one_line_error(capsys, ["export", "--preset", "csp-f3", "--controller", "lqr-drive", "--plant-set",
                             "F3.K=1.1e7", "--out", str(out)], "--plant-set changes the plant of the check only")
    assert not (out / "lqr_drive.c").exists()


def test_export_replaces_an_earlier_export_whole(capsys, tmp_path):
    out = tmp_path / "x"
    out.mkdir()
    # an export written before staging: its files named by its export.json, no manifest
    for f, text in (("old_ctrl.c", "int x;\n"), ("old_ctrl.h", "\n"), ("README.md", "old\n"), ("check.json", "{}\n")):
        (out / f).write_text(text)
    (out / "export.json").write_text(json.dumps({"name": "old_ctrl"}))
    (out / "notes.txt").write_text("mine\n")
    assert main(["export", "--preset", "csp-f3", "--controller", "lqr-drive", "--out", str(out)]) == 0, \
        capsys.readouterr().err
    names = sorted(p.name for p in out.iterdir() if not p.name.startswith("."))
    assert names == ["README.md", "export.json", "lqr_drive.c", "lqr_drive.h", "notes.txt"]
    assert json.loads((out / "export.json").read_text())["name"] == "lqr_drive"
    assert not list(out.glob(".staging-*"))


def test_failed_export_leaves_the_earlier_one(capsys, tmp_path, monkeypatch):
    import vibctl.export

    out = tmp_path / "x"
    assert main(["export", "--preset", "csp-f3", "--controller", "lqr-drive", "--out", str(out)]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}

    def broken(*a, **k):
        raise ParameterError("compiler exploded")

    monkeypatch.setattr(vibctl.export, "check_export", broken)
    _one_line_error(capsys, ["export", "--preset", "csp-f3", "--controller", "lqr-drive+ekf", "--check",
                             "--out", str(out)], "compiler exploded")
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
    assert not list(out.glob(".staging-*"))


@needs_cc
def test_checked_export_compiles_only_its_own_files(capsys, tmp_path):
    out = tmp_path / "x"
    assert main(["export", "--preset", "csp-f3", "--controller", "lqr-drive+ekf", "--check", "--out", str(out)]) == 0
    assert (out / "check.json").exists()
    rc = main(["export", "--preset", "csp-f3", "--controller", "lqr-drive", "--check", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    check = json.loads((out / "check.json").read_text())
    assert check["compiled"] == ["lqr_drive.c"] and check["controller"] == "lqr-drive"
    assert not (out / "lqr_drive_ekf.c").exists() and not (out / "lqr_drive_ekf.h").exists()
    # an unchecked re-export leaves no check.json of the earlier, checked one
    assert main(["export", "--preset", "csp-f3", "--controller", "lqr-drive", "--out", str(out)]) == 0
    assert not (out / "check.json").exists()


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_staging_folders_of_dead_processes_are_removed(tmp_path):
    out = tmp_path / "run"
    stale = out / f".staging-{_dead_pid()}-abc"
    live = out / f".staging-{os.getppid()}-def"
    legacy = out / ".staging-k2j4x"
    for d in (stale, live, legacy):
        d.mkdir(parents=True)
        (d / "half.csv").write_text("t\n")
    with StagedOutput(out) as st:
        assert st.path.name.startswith(f".staging-{os.getpid()}-")
        write_text(st.path / "a.txt", "1")
    assert not stale.exists() and live.exists() and legacy.exists()
    assert (out / "a.txt").read_text() == "1"
    assert remove_stale_staging(out) == []
