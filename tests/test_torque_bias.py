"""The torque-reading bias states of the mill EKF (EKFTuning.torque_bias_rw > 0).

A gain error ``g`` of the torque-from-current model reads ``(1 + g) T_M``: an offset ``g T_M`` that a
filter without bias states takes for load torque.  With a bias state per motor-torque reading the
offset goes into the bias and the load-disturbance estimate stays near its value with an exact
reading.
"""
import numpy as np
import pytest

from vibctl.controllers import SpeedPI
from vibctl.estimation.ekf import EKFTuning, MillEKF, torque_bias_stands
from vibctl.loop.contracts import Context
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.sensors import measurement_names
from vibctl.loop.simulate import simulate
from vibctl.plant.model import build_model
from vibctl.plant.params import ParameterError
from vibctl.plant.presets import load_preset
from vibctl.plant.trim import trim

GAIN = 0.05  # +5 % reading gain error: the edge of the uncertainty box
TUNING = EKFTuning(torque_bias_rw=1e-4)


@pytest.fixture(scope="module")
def f3():
    return build_model(load_preset("csp-f3"))


def _run(model, tuning, gain, native=False):
    est = MillEKF(tuning=tuning, native=native)
    r = simulate(model, get_scenario("steady"), SpeedPI(), estimator=est, duration=3.0, seed=1,
                 sensors={"torque_gain_error": gain})
    return est, r


def test_off_by_default_keeps_the_state(f3):
    est = MillEKF()
    est.reset(Context(f3, trim(f3), 1e-3), measurement_names(f3))
    assert est.nb == 0 and est.nz == f3.nx + len(f3.stands)
    assert torque_bias_stands(f3, measurement_names(f3), EKFTuning()) == ()


def test_bias_state_takes_the_gain_error(f3):
    est, r = _run(f3, TUNING, GAIN)
    assert est.state_names[-1] == "F3.torque_bias"
    T_M = float(np.mean(r["F3.motor_torque"][-500:]))
    b_hat = float(est.x[-1, 0])
    # after 3 s (the bias random walk of 1e-4 T_nom per ms settles in well under 1 s at the torque
    # reading's noise): the bias holds the reading's offset g T_M within 5 % (measured 0.7 %; the
    # bias's own random walk against the 10 kN m reading noise leaves about 1 % rms)
    assert abs(b_hat - GAIN * T_M) < 0.05 * GAIN * T_M, (b_hat, GAIN * T_M)


def test_load_estimate_free_of_the_gain_error(f3):
    _, r0 = _run(f3, TUNING, 0.0)
    _, r1 = _run(f3, TUNING, GAIN)
    _, rn = _run(f3, EKFTuning(), GAIN)  # no bias state: the offset is read as load
    T_M = float(np.mean(r1["F3.motor_torque"][-500:]))
    # the mean shaft-torque estimate error over the last 0.5 s: a gain error moves it by less than a
    # tenth of what it moves it without bias states, which take g T_M as load (measured: 3 kN m
    # against 90 kN m)
    e = lambda r: float(np.mean(r["F3.shaft_torque_est"][-500:] - r["F3.shaft_torque"][-500:]))  # noqa: E731
    shift_bias, shift_none = abs(e(r1) - e(r0)), abs(e(rn) - e(r0))
    assert shift_none > 0.3 * GAIN * T_M  # the failure the bias state is for exists
    assert shift_bias < 0.1 * shift_none, (shift_bias, shift_none)


def test_bias_state_on_the_native_sample_agrees(f3):
    a, _ = _run(f3, TUNING, GAIN, native=False)
    b, _ = _run(f3, TUNING, GAIN, native=True)
    # the one-call sample's sequential scalar updates against the Joseph form: equal to rounding,
    # grown over 3000 samples; 1e-6 of the bias is far above rounding and far below a wrong H row
    assert abs(a.x[-1, 0] - b.x[-1, 0]) < 1e-6 * abs(a.x[-1, 0])


def test_export_refuses_bias_states(f3):
    est = MillEKF(tuning=TUNING)
    est.reset(Context(f3, trim(f3), 1e-3), measurement_names(f3))
    with pytest.raises(ParameterError, match="torque_bias_rw"):
        est.export_description()
