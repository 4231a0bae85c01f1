"""The compiled closed loop (vibctl.loop.compiled) computes what the per-sample loop computes.

Each path is forced by ``simulate(..., loop=...)``; the runs use the same seed.  The tolerance:
both loops run the same plant step (the same native library), the same filter sample (the
per-sample path's one-call library) and the same controller sample (the LQR's per-sample call
evaluates the CasADi function the chunk runs), so what is left is rounding that differs between
the two, 1e-16 relative per sample, which a stable loop keeps far below 1e-9 of each signal's range.
The encoders' count quantization in an estimator's feedback turns a rounding difference into a
whole count once an angle lies at a count's edge (the records then part by percent of a range, two
realizations of the same noise): the runs with the default, quantized encoders show that no such
difference is left, on the 1e-9 bound.
"""
import numpy as np
import pytest

pytestmark = pytest.mark.filterwarnings("ignore::vibctl.loop.scenarios.RunSpanWarning")  # short runs

from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate
from vibctl.native.build import have_compiler
from vibctl.plant.params import ParameterError
from vibctl.controllers.lqr import LQRDrive
from vibctl.registry import make_controller

RTOL = 1e-9  # relative to each signal's range (see the module docstring)
needs_cc = pytest.mark.skipif(not have_compiler(), reason="no C compiler (gcc or $CC) on this machine")


def _run(model, scenario, name, loop, native=None, **kw):
    ctrl, est = make_controller(name)
    if est is not None and native is not None:
        est.native = native
    return simulate(model, get_scenario(scenario), ctrl, est, loop=loop, **kw)


def _worst(a, b) -> tuple[float, str]:
    assert a.t.size == b.t.size
    worst, name = 0.0, ""
    for k, v in a.signals.items():
        rng = float(np.ptp(v)) or 1.0
        d = float(np.max(np.abs(v - b.signals[k]))) / rng
        if not d <= worst:  # NaN counts as worst
            worst, name = d, k
    return worst, name


def _same_record(a, b):
    """Every signal within RTOL of its range, every reading as delivered (a dropout reads NaN on both)."""
    worst, sig = _worst(a, b)
    assert worst < RTOL, (sig, worst)
    for k, v in a.readings.items():
        np.testing.assert_allclose(b.readings[k], v, rtol=0, atol=RTOL * ((np.nanmax(v) - np.nanmin(v)) or 1))


def test_lqr_ideal_equals_per_sample_with_reschedule(mill_model):
    # tail-out: F2 empties, the gain scheduling switches the design twice (decided in Python)
    a = _run(mill_model, "tail-out", "lqr-drive", "per_sample", duration=1.2)
    b = _run(mill_model, "tail-out", "lqr-drive", "compiled", duration=1.2)
    assert a.solver["loop"] == "per_sample" and b.solver["loop"] == "compiled"
    assert b.solver["loop_python_samples"] >= 2  # the switch and its debounce ran in Python
    assert b.solver["redesigns"] == a.solver["redesigns"] >= 1
    _same_record(a, b)  # the readings: sensors, seeded noise, encoder counts as delivered
    assert a.status == b.status


@pytest.mark.parametrize("name", ["lqr-tension", "lqr-combined"])
def test_tension_channel_designs_equal_per_sample(mill_model, name):
    # looper torques and speed trims (their range follows the schedule), the held front-tension offset
    a = _run(mill_model, "tail-out", name, "per_sample", duration=1.0)
    b = _run(mill_model, "tail-out", name, "compiled", duration=1.0)
    assert b.solver["loop"] == "compiled"
    worst, sig = _worst(a, b)
    assert worst < RTOL, (sig, worst)


def test_strip_break_equals_per_sample(mill_model):
    # a break is the plant's schedule: every input held in the broken configuration (decided in Python)
    kw = dict(duration=0.8, faults=("break:F3-F4@4.0",))
    a = _run(mill_model, "tail-out", "lqr-drive", "per_sample", **kw)
    b = _run(mill_model, "tail-out", "lqr-drive", "compiled", **kw)
    assert b.solver["loop"] == "compiled" and b.solver["loop_python_samples"] >= 1
    assert a.status == b.status == "strip_break"
    worst, sig = _worst(a, b)
    assert worst < RTOL, (sig, worst)
    assert a.events == b.events


