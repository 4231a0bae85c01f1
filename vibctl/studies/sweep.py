"""Robustness studies: the same closed-loop case over a grid or random draws, on Dask distributed.

A study is a list of :class:`Case` objects, each a pure function of its inputs (preset, design
overrides, plant overrides, scenario, controller, conditions, faults, sensors, seed, duration,
sample time).  :func:`run_study` ships every case that is not stored yet to a Dask worker
(a :class:`~distributed.LocalCluster` by default, or an existing cluster given by its scheduler
address), where :func:`run_case` builds the design model (cached per worker, so model build and
native-code compilation are paid once per worker and design, not per case), the controller and
estimator, runs :func:`vibctl.loop.simulate.simulate` and returns one flat row of headline metrics.

Nothing is lost: each finished case (a failed one too) is stored atomically as
``DIR/cases/<hash>.json``, keyed by a hash of its inputs, as soon as its result arrives; a rerun
computes only what is missing.  The table of all rows is written as ``DIR/results.parquet`` and
``DIR/results.csv``, the bookkeeping as ``DIR/summary.json`` and the robustness plots as
``DIR/report.html`` (:mod:`vibctl.reports.study`).

Grid factors multiply the plant's value of a parameter (model mismatch: the design stays
nominal); ``vary_design`` factors change the design model as well (an operating-point study).

:func:`linear_study` (``vibctl sweep --linear``) runs no case: per plant of the same grid or draws it
reports the damping of the pivot's torsional mode in each design's linear closed loop, batched in this
process (:func:`vibctl.analysis.closed_loop.damping_grid`).
"""
from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import os
import re
import shlex
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence
import logging
import io as _io
import warnings

import numpy as np
import casadi

from vibctl.plant.params import ParameterError
from vibctl.plant.params import LOOPER_PARAMS, apply_overrides, parse_overrides
from vibctl.plant.presets import load_preset
from vibctl.registry import make_controller, split_controller_list
from vibctl.loop.scenarios import get_scenario, RunSpanWarning, Scenario
from vibctl.loop.faults import parse_faults
from vibctl.loop.sensors import SensorModel, sensor_model
from vibctl.progress import progress_bar
from vibctl.io import write_atomic, to_jsonable, write_json
from vibctl import __version__
from vibctl.plant.model import build_model
from vibctl.analysis.metrics import compute_metrics
from vibctl.loop.simulate import simulate
from vibctl.reports.study import write_study_report

__all__ = ["Vary", "Draw", "JointDraw", "load_draw_from", "Case", "StudySpec", "parse_vary", "parse_draw",
           "build_cases", "run_case", "run_study", "StudyResult", "case_command", "code_fingerprint", "HEADLINE",
           "COUNT_COLUMNS", "typed_table", "linear_study", "LINEAR_MAX_PLANTS"]

SENSOR_PREFIX = "sensor."  # a --draw of a sensor-model field: the drawn value itself (not a factor), e.g. a gain error
HEADLINE = "shaft_torque_osc_rms_Nm"  # the metric the ratio to the baseline is taken of
DEFAULT_PASS_RATIO = 0.5  # pass/fail maps: ratio to the baseline at most this (docs/targets.md, mismatch)
_STAND_KEYS = ("shaft_torque_osc_rms_Nm", "shaft_torque_peak_Nm", "shaft_torque_mean_Nm", "taf",
               "dominant_freq_hz", "damping_ratio_est", "motor_torque_peak_Nm", "shaft_torque_est_rms_err_Nm",
               "torque_trim_hf_rms_Nm", "motor_torque_hf_rms_Nm")
# at most this many cases in a study, checked before the grid is built: at about a second per case
# on a few workers 10^5 cases are a day of computing and a results table of 10^5 rows; a larger
# study is better split into several (or given coarser axes)
MAX_CASES = 100_000
# plants of a linear study (--linear): at about 1 ms per plant 10^6 plants are a quarter of an hour and a
# table of 10^6 rows per controller
LINEAR_MAX_PLANTS = 1_000_000
# s: a scheduler address must complete the Dask handshake (and say it is a scheduler) this soon
HANDSHAKE_TIMEOUT_S = 10.0
_SOLVER_KEYS = ("step_time_ms_median", "step_time_ms_p99", "overruns", "failures", "controller_failures", "fallbacks",
                "estimator_restarts", "rejected_measurements")
# the table's count columns: nullable integers (``Int64``: a case that raised has none)
COUNT_COLUMNS = ("seed", "overruns", "failures", "controller_failures", "fallbacks", "estimator_restarts",
                 "rejected_measurements", "worker_pid")


# ----------------------------------------------------------------------------------------------
# specifications
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Vary:
    """A grid axis: ``n`` factors from ``lo`` to ``hi`` (ends included) multiplying ``name``'s value.

    Examples
    --------
    >>> parse_vary("F3.K=0.85:1.15:3").factors
    (0.85, 1.0, 1.15)
    """

    name: str
    lo: float
    hi: float
    n: int
    design: bool = False  # vary the design model too (operating-point sweep)

    @property
    def factors(self) -> tuple[float, ...]:
        return tuple(float(round(v, 12)) for v in np.linspace(self.lo, self.hi, self.n))


@dataclass(frozen=True)
class Draw:
    """A Monte Carlo factor: ``normal`` (``a`` mean, ``b`` standard deviation), ``uniform`` (``a``..``b``) or
    ``loguniform`` (``a``..``b``, its logarithm uniform: as likely x0.5 as x2 for ``0.5:2``).

    Examples
    --------
    >>> parse_draw("F3.J_L=uniform:0.9:1.1").dist
    'uniform'
    """

    name: str
    dist: str
    a: float
    b: float

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        if self.dist == "normal":
            return rng.normal(self.a, self.b, n)
        if self.dist == "loguniform":
            return np.exp(rng.uniform(math.log(self.a), math.log(self.b), n))
        return rng.uniform(self.a, self.b, n)


