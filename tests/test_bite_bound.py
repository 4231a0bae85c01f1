"""The bound of a head-bite impact any motor-torque command can reach (benchmarks/bench_bite_bound.py).

F4 of csp-f2-f4 (roll 260 kg m^2 against a 12 000 kg m^2 motor) under a synthetic bite: the load
torque ramps from 0 to 0.6 MN m over 8 ms (the set-up transit) into a steady empty drive, the
motor-torque reference its trim plus the load feedforward switched in 6 ms after the bite, unless the programme may change it.
"""
import importlib.util
from pathlib import Path

import numpy as np

from vibctl.plant.presets import load_preset

_spec = importlib.util.spec_from_file_location(
    "bench_bite_bound", Path(__file__).resolve().parents[1] / "benchmarks" / "bench_bite_bound.py")
bb = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bb)


def _case():
    s = load_preset("csp-f2-f4").stand("F4")
    dt = 1e-3
    t = np.arange(0.0, 0.3, dt)
    t_bite, w = 0.04, 17.8
    T_L = 0.6e6 * np.clip((t - t_bite) / 0.008, 0.0, 1.0)
    Ts0 = s.C_L * w  # steady empty drive: the spindle carries the roll's bearing loss
    T0 = Ts0 + s.C_M * w
    x0 = [Ts0 / s.K, w, w, T0]
    # the basic automation's load feedforward, switched in by the detected bite 6 ms late
    T_ref = T0 + 0.6e6 * np.clip((t - t_bite - 0.006) / 0.008, 0.0, 1.0)
    return s, t, T_L, T_ref, x0, t_bite, w


def test_fixed_command_bound_is_the_replay():
    s, t, T_L, T_ref, x0, t_bite, w = _case()
    replay, z = bb.bound(s, t, T_L, T_ref, x0, t[-1] + 1.0, 0.5, w)
    # nothing to choose: the programme's peak is the linear replay's (HiGHS feasibility tolerance
    # 1e-7 on rows of ~1e6 N m: well inside 10 N m)
    assert z is not None and abs(z - replay) < 10.0
    # and the open-loop impact is one of a lightly damped two-mass drive: peak well above the load
    assert replay > 1.3 * 0.6e6


def test_bite_lead_lowers_the_bound_and_the_motor_alone_is_weak():
    s, t, T_L, T_ref, x0, t_bite, w = _case()
    replay, z0 = bb.bound(s, t, T_L, T_ref, x0, t_bite, 0.10, w)
    _, z20 = bb.bound(s, t, T_L, T_ref, x0, t_bite - 0.020, 0.10, w)
    steady = 0.6e6 + s.C_L * w
    # a larger feasible set never raises the minimum (1 N m: solver tolerance)
    assert z20 <= z0 + 1.0 <= replay + 2.0
    # acting only from the bite the motor (2 % of the mode's inertia seen from the roll) removes
    # little: the bound keeps at least 60 % of the open-loop overshoot (measured 0.8 of it)
    assert z0 - steady > 0.6 * (replay - steady)
    # 20 ms ahead it can pre-accelerate: the bound drops by at least 10 % of the open-loop overshoot
    assert z20 < z0 - 0.1 * (replay - steady)


def test_two_pulse_feedforward_timed_on_the_bite():
    s, t, T_L, T_ref, x0, t_bite, w = _case()
    steady = 0.6e6 + s.C_L * w
    pk0, _, _ = bb.replay(s, t, T_L, T_ref, x0)
    pk, w_min, w_max = bb.replay(s, t, T_L, T_ref + bb.two_pulse(t, t_bite, 0.012, 0.008, 0.018, s.T_M_max), x0)
    # pre-accelerated 12 ms ahead and braked through the impact, the overshoot falls by more than
    # 1.45x (measured 1.55x) with the motor within 15 % of its speed
    assert (pk0 - steady) / (pk - steady) > 1.45
    assert 0.85 * w < w_min and w_max < 1.15 * w
    # the same shape 20 ms off the bite is out of phase with the impact: no longer 1.45x
    pk_off, _, _ = bb.replay(s, t, T_L, T_ref + bb.two_pulse(t, t_bite + 0.020, 0.012, 0.008, 0.018, s.T_M_max), x0)
    assert (pk0 - steady) / (pk_off - steady) < 1.45
