"""The ``vibctl`` command line (DESIGN section 4).

    vibctl simulate  --preset P --scenario S --controller C [--duration T] [--seed N] --out DIR
    vibctl compare   --preset P --scenario S --controllers C1,C2,... --out DIR
    vibctl linearize --preset P [--controller C] [--conditions ideal|field] --json

``simulate`` and ``compare`` also take ``--conditions ideal|field``, ``--plant-set NAME=VALUE``,
``--sensor NAME=VALUE`` and ``--fault SPEC`` (all repeatable but the first).
    vibctl bench     --out DIR [--quick]
    vibctl export    --preset P --controller C [--conditions field] [--check] --out DIR
    vibctl sweep     --preset P --scenario S --controllers C1,C2 [--vary NAME=LO:HI:N ...] --out DIR

Every command takes ``--set NAME=VALUE`` (repeatable) and ``--json``.  Bad input
exits with status 2 and one line on stderr naming the offending item.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["main"]


class UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, status 2
        raise UsageError(f"{self.prog}: {message}")


def _common(p):
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override a parameter (repeatable), e.g. F3.K=1.1e7 or E_s=1.2e11")
    p.add_argument("--json", action="store_true", help="machine-readable result on stdout")
    p.add_argument("--strip-grade", default=None, metavar="NAME",
                   help="strip steel grade of the rolling-force model (SPA-H, SPHC; default: the preset's)")


def _field(p, faults=True):
    """Conditions, model mismatch, sensors and faults (DESIGN section 6)."""
    p.add_argument("--conditions", choices=("ideal", "field"), default="ideal",
                   help="ideal: true state/schedule, no delays; field: what a drive has")
    if not faults:
        return
    p.add_argument("--plant-set", action="append", default=[], metavar="NAME=VALUE",
                   help="change a parameter in the plant only (model mismatch; repeatable)")
    p.add_argument("--sensor", action="append", default=[], metavar="NAME=VALUE",
                   help="a SensorModel field, e.g. omega_noise=0.01 or delay_steps=2 (repeatable)")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="KIND:SIGNAL@T0[+DURATION][=VALUE], e.g. spike:F3.omega_M@5.0=1000 (repeatable)")


def _parser():
    ap = _Parser(prog="vibctl", description="vibration-suppression controllers for hot strip mills")
    sub = ap.add_subparsers(dest="cmd", required=True, parser_class=_Parser)
    s = sub.add_parser("simulate", help="one closed-loop run on the nonlinear plant")
    s.add_argument("--preset", required=True)
    s.add_argument("--scenario", required=True)
    s.add_argument("--controller", default="pi")
    s.add_argument("--duration", type=float, default=None, help="s")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--dt", type=float, default=1e-3, help="controller sample time, s")
    s.add_argument("--out", required=True)
    s.add_argument("--no-plots", action="store_true")
    _field(s)
    _common(s)
    c = sub.add_parser("compare", help="several controllers on the same run, with a report")
    c.add_argument("--preset", required=True)
    c.add_argument("--scenario", required=True)
    c.add_argument("--controllers", required=True, help="comma-separated names")
    c.add_argument("--duration", type=float, default=None)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--dt", type=float, default=1e-3)
    c.add_argument("--out", required=True)
    _field(c)
    _common(c)
    lz = sub.add_parser("linearize", help="trim, linearize, modes")
    lz.add_argument("--preset", required=True)
    lz.add_argument("--controller", default=None)
    lz.add_argument("--scenario", default="steady", help="operating configuration (initial schedule)")
    lz.add_argument("--dt", type=float, default=1e-3)
    _field(lz, faults=False)
    _common(lz)
    w = sub.add_parser("sweep", help="robustness study on Dask: grid / Monte Carlo over plant parameters")
    w.add_argument("--preset", required=True)
    w.add_argument("--scenario", required=True)
    w.add_argument("--controllers", required=True, help="comma-separated names")
    w.add_argument("--vary", action="append", default=[], metavar="NAME=LO:HI:N",
                   help="plant factor grid (design nominal); several: full factorial")
    w.add_argument("--vary-design", action="append", default=[], metavar="NAME=LO:HI:N",
                   help="factor grid on the design model and the plant")
    w.add_argument("--draw", action="append", default=[], metavar="NAME=normal:MEAN:SD|uniform:LO:HI")
    w.add_argument("--draws", type=int, default=0, help="Monte Carlo draws")
    w.add_argument("--seed", type=int, default=0, help="draw and sensor-noise seed")
    w.add_argument("--duration", type=float, default=None, help="s")
    w.add_argument("--dt", type=float, default=1e-3)
    w.add_argument("--baseline", default=None, help="ratio denominator (default pi when swept)")
    w.add_argument("--pass-ratio", type=float, default=0.5, help="report: pass when ratio <= this")
    w.add_argument("--workers", type=int, default=None, help="LocalCluster processes (default CPU count)")
    w.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT", help="join an existing cluster")
    w.add_argument("--retry-failed", action="store_true")
    w.add_argument("--no-codegen", action="store_true", help="interpreted CasADi on the workers")
    w.add_argument("--out", required=True)
    _field(w)
    _common(w)
    b = sub.add_parser("bench", help="benchmark suite -> DIR/bench.json")
    b.add_argument("--out", required=True)
    b.add_argument("--quick", action="store_true")
    _common(b)
    e = sub.add_parser("export", help="the designed controller as self-contained C99 (+ closed-loop check)")
    e.add_argument("--preset", required=True)
    e.add_argument("--controller", required=True)
    e.add_argument("--conditions", default="ideal", choices=("ideal", "field"))
    e.add_argument("--scenario", default="tail-out", help="pass the controller is set up for (and checked on)")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--dt", type=float, default=1e-3)
    e.add_argument("--check", action="store_true", help="compile, run against the Python design -> DIR/check.json")
    e.add_argument("--out", required=True)
    _common(e)
    return ap


def _model(preset: str, sets, strip_grade=None):
    from .model import build_model
    from .params import parse_overrides
    from .presets import load_preset

    ov = parse_overrides(sets)
    if strip_grade is not None:
        ov["strip_grade"] = strip_grade
    return build_model(load_preset(preset, ov))


def _field_kw(a) -> dict:
    """simulate() keywords of the field options, checked before any run (bad values: ParameterError)."""
    from .faults import parse_faults
    from .params import ParameterError, parse_overrides
    from .sensors import sensor_model

    def parsed(items, opt):
        try:
            return parse_overrides(items)
        except ParameterError as e:
            raise ParameterError(str(e).replace("--set", opt, 1)) from None

    sensors = parsed(a.sensor, "--sensor")
    sensor_model(a.conditions, sensors)
    return {"conditions": a.conditions, "plant_overrides": parsed(a.plant_set, "--plant-set"), "sensors": sensors,
            "faults": parse_faults(a.fault)}


def _checked_model(a, fkw):
    from .simulate import plant_model

    model = _model(a.preset, a.set, a.strip_grade)
    plant_model(model, fkw["plant_overrides"])  # a bad --plant-set fails before any run
    return model


def _run(model, scenario_name, controller_name, duration, seed, dt, fkw=None, sets=()):
    from .params import parse_overrides
    from .registry import make_controller
    from .scenarios import get_scenario
    from .simulate import simulate

    sc = get_scenario(scenario_name)
    ctrl, est = make_controller(controller_name)
    r = simulate(model, sc, ctrl, estimator=est, dt=dt, duration=duration, seed=seed, **(fkw or {}))
    r.overrides = parse_overrides(sets)
    return r


def _write_run(result, out: Path, plots: bool = True) -> dict:
    from .io import save_figure, write_json, write_timeseries_csv
    from .metrics import compute_metrics

    m = compute_metrics(result)
    write_timeseries_csv(out / "timeseries.csv", result)
    if plots:
        from .plotting import plot_result, plot_spectrum

        save_figure(plot_result(result, signals=("shaft_torque", "omega_L", "omega_M", "motor_torque")),
                    out / "timeseries.png")
        if result.t.size >= 256:  # a run that ended early may be too short for a spectrum
            stand = result.model.mill.pivot
            save_figure(plot_spectrum({result.controller: result}, stand=stand), out / "spectrum.png")
    write_json(out / "metrics.json", m)
    return m


def cmd_simulate(a):
    fkw = _field_kw(a)
    model = _checked_model(a, fkw)
    r = _run(model, a.scenario, a.controller, a.duration, a.seed, a.dt, fkw, a.set)
    m = _write_run(r, Path(a.out), plots=not a.no_plots)
    if a.json:
        from .io import to_jsonable

        print(json.dumps(to_jsonable(m)))
    else:
        print(f"{a.preset} {a.scenario} {a.controller} ({a.conditions}): status {m['status']} -> {a.out}")
    return 0


def cmd_compare(a):
    from .io import to_jsonable, write_json
    from .registry import make_controller

    names = [n.strip() for n in a.controllers.split(",") if n.strip()]
    if not names:
        raise UsageError("vibctl compare: --controllers needs at least one name")
    for n in names:
        make_controller(n)  # validate all names before any run
    fkw = _field_kw(a)
    model = _checked_model(a, fkw)
    out = Path(a.out)
    results, metrics = {}, {}
    for n in names:
        r = _run(model, a.scenario, n, a.duration, a.seed, a.dt, fkw, a.set)
        metrics[n] = _write_run(r, out / n)
        results[n] = r
    doc = {"preset": a.preset, "scenario": a.scenario, "conditions": a.conditions, "controllers": metrics}
    from .report import write_report

    write_report(out, results, metrics)
    write_json(out / "metrics.json", doc)
    if a.json:
        print(json.dumps(to_jsonable(doc)))
    else:
        print(f"compared {', '.join(names)} on {a.preset}/{a.scenario} -> {out / 'report.html'}")
    return 0


def cmd_linearize(a):
    from .io import to_jsonable

    from .analysis import linearize_document

    model = _model(a.preset, a.set, a.strip_grade)
    doc = linearize_document(model, a.scenario, a.controller, a.dt, conditions=a.conditions)
    if a.json:
        print(json.dumps(to_jsonable(doc)))
    else:
        for s, v in doc["trim"]["stands"].items():
            print(f"{s}: P = {v['rolling_force_N'] / 1e6:.2f} MN, T_shaft = {v['shaft_torque_Nm'] / 1e6:.3f} MN m, "
                  f"w_L = {v['omega_L_rad_s']:.3f} rad/s")
        for m in doc["modes"]:
            if 5 <= m["freq_hz"] <= 60:
                print(f"mode {m['freq_hz']:7.2f} Hz  zeta {m['zeta']:6.3f}  {m['stand']}")
    return 0


def cmd_bench(a):
    from .benchmarks import run_benchmarks
    from .io import to_jsonable

    doc = run_benchmarks(Path(a.out), quick=a.quick)
    print(json.dumps(to_jsonable(doc)) if a.json else f"benchmarks -> {Path(a.out) / 'bench.json'}")
    return 0


def cmd_export(a):
    from .export import check_export, export_controller
    from .export.writer import check_out_dir, validate_request
    from .io import to_jsonable
    from .scenarios import get_scenario

    validate_request(a.controller, a.conditions)
    get_scenario(a.scenario)
    out = check_out_dir(a.out)
    model = _model(a.preset, a.set, a.strip_grade)
    meta = export_controller(model, a.controller, out, preset=a.preset, scenario=a.scenario, dt=a.dt,
                             conditions=a.conditions)
    doc = {"export": meta}
    if a.check:
        doc["check"] = check_export(out, model, scenario=a.scenario, seed=a.seed, conditions=a.conditions)
    if a.json:
        print(json.dumps(to_jsonable(doc)))
    else:
        msg = f"{a.controller} -> {out / (meta['name'] + '.c')}"
        if a.check:
            c = doc["check"]
            msg += (f"; check: max |u_C - u_py| {c['max_abs_diff_u']:.3g} N m, C step {c['c_step_us_median']:.1f} us "
                    f"median, {c['state_bytes']} bytes")
        print(msg)
    if a.check and not doc["check"]["within_tolerance"]:
        c = doc["check"]
        print(f"vibctl export: check failed: max |u_C - u_py| {c['max_abs_diff_u']:.3g} N m > "
              f"{c['tolerance_Nm']:.3g} N m (see {out / 'check.json'})", file=sys.stderr)
        return 1
    return 0


def cmd_sweep(a):
    from .study import sweep_command

    return sweep_command(a)


def main(argv=None) -> int:
    from .params import ParameterError
    from .trim import TrimError

    try:
        a = _parser().parse_args(argv)
        return {"simulate": cmd_simulate, "compare": cmd_compare, "linearize": cmd_linearize,
                "bench": cmd_bench, "export": cmd_export, "sweep": cmd_sweep}[a.cmd](a)
    except (UsageError, ParameterError, TrimError) as e:
        print(f"vibctl: error: {e}".replace("vibctl: error: vibctl", "vibctl"), file=sys.stderr)
        return 2
    except SystemExit as e:  # --help
        return int(e.code or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
