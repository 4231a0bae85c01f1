"""NMPC under field conditions: ratios to pi under plant mismatch, step times, the QP fast path.

    python benchmarks/bench_nmpc_field.py --quick   # nominal plant + fast-path ratio (about 1 min)
    python benchmarks/bench_nmpc_field.py           # + the mismatch matrix (about 13 min on a loaded machine)

Every case: preset ``csp-f2-f4``, scenario ``tail-out``, ``conditions="field"``, designs on the
nominal model, seed 0; the figure is F3's shaft-torque oscillation RMS after the event divided
by ``pi``'s on the same plant.  The mismatch matrix multiplies the plant's F3.K and F3.J_L by
0.85 / 1.15, both gaps' E_s by 0.5 / 1.5 and F3.C by 0.5 / 2 (docs/targets.md, targets for
0.2: ``ok`` and <= 0.5).  Step times are wall clock (estimator + controller, the simulator's
``step_time_ms_*``; and the NMPC's own ``nmpc_step_ms_*``): on a shared machine the p99 is set
by preemption, so compare medians across runs and read p99s with the load.

``fast_path`` compares, in one process on the same run, the samples that need HPIPM's
interior-point solve with and without the active-set corrections of the fast path
(``qp_corrections``), for ``nmpc-tension`` (ideal, ``steady``): a count, not a timing.
Output: JSON on stdout.
"""
from __future__ import annotations

import argparse
import json
import sys

PLANT_CASES = (("F3.K", 0.85), ("F3.K", 1.15), ("F3.J_L", 0.85), ("F3.J_L", 1.15), ("E_s", 0.5), ("E_s", 1.5),
               ("F3.C", 0.5), ("F3.C", 2.0))
CONTROLLERS = ("pi", "lqr-drive+ekf", "nmpc-drive+ekf", "nmpc-tension+ekf")


def plant_overrides(preset, name: str, factor: float) -> dict:
    """``plant_overrides`` multiplying ``name`` (``STAND.KEY``, or ``E_s`` for every gap) by ``factor``."""
    if name == "E_s":
        return {f"{g.name}.E_s": factor * g.E_s for g in preset.gaps}
    stand, key = name.split(".")
    return {name: factor * getattr(preset.stand(stand), key)}


def field_case(model, overrides: dict | None, controllers=CONTROLLERS, seed: int = 0) -> dict:
    """Ratios to pi, statuses and step times of ``controllers`` on one plant (tail-out, field)."""
    from vibctl.analysis.metrics import compute_metrics
    from vibctl.registry import make_controller
    from vibctl.loop.scenarios import get_scenario
    from vibctl.loop.simulate import simulate

    sc = get_scenario("tail-out")
    out, base = {}, None
    for name in controllers:
        c, e = make_controller(name)
        r = simulate(model, sc, c, e, conditions="field", plant_overrides=overrides, seed=seed)
        osc = compute_metrics(r)["windows"]["after"]["F3"]["shaft_torque_osc_rms_Nm"]
        base = osc if name == "pi" else base
        row = {"osc_rms_Nm": osc, "ratio_to_pi": osc / base if base else None, "status": r.status,
               "fallbacks": int(r.solver.get("fallbacks", 0)), "strip_slack": bool(r.events),
               "step_time_ms_median": r.solver.get("step_time_ms_median"),
               "step_time_ms_p99": r.solver.get("step_time_ms_p99"), "overruns": r.solver.get("overruns")}
        st = c.stats() if hasattr(c, "stats") else {}
        for k in ("nmpc_step_ms_median", "nmpc_step_ms_p99", "qp_fast_path_fraction", "qp_corrections"):
            if k in st:
                row[k] = st[k]
        out[name] = row
    return out


def fast_path(model, duration: float = 1.0) -> dict:
    """HPIPM solves of ``nmpc-tension`` (steady, ideal) with and without active-set corrections."""
    from vibctl.controllers.nmpc import NMPCTension, QPSettings
    from vibctl.loop.scenarios import get_scenario
    from vibctl.loop.simulate import simulate

    out = {}
    for k in (0, 3):
        c = NMPCTension(qp=QPSettings(qp_corrections=k))
        simulate(model, get_scenario("steady"), c, duration=duration)
        st = c.stats()
        out[f"corrections_{k}"] = {"hpipm_fraction": 1.0 - st["qp_fast_path_fraction"],
                                  "nmpc_step_ms_median": st["nmpc_step_ms_median"],
                                  "nmpc_step_ms_p99": st["nmpc_step_ms_p99"], "fallbacks": st["fallbacks"]}
    a, b = out["corrections_3"]["hpipm_fraction"], out["corrections_0"]["hpipm_fraction"]
    out["hpipm_fraction_ratio"] = a / b if b else None
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="nominal plant and the fast-path count only")
    a = ap.parse_args(argv)
    from vibctl.plant.model import build_model
    from vibctl.plant.presets import load_preset

    preset = load_preset("csp-f2-f4")
    model = build_model(preset)
    doc = {"fast_path": fast_path(model, 0.5 if a.quick else 1.0), "nominal": field_case(model, None)}
    if not a.quick:
        doc["mismatch"] = {f"{n}x{f:g}": field_case(model, plant_overrides(preset, n, f)) for n, f in PLANT_CASES}
    json.dump(doc, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
