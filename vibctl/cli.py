"""The ``vibctl`` command line (see docs/contract.md).

    vibctl simulate  --preset P --scenario S --controller C [--duration T] [--seed N] --out DIR
    vibctl compare   --preset P --scenario S --controllers C1,C2,... --out DIR
    vibctl linearize --preset P [--controller C] [--at TIME] [--conditions ideal|field] --json
    vibctl bench     --out DIR [--quick]
    vibctl export    --preset P --controller C [--conditions field] [--check] --out DIR
    vibctl sweep     --preset P --scenario S --controllers C1,C2 [--vary NAME=LO:HI:N ...] --out DIR
    vibctl record    FILE [--map COLUMN=NAME[*SCALE] ...] [--preset P] [--require NAMES]
    vibctl analyze   RECORD [--preset P] [--map COLUMN=NAME[*SCALE] ...] [--channels NAMES] --out DIR
    vibctl identify  --preset P --records R1 [R2 ...] --fit NAME[,NAME...] [--map ...] --out DIR
    vibctl experiment --preset P --stand S --signal prbs|multisine --amplitude A --band LO:HI --duration T --out DIR
    vibctl preset show NAME --json;  vibctl controllers [NAME];  vibctl --version

``simulate`` and ``compare`` also take ``--conditions ideal|field``, ``--plant-set NAME=VALUE``,
``--sensor NAME=VALUE`` and ``--fault SPEC`` (all repeatable but the first); ``simulate --record
FILE`` (.csv or .parquet) also writes what the data acquisition would record (docs/records.md);
``simulate --experiment DIR`` runs the identification experiment ``vibctl experiment`` wrote
(steady rolling plus its torque-trim injection; docs/identification.md).

Every command takes ``--set NAME=VALUE`` (repeatable) and ``--json``.  Bad input
(and any error writing ``--out``) exits with status 2 and one line on stderr naming
the offending item; Ctrl-C exits with status 130.  ``--out`` is created and checked
writable before any work, and a run's files are staged and moved into place together.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import warnings
from pathlib import Path
from types import SimpleNamespace

from vibctl import __version__, interrupts
from vibctl.io import save_figure, select_signals, StagedOutput, to_jsonable, write_json, write_timeseries
from vibctl.loop.faults import parse_faults
from vibctl.loop.scenarios import get_scenario, scenario_names
from vibctl.plant.params import ParameterError, parse_overrides
from vibctl.plant.presets import load_preset, preset_document, preset_names
from vibctl.progress import progress
from vibctl.registry import CONTROLLER_NAMES, controller_settings, make_controller, split_controller_list

__all__ = ["main"]


class UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, status 2
        raise UsageError(f"{self.prog}: {message}")


def _output(p):
    p.add_argument("--format", choices=["csv", "parquet"], default="csv", help="time-series file format (default csv)")
    p.add_argument("--signals", default=None, metavar="PATTERNS",
                   help="comma-separated glob patterns of the signals to write, e.g. 'F3.*,*.tension' (default all)")


def _common(p):
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override a parameter (repeatable), e.g. F3.K=1.1e7 or E_s=1.2e11")
    p.add_argument("--json", action="store_true", help="machine-readable result on stdout")
    p.add_argument("--strip-grade", default=None, metavar="NAME",
                   help="strip steel grade of the rolling-force model (SPA-H, SPHC; default: the preset's)")


def _field(p, faults=True):
    """Conditions, model mismatch, sensors and faults (see docs/field-conditions.md)."""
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
    p.add_argument("--loop", choices=("auto", "per_sample", "compiled"), default="auto",
                   help="the sample loop: auto (compiled where the run supports it), per_sample (Python per "
                        "sample), compiled (refused where not supported); solver.loop names the one used")


_EPILOG = """examples:
  vibctl simulate --preset csp-f2-f4 --scenario tail-out --controller lqr-drive+ekf:q=0.3 --out out/run
  vibctl compare --preset my_mill.json --scenario bite --controllers pi,lqr-drive,lqr-drive:q=3 --out out/cmp
  vibctl linearize --preset csp-f3 --controller lqr-drive --json
  vibctl preset show csp-f2-f4 --json > my_mill.json"""


def _names_help():
    return (f"presets: {', '.join(preset_names())} or a preset file (.json/.toml); "
            f"scenarios: {', '.join(scenario_names())} or a scenario file; controllers: "
            f"{', '.join(CONTROLLER_NAMES)}, each optionally with settings NAME:KEY=VALUE,... "
            "(`vibctl controllers NAME` lists the keys and defaults)")


_H_PRESET = "shipped preset name or preset file (.json/.toml; `vibctl preset show NAME --json` gives a template)"
_H_SCENARIO = "shipped scenario name or scenario file (.json/.toml; see docs 'Your own mill')"
_H_CONTROLLER = "controller NAME or NAME:KEY=VALUE,... e.g. lqr-drive+ekf:q=0.3,feedforward=0"


def _run_options(p, runs: str, dt_default: str = "1e-3") -> None:
    """Run length, seed, sample time and result folder of ``simulate`` and ``compare``."""
    p.add_argument("--duration", type=float, default=None, help="run length in s (default: the scenario's)")
    p.add_argument("--seed", type=int, default=0, help="sensor-noise seed (default 0)")
    p.add_argument("--dt", type=float, default=None if runs == "run" else 1e-3,
                   help=f"controller sample time, s (default {dt_default})")
    p.add_argument("--out", required=True, help=f"result folder (created; checked writable before the {runs})")


def _parser():
    ap = _Parser(prog="vibctl", description="vibration-suppression controllers for hot strip mills. "
                 + _names_help(), epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--version", action="version", version=f"vibctl {__version__}")
    sub = ap.add_subparsers(dest="cmd", required=True, parser_class=_Parser)
    s = sub.add_parser("simulate", help="one closed-loop run on the nonlinear plant")
    s.add_argument("--preset", required=True, help=_H_PRESET)
    s.add_argument("--scenario", default=None, help=_H_SCENARIO + "; with --experiment the base (default steady)")
    s.add_argument("--controller", default="pi", help=_H_CONTROLLER + " (default: pi)")
    s.add_argument("--experiment", default=None, metavar="DIR",
                   help="play the identification experiment `vibctl experiment` wrote to DIR (steady rolling plus "
                   "its torque-trim injection; docs/identification.md)")
    _run_options(s, "run", dt_default="1e-3, or the experiment's")
    s.add_argument("--no-plots", action="store_true", help="no PNG plots")
    s.add_argument("--record", default=None, metavar="FILE",
                   help="also write the run as the data acquisition records it (.csv or .parquet; docs/records.md)")
    _output(s)
    _field(s)
    _common(s)
    c = sub.add_parser("compare", help="several controllers on the same run, with a report")
    c.add_argument("--preset", required=True, help=_H_PRESET)
    c.add_argument("--scenario", required=True, help=_H_SCENARIO)
    c.add_argument("--controllers", required=True, help="comma-separated controllers, each NAME or "
                   "NAME:KEY=VALUE,... (a setting list ends at the next NAME), e.g. pi,lqr-drive:q=0.3,weights.input=2,nmpc-drive")
    _run_options(c, "runs")
    c.add_argument("--quiet", action="store_true", help="no progress on stderr")
    _output(c)
    _field(c)
    _common(c)
    lz = sub.add_parser("linearize", help="trim, linearize, modes")
    lz.add_argument("--preset", required=True, help=_H_PRESET)
    lz.add_argument("--controller", default=None, help=_H_CONTROLLER + " (default: open loop)")
    lz.add_argument("--scenario", default="steady", help="scenario whose schedule sets the operating point")
    lz.add_argument("--at", type=float, default=None, metavar="TIME",
                    help="scenario clock time (s) of the operating point (default: the scenario's first sample)")
    lz.add_argument("--dt", type=float, default=1e-3, help="controller sample time, s (default 1e-3)")
    _field(lz, faults=False)
    lz.add_argument("--plant-set", action="append", default=[], metavar="NAME=VALUE",
                    help="change a parameter in the plant only: the design's loop on that plant (repeatable)")
    _common(lz)
    w = sub.add_parser("sweep", help="robustness study on Dask: grid / Monte Carlo over plant parameters")
    w.add_argument("--preset", required=True)
    w.add_argument("--scenario", required=True)
    w.add_argument("--controllers", required=True, help="comma-separated names")
    w.add_argument("--vary", action="append", default=[], metavar="NAME=LO:HI:N",
                   help="plant factor grid (design nominal); several: full factorial")
    w.add_argument("--vary-design", action="append", default=[], metavar="NAME=LO:HI:N",
                   help="factor grid on the design model and the plant")
    w.add_argument("--draw", action="append", default=[], metavar="NAME=normal:MEAN:SD|uniform:LO:HI|loguniform:LO:HI",
                   help="a Monte Carlo factor of a plant parameter, or sensor.FIELD (the drawn value of a sensor-model field)")
    w.add_argument("--draws", type=int, default=0, help="Monte Carlo draws")
    w.add_argument("--draw-from", default=None, metavar="FILE",
                   help="draw the parameters an identification determined from its estimate (vibctl identify's "
                   "DIR/identification.json, or DIR), with --draws N")
    w.add_argument("--seed", type=int, default=0, help="draw and sensor-noise seed")
    w.add_argument("--duration", type=float, default=None, help="s")
    w.add_argument("--dt", type=float, default=1e-3)
    w.add_argument("--baseline", default=None, help="ratio denominator (default pi when swept)")
    w.add_argument("--pass-ratio", type=float, default=0.5, help="report: pass when ratio <= this")
    w.add_argument("--workers", type=int, default=None, help="LocalCluster processes (default CPU count)")
    w.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT", help="join an existing cluster")
    w.add_argument("--retry-failed", action="store_true")
    w.add_argument("--no-codegen", action="store_true", help="interpreted CasADi on the workers")
    w.add_argument("--linear", action="store_true",
                   help="no runs: per plant the damping ratio and frequency of the pivot's torsional mode in "
                   "each design's linear closed loop (batched; --workers: threads)")
    w.add_argument("--quiet", action="store_true", help="no progress on stderr")
    w.add_argument("--out", required=True)
    _field(w)
    _common(w)
    b = sub.add_parser("bench", help="benchmark suite -> DIR/bench.json")
    b.add_argument("--out", required=True, help="result folder for bench.json")
    b.add_argument("--quick", action="store_true", help="short runs (smoke test)")
    b.add_argument("--quiet", action="store_true", help="no progress on stderr")
    _common(b)
    e = sub.add_parser("export", help="the designed controller as self-contained C99 (+ closed-loop check)")
    e.add_argument("--preset", required=True)
    e.add_argument("--controller", required=True)
    e.add_argument("--conditions", default="ideal", choices=("ideal", "field"))
    e.add_argument("--scenario", default="tail-out", help="pass the controller is set up for (and checked on)")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--dt", type=float, default=1e-3)
    e.add_argument("--check", action="store_true", help="compile, run against the Python design -> DIR/check.json")
    e.add_argument("--plant-set", action="append", default=[], metavar="NAME=VALUE",
                   help="with --check: change a parameter in the plant only (model mismatch; repeatable)")
    e.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="with --check: a fault in the check's runs, KIND:SIGNAL@T0[+DURATION][=VALUE], "
                        "e.g. torque_limit:F3@5.0=0.5 (repeatable)")
    e.add_argument("--timing-passes", type=int, default=None, metavar="R",
                   help="with --check: passes of the timing run (the C alone in the loop, the same run each "
                        "time); each sample's time is its least over the passes, 1 to 20 (default 3)")
    e.add_argument("--out", required=True)
    _common(e)
    pr = sub.add_parser("preset", help="shipped presets as starting points: preset show NAME --json")
    pr.add_argument("action", choices=["show", "list"])
    pr.add_argument("name", nargs="?", help="preset name or file")
    _common(pr)
    rc = sub.add_parser("record", help="read a measured record (CSV or Parquet) and check it (docs/records.md)")
    rc.add_argument("file", help="record file: column t (s) and channels named as vibctl signals")
    rc.add_argument("--map", action="append", default=[], metavar="COLUMN=NAME[*SCALE]",
                    help="rename a column and scale its unit, e.g. Drehzahl_F3=F3.omega_M*0.10472 (repeatable)")
    rc.add_argument("--require", default="", metavar="NAMES", help="comma-separated channels that must be present")
    rc.add_argument("--preset", default=None, help="check names and units against this preset's trim")
    _common(rc)
    an = sub.add_parser("analyze", help="field analysis of a record: events, modes, damping -> DIR/metrics.json, "
                        "DIR/report.html (docs/analyze.md)")
    an.add_argument("file", help="record file (.csv or .parquet; docs/records.md)")
    an.add_argument("--map", action="append", default=[], metavar="COLUMN=NAME[*SCALE]",
                    help="rename a column and scale its unit (repeatable)")
    an.add_argument("--preset", default=None, help="check the record against this preset and set its torsional "
                    "modes beside the measured ones")
    an.add_argument("--channels", default="", metavar="NAMES",
                    help="comma-separated channels to analyse (default: every S.shaft_torque and S.motor_torque)")
    an.add_argument("--out", required=True, help="result folder (created; checked writable before the analysis)")
    _common(an)
    idf = sub.add_parser("identify", help="grey-box fit of plant parameters to field records -> DIR/identified.json, "
                         "DIR/identification.json, DIR/report.html (docs/identification.md)")
    idf.add_argument("--preset", required=True, help=_H_PRESET + "; the fit starts from its values")
    idf.add_argument("--records", nargs="+", required=True, metavar="FILE",
                     help="field records of steady rolling, at most one bite or tail-out each (.csv or .parquet; "
                     "docs/records.md)")
    idf.add_argument("--fit", required=True, metavar="NAME[,NAME...]",
                     help="the parameters fitted, --set names, e.g. F3.K,F3.J_L,F3.C")
    idf.add_argument("--map", action="append", default=[], metavar="COLUMN=NAME[*SCALE]",
                     help="rename a column and scale its unit (repeatable; every record)")
    idf.add_argument("--channels", default="", metavar="NAMES",
                     help="comma-separated measured channels compared (default: every S.omega_M, S.motor_torque, "
                     "S.shaft_torque, G.tension, G.looper_angle of the record)")
    idf.add_argument("--delay-steps", type=int, default=None, metavar="N",
                     help="samples by which the drive's readings lag the plant (default: the record's, else estimated)")
    idf.add_argument("--out", required=True, help="result folder (created; checked writable before the fit)")
    _common(idf)
    ex = sub.add_parser("experiment", help="an identification experiment: a torque-trim PRBS or multisine within "
                        "the drive's headroom and a twist budget -> DIR/excitation.csv, DIR/experiment.json "
                        "(docs/identification.md)")
    ex.add_argument("--preset", required=True, help=_H_PRESET)
    ex.add_argument("--stand", required=True, help="the stand whose torque trim carries the excitation")
    ex.add_argument("--signal", required=True, choices=("prbs", "multisine"), help="the excitation signal")
    ex.add_argument("--amplitude", required=True, type=float, metavar="A", help="peak torque trim, N m")
    ex.add_argument("--band", required=True, metavar="LO:HI", help="the band excited, Hz, e.g. 5:60")
    ex.add_argument("--duration", required=True, type=float, metavar="T", help="the excitation's length, s")
    ex.add_argument("--dt", type=float, default=None, help="sample time, s (default 1e-3, the controller's)")
    ex.add_argument("--seed", type=int, default=0, help="PRBS register seed (default 0)")
    ex.add_argument("--out", required=True, help="result folder (written whole or not at all)")
    _common(ex)
    co = sub.add_parser("controllers", help="controller names, or one controller's settings and defaults")
    co.add_argument("name", nargs="?", help="controller name, e.g. lqr-drive+ekf")
    _common(co)
    return ap


def _model(preset: str, sets, strip_grade=None):
    from vibctl.plant.model import build_model  # deferred: loads CasADi; --help stays light

    ov = parse_overrides(sets)
    if strip_grade is not None:
        ov["strip_grade"] = strip_grade
    return build_model(load_preset(preset, ov))


def _check_controller(spec: str, conditions: str) -> None:
    """A controller spec that can run under ``conditions`` (ParameterError otherwise)."""
    ctrl, est = make_controller(spec)
    if conditions == "field" and est is None and not getattr(ctrl, "measurement_only", False):
        name, colon, settings = spec.partition(":")
        raise ParameterError(f"{spec} reads the true state; under --conditions field use "
                             f"{name}+ekf{colon}{settings} (or a measurement-only controller: none, pi)")


def _field_kw(a) -> dict:
    """simulate() keywords of the field options, checked before any run (bad values: ParameterError)."""
    from vibctl.loop.sensors import sensor_model  # deferred: loads CasADi; --help stays light

    def parsed(items, opt):
        try:
            return parse_overrides(items)
        except ParameterError as e:
            raise ParameterError(str(e).replace("--set", opt, 1)) from None

    sensors = parsed(a.sensor, "--sensor")
    sensor_model(a.conditions, sensors)
    return {"conditions": a.conditions, "plant_overrides": parsed(a.plant_set, "--plant-set"), "sensors": sensors,
            "faults": parse_faults(a.fault), "loop": getattr(a, "loop", "auto")}


def _checked_model(a, fkw):
    from vibctl.loop.simulate import plant_model  # deferred: loads CasADi; --help stays light

    model = _model(a.preset, a.set, a.strip_grade)
    plant_model(model, fkw["plant_overrides"])  # a bad --plant-set fails before any run
    return model


def _run(model, scenario, controller_name, duration, seed, dt, fkw=None, sets=()):
    from vibctl.loop.simulate import simulate  # deferred: loads CasADi; --help stays light

    ctrl, est = make_controller(controller_name)
    r = simulate(model, scenario, ctrl, estimator=est, dt=dt, duration=duration, seed=seed, **(fkw or {}))
    r.overrides = parse_overrides(sets)
    return r


def _scenario(name, model, a):
    """The scenario, checked with the run's arguments against the model before any work."""
    from vibctl.loop.simulate import check_run_args  # deferred: loads CasADi; --help stays light

    sc = get_scenario(name)
    check_run_args(model, sc, dt=a.dt, duration=a.duration, seed=a.seed, conditions=a.conditions)
    if getattr(a, "signals", None):  # patterns checked against the model's signal names before the run
        names = [*model.output_names, *model.input_names, *(f"{s}.shaft_torque_est" for s in model.stands)]
        select_signals(SimpleNamespace(signals=dict.fromkeys(names)), a.signals)
    return sc


