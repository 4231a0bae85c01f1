"""Exported controllers: the generated C compiles warning-free and commands what the Python design commands.

The closed-loop checks run the compiled C on the nonlinear plant with the Python controller
(and its EKF) in shadow, fed the same readings, schedule and applied commands: the target is
a command difference <= 1e-6 of the torque limit over the whole run (docs/export.md).  Both
sides evaluate the same functions in double precision; what is left is rounding (observed
1e-10 .. 1e-7 N m), so the tolerance has five or more orders of magnitude of margin and still
fails at once on a wrong table entry, a wrong signal order or a scheduling slip.
"""
from __future__ import annotations

import dataclasses
import json
import re

import numpy as np
import pytest

from vibctl.cli import main
from vibctl.native.build import have_compiler
from vibctl.export import ShadowPair, check_export, export_controller, load
from vibctl.export.check import BOUND_FLOOR, BOUND_LIMIT, tolerance_verdict
from vibctl.export.c_text import c_identifier
from vibctl.registry import make_controller
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate

needs_cc = pytest.mark.skipif(not have_compiler(), reason="no C compiler (gcc or $CC) on this machine: "
                                                          "the export cannot be compiled and run")


def test_c_identifier():
    assert c_identifier("lqr-drive+ekf") == "lqr_drive_ekf"
    assert c_identifier("lqr-tension") == "lqr_tension"


@pytest.mark.parametrize("args, word", [
    (["--controller", "nope"], "unknown controller 'nope'"),
    (["--controller", "lqr-drive", "--conditions", "field"], "use lqr-drive+ekf"),
    (["--controller", "pi"], "cannot be exported"),
    (["--controller", "lqr-drive", "--out", "/proc/no/such/dir"], "--out"),
    (["--controller", "lqr-drive", "--scenario", "nope"], "unknown scenario"),
    (["--controller", "lqr-drive", "--plant-set", "F3.nope=1"], "unknown parameter 'nope'"),
    (["--controller", "nmpc-drive+ekf:nope=1"], "nope"),
    (["--controller", "lqr-drive+ekf", "--fault", "torque_limit:F3@0.5=0.5"], "--fault acts in the runs of the check"),
    (["--controller", "lqr-drive+ekf", "--check", "--fault", "torque_limit:F9@5.0=0.5"], "acts on a stand"),
    (["--controller", "lqr-drive+ekf", "--check", "--fault", "torque_limit:F3@99=0.5"], "outside the run"),
    (["--controller", "lqr-drive+ekf", "--check", "--timing-passes", "0"], "--timing-passes 0: valid an integer"),
    (["--controller", "lqr-drive+ekf", "--timing-passes", "2"], "--timing-passes sets the check's timing run"),
])
def test_bad_export_requests_are_one_line_exit_2(args, word, capsys, tmp_path):
    argv = ["export", "--preset", "csp-f3"] + args
    if "--out" not in args:
        argv += ["--out", str(tmp_path / "x")]
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2
    assert len(err.strip().splitlines()) == 1 and word in err, err


def test_export_files_are_self_contained(f3_model, tmp_path):
    meta = export_controller(f3_model, "lqr-drive+ekf", tmp_path, scenario="tail-out")
    c = (tmp_path / "lqr_drive_ekf.c").read_text()
    h = (tmp_path / "lqr_drive_ekf.h").read_text()
    assert set(re.findall(r'#include\s*[<"]([^>"]+)[>"]', c)) == {"lqr_drive_ekf.h", "math.h", "string.h"}
    assert not re.search(r"\b(malloc|calloc|realloc|free)\s*\(", c)  # no dynamic memory at all
    for api in ("int lqr_drive_ekf_init(lqr_drive_ekf_state *s)", "int lqr_drive_ekf_reset(lqr_drive_ekf_state *s)",
                "int lqr_drive_ekf_step(lqr_drive_ekf_state *s, const double *y, double *u)"):
        assert api in h
    readme = (tmp_path / "README.md").read_text()
    for n in meta["y_names"] + meta["u_names"]:  # every signal documented with its index
        assert f"`{n}`" in readme
    assert meta["ny"] == 2 and meta["nu"] == f3_model.nu


@needs_cc
def test_ekf_export_matches_python_in_closed_loop(f3_model, tmp_path):
    """csp-f3 tail-out (boundary back tension lost at 1.0 s into the run): C vs Python, seed 0."""
    export_controller(f3_model, "lqr-drive+ekf", tmp_path, scenario="tail-out")
    doc = check_export(tmp_path, f3_model, scenario="tail-out", seed=0)
    saved = json.loads((tmp_path / "check.json").read_text())
    assert saved["max_abs_diff_u"] == doc["max_abs_diff_u"]
    assert {"max_abs_diff_u", "c_step_us_median", "c_step_us_max", "state_bytes"} <= set(saved)
    assert doc["samples"] == 2000 and doc["status"] == "ok"
    assert doc["max_abs_diff_u"] <= 1e-6 * doc["torque_limit_Nm"]
    assert doc["c_counters"]["switches"] == 1  # the gain really switched at tail-out, in C as in Python
    assert doc["state_bytes"] == json.loads((tmp_path / "export.json").read_text())["state_bytes_lp64"]