def test_lqr_ekf_ideal_equals_per_sample(mill_model):
    # the default sensors: the encoders' counts quantized in the filter's feedback
    kw = dict(duration=1.2)
    a = _run(mill_model, "tail-out", "lqr-drive+ekf", "per_sample", native=True, **kw)
    b = _run(mill_model, "tail-out", "lqr-drive+ekf", "compiled", native=True, **kw)
    assert b.solver["loop"] == "compiled"
    worst, name = _worst(a, b)
    assert worst < RTOL, (name, worst)
    assert b.solver["rejected_measurements"] == a.solver["rejected_measurements"]
    assert b.solver["estimator_restarts"] == 0


class _RoundsOtherwise(LQRDrive):
    """An LQR whose compiled program does not claim to be its Python sample bit for bit (``bitwise``)."""

    def __call__(self, obs):
        return super().__call__(obs)

    def compiled_sample(self, ctx, estimate=False):
        prog = super().compiled_sample(ctx, estimate)
        prog.bitwise = False
        return prog


def test_auto_falls_back_with_reason(mill_model):
    # field conditions with quantized encoders and a controller program not bitwise: the per-sample loop,
    # the reason named; loop="compiled" runs it compiled
    runs = {}
    for loop in ("auto", "compiled"):
        ctrl, est = make_controller("lqr-drive+ekf")
        ctrl.inner.__class__ = _RoundsOtherwise
        runs[loop] = simulate(mill_model, get_scenario("tail-out"), ctrl, est, conditions="field", duration=0.05,
                              loop=loop)
    assert runs["auto"].solver["loop"] == "per_sample" and "counts" in runs["auto"].solver["loop_reason"]
    assert runs["compiled"].solver["loop"] == "compiled"
    # the LQR's own program is bitwise: auto takes the compiled loop with the counts quantized
    r = _run(mill_model, "tail-out", "lqr-drive+ekf", "auto", conditions="field", duration=0.05)
    assert r.solver["loop"] == "compiled"
    # the filter's reference path (ideal default): known before any sample, the per-sample loop goes on
    r = _run(mill_model, "tail-out", "lqr-drive+ekf", "auto", duration=0.05)
    assert r.solver["loop"] == "per_sample" and "reference path" in r.solver["loop_reason"]
    with pytest.raises(ParameterError, match="reference path"):
        _run(mill_model, "tail-out", "lqr-drive+ekf", "compiled", duration=0.05)


def test_compiled_refused_where_not_supported(mill_model):
    with pytest.raises(ParameterError, match="loop='compiled'.*drive-train"):  # a plant with states of its own
        _run(mill_model, "tail-out", "lqr-drive+ekf", "compiled", conditions="field", duration=0.05,
             plant_overrides={"F3.torque_loop_hz": 200.0})
    with pytest.raises(ParameterError, match="loop="):
        _run(mill_model, "tail-out", "lqr-drive", "fast", duration=0.05)


def test_estimator_restart_falls_back(f3_model):
    # a speed spike the gate lets through after gate_reset samples would restart the filter only on a
    # bound breach; force a restart instead with an initial estimate far out of its bounds
    ctrl, est = make_controller("lqr-drive+ekf")
    est.native = True
    est.x0 = None
    est.d0 = np.full(len(f3_model.stands), 1e12)  # a disturbance estimate beyond its bound: restart at once
    r = simulate(f3_model, get_scenario("impact"), ctrl, est, loop="compiled", duration=0.05)
    assert r.solver["loop"] == "per_sample"
    assert "restart" in r.solver["loop_reason"] and "sample 0" in r.solver["loop_reason"]
    assert r.solver["estimator_restarts"] >= 1


def test_cli_loop_option(capsys, tmp_path):
    import json

    from cli_errors import cli_error
    from vibctl.cli import main

    out = tmp_path / "field"
    err = cli_error(capsys, "simulate", "--preset", "csp-f3", "--scenario", "impact", "--controller", "lqr-drive+ekf",
                    "--conditions", "field", "--loop", "compiled", "--duration", "0.05", "--plant-set",
                    "F3.torque_loop_hz=200", "--out", out)
    assert "loop='compiled'" in err and "drive-train" in err
    assert not out.exists()  # refused before anything was written
    err = cli_error(capsys, "simulate", "--preset", "csp-f3", "--scenario", "impact", "--controller", "lqr-drive",
                    "--loop", "fast", "--out", tmp_path / "bad")
    assert "--loop" in err
    rc = main(["simulate", "--preset", "csp-f3", "--scenario", "impact", "--controller", "lqr-drive", "--loop",
               "per_sample", "--duration", "0.05", "--no-plots", "--json", "--out", str(tmp_path / "ok")])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["solver"]["loop"] == "per_sample" and doc["solver"]["loop_reason"] == "loop=per_sample"