def _write_run(result, out: Path, plots: bool = True, fmt: str = "csv", signals=None) -> dict:
    from vibctl.analysis.metrics import compute_metrics  # deferred: loads scipy; --help stays light

    m = compute_metrics(result)
    write_timeseries(out, result, fmt, signals)
    if plots and result.t.size >= 2:
        from vibctl.reports.plots import plot_result, plot_spectrum  # deferred: matplotlib; --help stays light

        save_figure(plot_result(result, signals=("shaft_torque", "omega_L", "omega_M", "motor_torque")),
                    out / "timeseries.png")
        if result.t.size >= 256:  # a run that ended early may be too short for a spectrum
            stand = result.model.mill.pivot
            save_figure(plot_spectrum({result.controller: result}, stand=stand), out / "spectrum.png")
    write_json(out / "metrics.json", m)
    return m


def _band(text: str) -> tuple[float, float]:
    """``--band LO:HI`` in Hz."""
    lo, colon, hi = text.partition(":")
    try:
        if not colon:
            raise ValueError
        return float(lo), float(hi)
    except ValueError:
        raise UsageError(f"vibctl experiment: --band {text}: expected LO:HI in Hz, e.g. 5:60") from None


def cmd_experiment(a):
    from vibctl.identification.experiment import design_experiment  # deferred: loads CasADi; --help stays light

    band = _band(a.band)
    model = _model(a.preset, a.set, a.strip_grade)
    try:
        exp = design_experiment(model, a.stand, signal=a.signal, amplitude_Nm=a.amplitude, band_Hz=band,
                                duration_s=a.duration, dt=a.dt, seed=a.seed)
    except ParameterError as e:  # the API's parameter names as the command line's options
        text = str(e)
        for api, opt in (("amplitude_Nm=", "--amplitude "), ("band_Hz=", "--band "), ("duration_s=", "--duration "),
                         ("stand=", "--stand "), ("dt=", "--dt "), ("seed=", "--seed "), ("amplitude_Nm", "--amplitude"),
                         ("band_Hz", "--band"), ("duration_s", "--duration")):
            text = text.replace(api, opt)
        raise ParameterError(f"vibctl experiment: {text}") from None
    with StagedOutput(a.out) as st:
        exp.write(st.path)
    doc = exp.document()
    if a.json:
        print(json.dumps(to_jsonable(doc)))
    else:
        c = doc["checks"]
        print(f"{exp.stand} {exp.signal} +-{exp.amplitude_Nm:.4g} N m, {exp.band_Hz[0]:g}-{exp.band_Hz[1]:g} Hz, "
              f"{exp.duration_s:g} s: predicted twist change {c['twist_fraction']:.1%} of the steady twist (budget "
              f"{c['twist_budget']:.0%}), {exp.amplitude_Nm / c['headroom_Nm']:.1%} of the headroom -> "
              f"{Path(a.out) / 'excitation.csv'}")
    return 0