# the E_s x1.5 plant of docs/export.md: csp-f2-f4's torque limit 3e6 N m, nmpc-drive+ekf's C 3.08 N m
# from its design, the design 2.19 N m from itself when only its rounding changes
@pytest.mark.parametrize("diff, floor, within, bound", [
    (3.08, 2.19, True, BOUND_FLOOR),    # above 1e-6 of the limit (3 N m), below 2x the floor (4.38 N m)
    (4.50, 2.19, False, BOUND_FLOOR),   # above 2x the floor
    (2.90, 2.19, True, BOUND_FLOOR),    # below both: the larger bound is named
    (2.90, 0.20, True, BOUND_LIMIT),    # a small floor: 1e-6 of the limit applies
    (3.08, 0.20, False, BOUND_LIMIT),
    (3.08, 1.50, False, BOUND_LIMIT),   # a tie (2x 1.5 = 3 N m): the limit's bound
])
def test_check_verdict_against_the_rounding_floor(diff, floor, within, bound):
    v = tolerance_verdict(diff, 3e6, floor)
    assert v["within_tolerance"] is within and v["tolerance_bound"] == bound
    assert v["tolerance_of_limit_Nm"] == pytest.approx(3.0) and v["tolerance_of_floor_Nm"] == pytest.approx(2 * floor)
    assert v["tolerance_Nm"] == max(v["tolerance_of_limit_Nm"], v["tolerance_of_floor_Nm"])
    assert v["rounding_floor_measured"] is True and "rounding_floor_absent" not in v


def test_check_verdict_without_a_measured_floor_keeps_the_limit():
    v = tolerance_verdict(3.08, 3e6, None, "not measured: rounding_floor=False")
    assert v["within_tolerance"] is False and v["tolerance_bound"] == BOUND_LIMIT
    assert v["tolerance_Nm"] == pytest.approx(3.0) and v["tolerance_of_floor_Nm"] is None
    assert v["rounding_floor_measured"] is False and "rounding_floor=False" in v["rounding_floor_absent"]
    assert tolerance_verdict(2.9, 3e6)["within_tolerance"] is True


@needs_cc
def test_check_json_names_the_bound_it_applied(f3_model, tmp_path, capsys):
    """A real check (csp-f3, lqr-drive+ekf): the verdict's keys in check.json agree with its numbers;
    an LQR check measures no rounding floor, so 1e-6 of the limit applies and the JSON says so."""
    out = tmp_path / "x"
    assert main(["export", "--preset", "csp-f3", "--controller", "lqr-drive+ekf", "--check", "--out", str(out)]) == 0
    line = capsys.readouterr().out
    doc = json.loads((out / "check.json").read_text())
    assert {"tolerance_Nm", "tolerance_bound", "tolerance_of_limit_Nm", "tolerance_of_floor_Nm",
            "rounding_floor_measured", "rounding_floor_absent", "within_tolerance"} <= set(doc)
    assert doc["rounding_floor_measured"] is False and "rounding_floor_Nm" not in doc
    assert doc["tolerance_of_floor_Nm"] is None and doc["tolerance_bound"] == BOUND_LIMIT
    assert doc["tolerance_of_limit_Nm"] == pytest.approx(1e-6 * doc["torque_limit_Nm"])
    assert doc["tolerance_Nm"] == doc["tolerance_of_limit_Nm"]
    assert doc["within_tolerance"] is (doc["max_abs_diff_u"] <= doc["tolerance_Nm"]) is True
    assert f"bound: {BOUND_LIMIT}" in line and "rounding floor not measured" in line, line
    # the step's tail beside its median, as check.json has it (no work-alone figure: an LQR step is not repeated)
    assert f"p99.9 {doc['c_step_us_p999']:.1f} us, max {doc['c_step_us_max']:.1f} us" in line, line
    assert "work alone" not in line and "c_work_us_max" not in doc
    # the reported max is the least over the timing passes, the first pass's own beside it
    assert f"least of 3 passes; one pass: max {doc['c_step_us_max_raw']:.1f} us" in line, line
    assert doc["c_step_us_max"] <= doc["c_step_us_max_raw"] and doc["c_timing_passes_used"] == 3


@needs_cc
def test_missing_readings_degrade_like_python(f3_model, tmp_path):
    """A 20 ms motor-torque dropout (NaN): the C step reports FALLBACK and its reduced EKF update
    commands what the Python filter's partial update commands."""
    export_controller(f3_model, "lqr-drive+ekf", tmp_path, scenario="impact")
    c = load(tmp_path)
    ctrl, est = make_controller("lqr-drive+ekf")
    pair = ShadowPair(c, ctrl, est)

    class Dropout:
        name, speed_loop = "dropout", True

        def reset(self, ctx):
            self.k = 0
            pair.reset(ctx)

        def __call__(self, obs):
            self.k += 1
            if 300 <= self.k < 320:
                y = obs.y.copy()
                y[1] = np.nan  # F3.motor_torque
                obs = dataclasses.replace(obs, y=y)
            return pair(obs)

    r = simulate(f3_model, get_scenario("impact"), Dropout(), duration=0.8)
    assert r.status == "ok"
    assert c.statuses[299:319] == [1] * 20 and set(c.statuses[:299] + c.statuses[320:]) == {0}
    assert c.counters()["missing_samples"] == 20
    assert np.max(pair.diff) <= 1e-6 * 4e6


@needs_cc
def test_state_feedback_tension_export_runs_in_simulate(mill_model, tmp_path):
    """lqr-tension (speed trims, looper torques, the force-holding looper offset after tail-out) on
    csp-f2-f4: the C controller loaded into ``simulate`` against the Python controller in shadow."""
    export_controller(mill_model, "lqr-tension", tmp_path, scenario="tail-out")
    doc = check_export(tmp_path, mill_model, scenario="tail-out")
    assert doc["status"] == "ok"
    assert doc["max_abs_diff_u"] <= 1e-6 * doc["torque_limit_Nm"]
    # speed trims: 1e-6 of their +-2 % limit at ~100 rad/s motor speed
    assert doc["max_abs_diff_speed_trim_rad_s"] <= 1e-6 * 2.0
    assert doc["c_counters"]["switches"] >= 1  # the gain switched at the tail-out