def test_compiled_loop_builds_no_native_code(mill_model, monkeypatch):
    # the VM chunk calls the per-sample loop's native code (the structure's plant step, the filter's
    # sample): a plant of the same structure with other numbers runs without building a library
    from vibctl.native.build import build_count

    monkeypatch.setenv("VIBCTL_CHUNK", "vm")

    # libraries in place for the structure of a changed plant: a number equal to another one of the plant
    # (the preset's F3.K) is one constant of the function, a drawn number its own, so the preset and a
    # changed plant are two structures (vibctl.native.lifting); the test draws two changed plants
    _run(mill_model, "tail-out", "lqr-drive+ekf", "per_sample", native=True, duration=0.05,
         plant_overrides={"F3.K": 9.4e6, "F3.J_L": 2.5e4})
    b0 = build_count()
    r = _run(mill_model, "tail-out", "lqr-drive+ekf", "compiled", native=True, duration=0.3,
             plant_overrides={"F3.K": 9.0e6, "F3.J_L": 2.6e4})
    assert r.solver["loop"] == "compiled" and r.solver["loop_chunk"] == "vm"
    assert build_count() == b0


@needs_cc
def test_c_chunk_compiles_once_for_two_plants(mill_model, monkeypatch):
    # the C chunk: the plant's numbers, the filter's design data and the controller's gains are inputs of
    # the one library, so a second drawn plant (its own trim, filter and LQR design) builds nothing; its
    # record is the per-sample loop's (both run the same plant step and filter libraries; the controller's
    # and the sensors' SX compiled without fused multiply-adds compute what CasADi's VM computes)
    from vibctl.native.build import build_count

    monkeypatch.delenv("VIBCTL_CHUNK", raising=False)
    monkeypatch.delenv("VIBCTL_NO_CODEGEN", raising=False)
    kw = dict(native=True, duration=0.3, sensors={"encoder_counts": 0})
    a = _run(mill_model, "steady", "lqr-drive+ekf", "compiled", plant_overrides={"F3.K": 9.4e6, "F3.J_L": 2.5e4}, **kw)
    assert a.solver["loop"] == "compiled" and a.solver["loop_chunk"] == "c", a.solver.get("loop_chunk_reason")
    b0 = build_count()  # the first plant: at most the chunk's library built (the cache may hold it)
    over = {"F3.K": 9.0e6, "F3.J_L": 2.6e4}
    b = _run(mill_model, "steady", "lqr-drive+ekf", "compiled", plant_overrides=over, **kw)
    assert b.solver["loop_chunk"] == "c" and build_count() == b0
    ref = _run(mill_model, "steady", "lqr-drive+ekf", "per_sample", plant_overrides=over, **kw)
    _same_record(ref, b)
    assert not np.array_equal(a.signals["F3.shaft_torque"], b.signals["F3.shaft_torque"])  # two plants indeed


def test_vm_chunk_setting(mill_model, monkeypatch):
    # VIBCTL_CHUNK=vm: the VM chunk, named; its record is the C chunk's (both within rounding of the
    # per-sample loop); a value out of range is one line naming the setting
    runs = {}
    for chunk in ("vm", "c"):
        monkeypatch.setenv("VIBCTL_CHUNK", chunk)
        runs[chunk] = _run(mill_model, "tail-out", "lqr-drive", "compiled", duration=0.4)
    assert runs["vm"].solver["loop_chunk"] == "vm" and "VIBCTL_CHUNK=vm" in runs["vm"].solver["loop_chunk_reason"]
    _same_record(runs["vm"], runs["c"])
    monkeypatch.setenv("VIBCTL_CHUNK", "gpu")
    with pytest.raises(ParameterError, match="VIBCTL_CHUNK='gpu'; valid: c, vm"):
        _run(mill_model, "tail-out", "lqr-drive", "compiled", duration=0.05)


def test_zero_trim_sample_equals_per_sample(mill_model):
    # pi computed per sample (not in the open-loop blocks): its sample has no state and no output of its own
    runs = {}
    for loop in ("per_sample", "compiled"):
        ctrl = make_controller("pi")[0]
        ctrl.zero_input = False
        runs[loop] = simulate(mill_model, get_scenario("steady"), ctrl, duration=0.3, seed=2, loop=loop)
    a, b = runs["per_sample"], runs["compiled"]
    assert b.solver["loop"] == "compiled"
    _same_record(a, b)