def _experiment_scenario(a):
    """``simulate --experiment DIR``: the experiment's scenario on the base ``--scenario`` (default steady),
    ``a.dt`` set to the experiment's sample time where not given."""
    from vibctl.identification.experiment import load_experiment  # deferred: loads CasADi; --help stays light

    exp = load_experiment(a.experiment)
    if a.dt is None:
        a.dt = exp.dt
    return exp, exp.scenario(a.scenario or "steady")


def cmd_simulate(a):
    _check_controller(a.controller, a.conditions)  # before any work
    if a.scenario is None and a.experiment is None:
        raise UsageError("vibctl simulate: give --scenario NAME (or --experiment DIR)")
    exp = None
    if a.experiment is not None:
        try:
            exp, scenario = _experiment_scenario(a)
        except ParameterError as e:
            raise ParameterError(f"vibctl simulate: --experiment {a.experiment}: {e}") from None
    else:
        scenario = a.scenario
    if a.dt is None:
        a.dt = 1e-3
    if a.record is not None and Path(a.record).suffix.lower() not in (".csv", ".parquet"):
        raise UsageError(f"vibctl simulate: --record {a.record}: a record file ends in .csv or .parquet")
    if a.record is not None and not Path(a.record).resolve().parent.is_dir():
        raise UsageError(f"vibctl simulate: --record {a.record}: no folder {Path(a.record).parent}")
    fkw = _field_kw(a)
    model = _checked_model(a, fkw)
    if exp is not None and exp.preset != model.mill.name:
        raise UsageError(f"vibctl simulate: --experiment {a.experiment} was designed on preset {exp.preset}, not "
                         f"{model.mill.name}; run it with that --preset (a changed plant: --plant-set)")
    sc = _scenario(scenario, model, a)
    with StagedOutput(a.out) as st:
        r = _run(model, sc, a.controller, a.duration, a.seed, a.dt, fkw, a.set)
        m = _write_run(r, st.path, plots=not a.no_plots, fmt=a.format, signals=a.signals)
        if a.record is not None:
            from vibctl.records import simulated_record, write_record  # deferred: --help stays light

            interrupts.check()  # a Ctrl-C swallowed during the run: no record either
            write_record(a.record, simulated_record(r))
    if a.json:
        print(json.dumps(to_jsonable(m)))
    else:
        print(f"{a.preset} {sc.name} {a.controller} ({a.conditions}): status {m['status']} -> {a.out}")
    return 0