def _field_shadow_run(model, out, fault):
    """Export ``lqr-drive+ekf`` under field conditions to ``out`` and run the C beside the Python
    design (the Python one in shadow, fed the same readings) through ``tail-out`` with ``fault``."""
    export_controller(model, "lqr-drive+ekf", out, scenario="tail-out", conditions="field")
    c = load(out)
    ctrl, est = make_controller("lqr-drive+ekf")
    pair = ShadowPair(c, ctrl, est)
    r = simulate(model, get_scenario("tail-out"), pair, conditions="field", seed=3, faults=(fault,))
    assert r.status == "ok"
    return c, est, pair


@needs_cc
def test_field_export_with_sensor_fault_matches_python(f3_model, tmp_path):
    """Field conditions (measurement and computation delay, detected schedule, discrete basic
    automation) with a 1000 rad/s speed spike at 4.5 s: the C innovation gate rejects what the
    Python gate rejects, and the commands stay equal over the whole tail-out run."""
    c, est, pair = _field_shadow_run(f3_model, tmp_path, "spike:F3.omega_M@4.5=1000")
    meta = json.loads((tmp_path / "export.json").read_text())
    assert meta["comp_delay_steps"] == 1 and meta["meas_delay_steps"] == 1 and meta["automation_inputs"]
    assert c.counters()["rejected"] == est.stats()["rejected_measurements"] >= 1
    assert c.counters()["restarts"] == est.stats()["estimator_restarts"] == 0
    assert c.counters()["switches"] >= 1  # the detected tail-out switched the gain
    assert np.max(pair.diff) <= 1e-6 * 4e6


@needs_cc
def test_field_export_with_frozen_sensor_matches_python(f3_model, tmp_path):
    """Field conditions with the motor-torque reading frozen for 50 ms at 4.5 s: the C step skips the
    repeated readings as the Python filter does (a reading equal bit for bit to the previous one on
    ``stale_samples`` = 2 samples), counts the same number, and the commands stay equal."""
    c, est, pair = _field_shadow_run(f3_model, tmp_path, "stuck:F3.motor_torque@4.5+0.05")
    # 50 samples frozen: the first repeat is news-free but not yet stale, the other 49 are skipped
    # (a healthy noisy reading never repeats bit for bit, so nothing else is counted)
    assert c.counters()["rejected"] == est.stats()["rejected_measurements"] >= 40
    assert np.max(pair.diff) <= 1e-6 * 4e6


@pytest.fixture(scope="module")
def field_lqr_drive_export(mill_model, tmp_path_factory):
    """``lqr-drive+ekf`` exported for field conditions on csp-f2-f4 (tail-out): one folder for the
    saturated-drive checks below."""
    out = tmp_path_factory.mktemp("lqr_drive_field")
    meta = export_controller(mill_model, "lqr-drive+ekf", out, scenario="tail-out", conditions="field")
    return out, meta


def _saturating_limit_Nm(model) -> float:
    """F3's torque limit at 1.05 x its trim motor torque on tail-out: every damping trim of more than 5 % of
    the trim torque saturates the drive, whose design believes its nominal limit."""
    from vibctl.plant.trim import trim

    tr = trim(model, get_scenario("tail-out").initial_schedule(model))
    return 1.05 * float(tr.outputs["F3.motor_torque"])


@needs_cc
@pytest.mark.parametrize("case", ["plant_limit", "torque_limit_fault"])
def test_field_lqr_export_on_a_saturating_drive_matches_python(mill_model, field_lqr_drive_export, case):
    """A drive that delivers less than the design's torque limit: F3's plant limit at 1.05 x its trim
    motor torque for the whole run, or halved at 5.0 s (``torque_limit:F3@5.0=0.5``).  The C holds the
    drive's limit from its readings and the integral of its trim while the torque does not follow, as
    the Python design does, so the commands agree to rounding (1e-6 of the 3 MN m limit; without this
    the C differed by 2.08 MN m on the first case, the Python trim clipped to the held limit and the C's
    not)."""
    out, meta = field_lqr_drive_export
    assert meta["drive_limit"] is True and meta["automation_inputs"]
    kw = ({"plant_overrides": {"F3.T_M_max": _saturating_limit_Nm(mill_model)}} if case == "plant_limit"
          else {"faults": ("torque_limit:F3@5.0=0.5",)})
    doc = check_export(out, mill_model, scenario="tail-out", conditions="field", seed=0, **kw, timing_passes=1)
    assert doc["within_tolerance"] and doc["max_abs_diff_u"] <= 1e-6 * 3e6, doc["max_abs_diff_u"]
    assert doc["faults"] == list(kw.get("faults", ()))
    cc = doc["c_counters"]
    # the path is really taken: integrals held (measured 89 and 48 samples) and, on the whole-run limit,
    # the trim clipped to the held limit on most samples (1108; 88 with the design's bounds alone);
    # C and Python count alike up to a sample where rounding decides a comparison at its threshold
    assert cc["integrals_held"] > 10 and abs(cc["integrals_held"] - doc["python_integrals_held"]) <= 2, doc
    assert abs(cc["saturated_samples"] - doc["python_saturated_samples"]) <= 2, doc
    if case == "plant_limit":
        assert cc["saturated_samples"] > 500, cc


