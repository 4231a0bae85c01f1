"""``lqr-combined+ekf`` on a stiff F3-F4 strip (docs/output-feedback.md, "A stiff strip").

The loopers pull on their gap's tension in proportion to the strip's modulus, known to x0.5-1.5
(the uncertainty box, docs/robustness.md).  Designed on the nominal strip with the loopers as cheap
as the drives, ``lqr-combined+ekf`` lost F3's damping after the tail-out on a stiff F3-F4 strip
(E_s x1.42-1.50: 4 of 500 box draws above 0.5 of ``pi``); the shipped design weights the tensions
3 (``lqr-drive+ekf``: 1) and makes the looper torques 4x as costly (``LQRWeights.looper_input``).
"""
import numpy as np
import pytest

from vibctl.analysis.closed_loop import operating_point
from vibctl.analysis.metrics import compute_metrics
from vibctl.controllers.lqg_design import output_feedback_loop
from vibctl.controllers.lqr import LQRWeights, design_combined
from vibctl.loop.contracts import Context
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate
from vibctl.plant.linearize import linearize
from vibctl.plant.model import build_model
from vibctl.plant.params import ParameterError, apply_overrides
from vibctl.plant.trim import trim
from vibctl.registry import make_controller

# the lqr-combined+ekf shipped before (the design this change replaces)
EARLIER = "lqr-combined+ekf:weights.tension=1,weights.looper_input=1"

# the box's worst lqr-combined+ekf draw of 500 (seed 0) before the change: box.json's command
WORST_DRAW = {"F2-F3.E_s": 2089917541.9099998, "F2.tau_T": 0.004790251006137, "F3-F4.E_s": 18326153154.462498,
              "F3.C": 19739.781795708, "F3.J_L": 1024.5707737100001, "F3.K": 11943092.812354,
              "F3.mu_b": 0.0295507240693, "F3.tau_T": 0.004790251006137, "F4.tau_T": 0.004790251006137}
WORST_SENSOR = {"torque_gain_error": -0.012450446809}


def _tail_mode_zeta(mill_model, spec, factor):
    """Damping ratio of the linear field loop's 8-14 Hz pair after the tail-out (F3-F4 alone holds
    strip; F3's mode against the strip), the design and its estimator on the nominal model, the
    plant with F3-F4's ``E_s`` x``factor``."""
    sc = get_scenario("tail-out")
    tr = operating_point(mill_model, "tail-out", at=sc.t_start + sc.duration)
    plant = build_model(apply_overrides(mill_model.mill, {"F3-F4.E_s": factor * mill_model.mill.gap("F3-F4").E_s}))
    c, e = make_controller(spec)
    c.reset(Context(model=mill_model, trim=tr, dt=1e-3, conditions="field", meas_delay_steps=1, comp_delay_steps=1))
    loop = output_feedback_loop(mill_model, c.design, meas_delay_steps=1, comp_delay_steps=1,
                                feedforward_lead=c.feedforward_lead, tuning=e.tuning,
                                plant=linearize(plant, trim(plant, tr.p)))
    ev = np.linalg.eigvals(loop.A)
    s = np.log(ev[np.abs(ev) > 0]) / 1e-3
    f_hz = s.imag / (2 * np.pi)
    band = s[(f_hz > 8) & (f_hz < 14)]
    assert band.size == 1  # one pair in the band (its upper half): the mode this test is about
    return float(-band[0].real / abs(band[0]))


def test_tail_out_mode_on_a_stiff_strip_keeps_more_damping(mill_model):
    # measured after the tail-out, F3-F4 x1.5: zeta 0.130 (shipped) against 0.098 (earlier) and
    # 0.105 (lqr-drive+ekf); on the nominal strip 0.71 / 0.69. The bound 0.115 lies between the two
    # designs, 0.015 from each (a linear computation: rounding moves it by ~1e-9)
    assert _tail_mode_zeta(mill_model, "lqr-combined+ekf", 1.5) > 0.115
    assert _tail_mode_zeta(mill_model, EARLIER, 1.5) < 0.115
    # the nominal strip stays well damped (measured 0.71: half of it is far from any rounding)
    assert _tail_mode_zeta(mill_model, "lqr-combined+ekf", 1.0) > 0.5


def _after_f3(model, spec):
    c, e = make_controller(spec)
    r = simulate(model, get_scenario("tail-out"), c, estimator=e, seed=0, conditions="field",
                 plant_overrides=WORST_DRAW, sensors=WORST_SENSOR)
    return r.status, compute_metrics(r)["windows"]["after"]["F3"]["shaft_torque_osc_rms_Nm"]


def test_worst_box_draw_passes(mill_model):
    """The box's worst draw of the earlier design (F3-F4 E_s x1.47, F3.mu_b x1.48, tau_T x1.6):
    0.553 of ``pi`` before, now within the box's pass ratio 0.5."""
    _, base = _after_f3(mill_model, "pi")
    status, osc = _after_f3(mill_model, "lqr-combined+ekf")
    assert status == "ok"
    # measured 0.349 of pi: the pass ratio 0.5 of docs/robustness.md, with room for rounding
    assert osc <= 0.5 * base
    _, osc_before = _after_f3(mill_model, EARLIER)
    assert osc_before > 0.5 * base  # measured 0.553: the draw does exercise the failure


def test_looper_input_weight_leans_less_on_the_loopers(mill_model):
    tr = trim(mill_model)
    gains = []
    for f in (1.0, 4.0, 16.0):
        d = design_combined(mill_model, tr, weights=LQRWeights(tension=1.0, looper_input=f))
        rows = [j for j, n in enumerate(d.inputs) if n.endswith(".looper_torque")]
        gains.append(np.linalg.norm(d.K[rows]))
    # a costlier input gets a smaller gain: each 4x step of the cost lowers the looper rows' gain
    # (measured by more than 20 % per step; any decrease would show the cost acting)
    assert gains[0] > gains[1] > gains[2]


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan")])
def test_looper_input_weight_out_of_range(bad):
    with pytest.raises(ParameterError, match="looper_input"):
        LQRWeights(looper_input=bad)