def cmd_compare(a):
    names = split_controller_list(a.controllers)
    if not names:
        raise UsageError("vibctl compare: --controllers needs at least one name")
    for n in names:
        _check_controller(n, a.conditions)  # all names and settings before any run
    fkw = _field_kw(a)
    model = _checked_model(a, fkw)
    sc = _scenario(a.scenario, model, a)
    results, metrics = {}, {}
    with StagedOutput(a.out) as st:
        for n in progress(names, desc="compare", quiet=a.quiet):
            r = _run(model, sc, n, a.duration, a.seed, a.dt, fkw, a.set)
            metrics[n] = _write_run(r, st.path / n, fmt=a.format, signals=a.signals)
            results[n] = r
        doc = {"preset": model.mill.name, "scenario": sc.name, "conditions": a.conditions, "controllers": metrics}
        from vibctl.reports.comparison import write_report  # deferred: matplotlib; --help stays light

        write_report(st.path, results, metrics)
        write_json(st.path / "metrics.json", doc)
    if a.json:
        print(json.dumps(to_jsonable(doc)))
    else:
        print(f"compared {', '.join(names)} on {a.preset}/{a.scenario} -> {Path(a.out) / 'report.html'}")
    return 0


def cmd_linearize(a):
    from vibctl.analysis.closed_loop import linearize_document  # deferred: loads CasADi; --help stays light

    from vibctl.loop.simulate import plant_model  # deferred: loads CasADi; --help stays light

    try:
        po = {k: float(v) if v.lower() not in ("none", "null", "model") else v
              for k, v in parse_overrides(a.plant_set).items()}
    except ValueError:
        po = parse_overrides(a.plant_set)  # not a number: apply_overrides names it below
    except ParameterError as err:
        raise ParameterError(str(err).replace("--set", "--plant-set", 1)) from None
    model = _model(a.preset, a.set, a.strip_grade)
    try:
        plant_model(model, po)  # a bad --plant-set fails before any work
    except ParameterError as err:
        raise ParameterError(f"--plant-set: {err}") from None
    doc = linearize_document(model, a.scenario, a.controller, a.dt, at=a.at, conditions=a.conditions,
                             plant_overrides=po or None)
    if a.json:
        print(json.dumps(to_jsonable(doc)))
    else:
        for s, v in doc["trim"]["stands"].items():
            print(f"{s}: P = {v['rolling_force_N'] / 1e6:.2f} MN, T_shaft = {v['shaft_torque_Nm'] / 1e6:.3f} MN m, "
                  f"w_L = {v['omega_L_rad_s']:.3f} rad/s")
        for m in doc["modes"]:
            if 5 <= m["freq_hz"] <= 60:
                print(f"mode {m['freq_hz']:7.2f} Hz  zeta {m['zeta']:6.3f}  {m['stand']}")
        for m in doc.get("drive_train_modes", []):
            print(f"{m['kind']} mode {m['freq_hz']:7.2f} Hz  zeta {m['zeta']:6.3f}  {m['stand']} (plant alone: "
                  f"{m['open_loop_freq_hz']:.2f} Hz, zeta {m['open_loop_zeta']:.3f})")
    return 0