@needs_cc
def test_configuration_without_gain_falls_back(mill_model, tmp_path):
    """A schedule naming a strip configuration no pass of the preset has (F3 empty between two
    loaded stands) keeps the previous gain: FALLBACK once the debounce (2 samples) has passed."""
    export_controller(mill_model, "lqr-drive", tmp_path, scenario="steady")
    c = load(tmp_path)
    from vibctl.export.tables import run_context

    ctx = run_context(mill_model, get_scenario("steady"), 1e-3, c)
    c.reset(ctx)
    p = ctx.trim.p.copy()
    p[mill_model.schedule_index("F3.load")] = 0.0
    u = [c.step(ctx.trim.x, p) for _ in range(4)]
    assert c.statuses == [0, 1, 0, 0]  # the switch is tried once, on the second sample
    assert c.counters()["fallbacks"] == 1 and c.counters()["switches"] == 0
    assert np.all(np.isfinite(u)) and np.allclose(u[0], 0.0, atol=1e-6)  # at the trim: no trim command


# nmpc-drive+ekf as tuned before it was held to the trim-noise budget (input-rate scale 1.25e5 N m,
# twist-rate scale 0.01 rad/s, EKF load random-walk gain 5, the estimator trusting its model of the
# command and the torque reading: actuator noise 1e-4, reading scale 1): its noisy trim rides the rate bound, so
# the guessed active set keeps changing and the tests below that need the corrections, the QP
# behind the fast path or the fallback really get them.  The shipped tuning's trim stays off its
# bounds on these runs (measured: no correction and no QP solve on csp-f3's field tail-out).
RATE_BOUND_TUNING = {"weights": {"input_rate": (1.0, 1.25e5), "twist_rate": (1.0, 0.01)}}
RATE_BOUND_SETTINGS = ("weights.input_rate=1;1.25e5,weights.twist_rate=1;0.01,ekf.load_rw_gain=5,"
                       "ekf.actuator=1e-4,ekf.torque_reading_scale=1")


def _paths_agree_but_marginal_samples(doc, slack=0.02):
    """The fast path takes the same samples in C and in Python but for the few where rounding decides its
    KKT check (a constraint at its bound to the last digits: 1 of 300 samples differed with
    ``VIBCTL_CFLAGS="-O3 -march=native -ffp-contract=fast"``, none with the default flags).  With a QP
    solver behind the fast path either path gives the QP's solution, so the commands agree whatever
    path each sample took (asserted on ``max_abs_diff_u``); a C fast path that never held, or held
    where Python's fails, is far outside ``slack`` (fraction of the samples)."""
    assert abs(doc["c_qp_fast_path_fraction"] - doc["python_qp_fast_path_fraction"]) <= slack
    if doc["python_qp_corrections"]:
        py = doc["python_qp_corrections"]
        assert abs(doc["c_counters"]["corrections"] - py) <= slack * py + 10


def _no_dynamic_memory(folder, cname):
    c_src = (folder / f"{cname}.c").read_text()
    assert set(re.findall(r'#include\s*[<"]([^>"]+)[>"]', c_src)) == {f"{cname}.h", "math.h", "string.h"}
    assert not re.search(r"\b(malloc|calloc|realloc|free|printf)\s*\(", c_src)
    return c_src


@needs_cc
def test_nmpc_export_matches_python_in_closed_loop(f3_model, tmp_path):
    """``nmpc-drive+ekf`` under field conditions, csp-f3 tail-out, seed 0, the whole run: the generated C
    (real-time iteration, EKF, tooth-line observer, computation-delay prediction, the interior point
    behind the fast path) in the loop, the design as named in Python in shadow on the same
    readings.  The bound is 1e-6 of the 4 MN m limit, 4 N m; a wrong table entry, signal order,
    skipped preparation or shift gives kN m at once.  Both sides evaluate the same functions in
    double precision, so the C must stay within 10x the rounding floor (the design evaluated by
    CasADi's VM instead of compiled code) or 1e-10 of the limit (4e-4 N m); the fast path takes
    the same samples and about the same number of active-set corrections in C and Python (but for
    samples where rounding decides, :func:`_paths_agree_but_marginal_samples`), and the same samples
    end on the fallback input.  Which samples reach the interior point is rounding's choice
    (measured none of 2000 here with the shipped tuning, whose trim stays off its bounds, and no
    correction; 3 with :data:`RATE_BOUND_TUNING`): the corrections and the interior point's own
    run are forced in ``test_nmpc_export_on_a_mismatched_plant_matches_python`` and
    ``test_nmpc_export_generated_qp_matches_python``."""
    meta = export_controller(f3_model, "nmpc-drive+ekf", tmp_path, scenario="tail-out", conditions="field")
    c_src = _no_dynamic_memory(tmp_path, "nmpc_drive_ekf")
    # the interior point behind the fast path, generated from the Python design's own function
    assert "#define HAS_QP_ 1" in c_src and "#define HAS_CQP_ 0" in c_src
    assert re.search(r"\bint nmpc_drive_ekf_full_qp\(", c_src)
    assert re.search(r"\bint nmpc_drive_ekf_fast_feedback\(", c_src)
    h = (tmp_path / "nmpc_drive_ekf.h").read_text()
    for api in ("int nmpc_drive_ekf_step(nmpc_drive_ekf_state *s, const double *y, double *u)",
                "int nmpc_drive_ekf_feedback(nmpc_drive_ekf_state *s, const double *y, double *u)",
                "int nmpc_drive_ekf_prepare(nmpc_drive_ekf_state *s)"):
        assert api in h
    assert meta["comp_delay_steps"] == 1 and meta["nmpc"]["qp_solver_c"] == "ipm"
    assert meta["nmpc"]["interval"] == 1 and meta["nmpc"]["horizon"] == 15
    doc = check_export(tmp_path, f3_model, scenario="tail-out", seed=0, conditions="field", tuned_timing=False,
                       timing_passes=1)
    assert doc["samples"] == 2000 and doc["status"] in ("ok", "solver_fallback")
    assert doc["max_abs_diff_u"] <= 1e-6 * doc["torque_limit_Nm"]
    assert doc["max_abs_diff_u"] <= max(10 * doc["rounding_floor_Nm"], 1e-10 * doc["torque_limit_Nm"])
    assert doc["reference_design"].endswith("as named") and "named_design" not in doc
    cc = doc["c_counters"]
    assert cc["fallbacks"] == doc["python_fallbacks"]
    assert cc["corrections"] == doc["python_qp_corrections"] == 0  # the shipped trim keeps its active set
    assert doc["c_qp_fast_path_fraction"] >= 0.99 and doc["python_qp_fast_path_fraction"] >= 0.99
    _paths_agree_but_marginal_samples(doc)
    assert doc["state_bytes"] == meta["state_bytes_lp64"]
    assert {"c_feedback_us_median", "c_prepare_us_median", "c_step_us_p99"} <= set(doc)
    # beside the step times, whose tail a shared machine's preemption sets: the steps' work alone (each
    # step repeated from a copy of its state, the least time), and its 99.9th percentile
    assert {"c_step_us_p999", "c_work_us_median", "c_work_us_p999", "c_work_us_max", "c_work_is"} <= set(doc)
    assert 0.0 < doc["c_work_us_median"] <= doc["c_work_us_max"] and np.isfinite(doc["c_work_us_max"])


