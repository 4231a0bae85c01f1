"""Arithmetic operations of each part of one sample of the compiled loop's chunk.

The target case of ``bench_compiled_loop.py`` (``csp-f2-f4`` ``tail-out``, field conditions,
``lqr-drive+ekf``, default sensors) is run once on ``loop="auto"``; the programs its chunk is built
from are taken as the run made them (``EKFSampleProgram``, ``LQRSampleProgram``,
``AutomationProgram``), and the parts are counted with
:func:`vibctl.controllers.nmpc.budget.operation_count`, the counter the C export reports in
``check.json`` (SX: one per elementary operation; loads, stores, constants and copies not counted):

* the plant's sample step (``model.step_function``: RK4 substeps of ``model.f``) and its outputs
  (``model.y``, of which the chunk takes the load cells' forces);
* the filter's one-call sample (``ekf_sample``) and, rebuilt from the same functions
  (:mod:`vibctl.estimation.ekf_numerics`), its parts: the model step's mean, the mean with the
  Jacobian ``F``, the prediction ``F P F' + Q`` with both, the innovation gate, the measurement update
  and, through the delay, the mean-only forward prediction;
* the controller's law (the LQR's sample program, under field conditions with its drive-limit
  logic) and the basic automation's sample.

    python benchmarks/count_chunk_ops.py [--json OUT.json]

Measured on this preset (26 filter states, 10 readings, one sample of delay): the filter's sample
46293 operations: the prediction 34347 (the mean with ``F``, 390 of 676 entries nonzero, 9153; ``F P
F' + Q`` 25194), the update 7869, the forward prediction 2044, the gate 30, the rest (the queue, the
stale and bound checks, the choice between predicted and held covariance) ~2k; the plant's step 9805
(4 RK4 substeps), its outputs 411; the LQR law 1284; the automation 188.  See
``docs/field-conditions.md`` (the compiled loop) for what bounds them.  The counts are of the SX
functions; in the filter's library ``F P F' + Q`` is compact C (``vibctl.native.kernels``) whose
multiplies and adds, ``ekf_covariance_kernel``, are 27 211 (the same products: CasADi's SX drops the
multiplications by an exact 1 of ``F``).
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", default=None, metavar="OUT.json")
    a = ap.parse_args(argv)

    import casadi as ca

    from vibctl.controllers.lqr_program import LQRSampleProgram
    from vibctl.controllers.nmpc.budget import operation_count
    from vibctl.estimation import ekf as ekf_mod
    from vibctl.estimation.ekf_numerics import (augmented_step_function, bias_step_function, ekf_gate, ekf_mean,
                                                ekf_predict, ekf_update)
    from vibctl.loop import automation as auto_mod
    from vibctl.loop.scenarios import get_scenario
    from vibctl.loop.simulate import simulate
    from vibctl.native.kernels import covariance_plan
    from vibctl.plant.model import build_model
    from vibctl.plant.presets import load_preset
    from vibctl.registry import make_controller

    made: dict = {}

    def keep(cls, name):  # the run's programs, as the compiled loop makes them
        init = cls.__init__

        def wrapped(self, *args, **kw):
            init(self, *args, **kw)
            made.setdefault(name, self)
        return init, wrapped

    patched = [(cls, *keep(cls, n)) for cls, n in ((ekf_mod.EKFSampleProgram, "ekf"), (LQRSampleProgram, "lqr"),
                                                  (auto_mod.AutomationProgram, "automation"))]
    for cls, _, w in patched:
        cls.__init__ = w
    try:
        model = build_model(load_preset("csp-f2-f4"))
        ctrl, est = make_controller("lqr-drive+ekf")
        r = simulate(model, get_scenario("tail-out"), ctrl, est, conditions="field", loop="auto")
    finally:
        for cls, init, _ in patched:
            cls.__init__ = init
    if r.solver.get("loop") != "compiled" or "ekf" not in made:
        print(f"count_chunk_ops: the run did not take the compiled loop ({r.solver.get('loop_reason')})",
              file=sys.stderr)
        return 1
    desc = est.export_description()
    nz = desc.H.shape[1]
    n_bias = nz - model.nx - len(model.stands)
    step = bias_step_function(augmented_step_function(model, desc.dt, desc.n_sub), n_bias)
    h_index = [int(np.argmax(row)) for row in desc.H]
    z, u, p = (ca.SX.sym(n, step.size1_in(i)) for i, n in enumerate(("z", "u", "p")))
    z_next, F = step(z, u, p, 0.0)
    Qd = np.diag(np.diag(desc.Q))
    counts = {
        "plant_step": operation_count(model.step_function(desc.dt, 4)),
        "plant_outputs": operation_count(model.y),
        "ekf_sample": operation_count(made["ekf"].sample),
        "ekf_mean": operation_count(ekf_mean(step, "m")),
        "ekf_mean_and_F": operation_count(ca.Function("mf", [z, u, p], [z_next, F], {"cse": True})),
        "ekf_predict": operation_count(ekf_predict(model, step, Qd, "pr")),
        "ekf_gate": operation_count(ekf_gate(h_index, desc.R, nz, "g")),
        "ekf_update": operation_count(ekf_update(h_index, desc.R, nz, "up")),
        "lqr_law": operation_count(made["lqr"].function),
        "automation": operation_count(made["automation"].function),
    }
    counts["ekf_covariance"] = counts["ekf_predict"] - counts["ekf_mean_and_F"]
    # what the compact C of the same product (the filter's library, vibctl.native.kernels) performs
    counts["ekf_covariance_kernel"] = covariance_plan(ca.sparsify(F).sparsity()).operations
    counts["ekf_forward_prediction"] = counts["ekf_mean"] * desc.delay
    counts["F_nonzeros"] = int(ca.sparsify(F).nnz())
    counts["nz"], counts["readings"], counts["delay"] = nz, len(h_index), desc.delay
    for k, v in counts.items():
        print(f"{k:24s} {v}")
    if a.json:
        from vibctl.io import write_atomic

        text = json.dumps(counts, indent=2).encode()
        write_atomic(a.json, lambda fh: fh.write(text))
    return 0


if __name__ == "__main__":
    sys.exit(main())
