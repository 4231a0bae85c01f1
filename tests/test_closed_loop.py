"""Regression pins on closed-loop results through the public names (registry, metrics, CLI JSON).

These are the numbers a user of `vibctl compare` / `vibctl linearize` sees; the design
modules have their own, finer tests.
"""
import json

import pytest

from vibctl.cli import main
from vibctl.controllers.lqr import LQRDrive, TrueDisturbance
from vibctl.analysis.metrics import compute_metrics
from vibctl.registry import LQR_EKF_OPTIONS, make_controller
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate


@pytest.fixture(scope="module")
def tail_out(mill_model):
    runs = {}
    for name in ("pi", "lqr-drive", "lqr-drive+ekf"):
        ctrl, est = make_controller(name)
        runs[name] = compute_metrics(simulate(mill_model, get_scenario("tail-out"), ctrl, estimator=est, seed=7))
    # lqr-drive+ekf's state-feedback counterpart: the same law and feedforward, fed the true state
    # and the true load-torque disturbance instead of the EKF's estimates
    sf_ff = TrueDisturbance(LQRDrive(input_filter_hz=LQR_EKF_OPTIONS["input_filter_hz"]))
    runs["lqr-drive+true-d"] = compute_metrics(simulate(mill_model, get_scenario("tail-out"), sf_ff, seed=7))
    return runs


def _osc(m, stand="F3", window="after"):
    return m["windows"][window][stand]["shaft_torque_osc_rms_Nm"]


def test_tail_out_drive_damping_and_output_feedback(tail_out):
    pi, sf, of = (tail_out[n] for n in ("pi", "lqr-drive", "lqr-drive+ekf"))
    assert all(m["status"] == "ok" for m in tail_out.values())
    # docs/targets.md: damping alone <= 35 % of PI (measured 20.3 %); with the load-torque estimate fed
    # forward <= 20 % (measured 6.4 %)
    assert _osc(sf) <= 0.35 * _osc(pi)
    assert _osc(of) <= 0.20 * _osc(pi)
    # output feedback keeps >= 80 % of the reduction of the same design on the true state and the
    # true disturbance (measured 93 %)
    sf_ff = tail_out["lqr-drive+true-d"]
    assert (_osc(pi) - _osc(of)) >= 0.8 * (_osc(pi) - _osc(sf_ff))
    # the EKF's shaft-torque estimate: RMS error <= 2 % of the mean shaft torque (measured 0.25 %)
    for w in ("before", "after"):
        f3 = of["windows"][w]["F3"]
        assert f3["shaft_torque_est_rms_err_Nm"] <= 0.02 * f3["shaft_torque_mean_Nm"]
    # within the actuator limit (4 MN m on F3)
    assert of["windows"]["all"]["F3"]["motor_torque_peak_Nm"] <= 4.0e6


def test_cli_closed_loop_modes_pin_the_damping(capsys):
    assert main(["linearize", "--preset", "csp-f2-f4", "--controller", "lqr-drive", "--json"]) == 0
    modes = json.loads(capsys.readouterr().out)["modes"]
    f3 = [m for m in modes if m["stand"] == "F3" and 5.0 <= m["freq_hz"] <= 60.0]
    # docs/targets.md: drive-side LQR closed-loop torsional damping >= 0.5 at nominal (measured 0.591, its 21.9 Hz mode)
    assert f3 and min(m["zeta"] for m in f3) >= 0.5
    assert main(["linearize", "--preset", "csp-f2-f4", "--controller", "pi", "--json"]) == 0
    modes_pi = json.loads(capsys.readouterr().out)["modes"]
    f3_pi = [m for m in modes_pi if m["stand"] == "F3" and 5.0 <= m["freq_hz"] <= 60.0]
    assert min(m["zeta"] for m in f3_pi) < 0.1  # the lightly damped baseline it improves on


def test_run_holds_blas_to_one_thread(f3_model):
    """During a run numpy's and scipy's BLAS run on one thread (worker threads left busy-waiting
    by a multi-threaded call in the set-up took the core from the timed loop's first ~100 samples
    under load); the caller's thread counts are back afterwards."""
    threadpoolctl = pytest.importorskip("threadpoolctl")
    import scipy.linalg  # noqa: F401  (its BLAS loaded, so that it is in the picture)

    def counts():
        return [i["num_threads"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"]

    before = counts()
    ctrl, _ = make_controller("lqr-drive")
    seen = []

    class Probe:
        name, speed_loop = ctrl.name, ctrl.speed_loop

        def reset(self, ctx):
            ctrl.reset(ctx)

        def __call__(self, obs):
            seen.append(counts())
            return ctrl(obs)

    simulate(f3_model, get_scenario("impact"), Probe(), duration=0.01)
    assert seen and all(n == 1 for s in seen for n in s), seen
    assert counts() == before