@needs_cc
def test_nmpc_export_on_the_mill_matches_python(mill_model, tmp_path):
    """The default mill (csp-f2-f4, 3 MN m torque limit: bound 3 N m), field tail-out, the whole
    run.  Here the drive model's equilibrium sets the neighbouring tensions; with too little
    damping of its weakly determined directions, rounding alone moved the design's command by
    694 N m (VM against compiled code) and the C's by 419 N m (measured with move blocking, 2
    samples per interval).  Measured now: floor 0.12 N m, C 0.11 N m against the reference."""
    export_controller(mill_model, "nmpc-drive+ekf", tmp_path, scenario="tail-out", conditions="field")
    doc = check_export(tmp_path, mill_model, scenario="tail-out", seed=0, conditions="field", tuned_timing=False,
                       timing_passes=1)
    assert doc["samples"] == 2000
    assert doc["rounding_floor_Nm"] <= 1e-6 * doc["torque_limit_Nm"]
    assert doc["max_abs_diff_u"] <= 1e-6 * doc["torque_limit_Nm"]
    cc = doc["c_counters"]
    assert cc["fallbacks"] == doc["python_fallbacks"]
    _paths_agree_but_marginal_samples(doc)


@needs_cc
def test_nmpc_export_on_a_mismatched_plant_matches_python(mill_model, tmp_path):
    """Strip modulus x1.5 on both gaps of csp-f2-f4 (the hardest mismatch for this design), the design
    with :data:`RATE_BOUND_TUNING` (forced: the corrections and the interior point run): the fast path
    fails on about 1 % of the samples, and the C's interior point solves the same samples as the
    Python design's (measured 26 of 2000; with no QP solver behind the fast path 44 samples got the
    shifted plan; none left to the fallback), the same samples end on the fallback input in C and
    Python, and the commands stay within the 3 N m bound or 3x
    what rounding alone does on this run (the design evaluated by CasADi's VM against compiled:
    measured 2.2 N m, the C 3.1 N m: on this plant the design itself moves by 1e-6 of the limit
    with rounding)."""
    from vibctl.plant.presets import load_preset

    pre = load_preset("csp-f2-f4")
    po = {f"{g.name}.E_s": 1.5 * g.E_s for g in pre.gaps}
    export_controller(mill_model, f"nmpc-drive+ekf:{RATE_BOUND_SETTINGS}", tmp_path, scenario="tail-out",
                      conditions="field")
    doc = check_export(tmp_path, mill_model, scenario="tail-out", seed=0, conditions="field", plant_overrides=po,
                       tuned_timing=False, timing_passes=1)
    assert doc["plant_overrides"] == po
    cc = doc["c_counters"]
    assert cc["qp_solves"] >= 10  # the interior point really ran
    assert cc["corrections"] > 0 and doc["python_qp_corrections"] > 0
    assert cc["fallbacks"] == doc["python_fallbacks"]
    _paths_agree_but_marginal_samples(doc)
    assert doc["max_abs_diff_u"] <= max(1e-6 * doc["torque_limit_Nm"], 3 * doc["rounding_floor_Nm"])


