"""The impact of a head bite in metrics.json: F4's overshoot and torque amplification on csp-f2-f4.

The figures are recomputed here from the run's time series: the window's samples, its peak
|T|, and the steady torque after the event as the mean over the window's last 0.2 s.
"""
import numpy as np
import pytest

from vibctl.analysis.metrics import STEADY_TAIL_S, compute_metrics
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate
from vibctl.registry import make_controller


@pytest.fixture(scope="module")
def bite(mill_model):
    ctrl, est = make_controller("pi")
    r = simulate(mill_model, get_scenario("bite"), ctrl, estimator=est, conditions="field", seed=0)
    return r, compute_metrics(r)


def _window(r, name):
    t0, t1 = get_scenario("bite").windows(float(r.t[-1]) + r.dt)[name]
    return t0, t1, (r.t >= t0 - 1e-9) & (r.t < t1 - 1e-9)


@pytest.mark.parametrize("window", ["all", "after"])
def test_bite_overshoot_and_taf_follow_the_signals(bite, window):
    r, met = bite
    assert r.status == "ok"
    t0, t1, sel = _window(r, window)
    T = r["F4.shaft_torque"]
    peak = np.max(np.abs(T[sel]))
    steady = T[(r.t >= t1 - STEADY_TAIL_S - 1e-9) & (r.t < t1 - 1e-9)].mean()  # F4 loaded, after the bite
    m = met["windows"][window]["F4"]
    assert m["shaft_torque_peak_Nm"] == pytest.approx(peak, rel=1e-12)
    assert m["shaft_torque_overshoot_Nm"] == pytest.approx(peak - steady, rel=1e-9)
    assert m["taf"] == pytest.approx(peak / steady, rel=1e-9)
    # against the loaded stand: of order 1-2 (it read ~15 over the empty stand's trim torque)
    assert 1.2 < m["taf"] < 2.0
    assert 0.25e6 < m["shaft_torque_overshoot_Nm"] < 0.45e6
    empty = r.trim.output("F4.shaft_torque")
    assert peak / empty > 10  # the empty stand's torque is not what the bite is measured against
    # F3 is not bitten: its TAF stays over its trim torque, its overshoot over the steady after the event
    T3 = r["F3.shaft_torque"]
    m3 = met["windows"][window]["F3"]
    assert m3["taf"] == pytest.approx(np.max(np.abs(T3[sel])) / r.trim.output("F3.shaft_torque"), rel=1e-9)
    tail = (r.t >= t1 - STEADY_TAIL_S - 1e-9) & (r.t < t1 - 1e-9)
    assert m3["shaft_torque_overshoot_Nm"] == pytest.approx(np.max(np.abs(T3[sel])) - T3[tail].mean(), rel=1e-9)


def test_before_the_bite_the_reference_is_the_trim(bite):
    r, met = bite
    _, _, sel = _window(r, "before")
    T = r["F4.shaft_torque"][sel]
    m = met["windows"]["before"]["F4"]
    trim = r.trim.output("F4.shaft_torque")
    assert m["taf"] == pytest.approx(np.max(np.abs(T)) / trim, rel=1e-9)
    assert m["shaft_torque_overshoot_Nm"] == pytest.approx(np.max(np.abs(T)) - trim, rel=1e-6)
