"""Field-condition study of the output-feedback LQR designs (long: not part of the test suite).

csp-f2-f4 ``tail-out`` under ``conditions="field"``, designs on the nominal model:

* the model-mismatch matrix of docs/targets.md (plant F3.K x0.85/x1.15, F3.J_L x0.85/x1.15,
  E_s x0.5/x1.5, F3.C x0.5/x2): F3's oscillation after the event of each ``+ekf`` LQR design as a
  fraction of ``pi`` on the same plant, and the run's status;
* the faults: a 1000 rad/s speed spike, a 100 ms torque dropout, a 0.5 s stuck encoder;
* the torque-trim noise above 30 Hz in ``steady`` (first 0.5 s dropped, 4th-order
  Butterworth high-pass forward-backward).

Run: ``.venv/bin/python benchmarks/bench_field_design.py [--seeds 0,1,2] [--quick]``; prints one
line per case and a JSON summary.  ``--tune`` reruns the joint tuning of input filter, EKF load
random walk and feedforward lead on the linear output-feedback loop whose result the registry uses.
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from vibctl.analysis.metrics import compute_metrics, hf_rms
from vibctl.plant.model import build_model
from vibctl.plant.params import ParameterError
from vibctl.plant.presets import load_preset
from vibctl.registry import make_controller
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate

MISMATCH = [("F3.K", 0.85), ("F3.K", 1.15), ("F3.J_L", 0.85), ("F3.J_L", 1.15),
            ("E_s", 0.5), ("E_s", 1.5), ("F3.C", 0.5), ("F3.C", 2.0)]
FAULTS = ["spike:F3.omega_M@5.0=1000", "dropout:F3.motor_torque@5.0+0.1", "stuck:F3.omega_M@5.0+0.5"]
DESIGNS = ("lqr-drive+ekf", "lqr-tension+ekf", "lqr-combined+ekf")


def osc_after(r, stand="F3"):
    return compute_metrics(r)["windows"]["after"][stand]["shaft_torque_osc_rms_Nm"]


def trim_noise_hp(r, signal="F3.torque_trim"):
    """RMS (N m) of ``signal`` above 30 Hz over the run (``vibctl.analysis.metrics.hf_rms``)."""
    v, why = hf_rms(r, signal)
    if v is None:
        raise ValueError(why)
    return v


def scaled_overrides(model, name, factor):
    """``plant_overrides`` scaling parameter NAME by ``factor``: ``F3.K`` for one stand, a bare gap
    parameter (``E_s``) on every gap from its own nominal value (the gaps' moduli differ)."""
    mill = model.mill
    if "." in name:
        st, par = name.split(".")
        return {name: float(getattr(mill.stand(st), par)) * factor}
    return {f"{g.name}.{name}": float(getattr(g, name)) * factor for g in mill.gaps}


def run(model, name, seed, **kw):
    c, e = make_controller(name)
    return simulate(model, get_scenario(kw.pop("scenario", "tail-out")), c, estimator=e, seed=seed,
                    conditions="field", **kw)


def tune():
    """The joint tuning of ``lqr-drive+ekf`` (vibctl.registry documents its result)."""
    from vibctl.controllers.lqr import LQRDrive
    from vibctl.controllers.lqg_design import tune_output_feedback
    from vibctl.plant.trim import trim

    m = build_model(load_preset("csp-f2-f4"))
    sc = get_scenario("tail-out")
    after = LQRDrive.settled_schedule(m, sc.schedule(m, np.array([sc.t_start + sc.duration]))[:, 0])
    tr_after, tr_steady = trim(m, after), trim(m, get_scenario("steady").initial_schedule(m))
    res = None
    for q in (1.0, 1.5, 2.0, 3.0):  # the LQR weight scale, outermost
        try:
            r = tune_output_feedback(m, tr_after, tr_steady, q=q, noise_limit_Nm=40e3,
                                     input_filters_hz=(22.0, 26.0, 30.0), leads=(9, 11, 13),
                                     load_rw_gains=(1.0, 1.5, 2.5))
        except ParameterError as e:
            print("q", q, ":", e)
            continue
        print("q", q, "chosen: input_filter_hz", r.input_filter_hz, "feedforward_lead", r.feedforward_lead,
              "load_rw_gain", r.load_rw_gain, "predicted ratio", round(r.ratio, 3), "noise N m", round(r.noise_Nm),
              "zeta", round(r.zeta, 3), flush=True)
        for row in sorted(r.table, key=lambda x: x[3]):
            print("  filter %.0f Hz lead %d gain %.1f: ratio %.3f noise %.0f N m zeta %.3f" % row)
        if res is None or r.ratio < res[1].ratio:
            res = (q, r)
    print("best: q", res[0], "filter", res[1].input_filter_hz, "lead", res[1].feedforward_lead, "gain",
          res[1].load_rw_gain)
    return res


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--quick", action="store_true", help="one mismatch case, one seed")
    ap.add_argument("--tune", action="store_true", help="only rerun the joint tuning behind the registry settings")
    a = ap.parse_args(argv)
    if a.tune:
        return tune()
    seeds = [int(s) for s in a.seeds.split(",")]
    model = build_model(load_preset("csp-f2-f4"))
    cases = MISMATCH[:1] if a.quick else MISMATCH
    seeds = seeds[:1] if a.quick else seeds
    out = {"nominal": {}, "mismatch": {}, "faults": {}, "trim_noise_hp_Nm": {}}
    for seed in seeds:
        base = osc_after(run(model, "pi", seed))
        for n in DESIGNS:
            r = run(model, n, seed)
            out["nominal"].setdefault(n, []).append((osc_after(r) / base, r.status))
        r = run(model, "lqr-drive+ekf", seed, scenario="steady", duration=2.0)
        out["trim_noise_hp_Nm"].setdefault("lqr-drive+ekf", []).append(trim_noise_hp(r))
        print("seed", seed, "nominal", {k: v[-1] for k, v in out["nominal"].items()},
              "trim noise", round(out["trim_noise_hp_Nm"]["lqr-drive+ekf"][-1]), flush=True)
        for par, f in cases:
            po = scaled_overrides(model, par, f)
            rp = run(model, "pi", seed, plant_overrides=po)
            base = osc_after(rp)
            row = {"pi": rp.status}  # the baseline's status on the same plant
            for n in DESIGNS:
                r = run(model, n, seed, plant_overrides=po)
                row[n] = (round(osc_after(r) / base, 3), r.status)
            out["mismatch"].setdefault(f"{par}x{f}", []).append(row)
            print("seed", seed, f"{par} x{f}", row, flush=True)
        r0 = run(model, "lqr-drive+ekf", seed)
        for fs in FAULTS:
            r = run(model, "lqr-drive+ekf", seed, faults=[fs])
            finite = bool(np.all(np.isfinite(r["F3.shaft_torque"])))
            row = (round(osc_after(r) / osc_after(r0), 3), r.status, r.solver.get("rejected_measurements"),
                   r.solver.get("estimator_restarts"), finite)
            out["faults"].setdefault(fs, []).append(row)
            print("seed", seed, fs, "osc/no-fault, status, rejected, restarts, finite:", row, flush=True)
    json.dump(out, sys.stdout, indent=1, default=str)
    print()


if __name__ == "__main__":
    main()