@pytest.mark.parametrize("shift", [0.0, 1.0])
def test_nmpc_export_preparation_in_two_parts_is_ocp_prep(f3_model, shift):
    """The generated C prepares in two parts: ``ocp.prep_qp`` (the QP data), then the exported
    Riccati stage from the last stage to the first, in place on the data, for the guess shifted
    with the plan.  That is ``ocp.prep`` (the Python design's preparation): the same operations
    in the same order, so the buffers agree to rounding of at most a merged subexpression's
    order (1e-12 of the entry's size; measured: equal).  Evaluated by CasADi's virtual machine at a
    plan rolled out from the trim, with a guess that fixes some inputs on bounds and rates."""
    from vibctl.export.nmpc import nmpc_design, riccati_stage_function
    from vibctl.export.tables import run_context

    ctrl, _ = make_controller("nmpc-drive+ekf")
    ctx = run_context(f3_model, get_scenario("tail-out"), 1e-3, ctrl, "field")
    ocp = nmpc_design(f3_model, ctrl, ctx).ocp
    N, na, nzh, L, Lr = ocp.N, ocp.n_act, ocp.nzh, ocp.L, ocp.L_ric
    theta = np.concatenate([ctx.trim.x, ctx.trim.p, [0.0]])[:ocp.pm.ntheta]
    zh0 = np.asarray(ocp.predictor(0)[0](theta, np.zeros(ocp.pm.n_aux), np.zeros(ocp.pm.nu), np.zeros(0))).ravel()
    w = np.asarray(ocp.rollout(zh0 + 0.01, np.full(ocp.nv, 0.1), theta)).ravel()
    act = np.zeros((N, na))
    act[::3, 0], act[1::4, ocp.pm.nu] = 1.0, -1.0  # bounds and rates on some stages
    S = np.asarray(ctrl.rti.S, float).ravel(order="F")
    ref = np.asarray(ocp.prep(w, theta, shift, act.ravel(), S)).ravel()
    data = np.zeros(ocp.n_data)
    data[:ocp.off_ric] = np.asarray(ocp.prep_qp(w, theta, shift, S)).ravel()
    act_b = np.vstack([act[1:], act[-1:]]) if shift else act  # the guess shifted with the plan
    stage = riccati_stage_function(ocp, "stage")
    P, p = data[N * L:N * L + nzh * nzh], data[N * L + nzh * nzh:N * L + nzh * nzh + nzh]
    for k in range(N - 1, -1, -1):
        P, p, ric = (np.asarray(o).ravel(order="F") for o in stage(P.reshape(nzh, nzh, order="F"), p,
                                                                  data[k * L:(k + 1) * L], act_b[k]))
        data[ocp.off_ric + k * Lr:ocp.off_ric + (k + 1) * Lr] = ric
    assert np.all(np.isfinite(ref)) and np.abs(ref[ocp.off_ric:]).max() > 0
    np.testing.assert_allclose(data, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())


@needs_cc
def test_nmpc_export_move_blocking_and_reprepare_tol(f3_model, tmp_path):
    """Settings in the controller string (``NAME:KEY=VALUE``): move blocking (three samples per shooting
    interval: the plan shifts every third sample, the command is clipped to the rate bound of one
    sample) and a split preparation kept through schedule changes below 5 %; the C names stay the
    design's and the commands agree with the Python design's within 1e-6 of the limit over the
    first 0.5 s (measured 1.9e-8 N m)."""
    spec = "nmpc-drive+ekf:interval=3,horizon=10,reprepare_tol=0.05"
    meta = export_controller(f3_model, spec, tmp_path, scenario="tail-out", conditions="field")
    assert meta["name"] == "nmpc_drive_ekf" and meta["controller"] == spec
    assert meta["nmpc"]["interval"] == 3 and meta["nmpc"]["reprepare_tol"] == 0.05
    assert "#define HAS_REPREP_TOL_ 1" in (tmp_path / "nmpc_drive_ekf.c").read_text()
    assert "move blocking" in (tmp_path / "README.md").read_text()
    doc = check_export(tmp_path, f3_model, scenario="tail-out", seed=0, conditions="field", duration=0.5,
                       rounding_floor=False, tuned_timing=False, timing_passes=1)
    assert doc["max_abs_diff_u"] <= 1e-6 * doc["torque_limit_Nm"]
    assert doc["c_counters"]["fallbacks"] == doc["python_fallbacks"]


@needs_cc
@pytest.mark.slow  # 4-6 min on 2 cores (the sparse qrqp of horizon 30 generated, built and run on ~300 samples); the
# default suite keeps the generated QP path in test_nmpc_export_generated_qp_matches_python (qrqp on the condensed QP, ipm)
def test_nmpc_export_qp_path_matches_python(f3_model, tmp_path, monkeypatch):
    """A design with ``qp_solver=qrqp``: the generated code solves the QP with qrqp where the fast path
    fails (not real time: milliseconds per such sample).  No active-set corrections (every sample
    whose guessed active set fails its KKT check goes to the QP), horizon 30 at 1 ms, over the first
    0.5 s of the field tail-out run, against the Python design with the fast path then qrqp: the
    same samples go to the QP (forced: without corrections the fast path fails wherever the guessed
    active set changes, and :data:`RATE_BOUND_TUNING` changes it; measured 295 of 500), the same samples end on the fallback input, and the
    commands agree within 1e-6 of the torque limit, 4 N m (measured 1.4e-3 N m).  Whether qrqp
    solves every sample is left open: on a marginal sample it can fail on one machine's rounding
    and not another's (a property of the solver, not of the export; the run then ends
    ``solver_fallback``); C and Python run the same algorithm, so they fall back on the same
    samples."""
    import vibctl.registry as registry

    for k, v in {"qp_solver": "qrqp", "qp_corrections": 0, "interval": 1, "horizon": 30, **RATE_BOUND_TUNING}.items():
        monkeypatch.setitem(registry.NMPC_EKF_OPTIONS, k, v)
    monkeypatch.setitem(registry.CONTROLLERS, "nmpc-drive",
                        dataclasses.replace(registry.CONTROLLERS["nmpc-drive"], ekf_load_rw_gain=5.0, ekf_tuning={}))
    meta = export_controller(f3_model, "nmpc-drive+ekf", tmp_path, scenario="tail-out", conditions="field")
    assert meta["nmpc"]["qp_solver_c"] == "qrqp"
    # one timing pass: the step times are not what this test reads
    doc = check_export(tmp_path, f3_model, scenario="tail-out", seed=0, conditions="field", duration=0.5,
                       rounding_floor=False, tuned_timing=False, timing_passes=1)
    cc = doc["c_counters"]
    assert doc["status"] in ("ok", "solver_fallback")
    assert cc["fallbacks"] == doc["python_fallbacks"]
    assert cc["qp_solves"] > 0.2 * doc["samples"]  # the generated QP solver really ran
    _paths_agree_but_marginal_samples(doc)
    assert doc["max_abs_diff_u"] <= 1e-6 * doc["torque_limit_Nm"]


