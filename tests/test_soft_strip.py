"""The drive-side output-feedback designs on a soft strip (docs/output-feedback.md, "A soft strip").

The strip modulus of a gap is known to x0.5-1.5 (the uncertainty box, docs/robustness.md); the
estimator of ``lqr-drive+ekf`` / ``lqr-combined+ekf`` is designed on the nominal strip.  With the
tension modelled as exact (the earlier tension process noise 1e-5 sigma_ref per sample) the
estimator read a soft F3-F4 strip's smaller tension swing as a smaller speed difference and the
loop diverged at 0.75 Hz; the shipped tension process noise lets the estimate follow the reading.
"""
import numpy as np
import pytest

from vibctl.analysis.closed_loop import operating_point
from vibctl.analysis.metrics import compute_metrics
from vibctl.controllers.lqg_design import output_feedback_loop
from vibctl.loop.contracts import Context
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate
from vibctl.plant.linearize import linearize
from vibctl.plant.model import build_model
from vibctl.plant.params import apply_overrides
from vibctl.plant.trim import trim
from vibctl.registry import make_controller

# the estimator and loop settings shipped before (the design this change replaces)
EARLIER = "lqr-drive+ekf:ekf.tension=1e-5,ekf.actuator=0.015,ekf.load_rw_gain=1.5,feedforward_lead=12,weights.tension=0"


def _soft(mill_model, factor=0.5, gap="F3-F4"):
    return {f"{gap}.E_s": factor * mill_model.mill.gap(gap).E_s}


def _growth_per_s(mill_model, spec, plant_overrides, at=None):
    """Largest real part (1/s) of the linear field loop's eigenvalues, the design and its estimator
    on the nominal model at the tail-out's operating point, the plant with ``plant_overrides``."""
    tr = operating_point(mill_model, "tail-out", at=at)
    plant = build_model(apply_overrides(mill_model.mill, plant_overrides))
    lin = linearize(plant, trim(plant, tr.p))
    c, e = make_controller(spec)
    c.reset(Context(model=mill_model, trim=tr, dt=1e-3, conditions="field", meas_delay_steps=1, comp_delay_steps=1))
    loop = output_feedback_loop(mill_model, c.design, meas_delay_steps=1, comp_delay_steps=1,
                                feedforward_lead=c.feedforward_lead, tuning=e.tuning, plant=lin)
    ev = np.linalg.eigvals(loop.A)
    ev = ev[np.abs(ev) > 0]
    return float(np.max(np.log(np.abs(ev)))) / 1e-3


def test_linear_loop_on_a_soft_f3_f4_strip_is_stable_and_was_not(mill_model):
    po = _soft(mill_model)
    # the earlier estimator: a 0.75 Hz pair growing at 4.5 /s (measured), the shipped one none.
    # Tolerance 0.05 /s: the loop's integrators sit at z = 1 to ~1e-9 (0.05 /s is |z| = 1.00005,
    # far below the divergence and far above the rounding)
    assert _growth_per_s(mill_model, EARLIER, po) > 1.0
    assert _growth_per_s(mill_model, "lqr-drive+ekf", po) < 0.05
    assert _growth_per_s(mill_model, "lqr-combined+ekf", po) < 0.05


@pytest.mark.parametrize("factor", [0.5, 1.5])
def test_linear_loop_holds_both_ends_of_the_strip_modulus_after_the_tail_out(mill_model, factor):
    sc = get_scenario("tail-out")
    # after the tail-out only the F3-F4 gap holds strip: its modulus at either end of the box
    # (tolerance as above)
    assert _growth_per_s(mill_model, "lqr-drive+ekf", _soft(mill_model, factor),
                         at=sc.t_start + sc.duration) < 0.05


def _after_f3(r):
    return compute_metrics(r)["windows"]["after"]["F3"]["shaft_torque_osc_rms_Nm"]


def _run(model, spec, po, seed=3):
    c, e = make_controller(spec)
    return simulate(model, get_scenario("tail-out"), c, estimator=e, seed=seed, conditions="field",
                    plant_overrides=po)


def test_field_tail_out_on_a_soft_f3_f4_strip(mill_model):
    """`vibctl simulate --preset csp-f2-f4 --scenario tail-out --controller lqr-drive+ekf --conditions
    field --plant-set F3-F4.E_s=6.25e9 --seed 3`: the earlier design reversed the rolls (F3 ran away,
    the F3-F4 tension went slack), the shipped one ends ``ok``."""
    po = _soft(mill_model)
    base = _after_f3(_run(mill_model, "pi", po))
    assert _run(mill_model, EARLIER, po).status != "ok"  # measured: roll_reversed, 2.65 of pi
    r = _run(mill_model, "lqr-drive+ekf", po)
    assert r.status == "ok"
    # docs/robustness.md: at most 0.5 of pi on the same plant in every box draw; measured 0.229,
    # so 0.35 leaves room for the sensor noise of other seeds
    assert _after_f3(r) <= 0.35 * base