@dataclass(frozen=True)
class JointDraw:
    """Monte Carlo values of several parameters drawn together: their logarithms normal with mean
    ``mean_log`` and covariance ``cov_log`` (the estimate of an identification, ``vibctl identify``'s
    ``identification.json``: :func:`load_draw_from`)."""

    names: tuple
    mean_log: tuple
    cov_log: tuple  # rows
    source: str = ""

    def sample_values(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` draws of the values (not factors), shape ``(n, len(names))``."""
        return np.exp(rng.multivariate_normal(np.array(self.mean_log, float), np.array(self.cov_log, float), size=n,
                                              method="eigh"))


def load_draw_from(path) -> JointDraw:
    """The determined parameters of an ``identification.json`` (``vibctl identify``) as a :class:`JointDraw`:
    their estimates and the covariance of their logarithms (``--draw-from FILE``).  A parameter the
    records did not determine is left out (it stays at the preset's value)."""
    p = Path(path)
    if p.is_dir():
        p = p / "identification.json"
    try:
        doc = json.loads(p.read_text())
        params, cov = doc["parameters"], doc["covariance_log"]
        order = list(cov["names"])
        names = [n for n in order if params[n]["determined"]]
        idx = [order.index(n) for n in names]
        mean = tuple(math.log(float(params[n]["estimate"])) for n in names)
        C = np.array(cov["matrix"], float)[np.ix_(idx, idx)]
    except OSError as e:
        raise ParameterError(f"--draw-from {path}: {e.strerror or e}") from None
    except (ValueError, KeyError, TypeError) as e:
        raise ParameterError(f"--draw-from {path}: not an identification.json of vibctl identify ({e})") from None
    if not names:
        raise ParameterError(f"--draw-from {path}: no parameter the records determined; nothing to draw")
    if not (np.all(np.isfinite(C)) and np.all(np.linalg.eigvalsh(C) > -1e-12 * max(1.0, float(np.abs(C).max())))):
        raise ParameterError(f"--draw-from {path}: the covariance of {', '.join(names)} is not a covariance")
    return JointDraw(tuple(names), mean, tuple(tuple(r) for r in C.tolist()), str(p))


def _split_spec(text: str, flag: str) -> tuple[str, str]:
    if not isinstance(text, str) or "=" not in text:
        raise ParameterError(f"{flag} {text!r}: expected NAME=SPEC, e.g. F3.K=0.85:1.15:3")
    name, spec = (s.strip() for s in text.split("=", 1))
    if not name:
        raise ParameterError(f"{flag} {text!r}: empty parameter name")
    return name, spec


def _num(text: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise ParameterError(f"{what}={text!r} is not a number") from None
    if not math.isfinite(v):
        raise ParameterError(f"{what}={text!r} must be finite")
    return v


def parse_vary(text: str, design: bool = False) -> Vary:
    """Parse ``NAME=LO:HI:N`` (``--vary``; ``design=True`` for ``--vary-design``)."""
    flag = "--vary-design" if design else "--vary"
    name, spec = _split_spec(text, flag)
    parts = spec.split(":")
    if len(parts) != 3:
        raise ParameterError(f"{flag} {text!r}: expected NAME=LO:HI:N (factors LO to HI, N points)")
    lo, hi = _num(parts[0], f"{flag} {name} LO"), _num(parts[1], f"{flag} {name} HI")
    try:
        n = int(parts[2])
    except ValueError:
        raise ParameterError(f"{flag} {name}: N={parts[2]!r} must be an integer >= 1") from None
    if n < 1:
        raise ParameterError(f"{flag} {name}: N={n} gives an empty grid; valid N >= 1")
    if n > MAX_CASES:
        raise ParameterError(f"{flag} {name}: N={n} points; valid N <= {MAX_CASES} (a study has at most "
                             f"{MAX_CASES} cases: split it or use coarser axes)")
    if n == 1 and lo != hi:
        raise ParameterError(f"{flag} {name}: N=1 needs LO == HI (got {lo:g}:{hi:g})")
    if n > 1 and lo == hi:
        raise ParameterError(f"{flag} {name}: LO == HI with N={n} repeats one point; use N=1")
    return Vary(name, lo, hi, n, design)


def parse_draw(text: str) -> Draw:
    """Parse ``NAME=normal:MEAN:SD``, ``NAME=uniform:LO:HI`` or ``NAME=loguniform:LO:HI`` (``--draw``);
    ``NAME`` a plant parameter (the draw a factor on its value) or ``sensor.FIELD`` (the drawn value is
    that :class:`~vibctl.loop.sensors.SensorModel` field, e.g. ``sensor.torque_gain_error=uniform:-0.05:0.05``)."""
    name, spec = _split_spec(text, "--draw")
    parts = spec.split(":")
    dists = ("normal", "uniform", "loguniform")
    if len(parts) != 3 or parts[0] not in dists:
        raise ParameterError(f"--draw {text!r}: unknown distribution; valid normal:MEAN:SD, uniform:LO:HI, "
                             "loguniform:LO:HI")
    a, b = _num(parts[1], f"--draw {name} {parts[0]}"), _num(parts[2], f"--draw {name} {parts[0]}")
    if parts[0] == "normal" and b < 0:
        raise ParameterError(f"--draw {name}: SD={b:g} must be >= 0")
    if parts[0] in ("uniform", "loguniform") and not a < b:
        raise ParameterError(f"--draw {name}: {parts[0]} LO={a:g} must be < HI={b:g}")
    if parts[0] == "loguniform" and not a > 0:
        raise ParameterError(f"--draw {name}: loguniform LO={a:g} must be > 0")
    if name.startswith(SENSOR_PREFIX):
        fields = [f.name for f in dataclasses.fields(SensorModel) if f.type in ("float", float)]
        if name[len(SENSOR_PREFIX):] not in fields:
            raise ParameterError(f"--draw {name}: unknown sensor field; valid {', '.join(SENSOR_PREFIX + f for f in fields)}")
    return Draw(name, parts[0], a, b)


# ----------------------------------------------------------------------------------------------
# cases
# ----------------------------------------------------------------------------------------------

def _items(d) -> tuple:
    return tuple(sorted((str(k), v) for k, v in dict(d or {}).items()))


@dataclass(frozen=True)
class Case:
    """One closed-loop run, fully described by its inputs (a pure function of them).

    ``factors`` and ``values`` label the case (the varied parameters' factors and absolute values)
    and are not part of its identity; every other field is.
    """

    preset: str
    scenario: object  # a scenario name, or a Scenario object (API only: no CLI command reproduces it)
    controller: str
    conditions: str = "ideal"
    overrides: tuple = ()  # design model: ((NAME, VALUE), ...)
    plant_overrides: tuple = ()  # plant only (model mismatch)
    faults: tuple = ()
    sensors: tuple = ()
    seed: int = 0
    duration: float | None = None
    dt: float = 1e-3
    factors: tuple = field(default=(), compare=False)
    values: tuple = field(default=(), compare=False)

    def identity(self) -> dict:
        d = {k: getattr(self, k) for k in ("preset", "scenario", "controller", "conditions", "overrides",
                                          "plant_overrides", "faults", "sensors", "seed", "duration", "dt")}
        d["overrides"] = [list(p) for p in self.overrides]
        d["plant_overrides"] = [list(p) for p in self.plant_overrides]
        d["sensors"] = [list(p) for p in self.sensors]
        d["faults"] = list(self.faults)
        if not isinstance(self.scenario, str):
            d["scenario"] = {"class": type(self.scenario).__qualname__, "repr": repr(self.scenario)}
        return d

    @property
    def scenario_name(self) -> str:
        return self.scenario if isinstance(self.scenario, str) else self.scenario.name

    @property
    def key(self) -> str:
        """Hash of the inputs, of the code that computes them (:func:`code_fingerprint`) and of a
        preset file's content: a stored result is reused only for the same inputs and code."""
        ident = self.identity()
        ident["code"] = code_fingerprint()
        if os.path.isfile(self.preset):
            ident["preset_sha1"] = hashlib.sha1(Path(self.preset).read_bytes()).hexdigest()
        return hashlib.sha1(json.dumps(ident, sort_keys=True, default=repr).encode()).hexdigest()[:20]

    @property
    def plant_key(self) -> str:
        """Hash of everything but the controller: rows with equal ``plant_key`` share one plant."""
        ident = self.identity()
        ident.pop("controller")
        return hashlib.sha1(json.dumps(ident, sort_keys=True, default=repr).encode()).hexdigest()[:20]


_FINGERPRINT: list = []


def code_fingerprint() -> str:
    """Hash of the vibctl version, its Python sources and shipped presets, the CasADi version.

    The reports package is left out (it does not change a case's numbers). Computed once per process.
    """
    if not _FINGERPRINT:
        root = Path(__file__).resolve().parents[1]
        h = hashlib.sha1(f"{__version__} {casadi.__version__}".encode())
        for p in sorted([*root.rglob("*.py"), *root.rglob("presets/*.json"), *root.rglob("presets/*.toml")]):
            if p.relative_to(root).parts[0] != "reports" and "__pycache__" not in p.parts:
                h.update(str(p.relative_to(root)).encode())
                h.update(p.read_bytes())
        _FINGERPRINT.append(h.hexdigest()[:16])
    return _FINGERPRINT[0]


def case_command(case: Case, out: str | None = None) -> str:
    """The ``vibctl simulate`` command that reproduces ``case``."""
    q = shlex.quote
    parts = ["vibctl simulate", f"--preset {q(case.preset)}", f"--scenario {q(case.scenario_name)}",
             f"--controller {q(case.controller)}"]
    if case.conditions != "ideal":
        parts.append(f"--conditions {q(case.conditions)}")
    # floats as repr: the shortest text that reads back as the same number, so a drawn case reruns exactly
    parts += [f"--set {q(f'{k}={v!r}' if isinstance(v, float) else f'{k}={v}')}" for k, v in case.overrides]
    parts += [f"--plant-set {q(f'{k}={v!r}' if isinstance(v, float) else f'{k}={v}')}"
              for k, v in case.plant_overrides]
    parts += [f"--fault {q(f)}" for f in case.faults]
    parts += [f"--sensor {q(f'{k}={v}')}" for k, v in case.sensors]
    if case.duration is not None:
        parts.append(f"--duration {case.duration:g}")
    if case.dt != 1e-3:
        parts.append(f"--dt {case.dt:g}")
    parts.append(f"--seed {case.seed}")
    parts.append(f"--out {q(out or 'out/case-' + case.key[:10])}")
    if not isinstance(case.scenario, str):
        parts.append("# scenario object defined in Python: run it with vibctl.studies.sweep.run_case")
    return " ".join(parts)


def _owners(mill, name: str) -> list[tuple[str, float | None]]:
    """The fully qualified parameters ``name`` addresses in ``mill`` and their values."""
    stand_keys = set(f.name for f in dataclasses.fields(mill.stands[0])) - {"name"}
    gap_keys = {"L", "E_s", "sigma_ref"}
    loop_keys = set(LOOPER_PARAMS)

    def gap_value(g, key):
        if key in gap_keys:
            return getattr(g, key)
        return None if g.looper is None else getattr(g.looper, key)

    parts = name.split(".")
    if len(parts) == 1:
        if name in stand_keys:
            return [(f"{s.name}.{name}", getattr(s, name)) for s in mill.stands]
        if name in gap_keys or name in loop_keys:
            return [(f"{g.name}.{name}", gap_value(g, name)) for g in mill.gaps
                    if name in gap_keys or g.looper is not None]
        return []
    owner, key = parts[0], parts[-1]
    for s in mill.stands:
        if s.name == owner and len(parts) == 2 and key in stand_keys:
            return [(name, getattr(s, key))]
    for g in mill.gaps:
        if g.name == owner and (key in gap_keys or key in loop_keys):
            return [(f"{owner}.{key}", gap_value(g, key))]
    return []


def _scaled(mill, name: str, factor: float, flag: str) -> tuple[dict, float]:
    """Overrides that multiply ``name``'s value(s) by ``factor``; and the (common) absolute value."""
    owners = _owners(mill, name)
    if not owners:
        apply_overrides(mill, {name: 1.0})  # raises the parameter module's error naming valid names
        raise ParameterError(f"{flag} {name}: unknown parameter in preset {mill.name}")
    for full, v in owners:
        if v is None or not isinstance(v, (int, float)):
            raise ParameterError(f"{flag} {name}: {full} has no numeric value in preset {mill.name} "
                                 "(derived from the model); set it with --set first")
        if v == 0:
            raise ParameterError(f"{flag} {name}: {full} is 0 in preset {mill.name}; a factor cannot vary it")
    ov = {full: float(v) * factor for full, v in owners}
    vals = {round(v, 12) for v in ov.values()}
    return ov, (next(iter(ov.values())) if len(vals) == 1 else float("nan"))


@dataclass(frozen=True)
class StudySpec:
    """What to sweep (see :func:`build_cases`)."""

    preset: str
    scenario: object  # name, Scenario, or a sequence of them
    controllers: Sequence[str]
    vary: Sequence[Vary] = ()
    draws: Sequence[Draw] = ()
    n_draws: int = 0
    seed: int = 0
    draw_from: JointDraw | None = None  # parameters drawn together (an identification's estimate)
    conditions: str = "ideal"
    overrides: Mapping = field(default_factory=dict)
    plant_overrides: Mapping = field(default_factory=dict)
    faults: Sequence[str] = ()
    fault_sets: Sequence[Sequence[str]] | None = None  # alternatives crossed with the grid (campaigns)
    sensors: Mapping = field(default_factory=dict)
    duration: float | None = None
    dt: float = 1e-3


def _fault_spec(f) -> str:
    return str(getattr(f, "spec", f))


def build_cases(spec: StudySpec) -> list[Case]:
    """The full factorial of the grid axes (x Monte Carlo draws x fault sets x scenarios), crossed with
    the controllers. Every case's parameter values are checked against their ranges here, before
    any case runs.

    Parameters
    ----------
    spec : StudySpec

    Returns
    -------
    list of Case

    Examples
    --------
    >>> cs = build_cases(StudySpec("csp-f3", "impact", ["pi", "lqr-drive"], vary=[parse_vary("K=0.9:1.1:2")]))
    >>> len(cs), cs[0].plant_overrides, cs[-1].factors
    (4, (('F3.K', 9900000.0),), (('K', 1.1),))
    """
    controllers = [c.strip() for c in spec.controllers if c and c.strip()]
    if not controllers:
        raise ParameterError("controllers: at least one controller name is needed")
    if len(set(controllers)) != len(controllers):
        raise ParameterError(f"controllers: duplicate names in {','.join(controllers)}")
    for c in controllers:
        ctrl, est = make_controller(c)  # validates name and settings before any case runs
        dt_max = min(getattr(ctrl, "DT_MAX", 0.05), getattr(est, "DT_MAX", 0.05))
        if isinstance(spec.dt, (int, float)) and not isinstance(spec.dt, bool) and 1e-4 <= spec.dt <= 0.05 \
                and spec.dt > dt_max:  # the sample time each design supports (docs/controllers.md)
            raise ParameterError(f"controller {c} supports dt in [1e-4, {dt_max:g}] s; got --dt {spec.dt:g}")
    scenarios = [spec.scenario] if isinstance(spec.scenario, (str, Scenario)) else list(spec.scenario)
    if not scenarios:
        raise ParameterError("scenario: at least one scenario is needed")
    for s in scenarios:
        if isinstance(s, str):
            get_scenario(s)
    if spec.conditions not in ("ideal", "field"):
        raise ParameterError(f"conditions={spec.conditions!r}; valid: ideal, field")
    sensor_model(spec.conditions, dict(spec.sensors or {}) or None)
    all_faults = [_fault_spec(f) for f in list(spec.faults) + [f for fs in (spec.fault_sets or ()) for f in fs]]
    for sc in scenarios:
        t = (get_scenario(sc) if isinstance(sc, str) else sc).times(spec.dt, spec.duration)
        (get_scenario(sc) if isinstance(sc, str) else sc).check_span(spec.dt, spec.duration)  # before any case
        for f in parse_faults(all_faults):
            if not t[0] <= f.t0 <= t[-1]:
                raise ParameterError(f"fault {f.spec}: T0={f.t0:g} s is outside the run [{t[0]:g}, {t[-1]:g}] s "
                                     f"of scenario {sc} (times are on the scenario clock)")
    if isinstance(spec.seed, bool) or not isinstance(spec.seed, (int, np.integer)) or not 0 <= spec.seed < 2**63:
        raise ParameterError(f"seed={spec.seed!r} must be an integer in [0, 2**63)")
    drawn = bool(spec.draws) or spec.draw_from is not None
    if drawn and (not isinstance(spec.n_draws, int) or spec.n_draws < 1):
        raise ParameterError(f"draws={spec.n_draws!r}: --draw and --draw-from need --draws N with N >= 1")
    if spec.n_draws and not drawn:
        raise ParameterError("--draws N needs at least one --draw NAME=DIST or --draw-from FILE")
    names = [v.name for v in spec.vary] + [d.name for d in spec.draws] + \
        list(spec.draw_from.names if spec.draw_from is not None else ())
    if len(set(names)) != len(names):
        raise ParameterError(f"a parameter is varied twice: {', '.join(names)}")
    n_cases = math.prod(v.n for v in spec.vary) * max(int(spec.n_draws or 0), 1) * len(controllers) \
        * len(scenarios) * (1 if spec.fault_sets is None else len(spec.fault_sets))
    if n_cases > MAX_CASES:
        sizes = " x ".join([*(f"{v.name} {v.n}" for v in spec.vary), *([f"draws {spec.n_draws}"] if drawn else []),
                            f"controllers {len(controllers)}", f"scenarios {len(scenarios)}"])
        raise ParameterError(f"the study has {n_cases} cases ({sizes}); valid at most {MAX_CASES} (at about a "
                             "second per case: split it or use coarser axes and fewer --draws)")

    sets = parse_overrides([f"{k}={v}" for k, v in spec.overrides.items()]) if spec.overrides else {}
    design = load_preset(spec.preset, sets)
    plant_sets = dict(spec.plant_overrides or {})
    plant = apply_overrides(design, plant_sets) if plant_sets else design

    # points: list of (labels, design overrides, plant overrides)
    axes = []
    for v in spec.vary:
        pts = []
        for f in v.factors:
            flag = "--vary-design" if v.design else "--vary"
            ov, val = _scaled(design if v.design else plant, v.name, f, flag)
            pts.append((v.name, f, val, v.design, ov))
        axes.append(pts)
    if drawn:
        rng = np.random.default_rng(spec.seed)
        samples = {d.name: d.sample(rng, spec.n_draws) for d in spec.draws}
        if spec.draw_from is not None:  # values drawn together, as factors on the plant's
            V = spec.draw_from.sample_values(rng, spec.n_draws)
            for j, n in enumerate(spec.draw_from.names):
                samples[n] = V[:, j] / _scaled(plant, n, 1.0, "--draw-from")[1]
        pts = []
        for i in range(spec.n_draws):
            pts.append([(n, float(round(samples[n][i], 12)), None) for n in samples])
        draw_points = pts
    else:
        draw_points = [[]]
    base_faults = tuple(_fault_spec(f) for f in spec.faults)
    fault_sets = [base_faults] if spec.fault_sets is None else [base_faults + tuple(_fault_spec(f) for f in fs)
                                                                for fs in spec.fault_sets]
    cases = []
    seen = set()
    for combo in itertools.product(*axes) if axes else [()]:
        for dp in draw_points:
            d_ov, p_ov, factors, values = dict(sets), dict(plant_sets), [], []
            for name, f, val, is_design, ov in combo:
                (d_ov if is_design else p_ov).update(ov)
                factors.append((name, f))
                values.append((name, val))
            sens = dict(spec.sensors or {})
            for name, f, d in dp:
                if name.startswith(SENSOR_PREFIX):  # a sensor-model field: the drawn value is the setting
                    sens[name[len(SENSOR_PREFIX):]] = f
                    factors.append((name, f))
                    values.append((name, f))
                    continue
                ov, val = _scaled(plant, name, f, "--draw")
                p_ov.update(ov)
                factors.append((name, f))
                values.append((name, val))
            # range check of every value now, before any case runs
            try:
                d_mill = load_preset(spec.preset, d_ov) if d_ov != sets else design
                apply_overrides(d_mill, p_ov)
                sensor_model(spec.conditions, sens or None)
            except ParameterError as e:
                lab = ", ".join(f"{n}={f:g}" for n, f in factors)
                raise ParameterError(f"case {lab}: {e}") from None
            for sc in scenarios:
                for fs in fault_sets:
                    for c in controllers:
                        case = Case(preset=spec.preset, scenario=sc, controller=c, conditions=spec.conditions,
                                    overrides=_items(d_ov), plant_overrides=_items(p_ov), faults=fs,
                                    sensors=_items(sens), seed=int(spec.seed), duration=spec.duration,
                                    dt=float(spec.dt), factors=tuple(factors), values=tuple(values))
                        if case.key not in seen:
                            seen.add(case.key)
                            cases.append(case)
    return cases


# ----------------------------------------------------------------------------------------------
# the worker side
# ----------------------------------------------------------------------------------------------

_DESIGN_MODELS: dict = {}  # per worker process: (preset, overrides) -> MillModel (its compiled code cached on it)
_MAX_MODELS = 32


def _design_model(preset: str, overrides: tuple):
    key = (preset, overrides)
    m = _DESIGN_MODELS.get(key)
    if m is None:
        if len(_DESIGN_MODELS) >= _MAX_MODELS:
            _DESIGN_MODELS.pop(next(iter(_DESIGN_MODELS)))
        m = _DESIGN_MODELS[key] = build_model(load_preset(preset, dict(overrides)))
    return m


def _one_line(e: BaseException) -> str:
    msg = " ".join(str(e).split()) or "(no message)"
    return f"{type(e).__name__}: {msg}"[:500]


def _flatten(metrics: dict, result, pivot: str) -> dict:
    row: dict = {"status": metrics["status"]}
    for w, per in metrics["windows"].items():
        for k in _STAND_KEYS:
            if k in per.get(pivot, {}):
                row[f"{w}.{pivot}.{k}"] = per[pivot][k]
        hf = [sm["torque_trim_hf_rms_Nm"] for sm in per.values()
              if isinstance(sm, dict) and sm.get("torque_trim_hf_rms_Nm") is not None]
        if hf:  # the torque-trim noise above 30 Hz of the stand where it is largest
            row[f"{w}.torque_trim_hf_rms_max_Nm"] = max(hf)
        for g, gm in per.items():
            if "tension_dev_rms_Pa" in gm:
                row[f"{w}.{g}.tension_dev_rms_Pa"] = gm["tension_dev_rms_Pa"]
                mean = gm.get("tension_mean_Pa")
                row[f"{w}.{g}.tension_dev_rel"] = gm["tension_dev_rms_Pa"] / mean if mean else None
    solver = dict(metrics.get("solver", {}))
    st = np.asarray(result.step_times_s, dtype=float) * 1e3
    if "step_time_ms_p99" not in solver:  # step times cover estimator and controller where the simulator times both
        solver["step_time_ms_p99"] = float(np.percentile(st, 99)) if st.size else 0.0
    for k in _SOLVER_KEYS:
        if k in solver:
            row[k] = solver[k]
    row["events"] = ";".join(f"{e.get('event')}@{e.get('t', 0):.3f}" for e in metrics.get("events", []))
    row["sim_wall_s"] = float(result.wall_time_s)
    return row


def run_case(case: Case) -> dict:
    """Run one case (on a worker) and return its flat row; a case that raises is a row with
    ``status`` ``"error"`` and the one-line ``error``.

    Parameters
    ----------
    case : Case

    Returns
    -------
    dict
        ``status``, ``error``, headline metrics ``WINDOW.STAND.METRIC`` of the pivot stand,
        ``WINDOW.GAP.tension_dev_rms_Pa`` / ``tension_dev_rel``, solver figures, ``case_wall_s``.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        model = _design_model(case.preset, case.overrides)  # plants are cached on it (simulate.plant_model)
        ctrl, est = make_controller(case.controller)
        sc = get_scenario(case.scenario) if isinstance(case.scenario, str) else case.scenario
        with warnings.catch_warnings():  # a run cut short: warned once by the sweep's checks
            warnings.simplefilter("ignore", RunSpanWarning)
            r = simulate(model, sc, ctrl, est, dt=case.dt, duration=case.duration,
                         seed=case.seed, conditions=case.conditions, plant_overrides=dict(case.plant_overrides),
                         faults=list(case.faults), sensors=dict(case.sensors) or None)
        m = compute_metrics(r)
        row = _flatten(m, r, model.mill.pivot)
        row["error"] = ""
    except Exception as e:  # noqa: BLE001 - a failing case is a row, never a lost sweep
        row = {"status": "error", "error": _one_line(e)}
    row["case_wall_s"] = time.perf_counter() - t0
    row["case_cpu_s"] = time.process_time() - c0
    row["worker_pid"] = os.getpid()
    return row


_NO_CODEGEN_SET = False  # this module set VIBCTL_NO_CODEGEN in the worker (and may take it back)


def _worker_setup(codegen: bool) -> int:
    """Import the simulation stack once per worker (counted in start-up) and set its code generation."""
    global _NO_CODEGEN_SET
    if not codegen and not os.environ.get("VIBCTL_NO_CODEGEN"):
        os.environ["VIBCTL_NO_CODEGEN"] = "1"
        _NO_CODEGEN_SET = True
    elif codegen and _NO_CODEGEN_SET:
        os.environ.pop("VIBCTL_NO_CODEGEN", None)
        _NO_CODEGEN_SET = False
    from vibctl import registry  # noqa: F401
    from vibctl.analysis import metrics  # noqa: F401
    from vibctl.loop import simulate  # noqa: F401
    from vibctl.controllers import lqr  # noqa: F401  (the first case's modules, loaded in the start-up)

    return os.getpid()


# ----------------------------------------------------------------------------------------------
# the client side: storage, engine, table
# ----------------------------------------------------------------------------------------------

def _case_doc(case: Case, row: dict) -> dict:
    return {"key": case.key, "case": case.identity(), "factors": [list(p) for p in case.factors],
            "values": [list(p) for p in case.values], "row": row}


def _load_case(path: Path) -> dict | None:
    try:
        doc = json.loads(path.read_text())
        return doc if isinstance(doc, dict) and isinstance(doc.get("row"), dict) else None
    except (OSError, ValueError):
        return None  # a damaged entry is recomputed


@dataclass
class StudyResult:
    """A finished study: the table (pandas DataFrame, one row per case) and the bookkeeping."""

    table: object
    summary: dict
    out: Path | None
    cases: list

    def worst(self, n: int = 5):
        """The ``n`` worst rows (baseline rows left out): errors first, then the other non-``ok``
        statuses, then by ``ratio`` (descending)."""
        df = self.table.copy()
        base = self.summary.get("baseline")
        if base is not None and (df["controller"] != base).any():
            df = df[df["controller"] != base]
        df["_bad"] = (df["status"] != "ok").astype(int) + (df["status"] == "error").astype(int)
        sort = ["_bad", "ratio"] if "ratio" in df else ["_bad"]
        return df.sort_values(sort, ascending=False, na_position="last").drop(columns="_bad").head(n)


def _table(cases: list[Case], rows: dict, baseline: str | None, pivot: str):
    import pandas as pd  # deferred: pandas (~0.7 s) only for tables

    recs = []
    for c in cases:
        r = dict(rows[c.key])
        rec = {}
        for (name, f), (_, v) in zip(c.factors, c.values):
            rec[name] = f
            rec[f"{name}_value"] = v
        rec.update(preset=c.preset, controller=c.controller, scenario=c.scenario_name, conditions=c.conditions,
                   faults=";".join(c.faults), seed=c.seed, status=r.pop("status"), error=r.pop("error", ""))
        rec.update(r)
        rec["case"] = c.key
        rec["plant"] = c.plant_key
        rec["command"] = case_command(c)
        recs.append(rec)
    df = pd.DataFrame.from_records(recs)
    if "error" in df:
        df["error"] = df["error"].fillna("")
    df["ratio"] = np.nan
    if baseline is not None and len(df):
        ratio_cols = [c for c in df.columns if c.endswith(f".{pivot}.{HEADLINE}")]
        base = df[df["controller"] == baseline].set_index("plant")
        for col in ratio_cols:
            w = col.split(".")[0]
            b = df["plant"].map(base[col]) if col in base else np.nan
            df[f"{w}.{pivot}.osc_ratio"] = df[col] / b
        head = f"after.{pivot}.osc_ratio" if f"after.{pivot}.osc_ratio" in df else f"all.{pivot}.osc_ratio"
        if head in df:
            df["ratio"] = df[head]
    return typed_table(df)


def typed_table(df):
    """The study table with its column types fixed (as stored in ``results.parquet``).

    Every text column (names, statuses, labels, commands, hashes) becomes a ``category``; the
    count columns (:data:`COUNT_COLUMNS`, and any other column of whole numbers that came in as
    integers) nullable ``Int64``; every other numeric column ``float64``.

    Parameters
    ----------
    df : pandas.DataFrame, one row per case.

    Returns
    -------
    pandas.DataFrame
        A new frame, the same columns and rows.
    """
    import pandas as pd  # deferred: pandas (~0.7 s) only for tables

    out = {}
    for name in df.columns:
        col = df[name]
        if isinstance(col.dtype, pd.CategoricalDtype):
            out[name] = col
            continue
        vals = col.dropna()
        if name in COUNT_COLUMNS or pd.api.types.is_integer_dtype(col.dtype):
            num = pd.to_numeric(col, errors="coerce")
            whole = vals.empty or bool(np.all(np.mod(num.dropna().to_numpy(float), 1.0) == 0.0))
            out[name] = num.astype("Int64") if whole and num.notna().sum() == len(vals) else num.astype("float64")
        elif pd.api.types.is_bool_dtype(col.dtype):
            out[name] = col
        elif pd.api.types.is_numeric_dtype(col.dtype):
            out[name] = col.astype("float64")
        elif len(vals) and all(isinstance(v, str) for v in vals):
            out[name] = col.astype("category")
        elif len(vals) and all(isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
                               for v in vals):
            out[name] = pd.to_numeric(col).astype("float64")
        elif not len(vals):  # a column no case filled: numbers missing
            out[name] = pd.Series(np.nan, index=col.index, dtype="float64")
        else:
            out[name] = col
    return pd.DataFrame(out, index=df.index)


def _progress(total: int, initial: int):
    return progress_bar(total, desc="sweep", initial=initial, unit="case")


def _check_scheduler(address: str) -> None:
    if not re.match(r"^(tcp|tls|inproc|ucx)://[^\s:/]+(:\d+)?$", address or ""):
        raise ParameterError(f"--scheduler {address!r}: expected an address like tcp://HOST:PORT")


def _probe_scheduler(address: str, timeout: float | None = None) -> None:
    """Refuse ``address`` unless a Dask scheduler answers there within ``timeout`` s
    (:data:`HANDSHAKE_TIMEOUT_S`): the Dask handshake and an ``identity`` reply of type Scheduler.

    ``distributed.Client(timeout=...)`` bounds the TCP connect only: a server that accepts and never
    answers would hold it forever, and one that answers with other bytes fails it deep inside."""
    import asyncio
    import threading

    from distributed.comm import CommClosedError, connect  # deferred: Dask only for a study run

    timeout = HANDSHAKE_TIMEOUT_S if timeout is None else timeout
    outcome: dict = {}

    async def probe():
        comm = await connect(address, timeout=min(5.0, timeout))  # the TCP connect, as Client(timeout="5s")
        try:
            await comm.write({"op": "identity", "reply": True})
            return await comm.read()
        finally:
            comm.abort()

    def run():  # a thread of its own: works under a running event loop too (notebooks)
        try:
            outcome["reply"] = asyncio.run(asyncio.wait_for(probe(), timeout))
        except BaseException as e:  # noqa: BLE001 - reported below as one line
            outcome["error"] = e

    th = threading.Thread(target=run, name="vibctl-scheduler-probe", daemon=True)
    th.start()
    th.join(timeout + 2.0)
    err = outcome.get("error")
    if th.is_alive() or isinstance(err, (asyncio.TimeoutError, TimeoutError)):
        raise ParameterError(f"--scheduler {address}: no Dask scheduler answered within {timeout:g} s (the "
                             "handshake timed out)")
    if isinstance(err, OSError) and not isinstance(err, CommClosedError):
        raise ParameterError(f"--scheduler {address}: unreachable ({_one_line(err)})")
    reply = outcome.get("reply")
    if err is not None or not (isinstance(reply, dict) and reply.get("type") == "Scheduler"):
        raise ParameterError(f"--scheduler {address}: something answers, but not a Dask scheduler (its handshake "
                             "or identity reply is not Dask's)")


def _connect(scheduler: str | None, workers: int | None, codegen: bool):
    """(client, cluster_or_None, n_workers): a LocalCluster of ``workers`` processes or a connection."""
    from distributed import Client, LocalCluster  # deferred: Dask (~0.5 s) only for a study run

    if scheduler:
        _check_scheduler(scheduler)
        _probe_scheduler(scheduler)
        try:
            client = Client(scheduler, timeout="5s")
        except (OSError, TimeoutError) as e:
            raise ParameterError(f"--scheduler {scheduler}: unreachable ({_one_line(e)})") from None
        cluster = None
    else:
        n = workers or os.cpu_count() or 1
        with warnings.catch_warnings():  # "port 8787 in use, HTTP server on another port": not the user's concern
            warnings.filterwarnings("ignore", message=".*already in use.*", category=UserWarning)
            cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                                   silence_logs=logging.ERROR)
        client = Client(cluster)
    client.run(_worker_setup, codegen)
    n_workers = len(client.scheduler_info()["workers"])
    if n_workers < 1:
        client.close()
        raise ParameterError(f"--scheduler {scheduler}: the cluster has no workers")
    return client, cluster, n_workers


def run_study(spec: StudySpec | list, out=None, *, workers: int | None = None, scheduler: str | None = None,
              baseline: str | None = None, retry_failed: bool = False, codegen: bool = True,
              pass_ratio: float = DEFAULT_PASS_RATIO, report: bool = True, progress: bool = True,
              client=None) -> StudyResult:
    """Run every case of ``spec`` that is not stored yet, on Dask; collect the table.

    Parameters
    ----------
    spec : StudySpec, or a list of :class:`Case` built by :func:`build_cases`.
    out : folder for ``cases/``, ``results.parquet``, ``results.csv``, ``summary.json`` and
        ``report.html`` (None: nothing stored, every case computed).
    workers : processes of the :class:`~distributed.LocalCluster` (default: the CPU count).
    scheduler : ``tcp://HOST:PORT`` of an existing cluster (``dask scheduler`` / ``dask worker``).
    baseline : controller the ``ratio`` columns divide by, on the same plant (default ``pi`` when it
        is among the controllers; a name not among them is an error).
    retry_failed : recompute stored cases whose status is ``error``.
    codegen : compile CasADi functions to native code on the workers (default). ``False`` runs them
        interpreted: no C compilation per distinct plant (seconds each), per-sample cost of the
        PI/LQR/EKF loops about the same, NMPC steps slower.
    pass_ratio : the ratio to the baseline at most which a case passes (report maps).
    report : write ``report.html``.
    progress : progress bar on stderr when it is a terminal.
    client : an open :class:`distributed.Client` to run on (then ``workers`` and ``scheduler`` are
        not used and the client is left open), e.g. to run several studies on one cluster.

    Returns
    -------
    StudyResult

    Examples
    --------
    >>> spec = StudySpec("csp-f3", "impact", ["pi", "lqr-drive"], vary=[parse_vary("F3.K=0.9:1.1:2")],
    ...                  duration=0.8)
    >>> res = run_study(spec, workers=1, report=False)            # doctest: +SKIP
    >>> res.table[["F3.K", "controller", "status", "ratio"]]       # doctest: +SKIP
    """
    cases = build_cases(spec) if isinstance(spec, StudySpec) else list(spec)
    if not cases:
        raise ParameterError("the study has no cases")
    controllers = list(dict.fromkeys(c.controller for c in cases))
    if baseline is None:
        baseline = "pi" if "pi" in controllers else None
    elif baseline not in controllers:
        raise ParameterError(f"--baseline {baseline}: not among the controllers ({', '.join(controllers)})")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ParameterError(f"--workers {workers!r}: must be an integer >= 1")
    if scheduler:
        _check_scheduler(scheduler)
    if not (isinstance(pass_ratio, (int, float)) and pass_ratio > 0):
        raise ParameterError(f"pass_ratio={pass_ratio!r} must be > 0")
    out = Path(out) if out is not None else None
    case_dir = None
    if out is not None:
        try:
            case_dir = out / "cases"
            case_dir.mkdir(parents=True, exist_ok=True)
            probe = case_dir / ".write-probe"
            probe.write_text("")
            probe.unlink()
        except OSError as e:
            raise ParameterError(f"--out {out}: not writable ({_one_line(e)})") from None

    rows: dict[str, dict] = {}
    todo: list[Case] = []
    cached = 0
    for c in cases:
        doc = _load_case(case_dir / f"{c.key}.json") if case_dir else None
        if doc is not None and not (retry_failed and doc["row"].get("status") == "error"):
            rows[c.key] = doc["row"]
            cached += 1
        else:
            todo.append(c)

    startup = wall = 0.0
    n_workers = 0
    if todo:
        from distributed import as_completed  # deferred: Dask (~0.5 s) only for a study run

        t_start = time.perf_counter()
        own = client is None
        if own:
            client, cluster, n_workers = _connect(scheduler, workers, codegen)
        else:
            cluster = None
            client.run(_worker_setup, codegen)
            n_workers = len(client.scheduler_info()["workers"])
        startup = time.perf_counter() - t_start
        bar = _progress(len(cases), cached) if progress else None
        try:
            t0 = time.perf_counter()
            futs = {client.submit(run_case, c, key=f"vibctl-case-{c.key}-{time.monotonic_ns()}", pure=False): c
                    for c in todo}
            for fut in as_completed(futs):
                c = futs[fut]
                try:
                    row = fut.result()
                except Exception as e:  # noqa: BLE001 - e.g. a worker lost: the case is a failed row
                    row = {"status": "error", "error": _one_line(e)}
                rows[c.key] = row
                if case_dir is not None:
                    write_json(case_dir / f"{c.key}.json", _case_doc(c, row))
                if bar is not None:
                    bar.update(1)
            wall = time.perf_counter() - t0
        finally:
            if bar is not None:
                bar.close()
            if own:
                client.close()
                if cluster is not None:
                    cluster.close()

    pivot = load_preset(cases[0].preset).pivot
    df = _table(cases, rows, baseline, pivot)
    summary = {"cases": len(cases), "computed": len(todo), "cached": cached,
               "failed": int((df["status"] == "error").sum()), "wall_s": wall, "startup_s": startup,
               "workers": n_workers, "baseline": baseline, "pivot": pivot, "pass_ratio": pass_ratio,
               "per_case_s_median": float(np.median([rows[c.key].get("case_wall_s", np.nan) for c in todo]))
               if todo else None,
               "per_case_cpu_s_median": float(np.median([rows[c.key].get("case_cpu_s", np.nan) for c in todo]))
               if todo else None,
               # throughput: cases computed (the cached ones not counted) per wall second
               "cases_per_s": float(len(todo) / wall) if todo and wall > 0 else None,
               # case-seconds per wall second: how many cases ran at once on average
               "parallelism": float(sum(rows[c.key].get("case_wall_s", 0.0) for c in todo) / wall) if wall > 0 else None,
               "varied": list(dict.fromkeys(n for c in cases for n, _ in c.factors)),
               "controllers": controllers}
    res = StudyResult(table=df, summary=summary, out=out, cases=cases)
    if out is not None:
        _write_outputs(res, report)
    return res


def _write_outputs(res: StudyResult, report: bool) -> None:
    out = res.out
    df = res.table

    def parquet(fh):
        buf = _io.BytesIO()
        df.to_parquet(buf, index=False)
        fh.write(buf.getvalue())

    write_atomic(out / "results.parquet", parquet)
    write_atomic(out / "results.csv", lambda fh: fh.write(df.to_csv(index=False).encode()))
    write_json(out / "summary.json", res.summary)
    if report:
        write_study_report(out / "report.html", res)


def _linear_plants(spec: StudySpec):
    """The plants of a linear study: ``(plants NAME -> values, factors NAME -> factors, labels)``: the
    full factorial of the ``--vary`` axes times the ``--draw``/``--draw-from`` draws (as
    :func:`build_cases`), every plant with the ``--plant-set`` values."""
    if any(v.design for v in spec.vary):
        raise ParameterError("--vary-design changes the design model; the linear mode analyses one design on "
                             "many plants: use --vary (or run one linear study per design)")
    if any(d.name.startswith(SENSOR_PREFIX) for d in spec.draws):
        raise ParameterError("--draw sensor.*: the linear mode has no sensor model (its loops are linear, noise-free)")
    if spec.faults or spec.fault_sets:
        raise ParameterError("--fault: the linear mode analyses the loop at the operating point; faults need runs")
    if spec.sensors:
        raise ParameterError("--sensor: the linear mode has no sensor model (its loops are linear, noise-free)")
    drawn = bool(spec.draws) or spec.draw_from is not None
    if drawn and (isinstance(spec.n_draws, bool) or not isinstance(spec.n_draws, int) or spec.n_draws < 1):
        raise ParameterError(f"draws={spec.n_draws!r}: --draw and --draw-from need --draws N with N >= 1")
    if spec.n_draws and not drawn:
        raise ParameterError("--draws N needs at least one --draw NAME=DIST or --draw-from FILE")
    if isinstance(spec.seed, bool) or not isinstance(spec.seed, (int, np.integer)) or not 0 <= spec.seed < 2**63:
        raise ParameterError(f"seed={spec.seed!r} must be an integer in [0, 2**63)")
    names = [v.name for v in spec.vary] + [d.name for d in spec.draws] + \
        list(spec.draw_from.names if spec.draw_from is not None else ())
    if len(set(names)) != len(names):
        raise ParameterError(f"a parameter is varied twice: {', '.join(names)}")
    n_plants = math.prod(v.n for v in spec.vary) * max(int(spec.n_draws or 0), 1)
    if n_plants > LINEAR_MAX_PLANTS:
        raise ParameterError(f"the linear study has {n_plants} plants; valid at most {LINEAR_MAX_PLANTS}")
    sets = parse_overrides([f"{k}={v}" for k, v in spec.overrides.items()]) if spec.overrides else {}
    plant_sets = dict(spec.plant_overrides or {})
    plant = apply_overrides(load_preset(spec.preset, sets), plant_sets)
    grids = [np.array(v.factors) for v in spec.vary]
    mesh = [g.ravel() for g in np.meshgrid(*grids, indexing="ij")] if grids else []
    reps = max(int(spec.n_draws or 0), 1)
    factors = {v.name: np.repeat(f, reps) for v, f in zip(spec.vary, mesh)}
    if drawn:
        rng = np.random.default_rng(spec.seed)
        n_grid = math.prod(v.n for v in spec.vary)
        samples = {d.name: d.sample(rng, spec.n_draws) for d in spec.draws}
        if spec.draw_from is not None:
            V = spec.draw_from.sample_values(rng, spec.n_draws)
            for j, n in enumerate(spec.draw_from.names):
                samples[n] = V[:, j] / _scaled(plant, n, 1.0, "--draw-from")[1]
        for n, f in samples.items():
            factors[n] = np.tile(np.round(f, 12), n_grid)
    plants = {}
    for k, v in plant_sets.items():
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            raise ParameterError(f"--plant-set {k}={v}: the linear mode takes numeric plant values")
        plants[k] = np.full(n_plants, float(v))
    for n, f in factors.items():
        flag = "--vary" if n in {v.name for v in spec.vary} else "--draw"
        base, _ = _scaled(plant, n, 1.0, flag)
        for full, b in base.items():
            plants[full] = b * f
    if not plants:
        raise ParameterError("the linear mode needs plants: --vary NAME=LO:HI:N, --draw NAME=DIST --draws N, "
                             "--draw-from FILE --draws N or --plant-set NAME=VALUE")
    return plants, factors, n_plants


def linear_study(spec: StudySpec, out=None, *, threads: int = 1, stand: str | None = None):
    """The linear mode of a study (``vibctl sweep --linear``): per plant and controller the damping
    ratio and frequency of the pivot's (or ``stand``'s) torsional mode in the design's linear closed
    loop (:func:`vibctl.analysis.closed_loop.damping_grid`, batched), no runs.

    The plants are those :func:`build_cases` would run (``--vary`` grid x ``--draw`` draws, with
    ``--plant-set``); each design is made once on the design model (``--set``) at the operating point
    of the scenario's first sample.

    Parameters
    ----------
    spec : StudySpec (``faults``, ``sensors``, ``vary_design`` and ``sensor.*`` draws are refused).
    out : folder for ``results.parquet``, ``results.csv`` and ``summary.json`` (None: nothing stored).
    threads : threads of the batched eigenvalue computation.
    stand : the stand (default the preset's pivot).

    Returns
    -------
    StudyResult
        ``table`` one row per plant and controller: each varied name's factor and ``_value``,
        ``controller``, ``conditions``, ``stand``, ``zeta``, ``freq_hz``, ``growth_per_s``, ``stable``,
        ``status``, ``error``; ``summary`` with ``mode`` ``"linear"``, ``plants``, ``cases``,
        ``wall_s``, ``plants_per_s`` and per controller ``zeta_min``, ``zeta_median``, ``unstable``,
        ``no_trim``, ``no_mode``.
    """
    import pandas as pd  # deferred: pandas (~0.7 s) only for tables

    from vibctl.analysis.closed_loop import damping_grid

    controllers = [c.strip() for c in spec.controllers if c and c.strip()]
    if not controllers:
        raise ParameterError("controllers: at least one controller name is needed")
    if len(set(controllers)) != len(controllers):
        raise ParameterError(f"controllers: duplicate names in {','.join(controllers)}")
    if not isinstance(spec.scenario, (str, Scenario)):
        raise ParameterError("the linear mode takes one scenario (its first sample is the operating point)")
    if isinstance(spec.scenario, str):
        get_scenario(spec.scenario)
    for c in controllers:
        make_controller(c)
    plants, factors, n_plants = _linear_plants(spec)
    sets = parse_overrides([f"{k}={v}" for k, v in spec.overrides.items()]) if spec.overrides else {}
    model = build_model(load_preset(spec.preset, sets))
    t0 = time.perf_counter()
    grids = [damping_grid(model, c, plants, stand=stand, conditions=spec.conditions, dt=spec.dt,
                          scenario=spec.scenario, threads=threads) for c in controllers]
    wall = time.perf_counter() - t0
    frames = []
    for g in grids:
        cols = {}
        for n, f in factors.items():
            cols[n] = f
            full = _owners(model.mill, n)
            vals = [plants[k] for k, _ in full if k in plants]
            cols[f"{n}_value"] = vals[0] if len(vals) == 1 else np.full(n_plants, np.nan)
        for k, v in plants.items():
            if k not in cols and k not in factors:
                cols[f"{k}_value"] = v
        cols.update(preset=spec.preset, controller=g.controller, conditions=g.conditions, stand=g.stand,
                    zeta=g.zeta, freq_hz=g.freq_hz, growth_per_s=g.growth_per_s, stable=g.stable,
                    status=list(g.status), error=list(g.error))
        frames.append(pd.DataFrame(cols))
    df = typed_table(pd.concat(frames, ignore_index=True))
    per = {}
    for g in grids:
        st = np.array(g.status)
        per[g.controller] = {
            "zeta_min": float(np.nanmin(g.zeta)) if np.isfinite(g.zeta).any() else None,
            "zeta_median": float(np.nanmedian(g.zeta)) if np.isfinite(g.zeta).any() else None,
            "unstable": int((~g.stable & (st != "no_trim")).sum()), "no_trim": int((st == "no_trim").sum()),
            "no_mode": int((st == "no_mode").sum()), "trim_fallbacks": int(g.trim_fallbacks)}
    summary = {"mode": "linear", "plants": int(n_plants), "cases": int(n_plants * len(controllers)),
               "computed": int(n_plants * len(controllers)), "cached": 0,
               "failed": int(sum(v["no_trim"] for v in per.values())), "wall_s": wall,
               "plants_per_s": float(n_plants * len(controllers) / wall) if wall > 0 else None,
               "threads": int(threads), "stand": grids[0].stand, "conditions": spec.conditions,
               "varied": list(factors), "controllers": controllers, "per_controller": per}
    out = Path(out) if out is not None else None
    res = StudyResult(table=df, summary=summary, out=out, cases=[])
    if out is not None:
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise ParameterError(f"--out {out}: not writable ({_one_line(e)})") from None
        _write_outputs(res, report=False)
    return res


def sweep_command(a) -> int:
    """``vibctl sweep`` (arguments parsed by :mod:`vibctl.cli`): run, print the summary line or JSON."""
    vary = [parse_vary(v) for v in a.vary] + [parse_vary(v, design=True) for v in a.vary_design]
    sets = parse_overrides(a.set)
    if getattr(a, "strip_grade", None):
        sets["strip_grade"] = a.strip_grade
    spec = StudySpec(
        preset=a.preset, scenario=a.scenario, controllers=split_controller_list(a.controllers),
        vary=vary, draws=[parse_draw(d) for d in a.draw], n_draws=a.draws, seed=a.seed,
        draw_from=load_draw_from(a.draw_from) if getattr(a, "draw_from", None) else None,
        conditions=a.conditions, overrides=sets, plant_overrides=parse_overrides(a.plant_set),
        faults=tuple(a.fault), sensors=parse_overrides(a.sensor), duration=a.duration, dt=a.dt)
    if a.workers is not None and a.workers < 1:
        raise ParameterError(f"--workers {a.workers}: must be >= 1")
    if getattr(a, "linear", False):
        if a.scheduler:
            raise ParameterError("--scheduler: the linear mode runs in this process (batched); drop --scheduler")
        res = linear_study(spec, a.out, threads=min(a.workers or os.cpu_count() or 1, 64))
        s = res.summary
        if a.json:
            print(json.dumps(to_jsonable(s)))
        else:
            worst = ", ".join(f"{c} zeta_min {v['zeta_min']:.4f}" if v["zeta_min"] is not None else f"{c} no mode"
                              for c, v in s["per_controller"].items())
            print(f"sweep --linear: {s['plants']} plants x {len(s['controllers'])} controller(s) in {s['wall_s']:.2f} s "
                  f"({worst}) -> {Path(a.out) / 'results.parquet'}")
        return 0
    res = run_study(spec, a.out, workers=a.workers, scheduler=a.scheduler, baseline=a.baseline,
                    retry_failed=a.retry_failed, codegen=not a.no_codegen, pass_ratio=a.pass_ratio,
                    progress=not getattr(a, "quiet", False))
    s = res.summary
    if a.json:
        print(json.dumps(to_jsonable(s)))
    else:
        print(f"sweep: {s['cases']} cases ({s['computed']} computed, {s['cached']} cached, {s['failed']} failed) "
              f"in {s['wall_s']:.1f} s on {s['workers']} worker(s) -> {Path(a.out) / 'report.html'}")
    return 0