@needs_cc
@pytest.mark.parametrize("qp", ["condensed", "ipm"])
def test_nmpc_export_generated_qp_matches_python(f3_model, tmp_path, qp):
    """A design with ``qp_solver=condensed`` or ``ipm``: where the fast path fails, the generated code solves
    the QP with the Python design's own function (condensed onto the stage controls with qrqp, warm
    then cold; or the interior point), so the check's reference is the design as named.  No
    active-set corrections and :data:`RATE_BOUND_TUNING`, which force the QP path: every sample whose
    guessed active set fails its KKT check goes to the QP (measured 189 of 300 with condensed), first 0.3 s of the field
    tail-out run on csp-f3.  The same samples go to the QP in C and Python, the same end on the
    fallback input (measured none), and the commands agree within 1e-6 of the 4 MN m limit, 4 N m
    (measured 3.4e-8 N m with condensed: rounding)."""
    spec = f"nmpc-drive+ekf:qp_solver={qp},qp_corrections=0,{RATE_BOUND_SETTINGS}"
    meta = export_controller(f3_model, spec, tmp_path, scenario="tail-out", conditions="field")
    assert meta["nmpc"]["qp_solver_c"] == qp
    c_src = (tmp_path / "nmpc_drive_ekf.c").read_text()
    assert "#define HAS_QP_ 1" in c_src and f"#define HAS_CQP_ {int(qp == 'condensed')}" in c_src
    doc = check_export(tmp_path, f3_model, scenario="tail-out", seed=0, conditions="field", duration=0.3,
                       rounding_floor=False, tuned_timing=False, timing_passes=1)
    cc = doc["c_counters"]
    assert doc["reference_design"].endswith("as named")
    assert doc["status"] in ("ok", "solver_fallback")
    assert cc["fallbacks"] == doc["python_fallbacks"]
    assert cc["qp_solves"] >= 10  # forced: the generated QP solver really ran
    _paths_agree_but_marginal_samples(doc)
    assert doc["max_abs_diff_u"] <= 1e-6 * doc["torque_limit_Nm"]


@needs_cc
def test_nmpc_export_of_an_hpipm_design_checks_the_fast_path_alone(f3_model, tmp_path):
    """A design with HPIPM behind the fast path (a library, not generated): the C has no QP solver
    there, so the check's reference is the Python design with ``qp_solver=none`` and the design as
    named runs beside it; over the first 0.3 s of the field tail-out run on csp-f3 the C equals
    the reference within 1e-6 of the 4 MN m limit and the named design's difference is reported.
    No active-set corrections and :data:`RATE_BOUND_TUNING`, which force the path without a QP solver: every sample whose guessed
    active set fails its KKT check gets the fallback input (the shifted plan, or the LQR law) in C
    and in the reference, the same samples, and goes to HPIPM in the named design."""
    spec = f"nmpc-drive+ekf:qp_solver=hpipm,qp_corrections=0,{RATE_BOUND_SETTINGS}"
    meta = export_controller(f3_model, spec, tmp_path, scenario="tail-out", conditions="field")
    assert meta["nmpc"]["qp_solver_c"] == "none" and meta["nmpc"]["qp_solver_python"] == "hpipm"
    assert "#define HAS_QP_ 0" in (tmp_path / "nmpc_drive_ekf.c").read_text()
    doc = check_export(tmp_path, f3_model, scenario="tail-out", seed=0, conditions="field", duration=0.3,
                       rounding_floor=False, tuned_timing=False, timing_passes=1)
    assert "qp_solver=none" in doc["reference_design"] and "hpipm" in doc["named_design"]
    assert doc["max_abs_diff_u"] <= 1e-6 * doc["torque_limit_Nm"]
    cc = doc["c_counters"]
    # forced: the fast path fails, and each such sample is a fallback (no QP solver behind it)
    assert cc["fallbacks"] == doc["python_fallbacks"] >= cc["qp_solves"] >= 10
    assert doc["c_qp_fast_path_fraction"] == doc["python_qp_fast_path_fraction"]
    assert doc["named_design_qp_solves"] >= 10  # the named design's HPIPM ran where its fast path failed


def test_no_qp_solver_needs_the_fast_path():
    from vibctl.controllers.nmpc.rti import RTISolver
    from vibctl.plant.params import ParameterError

    with pytest.raises(ParameterError, match="needs fast_path=True"):
        RTISolver(None, "none", fast_path=False)  # refused before the transcription is read