@pytest.mark.parametrize("name, sensors", [
    # the filter's queue through a delay inside the chunk also runs in every field pair below (one sample of
    # delay); ideal conditions with a delay build a filter of their own (~50 s): slow
    pytest.param("lqr-drive+ekf", {"encoder_counts": 0, "delay_steps": 1}, marks=pytest.mark.slow),
    ("pi", {"delay_steps": 2})])
def test_measurement_delay_equals_per_sample(mill_model, name, sensors):
    # the readings' delay line inside the chunk: the filter reads them one sample late (its queue), pi's
    # readings (counts quantized, noise seeded) are logged two samples late
    runs = {}
    for loop in ("per_sample", "compiled"):
        ctrl, est = make_controller(name)
        if est is not None:
            est.native = True
        if name == "pi":
            ctrl.zero_input = False  # computed per sample, not in the open-loop blocks
        runs[loop] = simulate(mill_model, get_scenario("tail-out"), ctrl, est, duration=0.6, sensors=sensors, loop=loop)
    a, b = runs["per_sample"], runs["compiled"]
    assert b.solver["loop"] == "compiled"
    _same_record(a, b)
    # the delay is in the record: the first readings repeat the first sample's
    y = a.readings[f"{mill_model.stands[0]}.motor_torque"]
    assert y[0] == y[sensors["delay_steps"]]


def _field_pair(model, name, **kw):
    """The same field run on both loops (``auto`` must take the compiled one)."""
    runs = {}
    for loop in ("per_sample", "auto"):
        ctrl, est = make_controller(name)
        runs[loop] = simulate(model, get_scenario("tail-out"), ctrl, est, conditions="field", loop=loop, seed=3, **kw)
    a, b = runs["per_sample"], runs["auto"]
    assert a.solver["loop"] == "per_sample" and b.solver["loop"] == "compiled", b.solver["loop_reason"]
    return a, b


def _same_field_record(a, b):
    _same_record(a, b)
    # the event detection ran on the same readings and load cells: the same events at the same samples
    assert a.detections == b.detections and len(a.detections) >= 2
    np.testing.assert_array_equal(b.p_detected, a.p_detected)
    assert a.status == b.status
    for k in ("automation_rejected", "rejected_measurements", "clipped_commands", "saturated_samples",
              "integrals_held", "redesigns"):
        assert b.solver.get(k) == a.solver.get(k), k