def cmd_bench(a):
    from vibctl.bench import run_benchmarks  # deferred: loads CasADi; --help stays light

    with StagedOutput(a.out) as st:
        doc = run_benchmarks(st.path, quick=a.quick, quiet=a.quiet)
    print(json.dumps(to_jsonable(doc)) if a.json else f"benchmarks -> {Path(a.out) / 'bench.json'}")
    return 0


def cmd_preset(a):
    if a.action == "list" or not a.name:
        print("\n".join(preset_names()))
        return 0
    doc = preset_document(a.name)
    load_preset(a.name)  # a preset file is checked, not only printed
    print(json.dumps(doc, indent=2))
    return 0


def _load_record(a, names: str):
    """The record of ``a.file`` (``--map``, ``--preset``), the channels ``names`` (comma-separated)
    required: ``(record, preset model or None, channels, the loader's warnings)``."""
    from vibctl.records import RecordWarning, load  # deferred: --help stays light

    preset = _model(a.preset, a.set, a.strip_grade) if a.preset else None
    channels = [n.strip() for n in names.split(",") if n.strip()]
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always", RecordWarning)
        rec = load(a.file, a.map, require=channels, preset=preset)
    notes = list(dict.fromkeys(str(w.message) for w in seen if issubclass(w.category, RecordWarning)))
    return rec, preset, channels, notes