def test_nmpc_export_refuses_state_feedback_under_field(capsys, tmp_path):
    rc = main(["export", "--preset", "csp-f3", "--controller", "nmpc-drive", "--conditions", "field",
               "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "use nmpc-drive+ekf" in err, err




@needs_cc
def test_nmpc_export_with_sensor_fault_matches_python(f3_model, tmp_path):
    """``nmpc-drive+ekf`` (field) with a 1000 rad/s speed spike at 4.5 s on the tail-out clock: the C
    estimator gates the reading as the Python one does, and the NMPC commands stay within the 4 N m
    target of the Python design's over the first second of the run.  The reference is the design as
    named: the interior point behind the fast path in Python as in the C, so a sample whose fast path
    fails (in one of them, or both: rounding decides a marginal KKT check) gets the QP's solution on
    both sides, and the same samples end on the fallback input."""
    export_controller(f3_model, "nmpc-drive+ekf", tmp_path, scenario="tail-out", conditions="field")
    c = load(tmp_path)
    ctrl, est = make_controller("nmpc-drive+ekf")
    pair = ShadowPair(c, ctrl, est)
    r = simulate(f3_model, get_scenario("tail-out"), pair, conditions="field", seed=3, duration=1.0,
                 faults=("spike:F3.omega_M@4.5=1000",))
    assert r.status in ("ok", "solver_fallback")
    assert c.counters()["rejected"] == est.stats()["rejected_measurements"] >= 1
    assert c.counters()["fallbacks"] == ctrl.stats()["fallbacks"]
    assert np.max(pair.diff) <= 1e-6 * 4e6


def test_a_twin_that_falls_back_elsewhere_is_no_rounding_floor():
    """The NMPC check's floor run (the design evaluated by CasADi's virtual machine) is a floor of rounding
    only where it made the same discrete decisions as the reference on every sample: a fallback one side
    and not the other puts a whole step of the plan between them (7.4e5 N m on csp-f2-f4's saturated
    field plant with the earlier tuning), and twice that would pass any C.  Equal totals on other samples
    are a split too."""
    from vibctl.export.check import DISCRETE_DECISIONS, decisions, decisions_split

    assert DISCRETE_DECISIONS[:2] == ("fallbacks", "failures")
    assert decisions({"fallbacks": 2, "failures": 2, "saturated_samples": 9})[:2] == (2, 2)
    assert sum(decisions({"saturated_samples": 9, "integrals_held": 3})) == 0  # counts of no decision
    ref = [(0, 0), (1, 1), (1, 1), (1, 1)]
    assert decisions_split(ref, ref).size == 0
    assert decisions_split(ref, [(0, 0), (0, 0), (0, 0), (1, 1)]).tolist() == [1, 3]  # the same total
    assert decisions_split(ref, [(0, 0), (1, 1), (2, 2), (2, 2)]).tolist() == [2]


@needs_cc
@pytest.mark.parametrize("spec", ["lqr-drive+ekf", "lqr-drive+ekf:bite.source=hmd,bite.speed=measured"])
def test_field_bite_feedforward_export_matches_python(mill_model, tmp_path, spec):
    """``lqr-drive+ekf`` (``bite.on`` by default) exported for field conditions on csp-f2-f4 ``bite``:
    the C tracks the head from F3's load-cell detection, predicts F4's bite and adds the same
    pre-load and brake pulse on F4's torque trim as the Python feedforward, on the same sample (a
    pulse one sample early or late would differ by its amplitude, MN m).  Also tracked from F3's hot-metal detector on F3's
    motor-speed reading (the C's other branches: the estimated bite taken as it is, the reading's
    delay)."""
    meta = export_controller(mill_model, spec, tmp_path, scenario="bite", conditions="field")
    assert meta["bite"]["stands"] == ["F4"]
    amp = meta["bite"]["amp_Nm"][0]
    c = load(tmp_path)
    ctrl, est = make_controller(spec)
    pair = ShadowPair(c, ctrl, est)
    sc = get_scenario("bite")
    t_bite = min(e.t for e in sc.events if e.kind == "bite")
    r = simulate(mill_model, sc, pair, conditions="field", seed=0, duration=t_bite - sc.t_start + 0.03)  # the pulse ends 15 ms after the bite
    assert r.status == "ok"
    assert ctrl.predictions["F4"]["fired"]
    i = mill_model.input_names.index("F4.torque_trim")
    u = np.array(pair.u_py)[:, i]
    # the pulse is in the command: +amp then -amp on top of the design's own trim (far below amp)
    assert u.max() - u.min() >= 1.5 * amp
    # the C within 1e-6 of the torque limit of the Python command on every sample, pulse included
    assert np.max(pair.diff) <= 1e-6 * min(s.T_M_max for s in mill_model.mill.stands)


@needs_cc
@pytest.mark.slow
def test_nmpc_bite_feedforward_export_matches_python(mill_model, tmp_path):
    """``nmpc-drive+ekf:bite.on=1`` on csp-f2-f4 ``bite`` (field, seed 0): the C's pulse on F4 is the
    Python's (a pulse missing or a sample off would differ by its 2.62 MN m), the same samples fall back,
    and the commands agree within the design's own rounding floor.

    Measured: the C within 1.4e-6 N m of the Python design up to 1.646 s (the new configuration's
    terminal weight from 1.645 s); from 1.649 s F3's torque trim rides its -1 MN m bound and whether the
    fast path's guess holds that bound on a sample is decided by rounding: 2.40e5 N m at 1.653 s, the C
    on the bound with the design evaluated by CasADi's virtual machine (``rounding_floor_Nm`` the same
    2.40e5 N m), the compiled design off it.  The Python design against itself with F2's speed reading
    scaled by 1 + 1e-12 moves 3.0e5 N m (1.657 s)."""
    meta = export_controller(mill_model, "nmpc-drive+ekf:bite.on=1", tmp_path, scenario="bite", conditions="field")
    assert meta["bite"]["stands"] == ["F4"]
    doc = check_export(tmp_path, mill_model, scenario="bite", seed=0, conditions="field", tuned_timing=False,
                       timing_passes=1)
    assert doc["within_tolerance"] and doc["decisions_differ_samples"] == 0
    assert doc["rounding_floor_measured"]  # the bound is the floor's, measured on this run
    assert doc["c_counters"]["fallbacks"] == doc["python_fallbacks"]
    # a quarter of the pulse (6.5e5 N m): above twice the floors measured (2.40e5 virtual machine, 3.0e5
    # a 1e-12 perturbation of one reading), below the 2.62e6 N m of a pulse missing or a sample off
    assert doc["max_abs_diff_u"] < 0.25 * meta["bite"]["amp_Nm"][0]


def test_export_without_a_waiting_stand_has_no_bite_code(mill_model, field_lqr_drive_export):
    # tail-out: every stand loaded, no head to wait for: the C as without the feedforward
    out, meta = field_lqr_drive_export
    assert meta["bite"] is None
    assert "head_event" not in (out / "lqr_drive_ekf.h").read_text()
