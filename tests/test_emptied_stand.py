"""The LQR drive designs on a stand the tail has left: its motor-torque trim held at zero.

Through the ``tail-out`` on ``csp-f2-f4`` F2 rolls without back tension and its spindle unwinds
from its loaded twist as its load ramps out.  From the sample the detection sees F2's load fall,
the design in use is the one of F2 empty; driven by it, F2's trim acted against the span's lost
tension and the speed loop's integrator (down to -1.25 MN m) and F2's free roll turned backwards
on draws of the uncertainty box (docs/robustness.md).
"""
from __future__ import annotations

import numpy as np
import pytest

from vibctl.controllers.lqr import LQRCombined, LQRDrive
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate
from vibctl.registry import make_controller

# a draw of the uncertainty box (field, 8 parameters at once) whose F2 roll turned backwards under
# lqr-combined+ekf (to -0.45 rad/s, 25 ms after the tail left F2) before F2's trim was held
BOX_DRAW = {"F2-F3.E_s": 2932160484.7225003, "F2.tau_T": 0.0037757289048330005, "F3-F4.E_s": 14731592740.112501,
            "F3.C": 23187.14104602, "F3.J_L": 881.766672525, "F3.K": 11564797.574957,
            "F3.mu_b": 0.02705873621726, "F3.tau_T": 0.0037757289048330005,
            "F4.tau_T": 0.0037757289048330005}
BOX_TORQUE_GAIN_ERROR = -0.047710520262  # the motor-torque readings 4.8 % low


def _design(ctrl, model, scenario, t):
    p = ctrl.settled_schedule(model, get_scenario(scenario).schedule(model, np.array([t]))[:, 0])
    from vibctl.plant.trim import trim as solve_trim

    return ctrl.design_at(model, solve_trim(model, p), 1e-3)


def test_emptied_stands_are_the_stands_behind_the_tail(mill_model):
    m = mill_model
    ctrl = LQRDrive()
    loaded = _design(ctrl, m, "tail-out", 3.78)
    assert LQRDrive.emptied_stands(m, loaded) == [] and LQRDrive.dead_inputs(m, loaded).size == 0
    after = _design(ctrl, m, "tail-out", 5.0)  # the tail has left F2: F2 empty, F3 and F4 loaded
    assert LQRDrive.emptied_stands(m, after) == ["F2"]
    assert [after.inputs[j] for j in LQRDrive.dead_inputs(m, after)] == ["F2.torque_trim"]
    # before the head bite F4 is empty with nothing loaded downstream: ahead of the head, not emptied
    bite = _design(ctrl, m, "bite", 1.0)
    assert LQRDrive.emptied_stands(m, bite) == [] and LQRDrive.dead_inputs(m, bite).size == 0
    comb = _design(LQRCombined(), m, "tail-out", 5.0)
    held = [comb.inputs[j] for j in LQRCombined.held_inputs(m, comb)]
    assert "F2.torque_trim" in held and "F3.torque_trim" not in held and "F4.torque_trim" not in held


def test_lqr_combined_ekf_box_draw_keeps_f2_rolling_forward_through_the_tail_out(mill_model):
    c, e = make_controller("lqr-combined+ekf")
    r = simulate(mill_model, get_scenario("tail-out"), c, estimator=e, conditions="field", seed=0,
                 plant_overrides=BOX_DRAW, sensors={"torque_gain_error": BOX_TORQUE_GAIN_ERROR})
    assert r.status == "ok"
    t, w = r.t, r["F2.omega_L"]
    set_speed = float(np.mean(w[t < 4.6]))
    # an empty stand never runs backwards (docs/targets.md): the roll-gap torque opposes its turning
    # and, empty, it has none, so its roll only swings about its motor's speed, which the basic
    # automation holds near the set speed; 0 is the physical bound.  Measured 1.69 rad/s here
    # (-0.45 before F2's trim was held; pi 1.6 to 1.9 on the box's draws that failed so)
    assert w[t >= 4.6].min() > 0.0
    assert set_speed > 3.0  # the roll rolled forward at its set speed (3.5 rad/s) before the tail
    # the trim of F2 is held from the detected tail-out on (the detected load ramps out from 4.69 s
    # here; by 4.80 s the tail has left F2 for 20 ms), and was the design's before it
    trim = r["F2.torque_trim"]
    assert np.all(trim[t >= 4.80] == 0.0)
    assert np.abs(trim[t < 4.6]).max() > 1e3  # N m: the design drove the loaded F2 (tens of kN m)
