"""The NMPC's linearized feedback law: its gain is the one the controller applies, and the damping
of its closed loop is the one the nonlinear plant shows after the impact step."""
from __future__ import annotations

import numpy as np
import pytest

from vibctl.analysis.closed_loop import linearize_document, nmpc_feedback_gain, operating_point, torsional_damping
from vibctl.analysis.metrics import compute_metrics
from vibctl.loop.contracts import Context, Observation
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate
from vibctl.plant.model import build_model
from vibctl.plant.params import ParameterError
from vibctl.plant.presets import load_preset
from vibctl.registry import make_controller


@pytest.fixture(scope="module")
def mill():
    m = build_model(load_preset("csp-f2-f4"))
    return m, operating_point(m, "impact")


def test_gain_is_the_fast_path_input(mill):
    """A small state perturbation at the trim through the controller's own first sample gives K dx."""
    m, tr = mill
    ctrl, _ = make_controller("nmpc-drive")
    g = nmpc_feedback_gain(ctrl, m, tr)
    desc = g["desc"]
    pm, ocp = desc.pm, desc.ocp
    rng = np.random.default_rng(1)
    dx = np.zeros(m.nx)
    dx[pm.z_index] = 1e-2 * ocp.Dz[:len(pm.z_index)] * rng.standard_normal(len(pm.z_index))
    ctrl.reset(Context(model=m, trim=tr, dt=1e-3))
    u = ctrl(Observation(t=0.0, x=np.asarray(tr.x, float) + dx, y=np.zeros(0), y_names=(),
                         p=np.asarray(tr.p, float), d=None))[pm.u_index]
    dzh = np.zeros_like(g["zh0"])
    dzh[:len(pm.z_index)] = dx[pm.z_index] / ocp.Dz[:len(pm.z_index)]
    lin_u = g["u0"] + g["K"] @ dzh
    assert np.abs(lin_u).max() > 1e3  # a perturbation the law answers (N m)
    # the RTI linearizes at the perturbed state: second-order difference only
    assert np.allclose(u, lin_u, rtol=2e-2, atol=1e-3 * np.abs(lin_u).max())


def test_linearized_zeta_matches_impact_decay(mill):
    """F3's torsional mode of the linearized NMPC loop against the free decay of the impact run.

    The 10 % force step drives the torque trim into its bound and rate bound for a few samples
    (0.300 measured); a 1 % step stays linear (0.275) and the decay estimator read on the linear
    loop's own step response gives 0.272 for the mode's 0.259: the estimator's bias on this
    three-mode response is ~0.015, the saturation adds ~0.025; tolerance 0.06."""
    m, tr = mill
    mode = torsional_damping(m, "nmpc-drive", scenario="impact", stand="F3")
    assert mode is not None and 8.0 < mode.freq_hz < 15.0
    ctrl, est = make_controller("nmpc-drive")
    res = simulate(m, get_scenario("impact"), ctrl, est, dt=1e-3)
    zeta_run = compute_metrics(res)["windows"]["after"]["F3"]["damping_ratio_est"]
    assert zeta_run is not None
    assert abs(mode.zeta - zeta_run) < 0.06, (mode.zeta, zeta_run)
    doc = linearize_document(m, "impact", "nmpc-drive")
    assert doc["loop"].startswith("state feedback")
    assert any(x.get("torsional") and x["stand"] == "F3" and abs(x["zeta"] - mode.zeta) < 1e-9 for x in doc["modes"])


def test_nmpc_without_estimator_under_field_is_refused(mill):
    m, _ = mill
    with pytest.raises(ParameterError, match="use --conditions ideal"):
        torsional_damping(m, "nmpc-drive", conditions="field")