def cmd_record(a):
    rec, _, _, notes = _load_record(a, a.require)
    if a.json:
        print(json.dumps(to_jsonable({"file": rec.source, "samples": int(rec.t.size), "dt": rec.dt,
                                      "duration": rec.duration, "channels": list(rec.names),
                                      "map": [list(m) for m in rec.map], "warnings": notes})))
    else:
        print(f"{rec.source}: {rec.t.size} samples at dt={rec.dt:.6g} s ({rec.duration:.6g} s), "
              f"{len(rec.names)} channels: {', '.join(rec.names)}")
    for n in notes:
        print(f"vibctl: warning: {n}", file=sys.stderr)
    return 0


def cmd_analyze(a):
    from vibctl.analysis.field import analyze, check_record  # deferred: loads scipy; --help stays light

    rec, preset, channels, notes = _load_record(a, a.channels)
    check_record(rec, channels)  # before any work
    with StagedOutput(a.out) as st:
        res = analyze(rec, preset=preset, channels=channels or None)
        res.write(st.path)
    doc = res.document
    if a.json:
        print(json.dumps(to_jsonable(doc)))
    else:
        ev = ", ".join(f"{e['event']} {e['stand']} at {e['t']:.3f} s" for e in doc["events"]) or "no event"
        print(f"{rec.source}: {ev} -> {Path(a.out) / 'report.html'}")
    for n in notes:
        print(f"vibctl: warning: {n}", file=sys.stderr)
    return 0