def test_field_pi_equals_per_sample(mill_model):
    # tail-out under field conditions: the detected schedule (load cells, hot-metal detectors, tension
    # load cells), the basic automation on the quantized, seeded, delayed readings, one sample of
    # computation delay; pi's sample is Python's bit for bit, so auto takes the compiled loop
    a, b = _field_pair(mill_model, "pi", duration=1.2)
    _same_field_record(a, b)
    from vibctl.loop.compiled import CHUNK

    assert b.solver["loop_chunks"] > -(-(b.t.size - 1) // CHUNK)  # the detection cut chunks where it saw the tail
    assert any(e["event"] == "tail_in" for e in a.detections)


@pytest.mark.parametrize("name", ["lqr-drive+ekf", "lqr-combined+ekf"])
def test_field_lqr_ekf_equals_per_sample(mill_model, name):
    # the filter reads the delayed readings (the encoders' counts quantized, the default sensors) and the
    # automation's torque, the LQR's drive-limit logic reads the motor torques, the gain scheduling
    # switches on the detected schedule (decided in Python).  Were the gain law summed otherwise on the
    # two loops, a count would cross differently within the run's first 0.5 s and part the records
    # (by 2e-2 of a range over the scenario)
    a, b = _field_pair(mill_model, name, duration=1.2)
    _same_field_record(a, b)
    assert b.solver["loop_python_samples"] >= 1 and b.solver["redesigns"] >= 1


def test_field_faults_equal_per_sample(mill_model):
    # sensor faults on the delivered readings (a speed spike the automation rejects, a tension dropout,
    # a torque reading's gain and bias, a stuck encoder) and an actuator fault (F3's torque limit halved for 0.3 s: the
    # plant changes between chunks); the filter, the drive-limit logic and the automation read them
    faults = ("spike:F3.omega_M@4.5=1000", "dropout:F2-F3.tension@4.6+0.05", "gain:F4.motor_torque@4.0+0.5=1.1",
              "bias:F3.motor_torque@4.3=2e4", "torque_limit:F3@4.3+0.3=0.5", "stuck:F2.omega_M@4.75+0.1")
    a, b = _field_pair(mill_model, "lqr-drive+ekf", duration=1.2, faults=faults)  # the counts quantized
    _same_field_record(a, b)
    assert a.solver["automation_rejected"] >= 1  # the spike reached the automation's plausibility check
    k = np.searchsorted(a.t, 4.6 - 1e-9)  # the first sample of the dropout
    assert np.isnan(b.readings["F2-F3.tension"][k]) and np.isnan(a.readings["F2-F3.tension"][k])
    k = np.searchsorted(a.t, 4.75 - 1e-9)  # the stuck encoder repeats its last reading for 0.1 s
    w = b.readings["F2.omega_M"][k - 1:k + 100]
    assert np.all(w == w[0]) and b.readings["F2.omega_M"][k + 100] != w[0]


def test_field_pi_lag_fault_equals_per_sample(mill_model):
    # the current loop's time constant doubled from 4.2 s to the end: the run's last chunks step the faulted
    # plant; counts quantized (pi's sample is Python's bit for bit)
    a, b = _field_pair(mill_model, "pi", duration=1.0, faults=("lag:F2@4.2=2", "gain:F3.motor_torque@4.0=0.9"))
    _same_field_record(a, b)


def test_field_detection_counts_equal_per_sample(mill_model):
    # a strip break in F3-F4: the detection counts the tension load cell's low samples (passed in bulk by
    # the compiled loop) until the break and, later, the tail's lost tension are detected
    a, b = _field_pair(mill_model, "pi", duration=1.2, faults=("break:F3-F4@4.3",))
    _same_field_record(a, b)
    sources = {(e["event"], e["source"]) for e in a.detections}
    assert {("strip_break", "tension_load_cell"), ("tail_out", "tension_load_cell")} <= sources
    assert a.status == "strip_break"


def test_ideal_faults_equal_per_sample(mill_model):
    # ideal conditions: an actuator fault (the plant changes between chunks) and a sensor fault (the
    # readings logged, the state fed back) on the default loop, which takes the compiled one
    faults = ("torque_limit:F3@4.3+0.3=0.5", "bias:F3.motor_torque@4.3=2e4")
    a = _run(mill_model, "tail-out", "lqr-drive", "per_sample", duration=1.2, faults=faults)
    b = _run(mill_model, "tail-out", "lqr-drive", "auto", duration=1.2, faults=faults)
    assert b.solver["loop"] == "compiled"
    _same_record(a, b)
    # the bias is in the readings: their mean offset over the fault's 0.9 s is 2e4 N m, within 3e3 (the
    # reading's noise, 1e4 N m white, averages to 1e4 / sqrt(900) ~ 330 N m; the gain error is 0)
    w = slice(int(np.searchsorted(a.t, 4.3 + 1e-9)), a.t.size - 1)
    assert abs(np.mean(b.readings["F3.motor_torque"][w] - b.signals["F3.motor_torque"][w]) - 2e4) < 3e3


@needs_cc
def test_field_drawn_plant_builds_no_chunk_function(mill_model, monkeypatch):
    # a study's drawn plant (same structure, other numbers; the design made on the nominal mill): the C
    # chunk's functions of the first plant are reused with the second plant's numbers written into their
    # input, so the second run spends no time building (compile_seconds is a sum of measured build times:
    # any function built adds > 0), and its record is still the per-sample loop's on that plant
    from vibctl.loop.compiled import compile_seconds

    monkeypatch.delenv("VIBCTL_CHUNK", raising=False)
    monkeypatch.delenv("VIBCTL_NO_CODEGEN", raising=False)
    monkeypatch.delenv("VIBCTL_PER_PLANT_CODE", raising=False)
    first = _field_pair(mill_model, "lqr-drive+ekf", duration=1.2, plant_overrides={"F3.K": 1.145e7, "F3.J_L": 855.0})[1]
    assert first.solver["loop_chunk"] == "c", first.solver.get("loop_chunk_reason")
    c0 = compile_seconds()
    over = {"F3.K": 1.024e7, "F3.J_L": 1094.0}  # two of a study's draws (x0.85..1.15)
    ctrl, est = make_controller("lqr-drive+ekf")
    b = simulate(mill_model, get_scenario("tail-out"), ctrl, est, conditions="field", loop="auto", seed=3,
                 duration=1.2, plant_overrides=over)
    assert b.solver["loop"] == "compiled" and b.solver["loop_chunk"] == "c"
    assert b.solver["redesigns"] >= 1  # the gain scheduling's other programs ran too, none built anew
    assert compile_seconds() == c0
    ctrl, est = make_controller("lqr-drive+ekf")
    a = simulate(mill_model, get_scenario("tail-out"), ctrl, est, conditions="field", loop="per_sample", seed=3,
                 duration=1.2, plant_overrides=over)
    _same_field_record(a, b)
    assert not np.array_equal(first.signals["F3.shaft_torque"], b.signals["F3.shaft_torque"])  # two plants indeed


@needs_cc
def test_field_drawn_load_cells_read_the_plant_of_the_run(mill_model, monkeypatch):
    # the chunk's sample computes the load cells' forces (the plant's outputs through the library the
    # per-sample detection calls); a second plant of the same structure reuses the first one's chunk
    # with its own numbers written in, those of the forces too: the forces the detection consumes,
    # sample by sample, are the per-sample loop's on each plant, bit for bit (the same library on the
    # same state and schedule), and the two plants' differ (the rolling forces 15 % apart)
    from vibctl.loop.compiled import compile_seconds
    from vibctl.loop.events import EventDetector

    monkeypatch.delenv("VIBCTL_CHUNK", raising=False)
    monkeypatch.delenv("VIBCTL_NO_CODEGEN", raising=False)
    monkeypatch.delenv("VIBCTL_PER_PLANT_CODE", raising=False)
    seen = []
    sense, quiet = EventDetector.sense, EventDetector.advance_quiet

    def sense_logged(self, force_true, p_true):
        seen.append(np.array(force_true, dtype=float).reshape(-1, 1))
        return sense(self, force_true, p_true)

    def quiet_logged(self, force_true, p_true, t, y):
        m = quiet(self, force_true, p_true, t, y)
        seen.append(np.array(force_true[:, :m], dtype=float))  # the samples passed
        return m

    monkeypatch.setattr(EventDetector, "sense", sense_logged)
    monkeypatch.setattr(EventDetector, "advance_quiet", quiet_logged)

    def forces(run):
        seen.clear()
        r = run()
        return r, np.concatenate(seen, axis=1)

    def field(loop, over):
        ctrl, est = make_controller("pi")
        return lambda: simulate(mill_model, get_scenario("tail-out"), ctrl, est, conditions="field", loop=loop,
                                seed=3, duration=1.2, plant_overrides=over)

    over1, over2 = {"F3.force_scale": 1.07}, {"F3.force_scale": 0.93}
    b1, F_b1 = forces(field("auto", over1))
    assert b1.solver["loop"] == "compiled" and b1.solver["loop_chunk"] == "c", b1.solver.get("loop_chunk_reason")
    c0 = compile_seconds()
    b2, F_b2 = forces(field("auto", over2))
    assert b2.solver["loop_chunk"] == "c" and compile_seconds() == c0  # the first plant's chunk reused
    a2, F_a2 = forces(field("per_sample", over2))
    # every sample sensed once on each loop (and the set-up's readings)
    assert F_a2.shape == F_b2.shape and F_a2.shape[1] >= b2.t.size - 2
    np.testing.assert_array_equal(F_b2, F_a2)
    assert np.min(np.abs(F_b1 - F_b2)[1]) > 0  # F3's forces: the two plants' differ at every sample
    _same_field_record(a2, b2)


@needs_cc
def test_a_chunk_kept_from_an_earlier_run_records_the_same_run(mill_model):
    # the C chunk's runners are kept per process and bound again by the next run: a run made after another
    # one (another seed: other readings and noise in the arrays the runner read) records what the same run
    # recorded before it, bit for bit (the same operations on the same numbers: nothing of the other run read)
    def run(seed):
        ctrl, est = make_controller("lqr-drive+ekf")
        return simulate(mill_model, get_scenario("tail-out"), ctrl, est, conditions="field", seed=seed)

    a = run(3)
    other = run(5)
    b = run(3)
    assert a.solver["loop_chunk"] == b.solver["loop_chunk"] == "c" and b.solver["loop_python_samples"] >= 2
    assert not np.array_equal(a["F3.shaft_torque"], other["F3.shaft_torque"])  # the other run differs
    for k, v in a.signals.items():
        assert np.array_equal(b.signals[k], v, equal_nan=True), k
    assert np.array_equal(a.p_detected, b.p_detected) and a.detections == b.detections
