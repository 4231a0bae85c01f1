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
* strip break: ``break:F3-F4@5.3``, the strip between F3 and F4 parts at 5.3 s (that gap's tension
  is lost mid-pass while both stands keep rolling), on top of the tail-out: detected from the tension
  load cell while both hot-metal detectors see metal, the designs rescheduled on the configuration
  without that gap;
* stalled stand: ``torque_limit:F3@3.9=0.15``, F3 held at 15 % of its torque limit from 3.9 s
  while F4 pulls: the F3-F4 tension climbs past the strip's strength (``F3-F4.sigma_tear``,
  280 MPa) and the strip tears by itself (a ``strip_break`` event with ``cause`` ``strip_tear``);
* actuator saturation: the plant's F3 torque limit at 1.05 x its trim motor torque for the
  whole run (the design believes the nominal limit), so every damping trim beyond 5 % saturates;
* spindle backlash on the plant only: ``F3.backlash_rad`` = 1 mrad and 5 mrad;
* hot-metal-detector lag at either end of its spread (every switching 5 ms, or 20 ms, late; the
  detection back-dates by the nominal 10 ms): ``--sensor hmd_lag_min_s=... hmd_lag_max_s=...``
  (every other case draws the lag per event in 5-20 ms, the field default);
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
from pathlib import Path

import numpy as np

from vibctl.plant.params import ParameterError
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import STATUS_SEVERITY
from vibctl.studies.sweep import StudySpec, build_cases, run_study

DESIGNS = ("lqr-drive+ekf", "lqr-tension+ekf", "lqr-combined+ekf", "nmpc-drive+ekf", "nmpc-tension+ekf")
FAULTS = ("spike:F3.omega_M@5.0=1000", "dropout:F3.motor_torque@5.0+0.1", "stuck:F3.omega_M@5.0+0.5",
          "bias:F3.motor_torque@5.0=5e4", "gain:F3.motor_torque@5.0=0.9", "torque_limit:F3@5.0=0.5",
          "lag:F3@5.0=4", "break:F3-F4@5.3", "torque_limit:F3@3.9=0.15")
# plant-only changes: label -> plant overrides (None: the saturation case, from the trim)
PLANT_CASES = {"saturation": None, "backlash:F3.backlash_rad=0.001": {"F3.backlash_rad": 1e-3},
               "backlash:F3.backlash_rad=0.005": {"F3.backlash_rad": 5e-3}}
# sensor changes: label -> sensor model fields
SENSOR_CASES = {"hmd_lag:5ms": {"hmd_lag_min_s": 0.005, "hmd_lag_max_s": 0.005},
                "hmd_lag:20ms": {"hmd_lag_min_s": 0.020, "hmd_lag_max_s": 0.020}}
PRESET, SCENARIO = "csp-f2-f4", "tail-out"
SATURATION_MARGIN = 1.05  # plant torque limit / trim motor torque
TIME_BUDGET_S = 2e-5
METRIC = "after.F3.shaft_torque_osc_rms_Nm"


def _trim_motor_torque() -> float:
    from vibctl.plant.model import build_model
    from vibctl.plant.presets import load_preset
    from vibctl.plant.trim import trim

    m = build_model(load_preset(PRESET))
    return float(trim(m, get_scenario(SCENARIO).initial_schedule(m)).outputs["F3.motor_torque"])