def cmd_identify(a):
    from vibctl.identification.fit import check_fit_request, identify  # deferred: loads CasADi
    from vibctl.records import RecordWarning, load  # deferred: --help stays light

    if a.delay_steps is not None and not 0 <= a.delay_steps <= 100:
        raise UsageError(f"vibctl identify: --delay-steps {a.delay_steps}: valid an integer in [0, 100] (samples)")
    model = _model(a.preset, a.set, a.strip_grade)
    channels = [c.strip() for c in a.channels.split(",") if c.strip()] or None
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always", RecordWarning)
        recs = [load(f, a.map, require=channels or (), preset=model) for f in a.records]
    notes = list(dict.fromkeys(str(w.message) for w in seen if issubclass(w.category, RecordWarning)))
    check_fit_request(model, recs, a.fit, channels)  # before any work
    with StagedOutput(a.out) as st:
        res = identify(model, recs, a.fit, channels, delay_steps=a.delay_steps, check=False)
        res.write(st.path)
    if a.json:
        print(json.dumps(to_jsonable(res.document())))
    else:
        print(res.summary())
        print(f"-> {Path(a.out) / 'identified.json'}, {Path(a.out) / 'report.html'}")
    for n in notes:
        print(f"vibctl: warning: {n}", file=sys.stderr)
    return 0


def cmd_controllers(a):
    if not a.name:
        print("\n".join(CONTROLLER_NAMES))
        return 0
    name = a.name.partition(":")[0]
    st = controller_settings(name)
    if a.json:
        print(json.dumps(to_jsonable({"controller": name, "settings": st}), default=repr))
    else:
        for k, v in st.items():
            print(f"{name}:{k}={v!r}")
    return 0


def _bound_text(c: dict) -> str:
    """The export check's bound that applied, and the numbers behind both bounds (part of one line)."""
    floor = (f"rounding floor {c['rounding_floor_Nm']:.3g} N m" if c.get("rounding_floor_measured")
             else f"no rounding floor: its twin took other discrete decisions, {c['rounding_floor_Nm']:.3g} N m apart"
             if c.get("rounding_floor_split") else "rounding floor not measured")
    return f"bound: {c['tolerance_bound']}; 1e-6 of the limit {c['tolerance_of_limit_Nm']:.3g} N m, {floor}"


def _step_tail_text(c: dict) -> str:
    """The C step's tail beside its median (part of one line): p99.9 and max of the timed steps (each
    sample's least over the timing passes), the first pass's max, and the largest step's work without
    the machine's interruptions where the check measured it (NMPC)."""
    text = f", p99.9 {c['c_step_us_p999']:.1f} us, max {c['c_step_us_max']:.1f} us" if "c_step_us_p999" in c else ""
    notes = []
    if c.get("c_step_us_max_raw") is not None and c.get("c_timing_passes_used", 1) > 1:
        notes.append(f"least of {c['c_timing_passes_used']} passes; one pass: max {c['c_step_us_max_raw']:.1f} us")
    if c.get("c_work_us_max") is not None:
        notes.append(f"work alone: max {c['c_work_us_max']:.1f} us")
    return text + (f" ({'; '.join(notes)})" if notes else "")


def cmd_export(a):
    from vibctl.export import check_export, export_controller  # deferred: loads CasADi; --help stays light
    from vibctl.export.writer import check_out_dir, validate_request  # deferred: loads CasADi; --help stays light
    from vibctl.loop.simulate import plant_model  # deferred: loads CasADi; --help stays light
    from vibctl.export.folder import earlier_export_files  # deferred: as above
    from vibctl.export.check import TIMING_PASSES, TIMING_PASSES_MAX  # deferred: as above

    validate_request(a.controller, a.conditions)
    if a.timing_passes is not None and not 1 <= a.timing_passes <= TIMING_PASSES_MAX:
        raise UsageError(f"vibctl export: --timing-passes {a.timing_passes}: valid an integer in "
                         f"[1, {TIMING_PASSES_MAX}] (passes of the check's timing run)")
    if a.timing_passes is not None and not a.check:
        raise UsageError("vibctl export: --timing-passes sets the check's timing run; add --check or drop "
                         "--timing-passes")
    get_scenario(a.scenario)
    try:
        po = parse_overrides(a.plant_set)
    except ParameterError as err:
        raise ParameterError(str(err).replace("--set", "--plant-set", 1)) from None
    out = check_out_dir(a.out)
    model = _model(a.preset, a.set, a.strip_grade)
    plant_model(model, po)  # a bad --plant-set fails before the export
    if po and not a.check:
        raise UsageError("vibctl export: --plant-set changes the plant of the check only; add --check or drop "
                         "--plant-set")
    faults = parse_faults(a.fault)
    if faults and not a.check:
        raise UsageError("vibctl export: --fault acts in the runs of the check only; add --check or drop --fault")
    if faults:  # a fault on an unknown signal or outside the run fails before the export
        from vibctl.loop.faults import FaultInjector  # deferred: as above
        from vibctl.loop.sensors import measurement_names  # deferred: as above

        FaultInjector(faults, model, measurement_names(model), get_scenario(a.scenario).times(a.dt))
    with StagedOutput(out, previous=earlier_export_files) as st:  # replaces an earlier export whole
        meta = export_controller(model, a.controller, st.path, preset=a.preset, scenario=a.scenario, dt=a.dt,
                                 conditions=a.conditions)
        doc = {"export": meta}
        if a.check:
            doc["check"] = check_export(st.path, model, scenario=a.scenario, seed=a.seed, conditions=a.conditions,
                                        plant_overrides=po or None, faults=faults,
                                        timing_passes=TIMING_PASSES if a.timing_passes is None else a.timing_passes)
    if a.json:
        print(json.dumps(to_jsonable(doc)))
    else:
        msg = f"{a.controller} -> {out / (meta['name'] + '.c')}"
        if a.check:
            c = doc["check"]
            msg += (f"; check: max |u_C - u_py| {c['max_abs_diff_u']:.3g} N m "
                    f"{'<=' if c['within_tolerance'] else '>'} {c['tolerance_Nm']:.3g} N m ({_bound_text(c)}), "
                    f"C step {c['c_step_us_median']:.1f} us median{_step_tail_text(c)}, {c['state_bytes']} bytes")
        print(msg)
    if a.check and not doc["check"]["within_tolerance"]:
        c = doc["check"]
        where = (f" on {c['samples_beyond_tolerance']} of {c['samples']} samples, the largest at "
                 f"t = {c['max_abs_diff_u_t_s']:.4g} s" if c.get("max_abs_diff_u_t_s") is not None else "")
        print(f"vibctl export: check failed: max |u_C - u_py| {c['max_abs_diff_u']:.3g} N m > "
              f"{c['tolerance_Nm']:.3g} N m{where} ({_bound_text(c)}) (see {out / 'check.json'})", file=sys.stderr)
        return 1
    return 0


