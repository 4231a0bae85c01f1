"""Inputs at the edges of what vibctl supports: refused in one line, or marked in the results.

Objects of the wrong kind for ``simulate``, sample times beyond an estimator's range in the
linear analyses, analysis windows too short for a long sample time, a plant whose fastest mode
the integrator cannot follow, a damaged library in the cache and Ctrl-C while functions compile.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from cli_errors import cli_error, command_error
from vibctl.cli import main
from vibctl.plant.params import ParameterError


ROOT = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------------------------
# simulate() given a name or a number where an object belongs
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("estimator", ["ekf", 5, object()])
def test_estimator_that_is_not_an_estimator_is_named(f3_model, estimator):
    from vibctl.loop.scenarios import get_scenario
    from vibctl.loop.simulate import simulate
    from vibctl.registry import make_controller

    c, _ = make_controller("lqr-drive+ekf")
    with pytest.raises(TypeError, match=r"^estimator must be None or an object with the Estimator interface of "
                                        r"vibctl\.loop\.contracts .*make_controller\('lqr-drive\+ekf'\)"):
        simulate(f3_model, get_scenario("impact"), c, estimator=estimator, duration=0.05)


@pytest.mark.parametrize("controller", ["lqr-drive", 3.0, None])
def test_controller_that_is_not_a_controller_is_named(f3_model, controller):
    from vibctl.loop.scenarios import get_scenario
    from vibctl.loop.simulate import simulate
    from vibctl.registry import make_controller

    _, est = make_controller("lqr-drive+ekf")
    with pytest.raises(TypeError, match=r"^controller must be a controller object .*make_controller"):
        simulate(f3_model, get_scenario("impact"), controller, estimator=est, duration=0.05)


# ----------------------------------------------------------------------------------------------
# the EKF's sample-time limit in the linear analyses, as in a run
# ----------------------------------------------------------------------------------------------

EKF_LIMIT = r"the EKF of a +ekf controller supports dt in [1e-4, 0.005] s; got dt=0.008 s"


@pytest.mark.parametrize("conditions", ["ideal", "field"])
def test_linearize_refuses_an_ekf_design_beyond_its_dt(capsys, conditions):
    err = cli_error(capsys, "linearize", "--preset", "csp-f2-f4", "--controller", "lqr-drive+ekf", "--dt", "0.008",
                     "--conditions", conditions, "--json")
    assert EKF_LIMIT in err
    assert capsys.readouterr().out == ""


def test_linearize_ekf_dt_through_the_command():
    err = command_error("linearize", "--preset", "csp-f3", "--controller", "lqr-drive+ekf", "--dt", "0.008")
    assert EKF_LIMIT in err


def test_linear_analyses_refuse_an_ekf_design_beyond_its_dt(f3_model):
    from vibctl.analysis.closed_loop import closed_loop, linearize_document, torsional_damping
    from vibctl.testing import assert_damping

    for call in (lambda: linearize_document(f3_model, "steady", "lqr-drive+ekf:q=0.5", 0.008),
                 lambda: closed_loop(f3_model, "lqr-combined+ekf", dt=0.008),
                 lambda: torsional_damping(f3_model, "lqr-drive+ekf", dt=0.008, conditions="field"),
                 lambda: assert_damping("csp-f3", "lqr-drive+ekf", 0.1, dt=0.008)):
        with pytest.raises(ParameterError) as e:
            call()
        assert EKF_LIMIT in str(e.value)


def test_the_ekf_dt_limit_is_the_runs(f3_model):
    from vibctl.loop.scenarios import get_scenario
    from vibctl.loop.simulate import simulate
    from vibctl.registry import make_controller

    c, est = make_controller("lqr-drive+ekf")
    with pytest.raises(ParameterError) as e:
        simulate(f3_model, get_scenario("impact"), c, estimator=est, dt=0.008, duration=0.3)
    assert EKF_LIMIT in str(e.value)


def test_linearize_of_an_ekf_design_at_its_longest_dt_still_runs(f3_model):
    from vibctl.analysis.closed_loop import linearize_document

    doc = linearize_document(f3_model, "steady", "lqr-drive+ekf", 0.005)
    assert any(m.get("torsional") for m in doc["modes"])


# ----------------------------------------------------------------------------------------------
# analysis windows too short for the sample time
# ----------------------------------------------------------------------------------------------

def test_short_windows_are_absent_with_their_reason(f3_model):
    from vibctl.analysis.metrics import ShortWindowWarning, compute_metrics
    from vibctl.loop.scenarios import get_scenario
    from vibctl.loop.simulate import simulate
    from vibctl.registry import make_controller

    r = simulate(f3_model, get_scenario("impact"), make_controller("pi")[0], dt=0.05)
    with pytest.warns(ShortWindowWarning, match=r"windows before, after absent .* dt=0.05 s"):
        m = compute_metrics(r)
    assert m["status"] == "ok"
    for w in ("before", "after"):
        assert set(m["windows"][w]) == {"absent"}
        assert "6 samples at dt=0.05 s" in m["windows"][w]["absent"] and "need 16" in m["windows"][w]["absent"]
    assert m["windows"]["all"]["F3"]["shaft_torque_osc_rms_Nm"] > 0


@pytest.mark.parametrize("controller", ["pi", "none"])
def test_short_windows_on_the_command_line(capsys, tmp_path, controller):
    import json

    rc = main(["simulate", "--preset", "csp-f3", "--scenario", "impact", "--controller", controller, "--dt", "0.05",
               "--no-plots", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 0, err
    assert len(err) == 1 and err[0].startswith("vibctl: warning: scenario impact: windows before, after absent"), err
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert "absent" in m["windows"]["before"] and "absent" in m["windows"]["after"]


def test_short_windows_through_the_command(tmp_path):
    r = subprocess.run([sys.executable, "-m", "vibctl", "compare", "--preset", "csp-f3", "--scenario", "impact",
                        "--controllers", "none,pi", "--dt", "0.05", "--quiet", "--out", str(tmp_path / "c")],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    err = r.stderr.strip().splitlines()
    assert r.returncode == 0, r.stderr
    assert len(err) == 1 and "windows before, after absent" in err[0] and "Traceback" not in r.stderr, err
    assert (tmp_path / "c" / "report.html").is_file()


def test_a_normal_dt_keeps_its_windows(capsys, tmp_path):
    import json

    rc = main(["simulate", "--preset", "csp-f3", "--scenario", "impact", "--controller", "pi", "--dt", "0.01",
               "--no-plots", "--out", str(tmp_path / "o")])
    assert rc == 0 and "warning" not in capsys.readouterr().err
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert "shaft_torque_osc_rms_Nm" in m["windows"]["after"]["F3"]


# ----------------------------------------------------------------------------------------------
# a plant mode too fast for the RK4 substep
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("conditions", ["ideal", "field"])  # compiled blocks, and the sample loop
def test_a_mode_beyond_the_rk4_step_is_refused_with_the_n_sub_needed(conditions):
    from vibctl.loop.scenarios import get_scenario
    from vibctl.loop.simulate import simulate
    from vibctl.plant.model import build_model
    from vibctl.plant.presets import load_preset
    from vibctl.registry import make_controller

    m = build_model(load_preset("csp-f3", {"F3.J_M": 0.1}))
    with pytest.raises(ParameterError) as e:
        simulate(m, get_scenario("impact"), make_controller("pi")[0], duration=0.3, conditions=conditions)
    msg = str(e.value)
    assert "beyond the RK4 step: dt=0.001 s / n_sub=4" in msg and "needs n_sub >= 79 at dt=0.001 s" in msg, msg
    assert "1/s" in msg and "\n" not in msg


def test_the_n_sub_named_resolves_the_mode():
    from vibctl.loop.scenarios import get_scenario
    from vibctl.loop.simulate import simulate
    from vibctl.plant.model import build_model
    from vibctl.plant.presets import load_preset
    from vibctl.registry import make_controller

    m = build_model(load_preset("csp-f3", {"F3.J_M": 0.1}))
    r = simulate(m, get_scenario("impact"), make_controller("pi")[0], duration=0.1, n_sub=79)
    assert r.status != "non_finite_state"


def test_a_tiny_motor_inertia_on_the_command_line(capsys, tmp_path):
    err = cli_error(capsys, "simulate", "--preset", "csp-f3", "--scenario", "impact", "--set", "F3.J_M=0.001",
                     "--no-plots", "--out", tmp_path / "o")
    assert "beyond the RK4 step: dt=0.001 s / n_sub=4" in err
    assert "no dt in [0.0001, 0.05] s with n_sub <= 100 resolves it" in err and "check the plant's parameters" in err
    assert not (tmp_path / "o" / "metrics.json").exists()


def test_a_tiny_motor_inertia_through_the_command(tmp_path):
    err = command_error("simulate", "--preset", "csp-f3", "--scenario", "impact", "--set", "F3.J_M=0.1",
                         "--dt", "0.0001", "--no-plots", "--out", tmp_path / "o")
    assert "dt=0.0001 s / n_sub=4" in err and "needs n_sub >= 8 at dt=0.0001 s" in err
    assert not (tmp_path / "o" / "metrics.json").exists()


# ----------------------------------------------------------------------------------------------
# a damaged export library in the cache
# ----------------------------------------------------------------------------------------------

def test_a_truncated_export_library_is_rebuilt(f3_model, tmp_path, monkeypatch):
    from vibctl.export import export_controller
    from vibctl.export.runtime import build_library, load
    from vibctl.native.build import verified

    monkeypatch.setenv("VIBCTL_CACHE", str(tmp_path / "cache"))  # a library this process never loaded
    export_controller(f3_model, "lqr-drive", tmp_path / "x", scenario="impact")
    lib = build_library(tmp_path / "x")
    size = lib.stat().st_size
    assert verified(lib)
    with open(lib, "r+b") as fh:
        fh.truncate(size // 3)
    assert not verified(lib)
    assert build_library(tmp_path / "x") == lib and lib.stat().st_size == size and verified(lib)
    obj = next((tmp_path / "cache").glob("export_*.o"))
    obj.write_bytes(obj.read_bytes()[:100])  # a damaged object too: rebuilt before it is linked
    lib.unlink()
    assert verified(build_library(tmp_path / "x")) and verified(obj)
    assert load(tmp_path / "x").state_bytes > 0


def test_export_check_after_the_cached_library_was_truncated(tmp_path):
    import json
    import os

    env = {**os.environ, "VIBCTL_CACHE": str(tmp_path / "cache")}
    argv = [sys.executable, "-m", "vibctl", "export", "--preset", "csp-f3", "--controller", "lqr-drive",
            "--scenario", "impact", "--check", "--out", str(tmp_path / "x")]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=300, cwd=ROOT, env=env)
    assert r.returncode == 0, r.stderr
    check = tmp_path / "x" / "check.json"
    first = check.stat().st_mtime_ns
    (lib,) = (tmp_path / "cache").glob("export_*.so")
    with open(lib, "r+b") as fh:
        fh.truncate(4096)  # loaded as it is, the library's code pages lie beyond its end: SIGBUS
    r = subprocess.run(argv, capture_output=True, text=True, timeout=300, cwd=ROOT, env=env)
    assert r.returncode == 0 and "Traceback" not in r.stderr, (r.returncode, r.stderr)
    assert check.stat().st_mtime_ns > first and json.loads(check.read_text())["within_tolerance"]
    assert lib.stat().st_size > 4096


# ----------------------------------------------------------------------------------------------
# Ctrl-C that CasADi (or a caller catching Exception) swallows or converts
# ----------------------------------------------------------------------------------------------

def _sigint_now():
    import os
    import signal

    os.kill(os.getpid(), signal.SIGINT)


class _InterruptedOnce:
    """A controller that, at its fifth sample, gets a Ctrl-C and handles it the way CasADi code may:
    converted into another error (``convert``) or swallowed."""

    def __init__(self, inner, convert):
        self.inner, self.convert, self.k = inner, convert, 0
        self.name, self.speed_loop = inner.name, inner.speed_loop
        self.measurement_only = getattr(inner, "measurement_only", False)

    def reset(self, ctx):
        self.inner.reset(ctx)

    def __call__(self, obs):
        self.k += 1
        if self.k == 5:
            try:
                _sigint_now()
            except KeyboardInterrupt:
                if self.convert is not None:
                    raise self.convert("KeyboardInterrupt") from None
        return self.inner(obs)


@pytest.mark.parametrize("convert", [None, RuntimeError, SystemError])
def test_a_swallowed_interrupt_in_the_sample_loop_ends_the_run(capsys, tmp_path, monkeypatch, convert):
    import vibctl.cli as cli
    from vibctl.registry import make_controller

    def make(spec):
        c, e = make_controller(spec)
        return _InterruptedOnce(c, convert), e

    monkeypatch.setattr(cli, "make_controller", make)
    rc = main(["simulate", "--preset", "csp-f3", "--scenario", "impact", "--controller", "lqr-drive",
               "--duration", "0.3", "--no-plots", "--out", str(tmp_path / "o"), "--record", str(tmp_path / "r.csv")])
    err = capsys.readouterr().err.strip()
    assert rc == 130 and err == "vibctl: interrupted", err
    assert not (tmp_path / "o").exists() and not (tmp_path / "r.csv").exists()


@pytest.mark.parametrize("convert", [None, SystemError])
def test_a_swallowed_interrupt_before_the_files_are_written(capsys, tmp_path, monkeypatch, convert):
    import vibctl.analysis.metrics as metrics

    real = metrics.compute_metrics

    def compute(result):
        try:
            _sigint_now()
        except KeyboardInterrupt:
            if convert is not None:
                raise convert("<built-in function ...> returned a result with an exception set") from None
        return real(result)

    monkeypatch.setattr(metrics, "compute_metrics", compute)
    rc = main(["simulate", "--preset", "csp-f3", "--scenario", "impact", "--duration", "0.3", "--no-plots",
               "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 130 and err == "vibctl: interrupted", err
    assert not (tmp_path / "o").exists()


def test_the_handler_is_put_back_after_the_command(tmp_path):
    import signal

    before = signal.getsignal(signal.SIGINT)
    assert main(["controllers"]) == 0
    assert signal.getsignal(signal.SIGINT) is before


@pytest.mark.parametrize("delay", [0.05, 0.2, 0.5, 1.0])  # 0.05 s: while the command line still loads
def test_ctrl_c_while_functions_compile(tmp_path, delay):
    import os
    import signal
    import time

    env = {**os.environ, "VIBCTL_CACHE": str(tmp_path / "cache")}  # fresh: the run starts by compiling
    out = tmp_path / "run"
    # the delay counts from the interpreter being up (a line on stderr, then `python -m vibctl`'s own
    # start): a Ctrl-C inside Python's start-up (its site module) is the interpreter's to report, not
    # vibctl's, and on a loaded machine 0.05 s from the process's start can land there
    start = ("import runpy, sys; sys.stderr.write('up\\n'); sys.stderr.flush(); "
             "sys.argv[0] = 'vibctl'; runpy.run_module('vibctl', run_name='__main__', alter_sys=True)")
    p = subprocess.Popen([sys.executable, "-c", start, "simulate", "--preset", "csp-f2-f4", "--scenario",
                          "tail-out", "--controller", "lqr-drive+ekf", "--conditions", "field", "--no-plots",
                          "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                         env=env, start_new_session=True)
    try:
        assert p.stderr.readline() == "up\n"
        time.sleep(delay)
        os.killpg(p.pid, signal.SIGINT)  # as a terminal's Ctrl-C: to the compilers too
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    # 130 from vibctl's own handler; on a loaded machine the signal can also reach the interpreter after the
    # command has said so (-SIGINT): either way the run ended as interrupted, without a traceback or results
    assert p.returncode in (130, -signal.SIGINT), err
    assert err.strip().splitlines()[-1:] == ["vibctl: interrupted"] and "Traceback" not in err, err
    assert not out.exists() or not any(f.name in ("metrics.json", "timeseries.csv") for f in out.rglob("*"))


def test_a_reader_that_left_gets_no_error_line():
    # `vibctl controllers | true`: the pipe's reader is gone before the first line is written; the command
    # ends as one ended by SIGPIPE (141), with nothing on stderr (it was "vibctl: error: Broken pipe")
    r, w = os.pipe()
    os.close(r)  # the reader left before the command writes
    try:
        p = subprocess.run([sys.executable, "-m", "vibctl", "controllers"], stdout=w, stderr=subprocess.PIPE,
                           text=True, timeout=120, cwd=ROOT)
    finally:
        os.close(w)
    assert p.returncode == 141 and p.stderr == "", (p.returncode, p.stderr)
