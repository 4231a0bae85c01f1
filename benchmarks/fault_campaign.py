"""Fault campaign: every fault kind on every output-feedback (+ekf) design, as one study.

    python benchmarks/fault_campaign.py --out DIR [--workers N] [--quick]

Preset ``csp-f2-f4``, scenario ``tail-out`` (the tail leaves F2 at 4.78 s; run 3.78-5.78 s),
``--conditions field``.  Per design (``lqr-drive+ekf``, ``lqr-tension+ekf``, ``lqr-combined+ekf``,
``nmpc-drive+ekf``, ``nmpc-tension+ekf``) and for the ``pi`` baseline:

* no fault (the reference of the degradation);
* each fault kind of docs/field-conditions.md at 5.0 s: ``spike:F3.omega_M@5.0=1000``,
  ``dropout:F3.motor_torque@5.0+0.1``, ``stuck:F3.omega_M@5.0+0.5``,
  ``bias:F3.motor_torque@5.0=5e4``, ``gain:F3.motor_torque@5.0=0.9``, ``torque_limit:F3@5.0=0.5``,
  ``lag:F3@5.0=4``;
* strip break: the strip between F3 and F4 breaks at 5.3 s (that gap's tension is lost mid-pass,
  the looper feedforward with it), on top of the tail-out;
* actuator saturation: the plant's F3 torque limit at 1.05 x its trim motor torque for the
  whole run (the design believes the nominal limit), so every damping trim beyond 5 % saturates;
* solver time-out (NMPC designs): ``time_budget`` 20 us per sample, below any real step, so
  every late step falls back to the shifted plan (``NAME:time_budget=...`` controller setting).

Reported (``DIR/campaign.json``, and the study's ``results.*``/``report.html``): faults tried,
runs ending ``ok`` or with a named status, non-finite commands (the simulator's
``controller_failures``: non-finite or wrong-shape commands and exceptions; must be 0), and per
fault the worst degradation: the F3 shaft-torque oscillation RMS after the event over the same
design's no-fault run.

The exit status is 1 when a target is missed: an error, a non-finite command or a run that left the
plant non-finite.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vibctl.plant.params import ParameterError
from vibctl.loop.scenarios import Scenario, get_scenario
from vibctl.loop.simulate import STATUS_SEVERITY
from vibctl.studies.sweep import StudySpec, build_cases, run_study

DESIGNS = ("lqr-drive+ekf", "lqr-tension+ekf", "lqr-combined+ekf", "nmpc-drive+ekf", "nmpc-tension+ekf")
FAULTS = ("spike:F3.omega_M@5.0=1000", "dropout:F3.motor_torque@5.0+0.1", "stuck:F3.omega_M@5.0+0.5",
          "bias:F3.motor_torque@5.0=5e4", "gain:F3.motor_torque@5.0=0.9", "torque_limit:F3@5.0=0.5",
          "lag:F3@5.0=4")
PRESET, SCENARIO = "csp-f2-f4", "tail-out"
SATURATION_MARGIN = 1.05  # plant torque limit / trim motor torque
TIME_BUDGET_S = 2e-5
METRIC = "after.F3.shaft_torque_osc_rms_Nm"


@dataclass(frozen=True)
class StripBreak(Scenario):
    """``base`` with the strip of ``gap`` broken at ``break_s`` (its tension and looper feedforward gone)."""

    base: Scenario | None = None
    gap: str = "F3-F4"
    break_s: float = 5.3

    def schedule(self, model, t):
        P = self.base.schedule(model, t)
        intact = (np.atleast_1d(np.asarray(t, dtype=float)) < self.break_s).astype(float)
        for sig in ("present", "looper_ff"):
            P[model.schedule_index(f"{self.gap}.{sig}")] *= intact
        return P


def strip_break(gap="F3-F4", break_s=5.3) -> StripBreak:
    b = get_scenario(SCENARIO)
    return StripBreak(name="tail-out+strip-break", description=f"{b.description}; strip {gap} breaks at {break_s} s",
                      t_start=b.t_start, duration=b.duration, event_s=b.event_s, excitation=b.excitation,
                      base=b, gap=gap, break_s=break_s)


def _trim_motor_torque() -> float:
    from vibctl.plant.model import build_model
    from vibctl.plant.presets import load_preset
    from vibctl.plant.trim import trim

    m = build_model(load_preset(PRESET))
    return float(trim(m, get_scenario(SCENARIO).initial_schedule(m)).outputs["F3.motor_torque"])


def campaign_cases(designs=DESIGNS, faults=FAULTS):
    """(cases, labels): the campaign as study cases, each labelled by its fault."""
    from vibctl.registry import make_controller

    ctrls = ["pi", *designs]
    groups = []  # (label, cases)
    fs = build_cases(StudySpec(PRESET, SCENARIO, ctrls, conditions="field", fault_sets=[(), *[(f,) for f in faults]]))
    for c in fs:
        groups.append((c.faults[0] if c.faults else "none", c))
    for c in build_cases(StudySpec(PRESET, strip_break(), ctrls, conditions="field")):
        groups.append(("strip_break:F3-F4@5.3", c))
    tm = SATURATION_MARGIN * _trim_motor_torque()
    for c in build_cases(StudySpec(PRESET, SCENARIO, ctrls, conditions="field", plant_overrides={"F3.T_M_max": tm})):
        groups.append((f"saturation:F3.T_M_max={tm:.4g}", c))
    timeout = []
    for d in designs:
        if d.startswith("nmpc-"):
            spec = f"{d}:time_budget={TIME_BUDGET_S:g}"
            try:
                make_controller(spec)
            except ParameterError as e:
                print(f"solver time-out on {d} not run: {e}", file=sys.stderr)
                continue
            timeout.append(spec)
    if timeout:
        for c in build_cases(StudySpec(PRESET, SCENARIO, ["pi", *timeout], conditions="field")):
            if c.controller != "pi":
                groups.append((f"solver_timeout:time_budget={TIME_BUDGET_S:g}", c))
    return [c for _, c in groups], {c.key: lab for lab, c in groups}


def summarize(res, labels) -> dict:
    df = res.table.copy()
    df["fault"] = df["case"].map(labels)
    df["design"] = df["controller"].str.split(":").str[0]
    ref = df[df["fault"] == "none"].set_index("design")[METRIC]
    df["degradation"] = df[METRIC] / df["design"].map(ref)
    per_fault = {}
    for fault, g in df[df["controller"] != "pi"].groupby("fault", sort=False):
        worst = g.loc[g["degradation"].idxmax()] if g["degradation"].notna().any() else g.iloc[0]
        per_fault[fault] = {
            "runs": int(len(g)),
            "status": {str(k): int(v) for k, v in g["status"].value_counts().items() if v},
            "non_finite_commands": int(g.get("controller_failures", 0).fillna(0).sum()),
            "worst_degradation": float(worst["degradation"]) if np.isfinite(worst["degradation"]) else None,
            "worst_design": str(worst["controller"]),
            "ratio_to_pi_worst": float(g["ratio"].max()) if g["ratio"].notna().any() else None,
        }
    named = {"ok", *STATUS_SEVERITY}
    designs = df[df["controller"] != "pi"]
    return {
        "faults_tried": len(per_fault) - ("none" in per_fault),
        "runs": int(len(designs)),
        "runs_ok": int((designs["status"] == "ok").sum()),
        "runs_named_status": int(designs["status"].isin(named - {"ok"}).sum()),
        "runs_error": int((designs["status"] == "error").sum()),
        "runs_non_finite_state": int((designs["status"] == "non_finite_state").sum()),
        "non_finite_commands": int(designs.get("controller_failures", 0).fillna(0).sum()),
        "per_fault": per_fault,
        "errors": designs.loc[designs["status"] == "error", ["controller", "fault", "error"]].to_dict("records"),
        "summary": res.summary,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--quick", action="store_true", help="lqr-drive+ekf and nmpc-drive+ekf only")
    a = ap.parse_args(argv)
    designs = ("lqr-drive+ekf", "nmpc-drive+ekf") if a.quick else DESIGNS
    cases, labels = campaign_cases(designs)
    res = run_study(cases, a.out, workers=a.workers, baseline="pi")
    doc = summarize(res, labels)
    from vibctl.io import write_json

    write_json(Path(a.out) / "campaign.json", doc)
    print(f"faults tried {doc['faults_tried']}, runs {doc['runs']}: ok {doc['runs_ok']}, named status "
          f"{doc['runs_named_status']}, error {doc['runs_error']}; non-finite commands {doc['non_finite_commands']}")
    print(f"{'fault':42s} {'status':46s} {'worst degr.':>11s}  design")
    for f, v in doc["per_fault"].items():
        st = ", ".join(f"{k} {n}" for k, n in v["status"].items())
        wd = "–" if v["worst_degradation"] is None else f"{v['worst_degradation']:.3f}"
        print(f"{f:42s} {st:46s} {wd:>11s}  {v['worst_design']}")
    for e in doc["errors"]:
        print(f"error: {e['controller']} / {e['fault']}: {e['error']}")
    # the campaign's targets: no error, no non-finite command, no run that left the plant non-finite
    broken = doc["runs_error"] + doc["non_finite_commands"] + doc["runs_non_finite_state"]
    if broken:
        print(f"targets missed: {doc['runs_error']} errors, {doc['non_finite_commands']} non-finite commands, "
              f"{doc['runs_non_finite_state']} runs ending non_finite_state")
    return 1 if broken else 0


if __name__ == "__main__":
    raise SystemExit(main())