def cmd_sweep(a):
    from vibctl.studies.sweep import sweep_command  # deferred: loads CasADi; --help stays light

    return sweep_command(a)


def _one_line_warnings() -> list[str]:
    """Inside ``warnings.catch_warnings()``: the texts of the run-span warnings, once each, for one
    line each on stderr once the command has run (bad input is then the only line)."""
    from vibctl.loop.scenarios import RunSpanWarning

    shown, default = [], warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        if not issubclass(category, RunSpanWarning):
            return default(message, category, filename, lineno, file, line)
        if str(message) not in shown:
            shown.append(str(message))

    warnings.simplefilter("always", RunSpanWarning)
    warnings.showwarning = show
    return shown


def _interrupted() -> int:
    print("vibctl: interrupted", file=sys.stderr)
    return 130


def main(argv=None) -> int:
    try:
        from vibctl.plant.trim import TrimError  # deferred: loads CasADi, kept out of `import vibctl.cli`
    except KeyboardInterrupt:  # Ctrl-C while CasADi loads, before the handler below is installed
        return _interrupted()

    previous = interrupts.install()  # Ctrl-C noted where CasADi swallows or converts it (vibctl.interrupts)
    try:
        a = _parser().parse_args(argv)
        if getattr(a, "out", None) is not None and not a.out.strip():
            raise UsageError(f"vibctl {a.cmd}: --out is empty; name a result folder, e.g. --out out/run")
        with warnings.catch_warnings():
            notes = _one_line_warnings()
            rc = {"simulate": cmd_simulate, "compare": cmd_compare, "linearize": cmd_linearize,
                  "bench": cmd_bench, "export": cmd_export, "sweep": cmd_sweep, "preset": cmd_preset,
                  "controllers": cmd_controllers, "record": cmd_record,
                  "analyze": cmd_analyze, "experiment": cmd_experiment, "identify": cmd_identify}[a.cmd](a)
        interrupts.check()
        for n in notes:
            print(f"vibctl: warning: {n}", file=sys.stderr)
        return rc
    except (UsageError, ParameterError, TrimError) as e:
        if interrupts.interrupted():  # e.g. a native build cut short by the Ctrl-C
            return _interrupted()
        print(f"vibctl: error: {e}".replace("vibctl: error: vibctl", "vibctl"), file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader of the output left (e.g. `vibctl controllers | head -1`): nothing to say
        _quiet_stdout()
        return 141  # as a command ended by SIGPIPE
    except OSError as e:  # --out, preset files, caches: one line naming the file
        if interrupts.interrupted():
            return _interrupted()
        where = f" {e.filename}" if getattr(e, "filename", None) else ""
        print(f"vibctl: error:{where} {e.strerror or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return _interrupted()
    except SystemExit as e:  # --help, --version
        return int(e.code or 0)
    except Exception:  # an interrupt CasADi turned into a RuntimeError or SystemError
        if not interrupts.interrupted():
            raise
        return _interrupted()
    finally:
        interrupts.restore(previous)


def _quiet_stdout() -> None:
    """Point standard output at the null device: what is still buffered for a reader that left is dropped
    (Python would otherwise report the broken pipe again when it flushes at exit)."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # no file descriptor behind sys.stdout (e.g. captured)
        pass


def console_main() -> None:
    """The ``vibctl`` command (and ``python -m vibctl``): :func:`main` on the command line, exit with
    its status.

    After Ctrl-C (status 130) the process leaves at once with that status: CPython would otherwise
    exit by SIGINT itself (status -2 to the caller) where the interrupt arrived inside code run by
    ``exec`` from a string, as ``dataclasses`` does while a module imports, although vibctl
    handled it (measured: 1 in 15 interrupts right after ``--out`` was created, none since).
    """
    code = main()
    if code == 130:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(130)
    sys.exit(code)


if __name__ == "__main__":  # pragma: no cover
    console_main()