def campaign_cases(designs=DESIGNS, faults=FAULTS, plant_cases=PLANT_CASES, sensor_cases=SENSOR_CASES,
                   timeout=True, duration=None):
    """(cases, labels): the campaign as study cases, each labelled by its fault.

    Parameters
    ----------
    designs : the ``+ekf`` designs (``pi`` runs besides, the baseline).
    faults : fault specs, one run per spec.
    plant_cases : label -> plant overrides (``saturation``: None, from the trim).
    sensor_cases : label -> sensor model fields.
    timeout : add the solver time-out of the NMPC designs.
    duration : run length in s (None: the scenario's 2 s).
    """
    from vibctl.registry import make_controller

    ctrls = ["pi", *designs]
    groups = []  # (label, cases)
    kw = dict(conditions="field", duration=duration)
    fs = build_cases(StudySpec(PRESET, SCENARIO, ctrls, fault_sets=[(), *[(f,) for f in faults]], **kw))
    for c in fs:
        groups.append((c.faults[0] if c.faults else "none", c))
    for label, po in plant_cases.items():
        if po is None:
            tm = SATURATION_MARGIN * _trim_motor_torque()
            label, po = f"saturation:F3.T_M_max={tm:.4g}", {"F3.T_M_max": tm}
        for c in build_cases(StudySpec(PRESET, SCENARIO, ctrls, plant_overrides=po, **kw)):
            groups.append((label, c))
    for label, sm in sensor_cases.items():
        for c in build_cases(StudySpec(PRESET, SCENARIO, ctrls, sensors=sm, **kw)):
            groups.append((label, c))
    specs = []
    for d in designs if timeout else ():
        if d.startswith("nmpc-"):
            spec = f"{d}:time_budget={TIME_BUDGET_S:g}"
            try:
                make_controller(spec)
            except ParameterError as e:
                print(f"solver time-out on {d} not run: {e}", file=sys.stderr)
                continue
            specs.append(spec)
    if specs:
        for c in build_cases(StudySpec(PRESET, SCENARIO, ["pi", *specs], **kw)):
            if c.controller != "pi":
                groups.append((f"solver_timeout:time_budget={TIME_BUDGET_S:g}", c))
    return [c for _, c in groups], {c.key: lab for lab, c in groups}


def target_misses(rows) -> list[str]:
    """The campaign's targets missed by ``rows`` (flat rows of :func:`vibctl.studies.sweep.run_case`, or
    the study table's records): an error, a non-finite command (``controller_failures``), a run that
    left the plant non-finite, or a status that is neither ``ok`` nor named (:data:`STATUS_SEVERITY`)."""
    named = {"ok", *STATUS_SEVERITY}
    out = []
    for r in rows:
        who = f"{r.get('controller', '?')} / {r.get('faults', '') or 'no fault'}"
        st = r.get("status")
        if st == "error":
            out.append(f"{who}: error {r.get('error', '')}")
        elif st == "non_finite_state":
            out.append(f"{who}: the plant went non-finite")
        elif st not in named:
            out.append(f"{who}: status {st!r} is not a named one")
        cf = r.get("controller_failures", 0)
        if cf == cf and cf:  # (NaN: no figure)
            out.append(f"{who}: {int(cf)} non-finite or failed commands")
    return out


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


def markdown_table(doc) -> str:
    """The worst degradation per fault as a Markdown table (docs/field-conditions.md)."""
    lines = ["| fault | runs: status | worst degradation (design) | worst ratio to `pi` |", "|---|---|---|---|"]
    for f, v in doc["per_fault"].items():
        st = ", ".join(f"`{k}` {n}" for k, n in v["status"].items())
        wd = "–" if v["worst_degradation"] is None else f"{v['worst_degradation']:.2f} (`{v['worst_design']}`)"
        wr = "–" if v["ratio_to_pi_worst"] is None else f"{v['ratio_to_pi_worst']:.2f}"
        lines.append(f"| `{f}` | {st} | {wd} | {wr} |")
    return "\n".join(lines)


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
    print()
    print(markdown_table(doc))
    # the campaign's targets: no error, no non-finite command, no run that left the plant non-finite
    broken = doc["runs_error"] + doc["non_finite_commands"] + doc["runs_non_finite_state"]
    if broken:
        print(f"targets missed: {doc['runs_error']} errors, {doc['non_finite_commands']} non-finite commands, "
              f"{doc['runs_non_finite_state']} runs ending non_finite_state")
    return 1 if broken else 0


if __name__ == "__main__":
    raise SystemExit(main())
